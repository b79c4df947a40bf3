"""The fit renderer's own error in the likelihood: a low-rank covariance from re-preparations.

A binned render from a finite set of surface samples errs by a field eps that is correlated across
pixels, so it does not average away: left out of the likelihood, it shifts the estimate by
d_theta = (J^T J)^-1 J^T eps (J: the weighted Jacobian), which the noise's intervals do not
cover (benchmarks/calibration.py, part 1).  Its covariance over independent preparations (the same
settings, other sample seeds), C = cov(d_theta_j), is estimated from ``n_preparations`` renders of
the fitted material, and the likelihood's covariance of the weighted residuals becomes

    I + V V^T,  V = J L,  L L^T = C   (low-rank plus diagonal).

The rank is the number of parameters.  A low-rank covariance built from the renders' deviations
themselves would not do: a new preparation's error field is nearly orthogonal to any k draws of
it, so only its projection on J (what moves the estimate) is estimated.  With V in the span of J
the least-squares optimum is unchanged and the Laplace covariance becomes exactly
(J^T J)^-1 + C (Woodbury).  What this does not remove is the renderer's bias (the error the
preparations share), measured in benchmarks/calibration.py; more surface samples reduce both.

Path tables (:class:`bssrdf_jax.PathTable`) get the same treatment from tables re-traced with other
seeds (:func:`bssrdf_jax.transport.retrace_paths`; the fitted table is one more draw), each refitted
from the optimum: C is the covariance of those estimates.  Their per-pixel variance is already in
the likelihood, but their error is correlated across pixels, extinction nodes and channels (the
same paths serve every node and channel), and it is an error in the image's slopes as well as its
values; the per-pixel variance says neither.  What it already puts in the Laplace covariance,
A diag(table variance) A^T with A = (J^T J)^-1 J^T, is subtracted from C (negative eigenvalues
dropped), so it is not counted twice.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj
from bssrdf_jax.transport import PathTable, retrace_paths

from ._least_squares import (
    FitResult,
    OutsideTableError,
    _solve_corrected,
    assess,
    fit,
    laplace,
    problem_at_optimum,
)
from ._problem import as_list

__all__ = ["RendererError", "pool_table_error", "renderer_error", "shift_covariance"]


@dataclasses.dataclass(frozen=True)
class RendererError:
    """The renderer's own error as a low-rank covariance (module docstring); pass it to
    :func:`fitting.fit` as ``renderer_error``.

    Attributes:
        factors: per target, an (H, W, 3, p) array U in radiance units: the render error's
            covariance over the fitted pixels is U U^T (its rows: pixels x channels).
        parameter_covariance: (p, p) C, the covariance of the estimate caused by the error, in
            the fit's parameters (``names``).
        spread_sigma: (p,) sqrt(diag C) over the noise's posterior standard deviation.
        names: parameter names; n_preparations: the preparations (or path tables, the fitted
            one included) C was estimated from; seconds: the time the preparations and renders took.
        kind: ``"preparations"`` (binned renders) or ``"tables"`` (path tables).
        tables: for ``"tables"``, per fitted table (in the fit's order), the re-traced tables
            (what :func:`pool_table_error` pools); () otherwise.
        estimates: for ``"tables"``, (n_preparations, p) the estimate on each table (the fitted
            one first); None otherwise.
        bias: for a pooled table's error (:func:`pool_table_error`), (p,) the bias estimated
            for the pooled least squares without the noise correction, in the fit's parameters
            (what the correction removes; part of ``parameter_covariance``, as b b^T, only where
            that estimate is the one fitted: ``pooled_estimates["chosen"]``); None otherwise.
        draws: for a pooled table's error, per fitted (pooled) table, the N tables it pools:
            a fit with this error minimises the noise-corrected objective
            (``Problem.noise_correction``); () otherwise.
        jackknife_covariance: for a pooled table's error, (p, p) the leave-one-draw-out
            jackknife covariance of the corrected estimate; ``parameter_covariance`` is C / N
            plus what of it C / N does not hold.  None otherwise.
        pooled_estimates: for a pooled table's error, a dict: ``"uncorrected"``, ``"corrected"``
            ((p,) the two estimates, log mm^-1), ``"uncorrected_squared_bias"`` (b^T S^-1 b) and
            ``"correction_added_variance"`` (tr(S^-1 (C' - C / N))), S the corrected estimate's
            covariance, and ``"chosen"`` (the one the fit reports); with ``noise_correction=
            "never"`` only ``"uncorrected"`` and ``"chosen"``.  None otherwise.
    """

    factors: tuple
    parameter_covariance: np.ndarray
    spread_sigma: np.ndarray
    names: list
    n_preparations: int
    seconds: float
    kind: str = "preparations"
    tables: tuple = ()
    estimates: np.ndarray | None = None
    bias: np.ndarray | None = None
    draws: tuple = ()
    jackknife_covariance: np.ndarray | None = None
    pooled_estimates: dict | None = None


def retrace_seed(seed: int) -> int:
    """The first seed of the tables a fit of ``seed`` re-traces for its tables' own error.

    Drawn from ``numpy.random.SeedSequence`` rather than offset from ``seed``: fits of
    consecutive seeds re-tracing at ``seed + 1_000_003 + j`` shared all but one of their
    re-traced tables, so their table errors (and a calibration's targets) were correlated."""
    return int(np.random.SeedSequence([int(seed), 1_000_003]).generate_state(1, np.uint32)[0] >> 1)


def renderer_error(
    targets,
    scenes,
    prepared,
    fit_result: FitResult,
    n_preparations: int = 8,
    seed: int = 1_000_003,
    progress: bool = False,
) -> RendererError:
    """Estimate the renderer's own error for the problem ``fit_result`` solved.

    Args:
        targets, prepared: as passed to :func:`fitting.fit` (targets with a noise model);
            ``prepared``: :func:`bssrdf_jax.prepare` results or :class:`bssrdf_jax.PathTable` s.
        scenes: the :class:`bssrdf_jax.Scene` each prepared scene (or table) was made from
            (one, or one per prepared scene).
        fit_result: the fit whose material and Jacobian the error is evaluated at.
        n_preparations: independent re-preparations (same settings as each prepared scene,
            seeds ``seed``, ``seed + 1``, ...); >= 3.  Each costs one :func:`bssrdf_jax.prepare`,
            or for path tables one :func:`bssrdf_jax.transport.retrace_paths` (a trace).
    Returns:
        a :class:`RendererError`.
    """
    if not isinstance(fit_result, FitResult):
        raise TypeError(f"fit_result must be a fitting.FitResult, got {type(fit_result).__name__}")
    if int(n_preparations) != n_preparations or n_preparations < 3:
        raise ValueError(f"n_preparations must be an integer >= 3, got {n_preparations}")
    if not fit_result.noise_known:
        raise ValueError("renderer_error needs targets with a noise model (noise_std > 0)")
    prepared_list = as_list(prepared, "prepared", (bj.Prepared, PathTable))
    tables = isinstance(prepared_list[0], PathTable)
    if any(isinstance(p, PathTable) != tables for p in prepared_list):
        raise ValueError("prepared must be all bssrdf_jax.Prepared or all PathTable, not a mix")
    scene_list = as_list(scenes, "scenes", (bj.Scene, bj.LayeredScene) if tables else bj.Scene)
    if len(scene_list) == 1 and len(prepared_list) > 1:
        scene_list = scene_list * len(prepared_list)
    if len(scene_list) != len(prepared_list):
        raise ValueError(f"got {len(scene_list)} scenes for {len(prepared_list)} prepared scenes")
    # the fit's weights: the targets' noise and (path tables) each table's variance at the optimum
    problem = problem_at_optimum(
        fit_result,
        targets,
        prepared,
    )
    if len(prepared_list) == 1 and len(problem.prepared) > 1:
        scene_list = scene_list * len(problem.prepared)
    if len(fit_result.params) != len(problem.names):
        raise ValueError("fit_result was not fitted to these targets and prepared scenes")
    _, jac, *_ = laplace(problem, fit_result.params)  # without any earlier renderer error
    start = time.perf_counter()
    retraced = ()
    if tables:
        shifts, diagonal, retraced = _table_shifts(
            targets, scene_list, problem, fit_result, int(n_preparations), seed, progress
        )
    else:
        shifts, diagonal = _preparation_shifts(
            scene_list, problem, fit_result, jac, int(n_preparations), seed, progress
        )
    covariance, _ = shift_covariance(jac, shifts, diagonal)
    return _as_error(
        problem,
        jac,
        covariance,
        fit_result.names,
        int(n_preparations),
        time.perf_counter() - start,
        "tables" if tables else "preparations",
        tables=retraced,
        estimates=shifts if tables else None,
    )


def _as_error(problem, jac, covariance, names, n_tables, seconds, kind, **extra) -> RendererError:
    """The :class:`RendererError` of parameter covariance C for ``problem`` (weighted Jacobian
    ``jac``): the factors U of its residual covariance, V = J L with L L^T = C."""
    v = jac @ psd_root(covariance)
    normal = jac.T @ jac
    factors, row = [], 0
    for prep, select, weight in zip(problem.prepared, problem.select, problem.weight, strict=True):
        n = int(select.shape[0])
        block = v[row : row + 3 * n].reshape(n, 3, -1) / np.asarray(weight, np.float64)[..., None]
        row += 3 * n
        image = np.zeros((prep.height * prep.width, 3, v.shape[1]))
        image[np.asarray(prep.pixel_index)[np.asarray(select)]] = block
        factors.append(image.reshape(prep.height, prep.width, 3, -1))
    noise_sigma = np.sqrt(np.diag(np.linalg.pinv(normal)))  # pinv: as laplace, for a rank-deficient J
    return RendererError(
        factors=tuple(factors),
        parameter_covariance=covariance,
        spread_sigma=np.sqrt(np.diag(covariance)) / noise_sigma,
        names=list(names),
        n_preparations=n_tables,
        seconds=seconds,
        kind=kind,
        **extra,
    )


def _preparation_shifts(scene_list, problem, fit_result, jac, n, seed, progress):
    """(n, p) linearised shifts of the estimate over re-preparations: (J^T J)^-1 J^T eps_j."""
    cache = {}  # one re-preparation per distinct prepared scene and seed
    draws = []
    for j in range(n):
        parts = []
        for prep, scene, select, weight in zip(
            problem.prepared, scene_list, problem.select, problem.weight, strict=True
        ):
            key = (id(prep), j)
            if key not in cache:
                settings = prep.settings_dict()
                settings.pop("seed")
                again = bj.prepare(scene, **settings, seed=int(seed) + j, progress=progress)
                image = bj.render_pixels(
                    again,
                    fit_result.material,
                    terms=fit_result.terms,
                    mode=fit_result.mode,
                    model=fit_result.model,
                )
                cache[key] = np.asarray(image, np.float64)
            parts.append((cache[key][np.asarray(select)] * np.asarray(weight, np.float64)).reshape(-1))
        draws.append(np.concatenate(parts))
    deviations = np.array(draws)
    deviations -= deviations.mean(axis=0)
    return (np.linalg.pinv(jac) @ deviations.T).T, None


def _table_shifts(targets, scene_list, problem, fit_result, n, seed, progress):
    """(n, p) estimates on n tables (the fitted one and n - 1 re-traced ones), each refitted
    from the optimum, and the per-residual table variance the weights already hold.

    Refits, not the linearised shift of the binned case: a table's error is also an error in
    its slopes (the same paths serve every extinction node), and a slope error times the fit's
    residuals moves the estimate.  Measured on the 64 px marble cube behind eta = 1.5 (8 tables):
    the linearised shifts' spread was 0.2-0.7 of the noise's sigma per coefficient, the refits'
    0.8-10 (sigma_s[R] 10).
    """
    unique = {id(p): (p, s) for p, s in zip(problem.prepared, scene_list, strict=True)}
    estimates = [np.asarray(fit_result.params, np.float64)]
    retraced = {k: [] for k in unique}
    for j in range(1, n):
        again = {k: retrace_paths(p, s, int(seed) + j, progress=progress) for k, (p, s) in unique.items()}
        for k, table in again.items():
            retraced[k].append(table)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a refit's identifiability notes repeat the fit's
            try:
                refit = fit(
                    targets,
                    [again[id(p)] for p in problem.prepared],
                    init=fit_result.material,
                    free=fit_result.free,
                    max_table_relative_std=fit_result.max_table_relative_std,
                )
                material = refit.material
            except OutsideTableError as error:  # its optimum lies past the ladder: still a draw
                material = error.material
        estimates.append(problem.theta_of(material))
    diagonal = np.concatenate(
        [
            (
                np.asarray(prep.pixel_variance(fit_result.material), np.float64)[np.asarray(select)]
                * np.asarray(weight, np.float64) ** 2
            ).reshape(-1)
            for prep, select, weight in zip(problem.prepared, problem.select, problem.weight, strict=True)
        ]
    )
    return np.array(estimates), diagonal, tuple(tuple(retraced[id(p)]) for p in problem.prepared)


NOISE_CORRECTIONS = ("auto", "always", "never")


def pool_table_error(
    targets,
    tables,
    fit_result: FitResult,
    error: RendererError,
    noise_correction: str = "auto",
    **fit_options,
):
    """Refit on the fitted path tables pooled with their re-traces, correcting the objective for
    the tables' own noise where that lowers the estimate's error, with the pooled tables' error
    in the likelihood.

    A table's noise does not only scatter a fit, it biases it: |residuals|^2 on a noisy table is,
    in expectation, the exact table's plus the noise's variance, which depends on the material,
    and where the image constrains a combination of coefficients weakly (sigma_s under an
    environment light: the mean path length inside a scattering object does not depend on
    sigma_s, Blanco & Fournier 2003) its minimum moves consistently in one direction, by an
    amount that falls as 1 / paths.  The refits of :func:`renderer_error` cannot see it (every
    table shares it).  So the N tables are pooled (N times the paths:
    :func:`bssrdf_jax.transport.pool_tables`) and fitted by least squares (the *uncorrected*
    estimate), and again minimising |r|^2 minus the variance their spread estimates
    (``Problem.noise_correction``), an unbiased estimate of the exact table's |r|^2 (the
    *corrected* estimate).

    Measured on the 64 px marble cube behind eta = 1.5 (Mitsuba target; 256-path tables traced
    around the truth, fits from it): single tables sigma_s -12...-26%; N = 6 pooled, least squares
    -5/-5/-5%; pooled and corrected -1/+1/+2% (N = 5: +0/+1/+1%, N = 3: -2/+0/-4%).  A jackknife
    of the corrected estimate over the 6 tables put its remaining bias within 0.63 of the
    noise's sigma, and the jackknifed estimate was no closer to the truth: none is subtracted.

    The correction removes a bias but adds the noise of its own N draws, which is worse where
    there was little bias to remove (benchmarks/own_shape.py at aa7be16, marble under a
    directional light: estimated bias <= 0.1 sigma, corrected sigma_a -19/-12/-6% against
    -8/-7/-2% uncorrected).  So ``"auto"`` keeps the estimate of the smaller estimated mean
    square error, in the metric of the corrected estimate's covariance S: the uncorrected one
    when b^T S^-1 b (its squared bias, b below) < tr(S^-1 (C' - C / N)) (what the correction's
    noise adds), else the corrected one.  b is itself an estimate (from N + 1 fits); its noise
    is not weighed.

    The corrected estimate minimises the corrected objective with the weights and pixels the
    pooled least squares chose, without the low-rank term.  Its covariance is (J^T J)^-1 + C':
    C' is C / N (the single tables' spread scaled to N times the paths) widened where a
    leave-one-draw-out jackknife of the corrected estimate says more (the correction's own
    noise).  The correction's curvature is left out (it lowered the information by up to 0.36 on
    the 16 px cube of the tests); MCMC samples chi^2 recentred at the estimate
    (``fitting._mcmc._recentring_shift``).  The uncorrected estimate's covariance is
    (J^T J)^-1 + C / N + b b^T (its estimated bias counted as error).

    Args:
        targets, tables: as fitted (:class:`bssrdf_jax.PathTable` s).
        fit_result: the fit on ``tables`` (``error`` was estimated for it).
        error: :func:`renderer_error` of ``fit_result`` on path tables (``kind == "tables"``).
        noise_correction: ``"auto"`` (the smaller estimated mean square error, above),
            ``"always"`` (the corrected estimate) or ``"never"`` (the uncorrected one; no
            jackknife refits).
        fit_options: passed to :func:`fitting.fit` (not ``init``, ``renderer_error``).
    Returns:
        (the fit on the pooled tables, with the pooled error in its likelihood; the pooled
        tables (in the fit's order); the pooled :class:`RendererError`: its ``draws`` are the
        tables pooled when the estimate is the corrected one (() otherwise), its ``bias`` is the
        bias estimated for the uncorrected estimate, b = (mean single-table estimate - its
        estimate) / (N - 1), and ``pooled_estimates`` holds both estimates and the criterion).
    """
    from bssrdf_jax.transport import pool_tables

    if not isinstance(error, RendererError) or error.kind != "tables" or error.estimates is None:
        raise ValueError("pool_table_error needs a renderer_error of path tables (kind 'tables')")
    if noise_correction not in NOISE_CORRECTIONS:
        raise ValueError(f"noise_correction must be one of {NOISE_CORRECTIONS}, got {noise_correction!r}")
    start = time.perf_counter()
    problem = problem_at_optimum(fit_result, targets, tables)
    cache = {}
    pooled, draws = [], []
    for table, again in zip(problem.prepared, error.tables, strict=True):
        if id(table) not in cache:
            cache[id(table)] = pool_tables([table, *again])
        pooled.append(cache[id(table)])
        draws.append((table, *again))
    draws = tuple(draws)
    options = dict(free=fit_result.free, max_table_relative_std=fit_result.max_table_relative_std)
    options.update(fit_options)
    first = fit(targets, pooled, init=fit_result.material, **options)
    n = error.n_preparations
    bias = (error.estimates.mean(axis=0) - first.params) / (n - 1)
    target_list = list(targets) if isinstance(targets, list | tuple) else [targets]

    def error_at(at: FitResult, covariance, carried=()) -> RendererError:
        # V = J L at the estimate itself: there the covariance is exactly (J^T J)^-1 + C
        at_problem = problem_at_optimum(at, targets, pooled)
        _, jac, *_ = laplace(at_problem, at.params)
        return _as_error(
            at_problem,
            jac,
            covariance,
            at.names,
            n,
            error.seconds + time.perf_counter() - start,
            "tables",
            estimates=error.estimates,
            bias=bias,
            draws=carried,
        )

    def finish(at: FitResult, at_error: RendererError) -> FitResult:
        # the Laplace covariance with the pooled error: (J^T J)^-1 + its C exactly (Woodbury)
        final = problem_at_optimum(at, targets, pooled, low_rank=(at_error,))
        r, jac, cov, sv, _, scale, notes, cond, verdict = assess(
            final, at.params, target_list, fit_options.get("condition_threshold", 50.0),
            at.converged, at.iterations,
        )  # fmt: skip
        _, stderr = final.sigma_units(at.params, cov)
        return dataclasses.replace(
            at,
            residual_norm=float(np.linalg.norm(r)),
            jacobian=jac,
            covariance=cov,
            stderr=stderr,
            singular_values=sv,
            condition_number=cond,
            adequacy=verdict,
            residual_scale=scale,
            renderer_error=at_error,
            warnings=list(dict.fromkeys([*at.warnings, *notes])),
        )

    scaled = error.parameter_covariance / n
    uncorrected_covariance = scaled + np.outer(bias, bias)
    if noise_correction == "never":
        chosen = dataclasses.replace(
            error_at(first, uncorrected_covariance),
            pooled_estimates={"uncorrected": first.params, "chosen": "uncorrected"},
        )
        return finish(first, chosen), pooled, chosen

    # the corrected estimate: the noise-corrected objective's optimum (weights and pixels as the
    # pooled least squares chose them), without the low-rank term, which only widens the covariance
    carrier = error_at(first, np.zeros_like(error.parameter_covariance), draws)
    try:
        corrected = fit(targets, pooled, init=first.material, renderer_error=carrier, **options)
        bare = problem_at_optimum(corrected, targets, pooled, low_rank=(carrier,))
        jackknife = _jackknife_covariance(bare, corrected.params, fit_options.get("max_steps", 200))
    except (OutsideTableError, FloatingPointError) as failure:
        # |r|^2 less a variance that grows with the image is not bounded below: with few draws
        # and pixels its minimum can run off (measured: a 16 px cube, 3 x 64 paths)
        if noise_correction == "always":
            raise
        message = (
            f"pool_table_error: the noise-corrected objective has no minimum inside the tables "
            f"({failure}); the pooled least squares is reported"
        )
        warnings.warn(message, stacklevel=2)
        chosen = dataclasses.replace(
            error_at(first, uncorrected_covariance),
            pooled_estimates={"uncorrected": first.params, "chosen": "uncorrected"},
        )
        result = finish(first, chosen)
        return dataclasses.replace(result, warnings=[*result.warnings, message]), pooled, chosen
    root = psd_root(jackknife - scaled)  # what C / N does not already hold, its PSD part
    added = root @ root.T
    corrected_error = dataclasses.replace(
        error_at(corrected, scaled + added, draws), jackknife_covariance=jackknife
    )
    corrected_result = finish(corrected, corrected_error)
    # estimated mean square errors against each other, in the corrected estimate's metric
    squared_bias, added_variance, use_corrected = choose_corrected(
        corrected_result.covariance, bias, added, noise_correction
    )
    estimates = {
        "uncorrected": first.params,
        "corrected": corrected.params,
        "uncorrected_squared_bias": squared_bias,
        "correction_added_variance": added_variance,
        "chosen": "corrected" if use_corrected else "uncorrected",
    }
    if use_corrected:
        chosen = dataclasses.replace(corrected_error, pooled_estimates=estimates)
        return dataclasses.replace(corrected_result, renderer_error=chosen), pooled, chosen
    chosen = dataclasses.replace(
        error_at(first, uncorrected_covariance), jackknife_covariance=jackknife, pooled_estimates=estimates
    )
    return finish(first, chosen), pooled, chosen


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


def _jackknife_covariance(problem, theta, max_steps: int, pool=None, outside=None, locate=None) -> np.ndarray:
    """(p, p) the jackknife covariance of the noise-corrected estimate over the N pooled draws:
    refit with each draw left out (the others pooled, the weights held), (N - 1) / N times the
    scatter of those estimates.  It holds what C / N cannot: the noise of the correction itself
    (its N draws' spread is an estimate, not the variance).

    ``problem`` has ``prepared`` and ``draws`` (a :class:`Problem`, or fitting._layers' layered
    problem); ``pool`` pools a list of draws (default :func:`bssrdf_jax.transport.pool_tables`);
    ``outside(theta, tables)`` says why ``theta`` lies outside the tables, or None (default: the
    problem's material checked against each table); ``locate(theta)`` is what the
    :class:`OutsideTableError` carries (default: the problem's material)."""
    from bssrdf_jax.transport import pool_tables

    pool = pool or pool_tables

    def outside_material(theta_left, tables):
        material = problem.material(jnp.asarray(theta_left))
        for table in tables:
            try:
                table.check_material(material)
            except ValueError as error:
                return str(error)
        return None

    outside = outside or outside_material
    locate = locate or (lambda theta_left: problem.material(jnp.asarray(theta_left)))
    n = len(problem.draws[0])
    estimates = []
    for left in range(n):
        rest = tuple(tuple(t for k, t in enumerate(d) if k != left) for d in problem.draws)
        cache = {}
        loo = []
        for d in rest:
            if id(d[0]) not in cache:
                cache[id(d[0])] = pool(list(d))
            loo.append(cache[id(d[0])])
        sub = eqx.tree_at(lambda p: (p.prepared, p.draws), problem, (tuple(loo), rest))
        theta_left, _, _ = _solve_corrected(theta, sub, max_steps)
        if not np.all(np.isfinite(theta_left)):
            raise FloatingPointError(f"the fit without draw {left} produced non-finite parameters")
        why = outside(theta_left, loo)
        if why:
            raise OutsideTableError(f"the fit without draw {left}: {why}", locate(theta_left))
        estimates.append(theta_left)
    estimates = np.array(estimates)
    deviations = estimates - estimates.mean(axis=0)
    return (n - 1) / n * deviations.T @ deviations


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
        projector = np.linalg.pinv(jac)  # A = (J^T J)^-1 J^T, (p, n); pinv for a rank-deficient J
        covariance = covariance - (projector * diagonal) @ projector.T
    root = psd_root(covariance)
    return root @ root.T, jac @ root


def psd_root(covariance: np.ndarray) -> np.ndarray:
    """L with L L^T = C for a symmetric C, its negative eigenvalues dropped."""
    values, vectors = np.linalg.eigh(covariance)
    return vectors * np.sqrt(np.clip(values, 0.0, None))
