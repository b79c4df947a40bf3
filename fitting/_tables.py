"""The exact rungs' loop, shared by one-object and layered fits: trace path tables around a guess,
fit on them, trace again where the fit walks out, and (optionally) estimate the tables' own
correlated error from splits of their paths and correct the objective for their noise.

A table's Monte Carlo variance depends on the material (long paths weigh more as sigma_a falls, and
so does which pixels are reliable), so each fit on fixed tables is reweighted at its optimum until
it settles (IRLS).  Its per-pixel variance cannot describe an error the same paths share across
pixels, nodes and channels.  A table is traced as N splits of its paths (independent draws at the
cost of one table), the fit runs on their pool, and fits from its optimum on each split measure the
error: their spread C, over N, joins the likelihood as a low-rank covariance (Woodbury), and the
splits' mean offset from the pool's fit, over N - 1, estimates the bias a table's noise gives a
weakly constrained fit (it falls as 1 / paths).  The
noise-corrected objective |r|^2 - (the draws' spread) removes that bias at the cost of its own noise
(a leave-one-draw-out jackknife measures it); ``"auto"`` keeps the estimate of the smaller estimated
mean square error (b^T S^-1 b against tr(S^-1 A)).
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings

import equinox as eqx
import numpy as np
from tqdm.auto import tqdm

import bssrdf_jax as bj
from bssrdf_jax.transport import pool_joint_tables, pool_tables

from ._problem import ScreenedOut, build_problem, whitening_of
from ._renderable import JointTableRenderable, Renderable, TableRenderable
from ._solve import laplace, solve, solve_corrected

__all__ = ["TableFit", "Tracer", "fit_on_tables", "table_error"]

_REWEIGHTS = 4
_EDGE_STEPS = 2  # an optimum within this many node steps of a ladder's end gets a new table


class Tracer:
    """Traces the tables of a fit: one per distinct scene, around the free regions' materials.

    Where the fit may estimate its tables' correlated error (``Tables.table_error`` ``"auto"`` or
    N >= 3), each table is traced as N splits of its paths (:func:`bssrdf_jax.trace_paths`'
    ``splits``) and pooled: the fit uses the pool, the error the splits' spread (no path is traced
    twice).  The last trace's splits are in ``drawn`` (per target, N renderables); ``log`` lists
    every trace (why, seed, paths, splits, pixels, seconds)."""

    def __init__(self, scenes, regions, options, progress: bool):
        self.scenes = list(scenes)
        self.unique = {id(s): s for s in self.scenes}
        self.layered = isinstance(self.scenes[0], bj.LayeredScene)
        self.regions = tuple(regions)
        self.options = options
        self.progress = progress
        self.seconds = 0.0
        n = options.table_error
        self.splits = 4 if n == "auto" else int(n) if int(n) >= 3 else 1
        self.drawn = None
        self.log = []

    def trace(self, around, seed: int, ranges=None, progress=None, spp=None, why="") -> list[Renderable]:
        """Per target, the table around ``around`` (one material per region); ``ranges``: per
        region the (low, high) sigma_t ladder (default: the materials' extinctions / spread ..
        x spread); ``spp``: paths per pixel and node (default the options'; with splits, rounded
        up to a multiple of them, >= 2 paths each); ``why``: what the log records it was for."""
        spread = self.options.spread
        if ranges is None:
            ranges = []
            for m in around:
                sigma_t = np.asarray(m.sigma_t, np.float64)
                ranges.append((float(sigma_t.min()) / spread, float(sigma_t.max()) * spread))
        progress = self.progress if progress is None else progress
        spp = int(spp or self.options.spp)
        splits = self.splits
        if splits > 1:
            spp = splits * max(2, -(-spp // splits))
        max_spp = self.options.max_spp
        if max_spp is not None and splits > 1:
            max_spp = max(spp, max_spp - max_spp % splits)
        t0 = time.perf_counter()
        traced, drawn = {}, {}
        for key, scene in self.unique.items():
            if len(self.regions) == 2:
                tables = bj.trace_joint_paths(
                    scene, self.regions, list(around), sigma_t_ranges=ranges, spp=spp, seed=seed,
                    progress=progress, n_albedos=self.options.joint_albedos, executor=self.options.executor,
                    splits=splits,
                )  # fmt: skip
                kind, pool = JointTableRenderable, pool_joint_tables
            else:
                tables = bj.trace_paths(
                    scene, around[0], sigma_t_range=ranges[0], spp=spp, seed=seed, progress=progress,
                    max_spp=max_spp, region=self.regions[0] if self.layered else None,
                    executor=self.options.executor, splits=splits,
                )  # fmt: skip
                kind, pool = TableRenderable, pool_tables
            if splits > 1:
                drawn[key] = tuple(kind(t) for t in tables)
                traced[key] = kind(pool(tables))
            else:
                traced[key] = kind(tables)
        seconds = time.perf_counter() - t0
        self.seconds += seconds
        self.drawn = [drawn[id(s)] for s in self.scenes] if drawn else None
        self.log.append({
            "why": why, "seed": int(seed), "spp": spp, "splits": splits, "seconds": seconds,
            "pixels": [int(r.table.n_pixels) for r in traced.values()],
        })  # fmt: skip
        return [traced[id(s)] for s in self.scenes]


def ladders(renderable) -> list[tuple[str, np.ndarray]]:
    """Per free region (name, its ladder's log sigma_t nodes)."""
    table = renderable.table
    if isinstance(renderable, JointTableRenderable):
        return [(name, np.asarray(table.log_sigma_t[i])) for i, name in enumerate(table.regions)]
    return [(renderable.regions[0], np.asarray(table.log_sigma_t))]


def why_retrace(materials, renderables) -> str | None:
    """Why the optimum needs new tables (outside one, or within two node steps of a ladder's end)."""
    for renderable in renderables[:1]:
        for (name, nodes), m in zip(ladders(renderable), materials, strict=True):
            sigma_t = np.asarray(m.sigma_t, np.float64)
            low, high = float(np.exp(nodes[0])), float(np.exp(nodes[-1]))
            step = float(np.exp(_EDGE_STEPS * np.max(np.diff(nodes))))
            if np.any(sigma_t < low * step) or np.any(sigma_t > high / step):
                where = "" if name == "medium" else f"region {name!r}: "
                return (
                    f"{where}the optimum's sigma_t {np.round(sigma_t, 4).tolist()} mm^-1 lies within {_EDGE_STEPS} "
                    f"node steps of the ladder's ends [{low:.4g}, {high:.4g}]"
                )
    return outside(materials, renderables)


def outside(materials, renderables) -> str | None:
    for renderable in renderables:
        why = renderable.outside(materials)
        if why:
            return why
    return None


@dataclasses.dataclass
class TableFit:
    """The state of a fit on tables: its estimate, problem (weighed at ``at``), tables, solver
    outcome, rounds traced, the notes it keeps; after :func:`table_error`, the covariance the
    tables' correlated error adds (``extra``) and what pooling chose (``pooled``)."""

    theta: np.ndarray
    problem: object
    renderables: list
    at: tuple
    converged: bool
    steps: int
    rounds: int
    notes: list
    extra: np.ndarray | None = None
    bias: np.ndarray | None = None
    pooled: dict | None = None
    single: np.ndarray | None = None  # C, the single tables' correlated error
    # per target the N independent tables pooled (whichever estimate was chosen): the intervals
    # measure from their spread how uncertain the profile's rise is
    drawn: tuple | None = None
    # per target the N splits the tables were traced in (Tracer), or None
    splits: tuple | None = None


def table_bounds(parameters, renderables):
    """((p,) lower, (p,) upper) box on theta that the tables cover: per region, log sigma_a and
    log sigma_s at most the ladder's top extinction, log sigma_a at least its bottom extinction
    times (1 - the top albedo), log sigma_s at least 1e-3 of the bottom; the scale within e^+-10."""
    table = renderables[0].table
    lower, upper = [], []
    for i in range(len(parameters.regions)):
        if isinstance(renderables[0], JointTableRenderable):
            low, high = table.sigma_t_range(i)
            top = -np.expm1(-table.s_nodes[i][-1])
        else:
            low, high = table.sigma_t_range
            top = table.alpha0
        if "sigma_a" in parameters.free:
            lower += [np.log(low * (1 - top))] * 3
            upper += [np.log(high)] * 3
        if "sigma_s" in parameters.free:
            lower += [np.log(low * 1e-3)] * 3
            upper += [np.log(high)] * 3
    n_scale = len(parameters.names) - len(lower)
    return np.array(lower + [-10.0] * n_scale), np.array(upper + [10.0] * n_scale)


def irls(targets, renderables, parameters, theta, screen, solver, low_rank=(), bar=None, keep=None):
    """Least squares on fixed tables (inside :func:`table_bounds`), reweighted by their variance
    (and screen) at the current optimum until it settles: (theta, converged, steps, problem,
    materials weighed at).  ``keep``: fit these pixels per target (:func:`build_problem`), unscreened."""
    steps, converged = 0, False
    problem = at = None
    bounds = table_bounds(parameters, renderables)
    theta = np.clip(np.asarray(theta, np.float64), bounds[0] + 1e-9, bounds[1] - 1e-9)
    for _ in range(_REWEIGHTS + 1):
        weigh = tuple(parameters.concrete_materials(theta))
        try:
            problem = build_problem(
                targets, renderables, parameters, weigh_at=weigh, screen=screen, low_rank=low_rank, keep=keep
            )
        except ScreenedOut:
            if problem is not None:  # the optimum moved where no pixel is reliable: keep the last weights
                break
            # no pixel reliable at the start (a far guess or few paths): fit them all, reweigh there
            problem = build_problem(
                targets, renderables, parameters, weigh_at=weigh, screen=None, low_rank=low_rank
            )
        at = weigh
        previous = theta
        theta, converged, more = solve(theta, problem, solver, bounds=bounds)
        steps += more
        if not np.all(np.isfinite(theta)):
            raise FloatingPointError(
                f"the {solver.name} solver produced non-finite parameters; try solver='lm'"
            )
        change = float(np.max(np.abs(theta - previous)))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(steps=steps, change=f"{change:.1e}")
        if change < 1e-3:
            break
    return theta, converged, steps, problem, at


def fit_on_tables(
    targets, tracer: Tracer, parameters, start, solver, screen, seed: int, progress: bool
) -> TableFit:
    """Trace around ``start`` (materials per region), fit, and trace again around the optimum
    while it lies outside a table or near a ladder's end, up to ``tracer.options.max_rounds``
    tables.  An optimum still outside the last tables is projected onto their domain (a
    coefficient at an edge the image does not fix: the intervals report it as a bound)."""
    around = list(start)
    theta = parameters.theta_of(around)
    notes = []
    max_rounds = int(tracer.options.max_rounds)
    why = "the fit's table around its start"
    for round_ in range(1, max_rounds + 1):
        renderables = tracer.trace(around, seed, why=why)
        with tqdm(
            total=_REWEIGHTS + 1, desc=f"fit: solve on table {round_}", unit="round", disable=not progress
        ) as bar:
            theta, converged, steps, problem, at = irls(
                targets, renderables, parameters, parameters.theta_of(around, _scale_of(parameters, theta)),
                screen, solver, bar=bar,
            )  # fmt: skip
        optimum = parameters.concrete_materials(theta)
        reason = why_retrace(optimum, renderables)
        if reason is None:
            break
        if round_ == max_rounds:
            if outside(optimum, renderables):
                theta = project(parameters, theta, renderables)
                notes.append(
                    f"after {round_} tables the optimum lay outside them ({reason}); held at their edge"
                )
                theta, converged, more, problem, at = irls(
                    targets, renderables, parameters, theta, screen, solver
                )
                theta = project(parameters, theta, renderables)
            else:
                notes.append(f"after {round_} tables, {reason}")
            break
        around = optimum
        why = f"table {round_ + 1}: {reason}"
        if progress:
            print(f"fit: {reason}; tracing table {round_ + 1} around it", file=sys.stderr)
    return TableFit(theta, problem, renderables, at, converged, steps, round_, notes, splits=tracer.drawn)


def _scale_of(parameters, theta):
    if parameters.scale is None or theta is None:
        return None
    return np.asarray(parameters.scales(theta), np.float64)


def project(parameters, theta, renderables) -> np.ndarray:
    """``theta`` with each region's extinction moved into its ladder and its albedo below its
    table's top (or inside its window), per channel: the nearest point the tables can evaluate."""
    materials = parameters.concrete_materials(theta)
    table = renderables[0].table
    moved = []
    for i, m in enumerate(materials):
        sigma_a = np.asarray(m.sigma_a, np.float64).copy()
        sigma_s = np.asarray(m.sigma_s, np.float64).copy()
        sigma_t = sigma_a + sigma_s
        if isinstance(renderables[0], JointTableRenderable):
            low, high = table.sigma_t_range(i)
            s_low, s_high = table.s_nodes[i][0], table.s_nodes[i][-1]
        else:
            low, high = table.sigma_t_range
            s_low, s_high = 0.0, table.s_nodes[-1]
        inside_t = np.clip(sigma_t, low * (1 + 1e-6), high * (1 - 1e-6))
        s = np.clip(np.log(sigma_t) - np.log(np.maximum(sigma_a, 1e-300)), s_low + 1e-6, s_high - 1e-6)
        sigma_a = inside_t * np.exp(-s)
        moved.append(bj.Material(sigma_a, inside_t - sigma_a, m.g, m.eta))
    scale = _scale_of(parameters, theta)
    return parameters.theta_of(moved, scale)


def table_error(targets, tracer: Tracer, parameters, state: TableFit, n_tables: int, solver, screen,
                noise_correction: str, progress: bool) -> TableFit:  # fmt: skip
    """Refit from the optimum on each of the N splits of the fit's tables (their spread: the
    splits' correlated error C, so C / N the pooled tables'), and correct the fit on the pool for
    it (C / N + b b^T, or the noise-corrected estimate): the error in the likelihood (module
    docstring).  No path is traced: the splits are the paths the fit already used."""
    draws = state.splits
    if draws is None or len(draws[0]) != n_tables:
        raise ValueError(f"the tables' error needs the fit's tables traced in {n_tables} splits")
    n = n_tables
    # every split fitted on the pool's pixels, weighed by the pool's per-pixel variance times N
    # (a split's, estimated from all the paths): the same weights, pixels and compiled programs
    weighed = [tuple(_with_variance(r, state.renderables[k], n) for r in d) for k, d in enumerate(draws)]
    keep = tuple(np.asarray(s) for s in state.problem.select)
    estimates, failed, split_problem = [], [], None
    for j in tqdm(range(n), desc="fit: the tables' error from their splits", disable=not progress):
        split = [d[j] for d in weighed]
        try:
            theta_j, *_ = irls(targets, split, parameters, state.theta, None, solver, keep=keep)
        except (FloatingPointError, ValueError) as error:  # a noisier split: its pixels screened out
            failed.append(str(error))
            continue
        estimates.append(theta_j)
        if split_problem is None:  # the splits' common weights and pixels, at the fit's weights
            split_problem = build_problem(targets, split, parameters, weigh_at=state.at, keep=keep)
    if len(estimates) < 3:
        note = (f"the tables' error needs fits on >= 3 splits of the tables; {len(failed)} of {n} could not be "
                f"fitted ({failed[0] if failed else ''}): kept the fit on their pool without it")  # fmt: skip
        warnings.warn(note, stacklevel=3)
        return dataclasses.replace(state, notes=[*state.notes, note])
    if failed:
        notes_failed = [f"{len(failed)} of {n} splits of the tables could not be fitted ({failed[0]}); "
                        f"the tables' error is estimated from the other {len(estimates)}"]  # fmt: skip
    else:
        notes_failed = []
    estimates = np.array(estimates)
    split_jacobian = laplace(split_problem, state.theta).jacobian
    covariance, _ = shift_covariance(split_jacobian, estimates, _table_diagonal(split_problem, state.at))
    pooled = state.renderables
    theta_p, converged, steps, problem, at = state.theta, state.converged, 0, state.problem, state.at
    if outside(parameters.concrete_materials(theta_p), pooled):
        theta_p = project(parameters, theta_p, pooled)
    bias = (estimates.mean(axis=0) - theta_p) / (n - 1)
    scaled = covariance / n
    info = {"uncorrected": theta_p, "chosen": "uncorrected"}
    notes = [*state.notes, *notes_failed]

    def finish(theta, base_problem, error, info):
        jac = laplace(base_problem, theta).jacobian
        root = psd_root(error)
        whiten = whitening_of(jac @ root, len(parameters.names))
        problem = eqx.tree_at(lambda p: p.whiten, base_problem, whiten, is_leaf=lambda x: x is None)
        return TableFit(
            theta, problem, pooled, at, converged, state.steps + steps, state.rounds, notes, root @ root.T, bias,
            info, covariance, state.splits, state.splits,
        )  # fmt: skip

    uncorrected_error = scaled + np.outer(bias, bias)
    if noise_correction == "never":
        return finish(theta_p, problem, uncorrected_error, info)
    carrier = eqx.tree_at(lambda p: p.draws, problem, tuple(draws), is_leaf=lambda x: x is None)
    try:
        theta_c, _, more = solve_corrected(theta_p, carrier, solver.max_steps)
        if not np.all(np.isfinite(theta_c)):
            raise FloatingPointError("the noise-corrected fit produced non-finite parameters")
        why = outside(parameters.concrete_materials(theta_c), pooled)
        if why:
            info["corrected_outside"] = np.asarray(theta_c, np.float64)  # where a wider ladder should reach
            raise ValueError(why)
        ran_off = []
        jackknife = _jackknife(carrier, theta_c, solver.max_steps, parameters, ran_off)
        if ran_off:
            notes.append(
                f"{len(ran_off)} of {n} leave-one-table-out fits ran off the tables ({ran_off[0]}): the tables' "
                "noise moves the fit that far along a direction the image barely constrains; the "
                "intervals hold their spread (held at the ladder's edge, a lower bound)"
            )
    except (ValueError, FloatingPointError) as failure:
        # |r|^2 less a variance that grows with the image is not bounded below
        if noise_correction == "always":
            raise
        note = (
            f"the noise-corrected objective has no minimum inside the tables ({failure}); the pooled "
            "least squares is reported"
        )
        warnings.warn(note, stacklevel=3)
        notes.append(note)
        return finish(theta_p, problem, uncorrected_error, info)
    root = psd_root(jackknife - scaled)  # what C / N does not already hold, its PSD part
    added = root @ root.T
    jac = laplace(carrier, theta_c).jacobian
    # the pooled least squares' bias: the draws' 1/N scaling estimates it where it is small; where
    # the tables' noise drags the fit along a flat valley the scaling fails (every draw is dragged
    # about as far) and the corrected estimate's own offset is the estimate (it also carries the
    # corrected estimate's noise, which errs toward choosing the corrected estimate)
    offset = np.asarray(theta_p, np.float64) - np.asarray(theta_c, np.float64)
    if ran_off or float(offset @ offset) > float(bias @ bias):
        bias = offset
    squared_bias, added_variance, use_corrected = choose_corrected(
        np.linalg.pinv(jac.T @ jac) + scaled + added, bias, added, noise_correction
    )
    info = {
        "uncorrected": theta_p,
        "corrected": np.asarray(theta_c, np.float64),
        "uncorrected_squared_bias": squared_bias,
        "correction_added_variance": added_variance,
        "chosen": "corrected" if use_corrected else "uncorrected",
        "ran_off": len(ran_off),
    }
    if use_corrected:
        steps += more
        return finish(np.asarray(theta_c, np.float64), carrier, scaled + added, info)
    return finish(theta_p, problem, scaled + np.outer(bias, bias), info)


def _with_variance(split, pool, n: int):
    """``split`` (a renderable) with ``n`` x ``pool``'s per-entry variance in place of its own."""
    table = dataclasses.replace(split.table, variance=pool.table.variance * n)
    return type(split)(table)


def _pool_all(draws) -> list:
    cache, out = {}, []
    for d in draws:
        key = id(d[0])
        if key not in cache:
            tables = [r.table for r in d]
            if isinstance(d[0], JointTableRenderable):
                cache[key] = JointTableRenderable(pool_joint_tables(tables))
            else:
                cache[key] = TableRenderable(pool_tables(tables))
        out.append(cache[key])
    return out


def _table_diagonal(problem, at) -> np.ndarray:
    """(n,) the per-pixel table variance the weights already hold, in weighted units."""
    return np.concatenate(
        [
            (
                np.asarray(r.pixel_variance(at), np.float64)[np.asarray(s)] * np.asarray(w, np.float64) ** 2
            ).reshape(-1)
            for r, s, w in zip(problem.renderables, problem.select, problem.weight, strict=True)
        ]
    )


def _jackknife(problem, theta, max_steps: int, parameters, ran_off: list) -> np.ndarray:
    """(p, p) the leave-one-draw-out jackknife covariance of the noise-corrected estimate: refit
    with each draw left out (the others pooled, the weights held), (N - 1) / N times their scatter.
    A refit that leaves the tables is held at their edge and its reason appended to ``ran_off``."""
    n = len(problem.draws[0])
    estimates = []
    for left in range(n):
        rest = tuple(tuple(t for k, t in enumerate(d) if k != left) for d in problem.draws)
        loo = _pool_all(rest)
        sub = eqx.tree_at(lambda p: (p.renderables, p.draws), problem, (tuple(loo), rest))
        theta_left, _, _ = solve_corrected(theta, sub, max_steps)
        if not np.all(np.isfinite(theta_left)):
            raise FloatingPointError(f"the fit without draw {left} produced non-finite parameters")
        why = outside(parameters.concrete_materials(theta_left), loo)
        if why:
            # the corrected objective of these draws falls beyond the ladder: kept at the ladder's
            # edge, so the spread is a lower bound (noted by the caller)
            ran_off.append(f"the fit without draw {left}: {why}")
            theta_left = project(parameters, theta_left, loo)
        estimates.append(theta_left)
    estimates = np.array(estimates)
    deviations = estimates - estimates.mean(axis=0)
    return (n - 1) / n * deviations.T @ deviations


def choose_corrected(covariance, bias, added, noise_correction: str) -> tuple[float, float, bool]:
    """(b^T S^-1 b, tr(S^-1 A), use the corrected estimate): the uncorrected estimate's squared
    bias against the variance the correction adds, both in the corrected estimate's metric S^-1.

    Args:
        covariance: (p, p) S, the corrected estimate's Laplace covariance with its low-rank term.
        bias: (p,) b, the uncorrected (pooled least squares) estimate's estimated bias.
        added: (p, p) A, what the jackknife adds to C / N.
        noise_correction: ``"always"`` takes the corrected estimate; ``"auto"`` the one with the
            smaller estimated mean square error (ties go to the corrected one)."""
    metric = np.linalg.pinv(covariance)
    squared_bias = float(bias @ metric @ bias)
    added_variance = float(np.trace(metric @ added))
    return squared_bias, added_variance, noise_correction == "always" or squared_bias >= added_variance


def shift_covariance(jac: np.ndarray, shifts: np.ndarray, diagonal: np.ndarray | None = None):
    """(C, V): the covariance C (p, p) of the estimate over the renderer's error draws and
    V = J L (n, p), L L^T = C.

    Args:
        jac: (n, p) the weighted Jacobian at the optimum.
        shifts: (m, p) the estimate under m independent renderers (or tables), m >= 3.
        diagonal: (n,) the per-residual variance (weighted units) of the renderer's error that the
            weights already include: its contribution A diag A^T, A = (J^T J)^-1 J^T, is subtracted.
    Negative eigenvalues (from the subtraction or the estimate's own noise) are dropped.
    """
    deviations = shifts - shifts.mean(axis=0)
    covariance = deviations.T @ deviations / (len(deviations) - 1)
    if diagonal is not None:
        projector = np.linalg.pinv(jac)  # A = (J^T J)^-1 J^T, (p, n)
        covariance = covariance - (projector * diagonal) @ projector.T
    root = psd_root(covariance)
    return root @ root.T, jac @ root


def psd_root(covariance: np.ndarray) -> np.ndarray:
    """L with L L^T = C for a symmetric C, its negative eigenvalues dropped."""
    values, vectors = np.linalg.eigh(covariance)
    return vectors * np.sqrt(np.clip(values, 0.0, None))
