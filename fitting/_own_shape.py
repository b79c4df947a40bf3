"""Fits with exact transport in the object's own shape: a fast guess, a path table around it,
a refit, and a new table wherever the fit walks out of the old one."""

from __future__ import annotations

import dataclasses
import sys
import warnings

import numpy as np

import bssrdf_jax as bj

from ._least_squares import FitResult, InadequateModelWarning, OutsideTableError, fit
from ._problem import as_list

__all__ = ["OwnShapeFit", "fit_own_shape"]


@dataclasses.dataclass(frozen=True)
class OwnShapeFit:
    """Outcome of :func:`fit_own_shape`.

    Attributes:
        result: the :class:`FitResult` of the path-table fit (pass ``tables`` with it to
            :func:`fitting.mcmc`).
        tables: the :class:`bssrdf_jax.PathTable` of each target's scene it was fitted with.
        guess: the fast model's fit it started from (a :class:`FitResult`), or None with ``init``.
        rounds: tables traced (1 when the first ladder held the optimum).
        fast_model_error: per fast model name, for the fitted material on the first scene: the
            relative error of its mean radiance per channel (``mean``) and the RMS over pixels of
            its error relative to the mean radiance (``rms``), against the path table: what the
            cheap model would cost on this scene.
    """

    result: FitResult
    tables: list
    guess: FitResult | None
    rounds: int
    fast_model_error: dict


def _ladder_around(material: bj.Material, spread: float):
    sigma_t = np.asarray(material.sigma_t, np.float64)
    return float(sigma_t.min()) / spread, float(sigma_t.max()) * spread


def fit_own_shape(
    targets,
    scenes,
    init: bj.Material | None = None,
    g: float = 0.0,
    spp: int = 256,
    spread: float = 2.0,
    max_rounds: int = 3,
    fast_model: str = bj.models.DEFAULT_MODEL,
    n_samples: int = 65536,
    seed: int = 0,
    progress: bool = True,
    **fit_options,
) -> OwnShapeFit:
    """Fit sigma_a, sigma_s (mm^-1) with exact transport in each target's own scene (eta = 1).

    1. Without ``init``: a fast fit with ``fast_model`` on the :func:`bssrdf_jax.prepare`-d scenes.
    2. A path table per scene (:func:`bssrdf_jax.trace_paths`, ``spp`` paths per pixel and
       extinction node) covering the guess's extinctions / ``spread`` to x ``spread``.
    3. A least-squares fit on the tables (their Monte Carlo variance joins the targets' noise).
       If it converges outside a table, a new one is traced around that point (a message says
       so), up to ``max_rounds`` tables.

    Args:
        targets: one target (image or ``data_synth`` target) or a list.
        scenes: the matching :class:`bssrdf_jax.Scene` (one, or one per target).
        fit_options: passed to :func:`fitting.fit` (``solver``, ``max_steps``, ``free``...).
    Raises:
        ValueError: naming the argument, before any tracing.
    """
    scene_list = as_list(scenes, "scenes", bj.Scene)
    target_list = list(targets) if isinstance(targets, list | tuple) else [targets]
    if len(scene_list) == 1 and len(target_list) > 1:
        scene_list = scene_list * len(target_list)
    if len(scene_list) != len(target_list):
        raise ValueError(f"got {len(target_list)} targets but {len(scene_list)} scenes")
    if int(max_rounds) != max_rounds or max_rounds < 1:
        raise ValueError(f"max_rounds must be an integer >= 1, got {max_rounds}")
    if not spread > 1:
        raise ValueError(f"spread must be > 1, got {spread}")
    if "g" in fit_options.get("free", ()):
        raise ValueError(
            "fit_own_shape fits sigma_a and sigma_s with g fixed (the table is traced for one g)"
        )
    unique = {id(s): s for s in scene_list}
    guess = None
    prepared = None
    if init is None:
        prepared = {
            k: bj.prepare(s, eta=1.0, n_samples=n_samples, progress=progress) for k, s in unique.items()
        }
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", InadequateModelWarning)  # the fast model is only the start
            guess = fit(target_list, [prepared[id(s)] for s in scene_list], g=g, model=fast_model)
        init = guess.material
    elif not isinstance(init, bj.Material):
        raise TypeError(f"init must be a bssrdf_jax.Material, got {type(init).__name__}")
    around = init
    for round_ in range(1, int(max_rounds) + 1):
        ladder = _ladder_around(around, spread)
        tables = {
            k: bj.trace_paths(s, around, sigma_t_range=ladder, spp=spp, seed=seed, progress=progress)
            for k, s in unique.items()
        }
        table_list = [tables[id(s)] for s in scene_list]
        try:
            result = fit(target_list, table_list, init=around, **fit_options)
            break
        except OutsideTableError as error:
            if round_ == max_rounds:
                raise
            around = bj.Material(error.material.sigma_a, error.material.sigma_s, around.g, 1.0)
            print(
                f"fit_own_shape: the optimum left the path table ({error}); tracing round {round_ + 1} "
                "around it",
                file=sys.stderr,
            )
    fast_error = {}
    first = scene_list[0]
    if prepared is None:
        prepared = {id(first): bj.prepare(first, eta=1.0, n_samples=n_samples, progress=progress)}
    exact = np.asarray(table_list[0].render(result.material), np.float64)
    mask = table_list[0].mask
    for name in ("jensen2001", "better_dipole", "pbd", "tabulated"):
        try:
            image = np.asarray(bj.render(prepared[id(first)], result.material, model=name), np.float64)
        except (ValueError, OSError):  # a model that cannot render this material (e.g. no table)
            continue
        mean_exact = exact[mask].mean(0)
        fast_error[name] = {
            "mean": (image[mask].mean(0) / mean_exact - 1).tolist(),
            "rms": (np.sqrt(np.mean((image[mask] - exact[mask]) ** 2, axis=0)) / mean_exact).tolist(),
        }
    return OwnShapeFit(result, table_list, guess, round_, fast_error)
