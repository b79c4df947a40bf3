"""Solvers on a :class:`fitting._problem_core.Problem`: least squares (optimistix), the
noise-corrected objective (scipy L-BFGS-B), and the Laplace approximation at an optimum."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import scipy.optimize

__all__ = ["SOLVERS", "Solver", "laplace", "solve", "solve_corrected"]

SOLVERS = ("lm", "gauss_newton", "bfgs", "optimistix_lm")


@dataclasses.dataclass(frozen=True)
class Solver:
    """The least-squares solver's settings (keyword-only, all optional).

    Args:
        name: ``"lm"`` (Levenberg-Marquardt, MINPACK's lmder through scipy: the robust default;
            it drives the one compiled program of the residuals and their Jacobian, which the
            Laplace approximation and the profile likelihood reuse), ``"optimistix_lm"``,
            ``"gauss_newton"`` (undamped: for refining a good start) or ``"bfgs"`` (optimistix:
            each compiles its own solver program, ~10-25 s more on first use).
        max_steps: iterations (function evaluations for ``"lm"``) at most.
        rtol, atol: the convergence tolerances on the log parameters and the loss (None: by
            the working precision, (1e-5, 1e-6) in float32, (1e-8, 1e-10) in float64).
        condition_threshold: a parameter combination whose singular value is this many times
            smaller than the best-constrained one is reported as poorly constrained.
    """

    name: str = "lm"
    max_steps: int = 200
    rtol: float | None = None
    atol: float | None = None
    condition_threshold: float = 50.0

    def __post_init__(self):
        if self.name not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.name!r}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise ValueError(f"Solver.max_steps must be an integer >= 1, got {self.max_steps}")
        if not self.condition_threshold > 1:
            raise ValueError(f"Solver.condition_threshold must be > 1, got {self.condition_threshold}")

    def tolerances(self) -> tuple[float, float]:
        default_rtol, default_atol = default_tolerances()
        return (default_rtol if self.rtol is None else self.rtol), (
            default_atol if self.atol is None else self.atol
        )

    def optimistix(self):
        rtol, atol = self.tolerances()
        kind = {
            "lm": optx.LevenbergMarquardt,
            "optimistix_lm": optx.LevenbergMarquardt,
            "gauss_newton": optx.GaussNewton,
            "bfgs": optx.BFGS,
        }[self.name]
        return kind(rtol=rtol, atol=atol)


def default_tolerances():
    """(rtol, atol) of the solvers' convergence tests: float32 (1e-5, 1e-6), float64 (1e-8, 1e-10)."""
    if jnp.result_type(float) == jnp.float64:
        return 1e-8, 1e-10
    return 1e-5, 1e-6


# The optimistix solvers' Cauchy test compares each residual's change with atol + rtol |residual|,
# element by element, so a residual near zero would demand a change below atol: float32 cannot give
# that. They therefore see residuals scaled so that float32's atol means a resolution below which no
# change matters: 1e-3 noise std when the noise is known, else 1e-5 of the brightest weighted pixel.
NOISE_RESOLUTION, RELATIVE_RESOLUTION = 1e-3, 1e-5
RESIDUAL_SCALE_ATOL = 1e-6


def residual_resolution(data, weight, noise_known: bool):
    """The unit the optimistix solvers measure residuals in (module comment)."""
    if noise_known:
        return jnp.asarray(NOISE_RESOLUTION, jnp.result_type(float))
    brightest = jnp.max(jnp.stack([jnp.max(jnp.abs(d * w)) for d, w in zip(data, weight, strict=True)]))
    return RELATIVE_RESOLUTION * jnp.maximum(brightest, jnp.finfo(jnp.result_type(float)).tiny)


@eqx.filter_jit
def _solve(theta0, problem, solver, max_steps: int):
    scale = RESIDUAL_SCALE_ATOL / residual_resolution(problem.data, problem.weight, problem.noise_known)
    sol = optx.least_squares(
        lambda theta, args: problem.residuals(theta) * scale, solver, theta0, max_steps=max_steps, throw=False
    )
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


_HUGE = 1e30  # a non-finite residual vector's stand-in: the step that reached it is rejected


