"""Least-squares fit of sigma_a and sigma_s (mm^-1) with optimistix, and its Laplace uncertainty."""

from __future__ import annotations

import dataclasses
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import scipy.optimize

import bssrdf_jax as bj
from bssrdf_jax.transport import PathTable

from ._adequacy import Adequacy, adequacy
from ._problem import (
    DEFAULT_SINGLE_INTERVALS,
    Problem,
    as_list,
    build_problem,
    check_free_g,
    check_single_intervals,
    default_initial_material,
    floored_mask,
)

SOLVERS = ("lm", "gauss_newton", "bfgs")


class IdentifiabilityWarning(UserWarning):
    """The images constrain some parameter combination poorly."""


# least-squares rounds after the first with a path table's variance re-evaluated at the optimum
_REWEIGHTS = 4

# A path table's pixel whose relative Monte Carlo std exceeds this is left out of a fit.  Such a
# pixel (an unlit face far from the light: a camera path rarely reaches the lit region) has a
# heavy-tailed estimate: its typical value lies below its mean and its variance estimate is too
# small, so a Gaussian likelihood pulls the fit.  Measured on the 64 px marble cube against
# Mitsuba (256 spp table, fit from the truth): all pixels sigma_a +60/+18/+4% (z = 8.0/4.5/1.4),
# reduced chi^2 1.60; pixels under 10%: sigma_a -6/+6/+1% (|z| <= 0.5), sigma_s +1/+5/+3%,
# reduced chi^2 0.94 (benchmarks/own_shape.py).
TABLE_RELATIVE_STD = 0.1


class OutsideTableError(ValueError):
    """A path-table fit converged outside its table; ``material`` is where (trace around it)."""

    def __init__(self, message, material):
        super().__init__(message)
        self.material = material


