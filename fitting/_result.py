"""The one result type of :func:`fitting.fit`."""

from __future__ import annotations

import dataclasses

import numpy as np

import bssrdf_jax as bj

from ._adequacy import Adequacy

__all__ = ["FitResult"]


class IdentifiabilityWarning(UserWarning):
    """The images constrain some parameter combination poorly (or not at all)."""


class InadequateModelWarning(UserWarning):
    """The model does not explain the image (FitResult.adequacy): its error bars are not calibrated."""


class OutsideTableError(ValueError):
    """What was asked lies outside what the given path table can evaluate; ``material`` is where
    (trace a table around it, or pass the Scene so that the fit traces its own)."""

    def __init__(self, message, material=None):
        super().__init__(message)
        self.material = material


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fitting.fit`, whichever rung of the ladder won.

    Attributes:
        materials: per free region's name (``"medium"`` for one object), the fitted
            :class:`bssrdf_jax.Material` (mm^-1); :attr:`material` for one medium.
        params, names: the fitted parameters (logs of mm^-1, ``log_sigma_a[R]`` ... or
            ``core.log_sigma_a[R]``; ``atanh_g``; ``log_scale``).
        covariance: the Laplace covariance of ``params`` (with the renderer's or the tables' own
            error where it is in the likelihood).
        stderr: Laplace standard errors in the coefficients' units, keyed ``sigma_a``, ``sigma_s``,
            ``g`` (one medium) or ``<region>.sigma_a`` ...; (3,) each.
        intervals: per coefficient and channel (``sigma_s[R]``, ``core.sigma_a[B]``, ``scale[G]``)
            an :class:`fitting.Interval` from the profile likelihood: limits that hold along flat
            directions, or a bound, or ``"unconstrained"`` (what the image cannot tell).
        scale: (3,) the fitted image scale (ones unless ``"scale"`` is free).
        adequacy: does the model explain the image (:class:`fitting.Adequacy`)?
        identifiability: the parameter combinations the image constrains poorly, and the
            coefficients it does not constrain (their intervals' kinds).
        rung: the rung that won (a profile model's name, ``"own-shape"``, ``"layered"``).
        rungs: what each rung tried cost and scored (``name``, ``seconds``, ``adequacy``,
            ``model_error``: its own error on this scene in noise sigmas, ``chosen``, ``why``).
        warnings: every note for people (also issued as Python warnings).
        residual_norm, iterations, converged, seconds (solving, tracing excluded),
        trace_seconds, condition_number, singular_values, jacobian, noise_known, residual_scale.
        problem: the fitted likelihood (what :func:`fitting.mcmc` samples).
        renderables: per target, what rendered it (``.table`` for the exact rungs).
        model: the profile model (profile rungs), else None.
        table_error: the tables' correlated error (exact rungs with ``Tables(table_error=...)``):
            ``covariance`` (p, p) in ``params``, ``tables``, ``bias``, ``pooled``; else None.
        renderer_error: the binned renderer's own error (:class:`fitting.RendererError`) in the
            likelihood, or None.
        efficiency: an exact fit with a noise model: per coefficient its standard error against
            the image's own (the tables' noise left out), and the paths per pixel and node that
            would bring every one within 1.2x (:class:`fitting.Efficiency`); else None.
    """

    materials: dict
    params: np.ndarray
    names: list
    covariance: np.ndarray
    stderr: dict
    intervals: dict
    scale: np.ndarray
    adequacy: Adequacy
    identifiability: list
    rung: str
    rungs: list
    warnings: list
    residual_norm: float
    iterations: int
    converged: bool
    seconds: float
    trace_seconds: float
    condition_number: float
    singular_values: np.ndarray
    jacobian: np.ndarray
    noise_known: bool
    residual_scale: float
    problem: object
    renderables: list
    model: object = None
    table_error: dict | None = None
    renderer_error: object = None
    discrepancy: object = None
    efficiency: object = None

    @property
    def material(self) -> bj.Material:
        """The fitted material of a one-medium fit."""
        if len(self.materials) != 1:
            raise AttributeError(f"this fit has several regions {list(self.materials)}: use .materials[name]")
        return next(iter(self.materials.values()))

    @property
    def tables(self) -> list:
        """The path tables fitted (exact rungs), else []."""
        return [r.table for r in self.renderables if hasattr(r, "table")]

    def unconstrained(self) -> list[str]:
        """The coefficients whose interval is a bound or unconstrained."""
        return [name for name, interval in self.intervals.items() if interval.kind != "interval"]

    def summary(self) -> dict:
        """Everything above as JSON-ready values (the CLI writes it)."""
        return {
            "rung": self.rung,
            "materials_per_mm": {
                name: {
                    "sigma_a": np.asarray(m.sigma_a).tolist(),
                    "sigma_s": np.asarray(m.sigma_s).tolist(),
                    "g": np.asarray(m.g).tolist(),
                    "eta": float(np.asarray(m.eta)),
                }
                for name, m in self.materials.items()
            },
            "stderr_per_mm": {k: np.asarray(v).tolist() for k, v in self.stderr.items()},
            "intervals": {k: v.to_dict() for k, v in self.intervals.items()},
            "scale": np.asarray(self.scale).tolist(),
            "adequacy": self.adequacy.to_dict(),
            "identifiability": list(self.identifiability),
            "rungs": self.rungs,
            "params": dict(zip(self.names, np.asarray(self.params).tolist(), strict=True)),
            "residual_norm": self.residual_norm,
            "iterations": self.iterations,
            "converged": self.converged,
            "seconds": self.seconds,
            "trace_seconds": self.trace_seconds,
            "condition_number": self.condition_number,
            "table_error": None if self.table_error is None else _json(self.table_error),
            "efficiency": None if self.efficiency is None else self.efficiency.to_dict(),
            "warnings": list(self.warnings),
        }


def _json(value):
    if isinstance(value, dict):
        return {k: _json(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_json(v) for v in value]
    return value