class _Evaluator:
    """The residuals and their Jacobian at theta, one compiled program, the last point cached
    (MINPACK asks for both at the same point in turn); ``held``: a parameter held at its value."""

    def __init__(self, problem, theta_full, held: int | None = None):
        self.problem = problem
        self.full = np.asarray(theta_full, np.float64).copy()
        self.held = held
        self.free = np.ones(len(self.full), bool)
        if held is not None:
            self.free[held] = False
        self.dtype = jnp.result_type(float)
        self.key, self.value = None, None

    def embed(self, x) -> np.ndarray:
        theta = self.full.copy()
        theta[self.free] = x
        return theta

    def both(self, x):
        key = np.asarray(x, np.float64).tobytes()
        if key != self.key:
            r, jac = value_and_jacobian(jnp.asarray(self.embed(x), self.dtype), self.problem)
            r, jac = np.asarray(r, np.float64), np.asarray(jac, np.float64)[:, self.free]
            if not np.all(np.isfinite(r)):
                r = np.full_like(r, _HUGE / np.sqrt(max(len(r), 1)))
            self.key, self.value = key, (r, np.where(np.isfinite(jac), jac, 0.0))
        return self.value

    def residuals(self, x):
        return self.both(x)[0]

    def jacobian(self, x):
        return self.both(x)[1]


# MINPACK's initial step bound, in units of the scaled parameters' norm (its default 100 let the
# first step of a fit from the brightness guess jump e^10 in sigma_s and stall there; measured on a
# 20 px cube, 1 of 4 own-model targets; with 1 all four converge in 8-11 evaluations)
_STEP_BOUND = 1.0


def _minpack(problem, theta0, solver: Solver, held: int | None = None):
    """MINPACK's Levenberg-Marquardt (lmder, Moré 1978, through ``scipy.optimize.leastsq``) on
    the compiled residuals and Jacobian: (theta, converged, evaluations)."""
    evaluator = _Evaluator(problem, theta0, held)
    x0 = np.asarray(theta0, np.float64)[evaluator.free]
    if len(x0) == 0:
        return np.asarray(theta0, np.float64), True, 0
    if len(x0) > problem.n_residuals:
        raise ValueError(
            f"{len(x0)} parameters but only {problem.n_residuals} residuals: fit fewer, or more pixels"
        )
    rtol, _ = solver.tolerances()
    x, _, info, _, status = scipy.optimize.leastsq(
        evaluator.residuals,
        x0,
        Dfun=evaluator.jacobian,
        full_output=True,
        ftol=rtol,
        xtol=rtol,
        gtol=0.0,
        maxfev=int(solver.max_steps),
        factor=_STEP_BOUND,
    )
    return evaluator.embed(np.atleast_1d(x)), bool(status in (1, 2, 3, 4)), int(info["nfev"])


def _bounded(problem, theta0, solver: Solver, held: int | None, bounds):
    """scipy's trust-region reflective least squares inside the box ``bounds`` ((p,) lower,
    (p,) upper): what keeps a fit on path tables inside their ladders (past them the splines
    extrapolate, and a coefficient the image does not fix runs off to e^10)."""
    evaluator = _Evaluator(problem, theta0, held)
    lower, upper = (np.asarray(b, np.float64)[evaluator.free] for b in bounds)
    x0 = np.clip(np.asarray(theta0, np.float64)[evaluator.free], lower + 1e-9, upper - 1e-9)
    if len(x0) == 0:
        return np.asarray(theta0, np.float64), True, 0
    rtol, _ = solver.tolerances()
    result = scipy.optimize.least_squares(
        evaluator.residuals, x0, jac=evaluator.jacobian, bounds=(lower, upper), method="trf",
        xtol=rtol, ftol=rtol, gtol=1e-10, max_nfev=int(solver.max_steps), x_scale="jac",
    )  # fmt: skip
    return evaluator.embed(result.x), bool(result.status > 0), int(result.nfev)


