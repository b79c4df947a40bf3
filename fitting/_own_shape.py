"""Fits with exact transport in the object's own shape: a fast guess, a path table around it,
a refit, and a new table wherever the fit walks out of the old one."""

from __future__ import annotations

import dataclasses
import sys
import warnings

import numpy as np

import bssrdf_jax as bj

from ._least_squares import FitResult, IdentifiabilityWarning, InadequateModelWarning, OutsideTableError, fit
from ._problem import _as_target, as_list, default_initial_material
from ._renderer_error import NOISE_CORRECTIONS, RendererError, pool_table_error, renderer_error, retrace_seed

# a fast fit further than this factor from the brightness guess in any coefficient is not used
_GUESS_RANGE = 30.0

__all__ = ["OwnShapeFit", "fit_own_shape"]


@dataclasses.dataclass(frozen=True)
class OwnShapeFit:
    """Outcome of :func:`fit_own_shape`.

    Attributes:
        result: the :class:`FitResult` of the path-table fit (pass ``tables`` with it to
            :func:`fitting.mcmc`).
        tables: the :class:`bssrdf_jax.PathTable` of each target's scene it was fitted with.
        guess: the fast model's fit (a :class:`FitResult`), or None with ``init``.
        start: the material the first table was traced around and the fit started from (``init``,
            the fast fit's, or the brightness guess when the fast fit ran off).
        rounds: tables traced (1 when the first ladder held the optimum).
        fast_model_error: per fast model name, for the fitted material on the first scene: the
            relative error of its mean radiance per channel (``mean``) and the RMS over pixels of
            its error relative to the mean radiance (``rms``), against the path table: what the
            cheap model would cost on this scene.
        table_error: the tables' correlated Monte Carlo error (a :class:`RendererError` from
            ``table_error`` tables), already in ``result``'s likelihood; None without it.  With
            ``pool``, the pooled tables' error: its ``bias`` is the estimated bias the tables'
            noise leaves in ``result`` (in its parameters, logs of mm^-1), ``estimates`` the
            single tables' fits.
    """

    result: FitResult
    tables: list
    guess: FitResult | None
    start: bj.Material
    rounds: int
    fast_model_error: dict
    table_error: RendererError | None = None


def _ladder_around(material: bj.Material, spread: float):
    sigma_t = np.asarray(material.sigma_t, np.float64)
    return float(sigma_t.min()) / spread, float(sigma_t.max()) * spread


_EDGE_STEPS = 2


def _near_edge(material: bj.Material, table: bj.PathTable) -> str | None:
    """Why the optimum should get a new table (within two node steps of the ladder's ends: the
    splines' natural end conditions and a truth beyond the end both pull it there; measured on the
    64 px marble cube, a fit started at the truth 1.1 steps from the end moved sigma_s 10%), or
    None."""
    sigma_t = np.asarray(material.sigma_t, np.float64)
    low, high = table.sigma_t_range
    step = float(np.exp(_EDGE_STEPS * np.max(np.diff(table.log_sigma_t))))
    if np.any(sigma_t < low * step) or np.any(sigma_t > high / step):
        return (
            f"the optimum's sigma_t {np.round(sigma_t, 4).tolist()} mm^-1 lies within {_EDGE_STEPS} node steps of the "
            f"ladder's ends [{low:.4g}, {high:.4g}]"
        )
    return None


