"""Fits of a layered object's coefficients: one region with the others known, or two together.

The scene (:class:`bssrdf_jax.LayeredScene`) holds every region's medium: the known ones and a
guess for the free ones.  :func:`fit_layers` traces path tables around the guess (one free
region: a :class:`bssrdf_jax.PathTable` of it; two: a :class:`bssrdf_jax.JointPathTable`),
fits by Levenberg-Marquardt on the log coefficients, and traces again around the optimum while it
lies outside a table or near a ladder's end.  The likelihood is the targets' noise plus each
table's Monte Carlo variance at the current coefficients (re-evaluated at the optimum, as in
:func:`fitting.fit`); every pixel of the object is fitted unless ``max_table_relative_std``
screens out those whose table estimate is noisy (``fit``'s default, not this one's: on the
layered sphere the screened pixels are where light has crossed the core, and leaving them out
biased the core's blue coefficients 26-28% low; benchmarks/layered.py).  The result carries the
Laplace covariance, the identifiability report (the parameter combinations the images constrain
poorly, named by region) and the adequacy verdict.  With ``table_error`` the tables are
re-traced, pooled and fitted again (least squares, or the noise-corrected objective of
:func:`fitting.pool_table_error`), their correlated error added to the covariance.
:func:`mcmc_layers` samples the noise's likelihood with emcee and widens the samples by that
error.

Parameters: theta = per free region (log sigma_a[R, G, B], log sigma_s[R, G, B]), log mm^-1,
named ``<region>.log_sigma_a[R]`` ....
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

import bssrdf_jax as bj
from bssrdf_jax.transport import JointPathTable, pool_joint_tables, pool_tables

from ._adequacy import Adequacy
from ._least_squares import (
    RESIDUAL_SCALE_ATOL,
    IdentifiabilityWarning,
    OutsideTableError,
    _solve_corrected,
    _solver,
    assess,
    residual_resolution,
)
from ._mcmc import DEFAULT_PRIOR_BOUNDS, MCMCResult, _recentring_shift, check_prior_bounds, sample, start_ball
from ._problem import CHANNELS, _as_target, draws_variance, floored_mask, whitening_of
from ._renderer_error import (
    NOISE_CORRECTIONS,
    _jackknife_covariance,
    choose_corrected,
    psd_root,
    retrace_seed,
    shift_covariance,
)

__all__ = ["LayeredFit", "fit_layers", "mcmc_layers"]

_REWEIGHTS = 4
_EDGE_STEPS = 2


class _LayeredProblem(eqx.Module):
    """Fixed data of a layered fit (a pytree): per target its table, fitted pixels, data, weights."""

    prepared: tuple  # per target: a PathTable (one free region) or a JointPathTable (two)
    select: tuple
    data: tuple
    weight: tuple
    base: tuple  # per free region: a Material with its fixed g and eta
    regions: tuple = eqx.field(static=True)
    noise_known: bool = eqx.field(static=True)
    # the tables' correlated error (fit_layers' table_error): (basis, shrink) as Problem.whiten
    whiten: tuple | None = None
    # per target, the N tables pooled into its table, when the estimate is the noise-corrected
    # one (as Problem.draws); None otherwise
    draws: tuple | None = None

    @property
    def names(self) -> list[str]:
        return [f"{r}.log_{k}[{c}]" for r in self.regions for k in ("sigma_a", "sigma_s") for c in CHANNELS]

    def materials(self, theta) -> list:
        out = []
        for i, base in enumerate(self.base):
            part = theta[6 * i : 6 * i + 6]
            out.append(bj.Material.unchecked(jnp.exp(part[:3]), jnp.exp(part[3:]), base.g, base.eta))
        return out

    def predictions(self, theta):
        materials = self.materials(theta)
        return [_render(table, materials)[s] for table, s in zip(self.prepared, self.select, strict=True)]

    def residuals(self, theta):
        parts = [
            ((p - d) * w).reshape(-1)
            for p, d, w in zip(self.predictions(theta), self.data, self.weight, strict=True)
        ]
        r = jnp.concatenate(parts)
        if self.whiten is not None:
            basis, shrink = self.whiten
            r = r + basis @ (shrink * (basis.T @ r))
        return r

    def noise_correction(self, theta):
        """What the pooled tables' own noise adds to |residuals|^2, estimated without bias from
        their draws (as ``fitting.Problem.noise_correction``; 0.0 without draws)."""
        if self.draws is None:
            return jnp.zeros((), jnp.result_type(float))
        materials = self.materials(theta)
        return draws_variance(
            self.draws, self.select, self.weight, self.whiten, lambda t: _render(t, materials)
        )


def _render(table, materials, check=False):
    if isinstance(table, JointPathTable):
        return table.render_pixels(materials, check=check)
    return table.render_pixels(materials[0], check=check)


def _variance(table, materials):
    if isinstance(table, JointPathTable):
        return table.pixel_variance(materials)
    return table.pixel_variance(materials[0])


def _theta_of(materials) -> np.ndarray:
    return np.concatenate(
        [
            np.concatenate(
                [np.log(np.asarray(m.sigma_a, np.float64)), np.log(np.asarray(m.sigma_s, np.float64))]
            )
            for m in materials
        ]
    )


def _build(targets, tables, regions, base, at, screen) -> _LayeredProblem:
    selects, data, weights, known = [], [], [], []
    for k, (target, table) in enumerate(zip(targets, tables, strict=True)):
        image, mask, std = _as_target(target)
        if image.shape[:2] != (table.height, table.width):
            raise ValueError(
                f"target {k} has shape {image.shape[:2]} but its scene renders {(table.height, table.width)}"
            )
        rows = np.asarray(table.pixel_index)
        use = np.ones(table.n_pixels, bool)
        if mask is not None:
            use &= np.asarray(mask, bool).reshape(-1)[rows]
        value = np.abs(np.asarray(_render(table, at), np.float64))
        table_var = np.asarray(_variance(table, at), np.float64)
        if screen:
            use &= np.all(np.sqrt(table_var) <= screen * value, axis=1)
        if not np.any(use):
            raise ValueError(
                f"target {k}: no pixel is in its mask with a reliable path-table estimate: trace with more spp"
            )
        values = image.reshape(-1, 3)[rows[use]]
        if not np.all(np.isfinite(values)):
            raise ValueError(f"target {k} has NaN or inf pixels inside the object")
        if std is not None and np.any(std > 0):
            pixel_std = std.reshape(-1, 3)[rows[use]]
            if np.any(pixel_std <= 0):
                raise ValueError(
                    f"target {k}: noise_std must be > 0 at every fitted pixel (or 0 everywhere: unknown)"
                )
            w = 1.0 / np.sqrt(pixel_std**2 + table_var[use])
            known.append(True)
        else:
            w = np.ones_like(values)
            known.append(False)
        dtype = jnp.result_type(float)
        selects.append(jnp.asarray(np.flatnonzero(use), jnp.int32))
        data.append(jnp.asarray(values, dtype))
        weights.append(jnp.asarray(w, dtype))
    if any(known) and not all(known):
        raise ValueError("either every target carries a positive noise std or none does")
    return _LayeredProblem(
        tuple(tables), tuple(selects), tuple(data), tuple(weights), tuple(base), tuple(regions), all(known)
    )


@eqx.filter_jit
def _solve(theta0, problem: _LayeredProblem, solver, max_steps: int):
    import optimistix as optx

    scale = RESIDUAL_SCALE_ATOL / residual_resolution(problem.data, problem.weight, problem.noise_known)
    sol = optx.least_squares(
        lambda theta, args: problem.residuals(theta) * scale, solver, theta0, max_steps=max_steps, throw=False
    )
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


@dataclasses.dataclass(frozen=True)
class LayeredFit:
    """Outcome of :func:`fit_layers`.

    Attributes:
        materials: per free region name, the fitted :class:`bssrdf_jax.Material` (mm^-1).
        scene: the first target's scene with the fitted media.
        params, names: the fitted log coefficients (``<region>.log_sigma_a[R]`` ...).
        covariance: Laplace covariance of ``params``; stderr: per region, ``sigma_a`` and
            ``sigma_s`` standard errors (mm^-1).
        singular_values, condition_number: of the weighted Jacobian; warnings: the
            identifiability report (poorly constrained combinations, named) and other notes.
        adequacy: whether the tables explain the images (:class:`fitting.Adequacy`).
        residual_norm, iterations, converged, seconds (least squares, tracing excluded),
        trace_seconds, rounds (tables traced per scene), tables, noise_known, residual_scale.
        problem: the fitted likelihood (what :func:`mcmc_layers` samples).
        table_error: with ``table_error`` tables, the (p, p) covariance their correlated
            Monte Carlo error adds to the estimate (already in ``covariance`` and ``problem``:
            C, or C / N + b b^T when pooled); None without.
        table_bias: when pooled, b (p,), the pooled least-squares estimate's estimated bias
            (log units).
        pooled_estimates: when pooled, both estimates and the choice between them:
            ``"uncorrected"`` (the pooled least squares), ``"corrected"`` (the noise-corrected
            objective's optimum, unless ``noise_correction="never"`` or it failed),
            ``"uncorrected_squared_bias"``, ``"correction_added_variance"`` and ``"chosen"``
            (see :func:`fitting.pool_table_error`).
    """

    materials: dict
    scene: object
    params: np.ndarray
    names: list
    covariance: np.ndarray
    stderr: dict
    singular_values: np.ndarray
    condition_number: float
    warnings: list
    adequacy: Adequacy
    residual_norm: float
    iterations: int
    converged: bool
    seconds: float
    trace_seconds: float
    rounds: int
    tables: list
    noise_known: bool
    residual_scale: float
    problem: object
    table_error: np.ndarray | None = None
    table_bias: np.ndarray | None = None
    pooled_estimates: dict | None = None

    def summary(self) -> dict:
        out = {
            "materials_per_mm": {
                name: {"sigma_a": np.asarray(m.sigma_a).tolist(), "sigma_s": np.asarray(m.sigma_s).tolist()}
                for name, m in self.materials.items()
            },
            "stderr_per_mm": {
                name: {k: np.asarray(v).tolist() for k, v in e.items()} for name, e in self.stderr.items()
            },
            "condition_number": self.condition_number,
            "adequacy": self.adequacy.to_dict(),
            "converged": self.converged,
            "iterations": self.iterations,
            "seconds": self.seconds,
            "trace_seconds": self.trace_seconds,
            "rounds": self.rounds,
            "warnings": self.warnings,
        }
        if self.table_error is not None:
            out["table_error"] = {
                "pooled": self.table_bias is not None,
                "estimated_bias_log": None
                if self.table_bias is None
                else np.asarray(self.table_bias).tolist(),
            }
            if self.pooled_estimates is not None:
                out["table_error"].update(
                    {
                        k: v.tolist() if isinstance(v, np.ndarray) else v
                        for k, v in self.pooled_estimates.items()
                    }
                )
        return out


def _why_retrace(materials, tables) -> str | None:
    """Why the optimum needs new tables (outside one, or within two node steps of a ladder's
    end), or None."""
    table = tables[0]
    for i, m in enumerate(materials):
        sigma_t = np.asarray(m.sigma_t, np.float64)
        if isinstance(table, JointPathTable):
            low, high = table.sigma_t_range(i)
            log_nodes, name = table.log_sigma_t[i], table.regions[i]
        else:
            low, high = table.sigma_t_range
            log_nodes, name = table.log_sigma_t, table.region
        step = float(np.exp(_EDGE_STEPS * np.max(np.diff(log_nodes))))
        if np.any(sigma_t < low * step) or np.any(sigma_t > high / step):
            return (
                f"region {name!r}: the optimum's sigma_t {np.round(sigma_t, 4).tolist()} mm^-1 lies within "
                f"{_EDGE_STEPS} node steps of the ladder's ends [{low:.4g}, {high:.4g}]"
            )
    return _outside(materials, tables)


def _trace(scene, regions, around, spread, spp, seed, progress, joint_albedos, max_spp):
    ranges = []
    for m in around:
        sigma_t = np.asarray(m.sigma_t, np.float64)
        ranges.append((float(sigma_t.min()) / spread, float(sigma_t.max()) * spread))
    if len(regions) == 1:
        return bj.trace_paths(
            scene,
            around[0],
            sigma_t_range=ranges[0],
            spp=spp,
            seed=seed,
            progress=progress,
            region=regions[0],
        )
    return bj.trace_joint_paths(
        scene,
        regions,
        around,
        sigma_t_ranges=ranges,
        spp=spp,
        seed=seed,
        progress=progress,
        n_albedos=joint_albedos,
    )


def fit_layers(
    targets,
    scenes,
    free,
    init=None,
    spp: int = 256,
    max_spp: int | None = 2048,
    spread: float = 2.0,
    max_rounds: int = 3,
    solver: str = "lm",
    max_steps: int = 200,
    condition_threshold: float = 50.0,
    max_table_relative_std: float | None = None,
    joint_albedos: int = 12,
    seed: int = 0,
    progress: bool = True,
    table_error: int = 0,
    pool: bool = True,
    noise_correction: str = "auto",
) -> LayeredFit:
    """Fit the sigma_a, sigma_s (mm^-1) of one or two regions of a layered object, the others known.

    Args:
        targets: one target (image or ``data_synth`` target) or a list (views, lights).
        scenes: the matching :class:`bssrdf_jax.LayeredScene` (one, or one per target): its
            regions' media are the known ones and, for the free regions, the start (unless
            ``init``).
        free: a region name, or two.
        init: per free region name, a starting :class:`bssrdf_jax.Material` (its g and index
            are the region's: they stay fixed).
        spp: camera paths per pixel and extinction node (pair) of each table.
        max_spp: one free region: pixels whose estimate is noisier than 5% get more paths, up to
            this (see :func:`bssrdf_jax.trace_paths`; their estimates are heavy-tailed, and
            without it a table's realisation can pull the fit several sigma: measured in
            benchmarks/layered.py).  Two regions: unused (every pixel gets ``spp``).
        spread: a table's ladder covers the guess's extinctions / spread .. x spread.
        max_rounds: tables traced at most (the fit refits on a new table around its optimum
            while that lies outside, or within two node steps of a ladder's end).
        joint_albedos: albedo nodes per region of a two-region table.
        max_table_relative_std: pixels whose table estimate has a larger relative Monte Carlo
            std at the current coefficients are left out; None (the default): keep all.  Unlike
            :func:`fitting.fit` (whose default, :data:`fitting.TABLE_RELATIVE_STD`, the cube's
            unlit faces need), a layered object is fitted whole: on the two-layer sphere the
            screen at 0.1 leaves out 17-19 of 188 pixels, the dim band where light has crossed
            the core, and the joint fit's core blue sigma_a, sigma_s came out 28% and 26% low
            with it, 5.1% and 7.3% without (benchmarks/layered.py).
        table_error: 0, or the number of tables (the fitted one included, the others traced
            around the same guess with other seeds) from which the tables' correlated Monte
            Carlo error is estimated and added to the likelihood as a low-rank covariance
            (:func:`fitting.renderer_error`'s method; the optimum stays, the covariance grows by
            the spread of the estimate over tables).  >= 3; each more costs one trace.
        pool: with ``table_error``, fit again on each table pooled with its re-traces (N times
            the paths, so a table noise's bias on the fit falls N-fold), with C / N + b b^T in
            the likelihood (b: the estimated bias of the pooled estimate, see
            :func:`fitting.pool_table_error`); ``tables`` are then the pooled ones.  False: the
            first table's fit, with C.
        noise_correction: with ``pool``, ``"auto"``, ``"always"`` or ``"never"``: whether the
            pooled estimate minimises |r|^2 less the pooled tables' own noise (its N draws'
            spread), which removes the bias the tables' noise gives a weakly constrained fit,
            at the cost of that estimate's own noise (a leave-one-draw-out jackknife widens its
            covariance); ``"auto"`` keeps the estimate of the smaller estimated mean square
            error, as :func:`fitting.pool_table_error` does.
    Raises:
        ValueError: naming the argument, before any tracing.
    """
    scene_list = list(scenes) if isinstance(scenes, list | tuple) else [scenes]
    target_list = list(targets) if isinstance(targets, list | tuple) else [targets]
    for k, s in enumerate(scene_list):
        if not isinstance(s, bj.LayeredScene):
            raise TypeError(f"scenes[{k}] must be a bssrdf_jax.LayeredScene, got {type(s).__name__}")
    if len(scene_list) == 1 and len(target_list) > 1:
        scene_list = scene_list * len(target_list)
    if len(scene_list) != len(target_list):
        raise ValueError(f"got {len(target_list)} targets but {len(scene_list)} scenes")
    regions = (free,) if isinstance(free, str) else tuple(free)
    if len(regions) not in (1, 2) or len(set(regions)) != len(regions):
        raise ValueError(f"free must name one region or two different ones, got {free!r}")
    for s in scene_list:
        for name in regions:
            if name not in s.names:
                raise ValueError(f"free: no region {name!r}; the scene has {s.names}")
            if s.region(name).medium is None:
                raise ValueError(f"free region {name!r} is clear (no medium): nothing to fit")
    init = dict(init or {})
    for name in init:
        if name not in regions:
            raise ValueError(f"init gives region {name!r}, which is not free ({list(regions)})")
    start = []
    for name in regions:
        region = scene_list[0].region(name)
        m = init.get(name, region.medium)
        if not isinstance(m, bj.Material):
            raise TypeError(f"init[{name!r}] must be a bssrdf_jax.Material, got {type(m).__name__}")
        if abs(float(np.asarray(m.eta)) - region.eta) > 1e-9:
            raise ValueError(
                f"init[{name!r}].eta = {float(np.asarray(m.eta))} must be the region's index {region.eta}"
            )
        if np.ptp(np.asarray(m.g)) > 0:
            raise ValueError(f"init[{name!r}] needs one g for all channels")
        if not (np.all(np.asarray(m.sigma_a) > 0) and np.all(np.asarray(m.sigma_s) > 0)):
            raise ValueError(f"init[{name!r}] must have sigma_a > 0 and sigma_s > 0 (the fit works in logs)")
        start.append(m)
    for k, (target, s) in enumerate(zip(target_list, scene_list, strict=True)):
        image, _, _ = _as_target(target)
        floored_mask(target)
        if image.shape[:2] != (s.camera.height, s.camera.width):
            raise ValueError(
                f"target {k} has shape {image.shape[:2]} but its scene renders {(s.camera.height, s.camera.width)}"
            )
    if int(max_rounds) != max_rounds or max_rounds < 1:
        raise ValueError(f"max_rounds must be an integer >= 1, got {max_rounds}")
    if not spread > 1:
        raise ValueError(f"spread must be > 1, got {spread}")
    if max_table_relative_std is not None and not max_table_relative_std > 0:
        raise ValueError(f"max_table_relative_std must be > 0 or None, got {max_table_relative_std}")
    if int(table_error) != table_error or table_error < 0 or table_error in (1, 2):
        raise ValueError(f"table_error must be 0 or an integer >= 3, got {table_error}")
    if noise_correction not in NOISE_CORRECTIONS:
        raise ValueError(f"noise_correction must be one of {NOISE_CORRECTIONS}, got {noise_correction!r}")
    if table_error and not all(
        (std := _as_target(t)[2]) is not None and np.any(std > 0) for t in target_list
    ):
        raise ValueError("table_error needs targets with a noise model (noise_std > 0)")
    solve_with = _solver(solver, None, None)

    unique = {id(s): s for s in scene_list}
    around = start
    trace_seconds = 0.0
    recorded = []  # warnings the result keeps, besides the identifiability report
    base = [bj.Material(1.0, 1.0, float(np.asarray(m.g)[0]), float(np.asarray(m.eta))) for m in start]
    for round_ in range(1, int(max_rounds) + 1):
        t0 = time.perf_counter()
        tables = {
            k: _trace(s, regions, around, spread, spp, seed, progress, joint_albedos, max_spp)
            for k, s in unique.items()
        }
        trace_seconds += time.perf_counter() - t0
        table_list = [tables[id(s)] for s in scene_list]
        t0 = time.perf_counter()
        with tqdm(
            total=_REWEIGHTS + 1,
            desc=f"fit_layers: solve on table {round_}",
            unit="round",
            disable=not progress,
        ) as bar:
            theta, converged, steps, problem, at = _irls(
                target_list, table_list, regions, base, _theta_of(around), max_table_relative_std, solve_with,
                max_steps, bar,
            )  # fmt: skip
        seconds = time.perf_counter() - t0
        optimum = _materials_of(theta, base)
        reason = _why_retrace(optimum, table_list)
        if reason is None:
            break
        if round_ == max_rounds:
            outside = _outside(optimum, table_list)
            if outside:
                raise OutsideTableError(f"after {round_} tables: {outside}", optimum)
            recorded.append(f"fit_layers: after {round_} tables, {reason}")
            warnings.warn(recorded[-1], stacklevel=2)
            break
        around = [bj.Material(m.sigma_a, m.sigma_s, b.g, b.eta) for m, b in zip(optimum, base, strict=True)]
        print(f"fit_layers: {reason}; tracing table {round_ + 1} around it", file=sys.stderr)
    extra, bias, pooled_estimates = None, None, None
    if table_error:
        t0 = time.perf_counter()
        extra, whiten, estimates, retraced = _table_error(
            problem, theta, at, target_list, scene_list, regions, around, spread, spp, seed, progress,
            joint_albedos, max_spp, int(table_error), max_table_relative_std, solve_with, max_steps,
        )  # fmt: skip
        trace_seconds += time.perf_counter() - t0
        pooled = None
        if pool:
            t0 = time.perf_counter()
            pooled = _pooled_fit(
                target_list, scene_list, tables, retraced, estimates, extra, regions, base, theta,
                max_table_relative_std, solve_with, max_steps, noise_correction, recorded,
            )  # fmt: skip
            seconds += time.perf_counter() - t0
        if pooled is not None:
            theta, converged, problem, at = pooled.theta, pooled.converged, pooled.problem, pooled.at
            extra, bias, table_list, whiten = pooled.table_error, pooled.bias, pooled.tables, pooled.whiten
            steps += pooled.steps
            pooled_estimates = pooled.estimates
            optimum = _materials_of(theta, base)
        problem = eqx.tree_at(lambda p: p.whiten, problem, whiten, is_leaf=lambda x: x is None)
    r, jac, cov, s, vt, scale, notes, cond, verdict = assess(
        problem, theta, target_list, condition_threshold, bool(converged), int(steps)
    )
    names = problem.names
    var = np.diag(cov)
    materials, stderr = {}, {}
    for i, name in enumerate(regions):
        m = optimum[i]
        materials[name] = bj.Material(m.sigma_a, m.sigma_s, base[i].g, base[i].eta)
        stderr[name] = {
            "sigma_a": np.asarray(m.sigma_a, np.float64) * np.sqrt(var[6 * i : 6 * i + 3]),
            "sigma_s": np.asarray(m.sigma_s, np.float64) * np.sqrt(var[6 * i + 3 : 6 * i + 6]),
        }
    for message in notes:
        warnings.warn(message, IdentifiabilityWarning, stacklevel=2)
    notes = [*notes, *recorded]
    fitted_scene = scene_list[0]
    for name, m in materials.items():
        fitted_scene = fitted_scene.with_medium(name, m)
    return LayeredFit(
        materials, fitted_scene, theta, names, cov, stderr, s, cond, notes, verdict, float(np.linalg.norm(r)),
        steps, bool(converged), seconds, trace_seconds, round_, table_list, problem.noise_known, scale, problem,
        extra, bias, pooled_estimates,
    )  # fmt: skip


def _irls(target_list, table_list, regions, base, theta, screen, solve_with, max_steps, bar=None):
    """Least squares on fixed tables, reweighted by the tables' variance (and screen) at the
    current optimum until it settles: (theta, converged, steps, problem, materials weighed at)."""
    steps, converged = 0, False
    for _ in range(_REWEIGHTS + 1):
        at = [bj.Material(m.sigma_a, m.sigma_s, m.g, m.eta) for m in _materials_of(theta, base)]
        problem = _build(target_list, table_list, regions, base, at, screen)
        previous = theta
        value, converged, more = _solve(
            jnp.asarray(theta, jnp.result_type(float)), problem, solve_with, max_steps
        )
        theta = np.asarray(value, np.float64)
        steps += int(more)
        change = float(np.max(np.abs(theta - previous)))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(steps=steps, change=f"{change:.1e}")
        if not np.all(np.isfinite(theta)):
            raise FloatingPointError(f"the {type(solve_with).__name__} solver produced non-finite parameters")
        if change < 1e-3:
            break
    return theta, converged, steps, problem, at


def _table_error(problem, theta, at, target_list, scene_list, regions, around, spread, spp, seed, progress,
                 joint_albedos, max_spp, n_tables, screen, solve_with, max_steps):  # fmt: skip
    """(C, whiten, estimates, retraced) of the tables' correlated error: the estimate refitted
    from the optimum on ``n_tables - 1`` more tables around ``around`` (other seeds), the fitted
    one the first draw (fitting._renderer_error's method for path tables); ``retraced``: per
    draw, the new tables by ``id`` of their scene."""
    jac = np.asarray(jax.jacfwd(problem.residuals)(jnp.asarray(theta, jnp.result_type(float))), np.float64)
    estimates = [np.asarray(theta, np.float64)]
    unique = {id(s): s for s in scene_list}
    retraced = []
    first = retrace_seed(seed)
    for j in tqdm(range(1, n_tables), desc="fit_layers: tables for the table error", disable=not progress):
        again = {
            k: _trace(s, regions, around, spread, spp, first + j, False, joint_albedos, max_spp)
            for k, s in unique.items()
        }
        retraced.append(again)
        tables = [again[id(s)] for s in scene_list]
        estimates.append(
            _irls(target_list, tables, regions, problem.base, theta, screen, solve_with, max_steps)[0]
        )
    covariance, v = shift_covariance(jac, np.array(estimates), _table_diagonal(problem, at))
    return covariance, whitening_of(v), np.array(estimates), retraced


def _table_diagonal(problem, at) -> np.ndarray:
    """(n,) the per-pixel table variance the weights already hold, in weighted units."""
    return np.concatenate(
        [
            (
                np.asarray(_variance(t, at), np.float64)[np.asarray(sel)] * np.asarray(w, np.float64) ** 2
            ).reshape(-1)
            for t, sel, w in zip(problem.prepared, problem.select, problem.weight, strict=True)
        ]
    )


def _pool(tables):
    if isinstance(tables[0], JointPathTable):
        return pool_joint_tables(tables)
    return pool_tables(tables)


@dataclasses.dataclass(frozen=True)
class _PooledFit:
    """The estimate on the pooled tables: its parameters, solver outcome, problem (weighed at
    ``at``), the tables' error C_pooled, the uncorrected estimate's estimated bias, the pooled
    tables, the low-rank whitening of C_pooled, and both estimates with the choice."""

    theta: np.ndarray
    converged: bool
    steps: int
    problem: _LayeredProblem
    at: list
    table_error: np.ndarray
    bias: np.ndarray
    tables: list
    whiten: tuple
    estimates: dict


def _pooled_fit(target_list, scene_list, tables, retraced, estimates, covariance, regions, base, theta, screen,
                solve_with, max_steps, noise_correction="auto", recorded=None):  # fmt: skip
    """The fit on each table pooled with its re-traces (N times the paths), with the pooled
    error in the likelihood (a :class:`_PooledFit`), or None (with a warning) where the pooled
    least squares leaves the tables or fails.

    A table's noise biases a weakly constrained fit by an amount that falls as 1 / paths
    (:func:`fitting.pool_table_error`), so pooling divides it by N.  The uncorrected estimate
    (pooled least squares) has C_pooled = C / N + b b^T: the single tables' correlated error
    scaled to N times the paths, and its estimated bias b = (mean single-table estimate -
    pooled estimate) / (N - 1) counted as error.  The corrected estimate minimises |r|^2 less
    the draws' noise (weights and pixels as the least squares chose them), C_pooled = C / N
    widened where a leave-one-draw-out jackknife says more.  ``noise_correction`` chooses as
    :func:`fitting.pool_table_error` does: ``"auto"`` the smaller estimated mean square error.
    Each fallback is warned and appended to ``recorded`` (the fit's ``warnings``)."""
    recorded = [] if recorded is None else recorded

    def fall_back(message):
        warnings.warn(message, stacklevel=4)
        recorded.append(message)

    n = len(estimates)
    draws = {k: (t, *(again[k] for again in retraced)) for k, t in tables.items()}
    pooled = {k: _pool(list(d)) for k, d in draws.items()}
    pooled_list = [pooled[id(s)] for s in scene_list]
    try:
        theta_p, converged, steps, problem, at = _irls(
            target_list, pooled_list, regions, base, theta, screen, solve_with, max_steps
        )
    except (FloatingPointError, ValueError) as error:
        fall_back(f"fit_layers: the fit on the pooled tables failed ({error}); kept the single table's")
        return None
    outside = _outside(_materials_of(theta_p, base), pooled_list)
    if outside:
        fall_back(f"fit_layers: the pooled optimum left the tables ({outside}); kept the single table's")
        return None
    bias = (estimates.mean(axis=0) - theta_p) / (n - 1)
    scaled = covariance / n

    def with_error(at_theta, at_problem, error, done, more, info):
        jac = np.asarray(
            jax.jacfwd(at_problem.residuals)(jnp.asarray(at_theta, jnp.result_type(float))), np.float64
        )
        root = psd_root(error)
        return _PooledFit(
            at_theta,
            done,
            more,
            at_problem,
            at,
            root @ root.T,
            bias,
            pooled_list,
            whitening_of(jac @ root),
            info,
        )

    info = {"uncorrected": theta_p, "chosen": "uncorrected"}
    uncorrected_error = scaled + np.outer(bias, bias)
    if noise_correction == "never":
        return with_error(theta_p, problem, uncorrected_error, converged, steps, info)

    def outside_of(at_theta, at_tables):
        return _outside(_materials_of(at_theta, base), at_tables)

    carrier = eqx.tree_at(
        lambda p: p.draws, problem, tuple(draws[id(s)] for s in scene_list), is_leaf=lambda x: x is None
    )
    try:
        theta_c, corrected_converged, more = _solve_corrected(theta_p, carrier, max_steps)
        if not np.all(np.isfinite(theta_c)):
            raise FloatingPointError("the noise-corrected fit produced non-finite parameters")
        why = outside_of(theta_c, pooled_list)
        if why:
            raise OutsideTableError(why, _materials_of(theta_c, base))
        jackknife = _jackknife_covariance(
            carrier,
            theta_c,
            max_steps,
            pool=_pool,
            outside=outside_of,
            locate=lambda t: _materials_of(t, base),
        )
    except (OutsideTableError, FloatingPointError) as failure:
        # |r|^2 less a variance that grows with the image is not bounded below
        if noise_correction == "always":
            raise
        fall_back(
            f"fit_layers: the noise-corrected objective has no minimum inside the tables ({failure}); "
            "the pooled least squares is reported"
        )
        return with_error(theta_p, problem, uncorrected_error, converged, steps, info)
    root = psd_root(jackknife - scaled)  # what C / N does not already hold, its PSD part
    added = root @ root.T
    corrected_error = scaled + added
    # estimated mean square errors against each other, in the corrected estimate's metric
    # (J^T J)^-1 + C_pooled (its Laplace covariance with the low-rank term, by Woodbury)
    jac = np.asarray(jax.jacfwd(carrier.residuals)(jnp.asarray(theta_c, jnp.result_type(float))), np.float64)
    squared_bias, added_variance, use_corrected = choose_corrected(
        np.linalg.pinv(jac.T @ jac) + corrected_error, bias, added, noise_correction
    )
    info = {
        "uncorrected": theta_p,
        "corrected": np.asarray(theta_c, np.float64),
        "uncorrected_squared_bias": squared_bias,
        "correction_added_variance": added_variance,
        "chosen": "corrected" if use_corrected else "uncorrected",
    }
    if use_corrected:
        return with_error(
            np.asarray(theta_c, np.float64), carrier, corrected_error, corrected_converged, steps + more, info
        )
    return with_error(theta_p, problem, uncorrected_error, converged, steps, info)


def _materials_of(theta, base):
    theta = np.asarray(theta, np.float64)
    return [
        bj.Material(np.exp(theta[6 * i : 6 * i + 3]), np.exp(theta[6 * i + 3 : 6 * i + 6]), b.g, b.eta)
        for i, b in enumerate(base)
    ]


def _outside(materials, tables) -> str | None:
    try:
        for t in tables:
            if isinstance(t, JointPathTable):
                t.check_materials(materials)
            else:
                t.check_material(materials[0])
    except ValueError as error:
        return str(error)
    return None


def mcmc_layers(
    layered_fit: LayeredFit,
    n_walkers: int = 32,
    n_steps: int = 5000,
    seed: int = 0,
    progress: bool = True,
    init_scale: float = 0.1,
    prior_bounds=DEFAULT_PRIOR_BOUNDS,
) -> MCMCResult:
    """Sample the posterior of :func:`fit_layers`'s coefficients with emcee (:func:`fitting.sample`)
    and a log-uniform prior over ``prior_bounds`` (mm^-1).  The result's ``samples`` and
    ``summary`` are keyed ``<region>.sigma_a`` and ``<region>.sigma_s`` ((n, 3) mm^-1).

    The chain samples chi^2 of the targets' noise and the tables' per-pixel variance at the
    optimum (recentred on the estimate when that is the noise-corrected one, as
    :func:`fitting.sample` does).  The tables' correlated error (``table_error``: an offset C of
    the estimate in the parameters) is then added to every sample, a draw of N(0, C): the
    posterior of the truth is the noise's posterior widened by the estimate's offset over
    tables.  In the likelihood instead, as the low-rank covariance of the fit's residuals, it
    flattens chi^2 along the directions it widens so far that chi^2's own curvature beyond the
    Laplace approximation decides where the walkers go (measured: a 16 px core fit, sigma_s
    1.41 +- 0.18 mm^-1 by least squares and the Laplace covariance; the chain's median 2.0).
    ``chain`` is the raw chain before that widening."""
    if not isinstance(layered_fit, LayeredFit):
        raise TypeError(f"layered_fit must be a fitting.LayeredFit, got {type(layered_fit).__name__}")
    low, high = check_prior_bounds(prior_bounds)
    problem = eqx.tree_at(lambda p: p.whiten, layered_fit.problem, None, is_leaf=lambda x: x is None)
    scale = 1.0 if problem.noise_known else layered_fit.residual_scale
    shift = 0.0
    if problem.draws is not None:  # the noise-corrected estimate: chi^2 recentred on it
        shift = jnp.asarray(_recentring_shift(problem, layered_fit.params), jnp.result_type(float))
    batch = jax.jit(jax.vmap(lambda t: -0.5 * jnp.sum((problem.residuals(t) - shift) ** 2)))
    log_low, log_high = np.log(low), np.log(high)

    def log_prob(thetas):
        thetas = np.atleast_2d(thetas)
        inside = np.all((thetas >= log_low) & (thetas <= log_high), axis=1)
        values = np.asarray(batch(jnp.asarray(thetas, jnp.result_type(float))), np.float64) / scale
        out = np.where(inside, values, -np.inf)
        return np.where(np.isfinite(out), out, -np.inf)

    ndim = len(layered_fit.names)
    rng = np.random.default_rng(seed)
    start = start_ball(layered_fit.params, layered_fit.covariance, n_walkers, init_scale, rng)
    result = sample(
        log_prob,
        start,
        n_steps,
        names=layered_fit.names,
        seed=int(rng.integers(2**31)),
        progress=progress,
        likelihood="direct",
    )
    flat = result.chain[result.burn_in :: result.thin].reshape(-1, ndim)
    if layered_fit.table_error is not None:
        flat = flat + rng.standard_normal(flat.shape) @ psd_root(layered_fit.table_error).T
    samples, summary = {}, {}
    for i, name in enumerate(problem.regions):
        for j, key in enumerate(("sigma_a", "sigma_s")):
            values = np.exp(flat[:, 6 * i + 3 * j : 6 * i + 3 * j + 3])
            samples[f"{name}.{key}"] = values
            summary[f"{name}.{key}"] = {
                "mean": values.mean(0).tolist(),
                "std": values.std(0, ddof=1).tolist(),
                "q16": np.quantile(values, 0.16, axis=0).tolist(),
                "q50": np.quantile(values, 0.50, axis=0).tolist(),
                "q84": np.quantile(values, 0.84, axis=0).tolist(),
            }
    return dataclasses.replace(result, samples=samples, summary=summary, adequacy=layered_fit.adequacy)