def solve(theta0, problem, solver: Solver, held: int | None = None, bounds=None):
    """Least squares from ``theta0`` (with parameter ``held`` kept at its value, and inside
    ``bounds`` where given): (theta (float64), converged, steps)."""
    if bounds is not None and solver.name == "lm":
        return _bounded(problem, theta0, solver, held, bounds)
    if solver.name == "lm":
        return _minpack(problem, theta0, solver, held)
    if held is not None:
        raise ValueError("a held parameter is for the 'lm' solver")
    theta, converged, steps = _solve(
        jnp.asarray(theta0, jnp.result_type(float)), problem, solver.optimistix(), int(solver.max_steps)
    )
    return np.asarray(theta, np.float64), bool(converged), int(steps)


@eqx.filter_jit
def _corrected_value_and_grad(theta, problem):
    def objective(theta):
        r = problem.residuals(theta)
        return jnp.sum(r * r) - problem.noise_correction(theta)

    return jax.value_and_grad(objective)(theta)


# the corrected objective's gradient tolerance (chi^2 units per unit of a log parameter): the
# optimum is found within 0.005 sigma for any coefficient whose sigma is below 1 in its log
CORRECTED_GRADIENT_TOLERANCE = 1e-2


def solve_corrected(theta0, problem, max_steps: int):
    """Minimise |residuals|^2 - Problem.noise_correction (not a sum of squares: scipy's L-BFGS-B,
    which stops on the gradient; optimistix's BFGS stopped early in this flat valley in float32)."""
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
    # a line search that cannot improve in the working precision ends at its best point
    converged = bool(result.success) or bool(np.max(np.abs(result.jac)) < 10 * CORRECTED_GRADIENT_TOLERANCE)
    return np.asarray(result.x, np.float64), converged, int(result.nit)


@eqx.filter_jit
def value_and_jacobian(theta, problem):
    return problem.residuals(theta), jax.jacfwd(problem.residuals)(theta)


@dataclasses.dataclass(frozen=True)
class Laplace:
    """The Gauss-Newton (Laplace) approximation at an optimum: residuals r, weighted Jacobian J,
    covariance (J^T J)^-1 (times the residual variance without a noise model), J's singular
    values and right singular vectors, the residual variance scale."""

    residuals: np.ndarray
    jacobian: np.ndarray
    covariance: np.ndarray
    singular_values: np.ndarray
    directions: np.ndarray
    scale: float


def laplace(problem, theta) -> Laplace:
    r, jac = value_and_jacobian(jnp.asarray(theta, jnp.result_type(float)), problem)
    r, jac = np.asarray(r, np.float64), np.asarray(jac, np.float64)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(jac))):
        raise FloatingPointError(
            "the fit ended where the residuals or their Jacobian are not finite (a coefficient "
            f"underflowed or overflowed: log parameters {np.round(theta, 2).tolist()}); start closer or use solver='lm'"
        )
    n, p = jac.shape
    scale = 1.0 if problem.noise_known else float(np.sum(r**2) / max(n - p, 1))
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    tiny = s <= s[0] * 1e-12 if s[0] > 0 else np.ones_like(s, bool)
    inv = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, s) ** 2)
    cov = (vt.T * inv) @ vt * scale
    if np.any(tiny):
        cov = np.where(np.isfinite(cov), cov, np.inf)
        for k in np.flatnonzero(tiny):  # no information at all along this direction
            cov = cov + np.inf * np.outer(np.abs(vt[k]) > 1e-9, np.abs(vt[k]) > 1e-9)
    return Laplace(r, jac, cov, s, vt, scale)


def identifiability(names, lap: Laplace, threshold: float) -> tuple[list[str], float]:
    """(notes on the parameter combinations the image constrains poorly, condition number)."""
    s, vt = lap.singular_values, lap.directions
    if s[0] <= 0:
        return ["the images do not depend on the free parameters at all"], np.inf
    notes = []
    for k in np.flatnonzero(s < s[0] / threshold):
        v = vt[k]
        order = np.argsort(-np.abs(v))
        combo = " ".join(f"{v[i]:+.2f} {names[i]}" for i in order if abs(v[i]) > 0.15)
        notes.append(f"poorly constrained combination (singular value ratio {s[k] / s[0]:.1e}): {combo}")
    return notes, float(s[0] / max(s[-1], 1e-300))