def fit_own_shape(
    targets,
    scenes,
    init: bj.Material | None = None,
    g: float = 0.0,
    eta: float = 1.0,
    spp: int = 256,
    spread: float = 2.0,
    max_rounds: int = 3,
    fast_model: str = "pbd",
    n_samples: int = 65536,
    seed: int = 0,
    progress: bool = True,
    table_error: int = 0,
    pool: bool = True,
    noise_correction: str = "auto",
    **fit_options,
) -> OwnShapeFit:
    """Fit sigma_a, sigma_s (mm^-1) with exact transport in each target's own scene.

    1. Without ``init``: a fast fit with ``fast_model`` (from the brightness guess; the brightness
       guess itself if the fit runs more than 30x away from it) on the :func:`bssrdf_jax.prepare`-d scenes.
    2. A path table per scene (:func:`bssrdf_jax.trace_paths`, ``spp`` paths per pixel and
       extinction node) covering the guess's extinctions / ``spread`` to x ``spread``.
    3. A least-squares fit on the tables (their Monte Carlo variance joins the targets' noise).
       If it converges outside a table, or within two node steps of its sigma_t ladder's ends, a
       new one is traced around that point (a message says so), up to ``max_rounds`` tables
       (then: an :class:`OutsideTableError`, or a warning for an optimum near the edge).
    4. With ``table_error``: the last table is traced again with ``table_error - 1`` other seeds
       and the fits' spread over the tables joins the likelihood (:func:`fitting.renderer_error`),
       and the fit is repeated with it.  The per-pixel table variance of step 3 cannot describe
       an error that the same paths share across pixels, nodes and channels: on the 64 px marble
       cube behind eta = 1.5 the spread of refits over 8 tables was up to 10x the noise's sigma
       (sigma_s[R]); on a 16 px skin1 cube the variance of fits over independent tables was 1.8x
       the per-pixel likelihood's, 0.8x the likelihood's with the table error (tests/test_transport.py).
    5. With ``table_error`` and ``pool``: the fit is repeated on the tables pooled (N times the
       paths), minimising chi^2 less the variance that the N tables' spread estimates (an
       unbiased estimate of the exact table's chi^2), with the single tables' error over N in
       the likelihood (:func:`fitting.pool_table_error`): a table's noise biases a weakly
       constrained fit consistently (sigma_s -12...-26% from single 256-path tables on the
       marble cube behind eta = 1.5, -5% from 6 of them pooled, -1...+2% pooled and corrected).
       By default the corrected estimate is kept only where its estimated mean square error is
       the smaller (``noise_correction``).

    Args:
        targets: one target (image or ``data_synth`` target) or a list.
        scenes: the matching :class:`bssrdf_jax.Scene` (one, or one per target).
        g, eta: the fixed HG g and relative index (``init``'s when given; eta != 1 needs an
            environment light, see :func:`bssrdf_jax.trace_paths`).
        table_error: 0 (the per-pixel table variance only) or the number of tables, the fitted
            one included, that the tables' error is estimated from (>= 3; each more costs one
            trace, ``OwnShapeFit.tables[0].stats_dict()["trace_seconds"]``).
        pool: with ``table_error``, fit on the pooled tables (step 5; ``OwnShapeFit.tables`` are
            then the pooled ones); False: on the last single table, with its error.
        noise_correction: with ``pool``, which pooled estimate is reported: ``"auto"`` (the one
            of smaller estimated mean square error), ``"always"`` (noise-corrected) or
            ``"never"`` (least squares); see :func:`fitting.pool_table_error`.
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
    if int(table_error) != table_error or table_error < 0 or table_error in (1, 2):
        raise ValueError(f"table_error must be 0 or an integer >= 3, got {table_error}")
    if table_error and not all(
        (std := _as_target(t)[2]) is not None and np.any(std > 0) for t in target_list
    ):
        raise ValueError("table_error needs targets with a noise model (noise_std > 0)")
    if noise_correction not in NOISE_CORRECTIONS:
        raise ValueError(f"noise_correction must be one of {NOISE_CORRECTIONS}, got {noise_correction!r}")
    if "renderer_error" in fit_options:
        raise ValueError(
            "fit_own_shape estimates the tables' error itself: pass table_error=, not renderer_error="
        )
    if "g" in fit_options.get("free", ()):
        raise ValueError(
            "fit_own_shape fits sigma_a and sigma_s with g fixed (the table is traced for one g)"
        )
    if init is not None:
        if not isinstance(init, bj.Material):
            raise TypeError(f"init must be a bssrdf_jax.Material, got {type(init).__name__}")
        eta = float(init.eta)
    if not (np.isfinite(eta) and eta > 0):
        raise ValueError(f"eta must be > 0, got {eta}")
    if eta != 1.0 and any(
        isinstance(light, bj.DirectionalLight | bj.PointLight) for s in scene_list for light in s.lights
    ):
        raise ValueError(
            f"eta = {eta}: a path through a smooth dielectric boundary cannot reach a directional or "
            "point light; light the scene with an EnvironmentLight, or use eta = 1"
        )
    unique = {id(s): s for s in scene_list}
    guess = None
    prepared = None
    if init is None:
        prepared = {
            k: bj.prepare(s, eta=eta, n_samples=n_samples, progress=progress) for k, s in unique.items()
        }
        prepared_list = [prepared[id(s)] for s in scene_list]
        brightness = default_initial_material(target_list, prepared_list, g=g, eta=eta, model=fast_model)
        with warnings.catch_warnings():
            warnings.simplefilter(
                "ignore", (InadequateModelWarning, IdentifiabilityWarning)
            )  # only the start
            guess = fit(target_list, prepared_list, init=brightness, g=g, model=fast_model)
        init = guess.material
        # a fast model far from the image can run off to a degenerate optimum (measured: skin1 on
        # a 64 px Mitsuba target, sigma_s[B] -> 1e-12): then start from the brightness guess
        ratios = np.concatenate(
            [
                np.asarray(init.sigma_a, np.float64) / np.asarray(brightness.sigma_a, np.float64),
                np.asarray(init.sigma_s, np.float64) / np.asarray(brightness.sigma_s, np.float64),
            ]
        )
        if not guess.converged or not np.all((ratios > 1 / _GUESS_RANGE) & (ratios < _GUESS_RANGE)):
            warnings.warn(
                f"fit_own_shape: the {fast_model} fit ran {np.round(ratios, 3).tolist()} x from the "
                "brightness guess (or did not converge); the path table starts from the brightness guess",
                stacklevel=2,
            )
            init = brightness
    around = start = init
    for round_ in range(1, int(max_rounds) + 1):
        ladder = _ladder_around(around, spread)
        tables = {
            k: bj.trace_paths(s, around, sigma_t_range=ladder, spp=spp, seed=seed, progress=progress)
            for k, s in unique.items()
        }
        table_list = [tables[id(s)] for s in scene_list]
        try:
            result = fit(target_list, table_list, init=around, **fit_options)
            reason = _near_edge(result.material, table_list[0])
        except OutsideTableError as error:
            result, reason = None, str(error)
            optimum = error.material
        else:
            optimum = result.material
        if reason is None:
            break
        if round_ == max_rounds:
            if result is None:
                raise OutsideTableError(reason, optimum)
            warnings.warn(f"fit_own_shape: after {round_} tables, {reason}", stacklevel=2)
            break
        around = bj.Material(optimum.sigma_a, optimum.sigma_s, around.g, eta)
        print(f"fit_own_shape: {reason}; tracing table {round_ + 1} around it", file=sys.stderr)
    error = None
    if table_error:
        if progress:
            print(
                f"fit_own_shape: tracing {int(table_error) - 1} more tables for the tables' own error",
                file=sys.stderr,
            )
        error = renderer_error(
            target_list, scene_list, table_list, result, n_preparations=int(table_error),
            seed=retrace_seed(seed), progress=progress,
        )  # fmt: skip
        if pool:
            result, table_list, error = pool_table_error(
                target_list, table_list, result, error, noise_correction=noise_correction, **fit_options
            )
        else:
            result = fit(target_list, table_list, init=result.material, renderer_error=error, **fit_options)
    fast_error = {}
    first = scene_list[0]
    if prepared is None:
        prepared = {id(first): bj.prepare(first, eta=eta, n_samples=n_samples, progress=progress)}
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
    return OwnShapeFit(result, table_list, guess, start, round_, fast_error, error)