class InadequateModelWarning(UserWarning):
    """The model does not explain the image (FitResult.adequacy): its error bars are not calibrated."""


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit`.

    Attributes:
        material: the fitted :class:`bssrdf_jax.Material` (mm^-1).
        params: the fitted parameter vector (see ``names``; logs of mm^-1).
        names: parameter names, e.g. ``log_sigma_a[R]``.
        residual_norm: ||weighted residuals||_2 at the optimum.
        iterations, converged, seconds: solver statistics (seconds include compilation on the
            first fit of a problem's shape).
        jacobian: (n_residuals, n_params) weighted Jacobian at the optimum.
        covariance: Gauss-Newton (Laplace) covariance of ``params``; scaled by the residual
            variance RSS / (n - p) when the targets carry no noise model.
        stderr: standard errors in sigma units: ``stderr["sigma_a"]``, ``stderr["sigma_s"]`` (mm^-1)
            and ``stderr["g"]``.
        singular_values, condition_number: of the weighted Jacobian.
        warnings: human-readable warnings (also issued as Python warnings).
        noise_known: whether the targets carried a noise model (else ``residual_scale`` stands
            in for the noise variance).
        residual_scale: the variance scale of the likelihood (1 with a noise model).
        adequacy: whether the model explains the image (:class:`fitting.Adequacy`: reduced chi^2
            with its expected spread, correlation of neighbouring residuals, a verdict and a
            message); an inadequate fit also warns, and its error bars are not calibrated.
        model, free, mode, terms, single_intervals, max_table_relative_std, renderer_error,
        discrepancy: the problem that was fitted (:func:`fitting.mcmc` samples that same problem).
        table_variance_at: with path tables, the material at which their Monte Carlo variance
            weighed the fit and chose its pixels (the last reweighting's); None otherwise.
    """

    material: bj.Material
    params: np.ndarray
    names: list
    residual_norm: float
    iterations: int
    converged: bool
    seconds: float
    jacobian: np.ndarray
    covariance: np.ndarray
    stderr: dict
    singular_values: np.ndarray
    condition_number: float
    warnings: list
    noise_known: bool
    residual_scale: float
    adequacy: Adequacy
    model: bj.models.ProfileModel
    free: tuple
    mode: str
    terms: tuple | None
    single_intervals: int | None
    max_table_relative_std: float | None = None
    renderer_error: object = None
    discrepancy: object = None
    table_variance_at: bj.Material | None = None

    def summary(self) -> dict:
        values = {
            "sigma_a": np.asarray(self.material.sigma_a).tolist(),
            "sigma_s": np.asarray(self.material.sigma_s).tolist(),
            "g": np.asarray(self.material.g).tolist(),
        }
        return {
            "material_per_mm": values,
            "stderr_per_mm": {k: np.asarray(v).tolist() for k, v in self.stderr.items()},
            "params": dict(zip(self.names, np.asarray(self.params).tolist(), strict=True)),
            "residual_norm": self.residual_norm,
            "iterations": self.iterations,
            "converged": self.converged,
            "seconds": self.seconds,
            "condition_number": self.condition_number,
            "model": self.model.name,
            "adequacy": self.adequacy.to_dict(),
            "free": list(self.free),
            "warnings": self.warnings,
        }


def fitted_problem(fit_result: FitResult, targets, prepared, **options) -> Problem:
    """The problem ``fit_result`` solved (its free parameters, starting material, mode, terms,
    model and single-scattering intervals), rebuilt for ``targets`` and ``prepared``;
    ``options`` go to :func:`build_problem` (e.g. ``table_variance_at``, ``low_rank``)."""
    return build_problem(
        targets,
        prepared,
        fit_result.free,
        fit_result.material,
        fit_result.mode,
        fit_result.terms,
        fit_result.model,
        fit_result.single_intervals,
        **options,
    )


def problem_at_optimum(fit_result: FitResult, targets, prepared, **options) -> Problem:
    """:func:`fitted_problem` weighted as the fit ended: each path table's variance joins the
    noise, taken where the fit took it (``fit_result.table_variance_at``, else its optimum), with
    the pixels the fit's table screen kept there (``options``: e.g. ``low_rank``)."""
    at = fit_result.material if fit_result.table_variance_at is None else fit_result.table_variance_at
    return fitted_problem(
        fit_result,
        targets,
        prepared,
        table_variance_at=at,
        max_table_relative_std=fit_result.max_table_relative_std,
        **options,
    )


def default_tolerances():
    """(rtol, atol) of the solvers' Cauchy test on the log parameters and the loss.

    Tighter than the working precision can resolve never triggers: float32 gets (1e-5, 1e-6),
    float64 (1e-8, 1e-10).
    """
    if jnp.result_type(float) == jnp.float64:
        return 1e-8, 1e-10
    return 1e-5, 1e-6


# The solvers' Cauchy test compares each residual's change with atol + rtol |residual|, element
# by element, so a residual near zero would demand a change below atol: float32 cannot give that
# (a fit then alternates between two iterates one ulp apart until max_steps). The solvers therefore
# see residuals scaled by RESIDUAL_SCALE_ATOL / resolution (float32's default atol), so that this
# atol means a resolution below which no change matters: 1e-3 noise std when the noise is known,
# else 1e-5 of the brightest weighted pixel.  The scale does not follow a tighter atol (float64's
# 1e-10): Levenberg-Marquardt's damping is absolute, and residuals scaled 1e4 times smaller made its
# first steps so short that the Cauchy test stopped it where it started (measured: float64 fits on
# path tables returned their init unchanged).
NOISE_RESOLUTION, RELATIVE_RESOLUTION = 1e-3, 1e-5
RESIDUAL_SCALE_ATOL = 1e-6


def residual_resolution(data, weight, noise_known: bool):
    """The unit the solver measures residuals in (module comment); data and weight as in Problem."""
    if noise_known:
        return jnp.asarray(NOISE_RESOLUTION, jnp.result_type(float))
    brightest = jnp.max(jnp.stack([jnp.max(jnp.abs(d * w)) for d, w in zip(data, weight, strict=True)]))
    return RELATIVE_RESOLUTION * jnp.maximum(brightest, jnp.finfo(jnp.result_type(float)).tiny)


def _solver(name: str, rtol: float | None, atol: float | None):
    default_rtol, default_atol = default_tolerances()
    rtol = default_rtol if rtol is None else rtol
    atol = default_atol if atol is None else atol
    if name == "lm":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if name == "gauss_newton":
        return optx.GaussNewton(rtol=rtol, atol=atol)
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"solver must be one of {SOLVERS}, got {name!r}")


@eqx.filter_jit
def _solve(theta0, problem: Problem, solver, max_steps: int):
    scale = RESIDUAL_SCALE_ATOL / residual_resolution(problem.data, problem.weight, problem.noise_known)
    sol = optx.least_squares(
        lambda theta, args: problem.residuals(theta) * scale,
        solver,
        theta0,
        max_steps=max_steps,
        throw=False,
    )
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


@eqx.filter_jit
def _corrected_value_and_grad(theta, problem: Problem):
    def objective(theta):
        r = problem.residuals(theta)
        return jnp.sum(r * r) - problem.noise_correction(theta)

    return jax.value_and_grad(objective)(theta)


# the corrected objective's gradient tolerance (chi^2 units per unit of a log parameter): a
# quadratic's gradient is 2 offset / sigma^2, so the optimum is found within 0.005 sigma for any
# coefficient whose sigma is below 1 in its log
CORRECTED_GRADIENT_TOLERANCE = 1e-2


def _solve_corrected(theta0, problem: Problem, max_steps: int):
    """Minimise |residuals|^2 - Problem.noise_correction from ``theta0`` (not a sum of squares,
    so not Levenberg-Marquardt) with scipy's L-BFGS-B, which stops on the gradient.  optimistix's
    BFGS stops on small changes of the parameters and the objective, and in float32 did so
    early in this flat valley (measured: 1.5 sigma short of the optimum on the 16 px cube of
    tests/test_transport.py, the objective 1.5 chi^2 units above it)."""
    dtype = jnp.result_type(float)

    def value_and_grad(theta):
        value, grad = _corrected_value_and_grad(jnp.asarray(theta, dtype), problem)
        return float(value), np.asarray(grad, np.float64)

    result = scipy.optimize.minimize(
        value_and_grad,
        np.asarray(theta0, np.float64),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": int(max_steps), "gtol": CORRECTED_GRADIENT_TOLERANCE},
    )
    # a line search that cannot improve in the working precision ends at its best point: that is
    # converged when the gradient is small there
    converged = bool(result.success) or bool(np.max(np.abs(result.jac)) < 10 * CORRECTED_GRADIENT_TOLERANCE)
    return result.x, converged, int(result.nit)


@eqx.filter_jit
def _value_and_jacobian(theta, problem: Problem):
    return problem.residuals(theta), jax.jacfwd(problem.residuals)(theta)


def laplace(problem: Problem, theta: np.ndarray):
    """Residuals, Jacobian, covariance, singular values and residual scale at ``theta``."""
    r, jac = _value_and_jacobian(jnp.asarray(theta), problem)
    r, jac = np.asarray(r, np.float64), np.asarray(jac, np.float64)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(jac))):
        raise FloatingPointError(
            "the fit ended where the residuals or their Jacobian are not finite (a coefficient "
            f"underflowed or overflowed: log parameters {np.round(theta, 2).tolist()}); start closer or use solver='lm'"
        )
    n, p = jac.shape
    scale = 1.0
    if not problem.noise_known:
        scale = float(np.sum(r**2) / max(n - p, 1))
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    tiny = s <= s[0] * 1e-12 if s[0] > 0 else np.ones_like(s, bool)
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, s) ** 2)
    cov = (vt.T * inv) @ vt * scale
    if np.any(tiny):
        cov[:, :] = np.where(np.isfinite(cov), cov, np.inf)
    return r, jac, cov, s, vt, scale


def residual_images(problem: Problem, r: np.ndarray) -> list:
    """The flat weighted residuals ``r`` of ``problem`` as one (H, W, 3) image per target (NaN
    where not fitted)."""
    images, start = [], 0
    for prep, select in zip(problem.prepared, problem.select, strict=True):
        rows = np.asarray(prep.pixel_index)[np.asarray(select)]
        n = len(rows)
        image = np.full((prep.height * prep.width, 3), np.nan)
        image[rows] = r[start : start + 3 * n].reshape(n, 3)
        images.append(image.reshape(prep.height, prep.width, 3))
        start += 3 * n
    return images


def _identifiability(names, s, vt, threshold):
    messages = []
    if s[0] <= 0:
        return ["the images do not depend on the free parameters at all"], np.inf
    cond = float(s[0] / max(s[-1], 1e-300))
    for k in np.flatnonzero(s < s[0] / threshold):
        v = vt[k]
        order = np.argsort(-np.abs(v))
        combo = " ".join(f"{v[i]:+.2f} {names[i]}" for i in order if abs(v[i]) > 0.15)
        messages.append(f"poorly constrained combination (singular value ratio {s[k] / s[0]:.1e}): {combo}")
    return messages, cond


def assess(problem, theta, targets, condition_threshold: float, converged: bool, steps: int):
    """The Laplace approximation at the optimum ``theta`` with its identifiability notes and the
    adequacy verdict (warned when not "consistent").  Returns (r, jac, cov, s, vt, scale, notes,
    condition_number, verdict); ``notes`` gains a line when the solver did not converge."""
    r, jac, cov, s, vt, scale = laplace(problem, theta)
    notes, cond = _identifiability(problem.names, s, vt, condition_threshold)
    data = np.concatenate(
        [
            np.asarray(d, np.float64).reshape(-1) * np.asarray(w).reshape(-1)
            for d, w in zip(problem.data, problem.weight, strict=True)
        ]
    )
    relative_rms = float(np.sqrt(np.mean(r**2)) / max(np.sqrt(np.mean(data**2)), 1e-300))
    verdict = adequacy(
        residual_images(problem, r / np.sqrt(scale)),
        len(theta),
        problem.noise_known,
        relative_rms,
        [floored_mask(t) for t in targets],
    )
    if verdict.verdict != "consistent":
        warnings.warn(verdict.message, InadequateModelWarning, stacklevel=3)
    if not converged:
        notes.append(f"the solver did not converge in {steps} steps")
    return r, jac, cov, s, vt, scale, notes, cond, verdict


def fit(
    targets,
    prepared,
    init: bj.Material | None = None,
    solver: str = "lm",
    free=("sigma_a", "sigma_s"),
    mode: str = "binned",
    terms=None,
    model=bj.models.DEFAULT_MODEL,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    g: float = 0.0,
    condition_threshold: float = 50.0,
    single_intervals: int | None = DEFAULT_SINGLE_INTERVALS,
    max_table_relative_std: float | None = TABLE_RELATIVE_STD,
    renderer_error=None,
    discrepancy=None,
) -> FitResult:
    """Fit a material's coefficients to one or several images of known geometry and lighting.

    Args:
        targets: an (H, W, 3) linear-radiance image, a ``data_synth`` target (with ``mask`` and
            ``noise_std``), or a list of them (several views or lights of one material).
        prepared: the matching :func:`bssrdf_jax.prepare` result(s): one, or one per target.
        init: starting material (mm^-1); default: a guess from the mean brightness (see
            :func:`fitting.default_initial_material`).  Its g and eta are kept for the fixed
            parameters; eta must equal the prepared eta.
        solver: ``"lm"`` (Levenberg-Marquardt, damped: the robust default), ``"gauss_newton"``
            (undamped: for refining a good start) or ``"bfgs"`` (optimistix).  A solver that steps
            to non-finite residuals raises ``FloatingPointError``.
        free: which of ``"sigma_a"``, ``"sigma_s"``, ``"g"`` to fit.
        mode, terms, model: passed to :func:`bssrdf_jax.render_pixels` (``model``: a profile
            model name or :class:`bssrdf_jax.models.ProfileModel`, default ``"tabulated"``;
            ``terms=None``: every term of the model).
        g: HG g of the default initial material.
        rtol, atol: the solver's convergence tolerances (None: :func:`default_tolerances`, by
            the working precision).
        condition_threshold: a parameter combination whose singular value is this many times
            smaller than the best-constrained one is reported (its error is that many times
            larger); the marble cube with an unlit side measures about 8.
        single_intervals: with g fixed and ``mode="binned"``, single scattering is tabulated
            once over this many path-length intervals (one matrix product per evaluation; at the
            default 64 the fitted coefficients match the direct evaluation's within 0.03% on the
            128 px marble and skin cubes; benchmarks/single_table.py measures the table's error
            and cost per interval count); None evaluates it directly.
        max_table_relative_std: with path tables, the pixels whose table estimate has a larger
            relative Monte Carlo std at the current material are left out (chosen again at each
            reweighting; see :data:`fitting.TABLE_RELATIVE_STD`); None keeps every pixel.
        renderer_error: a :class:`fitting.RendererError` (:func:`fitting.renderer_error`): the
            binned renderer's own sampling error joins the likelihood as a low-rank covariance,
            so the intervals include it; None: the targets' noise only.  One that
            :func:`fitting.pool_table_error` returned (with ``draws``) also makes the fit minimise
            chi^2 less the pooled tables' noise (``Problem.noise_correction``; L-BFGS-B after
            the first least squares).
        discrepancy: a :class:`fitting.ModelDiscrepancy` (:func:`fitting.model_discrepancy`): a
            smooth multiplicative model error, marginalised (another low-rank covariance).
    Returns:
        a :class:`FitResult`.
    """
    prepared_list = as_list(prepared, "prepared", (bj.Prepared, PathTable))
    target_list = list(targets) if isinstance(targets, list | tuple) else [targets]
    tables = [p for p in prepared_list if isinstance(p, PathTable)]
    if tables and init is None:
        raise ValueError(
            "fitting a PathTable needs init (the table was traced around a guess): pass it, or use "
            "fitting.fit_own_shape(targets, scene), which traces and refits as needed"
        )
    eta = prepared_list[0].eta
    if any(p.eta != eta for p in prepared_list):
        raise ValueError("all prepared scenes of one fit must share one eta")
    # validate everything (shapes, masks, NaN, noise) before any rendering
    model = bj.models.resolve_model(model)
    if not tables:  # a path table refuses free g itself (below)
        check_free_g(model, free)
    model = model.for_material(bj.Material(1.0, 1.0, g, eta))
    build_problem(
        targets,
        prepared,
        free,
        bj.Material(1.0, 1.0, g, eta),
        mode,
        terms,
        model,
        low_rank=(renderer_error, discrepancy),
    )
    _solver(solver, rtol, atol)
    check_single_intervals(single_intervals)
    if init is not None:
        if not isinstance(init, bj.Material):
            raise TypeError(f"init must be a bssrdf_jax.Material, got {type(init).__name__}")
        if abs(float(init.eta) - eta) > 1e-6:
            raise ValueError(
                f"init.eta = {float(init.eta)} differs from the eta the scenes were prepared with ({eta})"
            )
    else:
        if len(prepared_list) == 1 and len(target_list) > 1:
            prepared_list = prepared_list * len(target_list)
        init = default_initial_material(target_list, prepared_list, g=g, eta=eta, model=model)
    if max_table_relative_std is not None and not max_table_relative_std > 0:
        raise ValueError(f"max_table_relative_std must be > 0 or None, got {max_table_relative_std}")
    screen = max_table_relative_std if tables else None
    problem = build_problem(
        targets,
        prepared,
        free,
        init,
        mode,
        terms,
        model,
        single_intervals,
        init if screen else None,
        screen,
        (renderer_error, discrepancy),
    )
    weights_at = init if screen else None  # the material the table variance is taken at
    theta0 = jnp.asarray(problem.theta_of(init), jnp.result_type(float))
    if not np.all(np.isfinite(np.asarray(theta0))):
        raise ValueError(
            "init must have sigma_a > 0 and sigma_s > 0 in every channel (the fit works in logs)"
        )
    start = time.perf_counter()
    theta, converged, steps = _solve(theta0, problem, _solver(solver, rtol, atol), max_steps)
    theta = np.asarray(theta, np.float64)
    # a path table's Monte Carlo variance depends on the material (long paths weigh more as sigma_a
    # falls, and so does which pixels are reliable): the first solve weighs by the targets' noise
    # and the table's variance at the start, then the variance (and the screen) at the optimum
    # and the solve repeats until it settles (IRLS); without the screen the first solve weighs
    # by the targets' noise alone
    for _ in range(_REWEIGHTS if tables else 0):
        if not np.all(np.isfinite(theta)):
            break
        at = problem.material(jnp.asarray(theta))
        problem = build_problem(
            targets,
            prepared,
            free,
            at,
            mode,
            terms,
            model,
            single_intervals,
            at,
            screen,
            (renderer_error, discrepancy),
        )
        previous = theta
        theta, converged, more = _solve(
            jnp.asarray(theta, theta0.dtype), problem, _solver(solver, rtol, atol), max_steps
        )
        theta = np.asarray(theta, np.float64)
        steps = int(steps) + int(more)
        weights_at = at
        if np.max(np.abs(theta - previous)) < 1e-3:
            break
    if problem.draws is not None and np.all(np.isfinite(theta)):
        # pooled tables: from the least-squares optimum, the noise-corrected objective's, with
        # the weights and pixels held: chosen again at its optimum, one pixel crossing the
        # screen moved it by 1.5 sigma and back (16 px cube, 68-69 pixels), without end
        theta, converged, more = _solve_corrected(theta, problem, max_steps)
        steps = int(steps) + int(more)
    seconds = time.perf_counter() - start
    if not np.all(np.isfinite(theta)):
        raise FloatingPointError(f"the {solver} solver produced non-finite parameters; try solver='lm'")
    optimum = problem.material(jnp.asarray(theta))
    for table in tables:  # trial steps extrapolate; the optimum must lie inside every table
        try:
            table.check_material(optimum)
        except ValueError as error:
            raise OutsideTableError(str(error), optimum) from None
    r, jac, cov, s, vt, scale, notes, cond, verdict = assess(
        problem, theta, target_list, condition_threshold, bool(converged), int(steps)
    )
    if screen:
        fitted = sum(int(sel.shape[0]) for sel in problem.select)
        offered = sum(int(p.n_pixels) for p in problem.prepared)
        if fitted < offered:
            notes.append(
                f"fitted {fitted} of the path tables' {offered} pixels: the others' table estimates have "
                f"a relative Monte Carlo std above {screen:g} at the optimum (or lie outside the mask)"
            )
    values, errors = problem.sigma_units(theta, cov)
    if "sigma_a" in free:
        for c, name in enumerate("RGB"):
            if values["sigma_a"][c] < 1e-4 * values["sigma_s"][c]:
                notes.append(
                    f"albedo near 1 in channel {name}: sigma_a = {values['sigma_a'][c]:.3g} mm^-1 is "
                    "only weakly constrained (the images mostly bound it from above)"
                )
    for message in notes:
        warnings.warn(message, IdentifiabilityWarning, stacklevel=2)
    return FitResult(
        material=optimum,
        params=theta,
        names=problem.names,
        residual_norm=float(np.linalg.norm(r)),
        iterations=int(steps),
        converged=bool(converged),
        seconds=seconds,
        jacobian=jac,
        covariance=cov,
        stderr=errors,
        singular_values=s,
        condition_number=cond,
        warnings=notes,
        noise_known=problem.noise_known,
        residual_scale=scale,
        adequacy=verdict,
        model=problem.model,
        free=problem.free,
        mode=problem.mode,
        terms=problem.terms,
        single_intervals=single_intervals,
        max_table_relative_std=screen,
        table_variance_at=weights_at,
        renderer_error=renderer_error,
        discrepancy=discrepancy,
    )
