"""Posterior sampling of the material coefficients with emcee, in the fit's parameterisation.

Two layers, as in emcee itself: :func:`log_posterior` turns a fit's problem (whichever rung won)
into a flat, vectorised log-probability over parameter arrays; :func:`sample` runs emcee's
ensemble sampler on any such log-probability and returns the chain with its diagnostics.
:func:`mcmc` is the two together, started around the fit.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path

import emcee
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from bssrdf_jax.io import atomic_path

from ._compressed import CompressedChiSquare, compressible
from ._problem import Problem, without_low_rank
from ._result import FitResult
from ._solve import value_and_jacobian
from ._tables import psd_root

__all__ = [
    "DEFAULT_PRIOR_BOUNDS",
    "ChainTooShortWarning",
    "LogPosterior",
    "MCMCResult",
    "log_posterior",
    "mcmc",
    "sample",
]

DEFAULT_PRIOR_BOUNDS = (1e-6, 1e3)  # mm^-1, log-uniform for sigma_a and sigma_s


class ChainTooShortWarning(UserWarning):
    """The chain is shorter than 50 integrated autocorrelation times."""


@dataclasses.dataclass(frozen=True)
class MCMCResult:
    """Posterior samples and diagnostics of :func:`sample` / :func:`mcmc`.

    Attributes:
        chain: (n_steps, n_walkers, n_params) raw chain in the fit's parameters.
        log_prob: (n_steps, n_walkers).
        names: parameter names.
        samples: flat posterior samples after burn-in and thinning, in sigma units:
            ``samples["sigma_a"]`` and ``samples["sigma_s"]`` (n, 3) mm^-1 (and ``"g"``).
        summary: per coefficient and channel: mean, std and the 16/50/84% quantiles.
        acceptance_fraction: mean over walkers.
        autocorr_time: integrated autocorrelation time per parameter (steps).
        burn_in, thin: chosen from the autocorrelation time.
        seconds: sampling wall time (excluding compilation).
        warnings: human-readable warnings.
        likelihood: ``"compressed"`` (QR-reduced linear form), ``"direct"`` (every pixel
            rendered) or ``"custom"`` (a log-probability of the caller's).
        adequacy: the least-squares fit's verdict on the model (:class:`fitting.Adequacy`; None
            for a custom log-probability): when it is ``"inadequate"`` these intervals describe
            the noise only and are not calibrated.
    """

    chain: np.ndarray
    log_prob: np.ndarray
    names: list
    samples: dict
    summary: dict
    acceptance_fraction: float
    autocorr_time: np.ndarray
    burn_in: int
    thin: int
    seconds: float
    warnings: list
    likelihood: str
    adequacy: object = None

    def save(self, path) -> Path:
        """Write the chain and diagnostics to ``path`` (.npz), atomically."""
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as handle:
                np.savez(
                    handle,
                    chain=self.chain,
                    log_prob=self.log_prob,
                    names=np.array(self.names),
                    autocorr_time=self.autocorr_time,
                    burn_in=self.burn_in,
                    thin=self.thin,
                    summary=json.dumps(self.summary),
                )
        return Path(path)

    def to_inference_data(self):
        """The chain after burn-in as ArviZ ``InferenceData`` (walkers as chains, in sigma units
        and in the fit's parameters; ``sample_stats.lp`` the log-posterior): ``.to_netcdf(path)``
        writes it."""
        import arviz as az

        kept = self.chain[self.burn_in :].transpose(1, 0, 2)  # (walkers, draws, params)
        posterior = {}
        for key, values in _to_sigma_units(self.names, kept.reshape(-1, kept.shape[-1])).items():
            posterior[key] = values.reshape(kept.shape[0], kept.shape[1], -1)
        for i, name in enumerate(self.names):
            posterior[name] = kept[:, :, i]
        lp = self.log_prob[self.burn_in :].T
        return az.from_dict(posterior=posterior, sample_stats={"lp": lp})

    def diagnostics(self) -> dict:
        """Per parameter: ArviZ's bulk and tail effective sample sizes and rank-normalised R-hat
        (walkers as chains, after burn-in) beside emcee's integrated autocorrelation time."""
        import arviz as az

        table = az.summary(self.to_inference_data(), var_names=list(self.names), kind="diagnostics")
        out = {}
        for i, name in enumerate(self.names):
            row = table.loc[name]
            out[name] = {
                "ess_bulk": float(row["ess_bulk"]),
                "ess_tail": float(row["ess_tail"]),
                "r_hat": float(row["r_hat"]),
                "autocorr_time": float(self.autocorr_time[i]),
            }
        return out

    def corner_plot(self, path, truth=None) -> Path:
        """A corner plot of the posterior in sigma units (PNG); ``truth``: a Material to mark (or,
        for a layered fit, {region: Material})."""
        import corner
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        columns, labels, truths = [], [], []
        for key, values in self.samples.items():
            coefficient = key.rsplit(".", 1)[-1]
            if coefficient not in ("sigma_a", "sigma_s"):
                continue
            region = key.rsplit(".", 1)[0] if "." in key else None
            medium = truth.get(region) if isinstance(truth, dict) else truth
            for c, channel in enumerate("RGB"):
                columns.append(values[:, c])
                labels.append(f"{key}[{channel}]")
                truths.append(None if medium is None else float(np.asarray(getattr(medium, coefficient))[c]))
        data = np.stack(columns, axis=1)
        fig = corner.corner(
            data,
            labels=labels,
            truths=truths if truth is not None else None,
            quantiles=[0.16, 0.5, 0.84],
            label_kwargs={"fontsize": 15},
            max_n_ticks=3,
        )
        for ax in fig.get_axes():
            ax.tick_params(labelsize=11)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=90, format="png")
        plt.close(fig)
        return Path(path)


@eqx.filter_jit
def _log_likelihood_batch(thetas, problem: Problem, scale, shift=None):
    def one(theta):
        r = problem.residuals(theta)
        if shift is not None:
            r = r - shift
        return -0.5 * jnp.sum(r * r) / scale

    return jax.vmap(one)(thetas)


def _recentring_shift(problem: Problem, centre):
    """(n_residuals,) the fixed shift of the (whitened) residuals that makes the fit's estimate
    the likelihood's mode on pooled tables: the residuals' projection on the Jacobian's span there,
    J (J^T J)^-1 J^T r(centre).

    The estimate minimises chi^2 less the tables' noise (Problem.noise_correction), not chi^2;
    the correction costs N more table evaluations per walker, so the chain samples chi^2 of
    residuals shifted to be stationary at the estimate: still a sum of squares (bounded), with
    chi^2's own curvature.  A correction term added to chi^2 instead (its slope, or its
    second-order expansion) is unbounded: on the 64 px marble cube the walkers followed it to
    the prior's edge (sigma_a[R] 1e-6 mm^-1 for an estimate of 1.7e-3)."""
    r, jac = value_and_jacobian(jnp.asarray(centre, jnp.result_type(float)), problem)
    r, jac = np.asarray(r, np.float64), np.asarray(jac, np.float64)
    return jac @ np.linalg.lstsq(jac, r, rcond=None)[0]


def _log_uniform_prior(names, bounds):
    low, high = np.log(bounds[0]), np.log(bounds[1])
    is_log = np.array([n.split(".")[-1].startswith("log_sigma") for n in names])

    def prior(thetas):
        inside = np.all(~is_log | ((thetas >= low) & (thetas <= high)), axis=1)
        return np.where(inside, 0.0, -np.inf)

    return prior


class LogPosterior:
    """``log p(theta | images)`` up to a constant: (n, p) parameters -> (n,) float64.

    The likelihood is the targets' Gaussian noise model (``-chi^2 / 2`` of the weighted
    residuals, divided by the fit's residual variance when the targets carry no noise model;
    on pooled path tables chi^2 of residuals shifted so that ``centre``, the fit's
    noise-corrected estimate, is the mode: see ``_recentring_shift``);
    the prior is a callable of the same signature.  Made by :func:`log_posterior`.

    Attributes:
        problem: the fit problem; names: its parameter names; likelihood: ``"compressed"`` or
        ``"direct"``.
    """

    def __init__(self, problem: Problem, scale: float, prior, compress: bool | None, centre=None):
        if compress and not compressible(problem):
            raise ValueError(
                "compress=True needs a profile model in binned mode with g fixed and single scattering tabulated"
            )
        self.problem = problem
        self.names = problem.names
        self.prior = prior
        self._scale = float(scale)
        self._chi2 = CompressedChiSquare(problem) if compress is not False and compressible(problem) else None
        self.likelihood = "direct" if self._chi2 is None else "compressed"
        self._shift = None
        if problem.draws is not None:
            if centre is None:
                raise ValueError("a problem with pooled tables' draws needs the fit's optimum as centre")
            self._shift = jnp.asarray(_recentring_shift(problem, centre), jnp.result_type(float))

    def log_likelihood(self, thetas) -> np.ndarray:
        thetas = np.asarray(thetas, jnp.result_type(float))  # numpy in: no extra dispatch
        if self._chi2 is not None:
            return -0.5 * self._chi2(thetas) / self._scale
        scale = jnp.asarray(self._scale, thetas.dtype)
        return np.asarray(_log_likelihood_batch(thetas, self.problem, scale, self._shift), np.float64)

    def __call__(self, thetas) -> np.ndarray:
        thetas = np.atleast_2d(thetas)
        lp = self.prior(thetas)
        out = np.full(len(thetas), -np.inf)
        ok = np.isfinite(lp)
        if np.any(ok):
            out = np.where(ok, lp + self.log_likelihood(thetas), -np.inf)
        return np.where(np.isfinite(out), out, -np.inf)


def _sampled_problem(result: FitResult) -> Problem:
    """The likelihood a chain samples: the fit's, but with a table error (its correlated error,
    an offset of the estimate) taken out of the likelihood: :func:`mcmc` adds it to the samples."""
    problem = result.problem
    if result.table_error is not None:
        problem = without_low_rank(problem)
    return problem


def log_posterior(
    result: FitResult, prior=None, prior_bounds=DEFAULT_PRIOR_BOUNDS, compress: bool | None = None
) -> LogPosterior:
    """The log-posterior of the problem ``result`` (:func:`fitting.fit`) solved.

    Args:
        prior: a callable ``(n, n_params) array -> (n,) log prior`` in the fit's parameters;
            default log-uniform over ``prior_bounds`` (mm^-1) for every sigma.
        compress: evaluate the likelihood through the QR-compressed linear form of the binned
            render (exact algebra in float64; needs a profile model, binned, g fixed).  None:
            whenever possible; False: render every pixel per evaluation.
    """
    if not isinstance(result, FitResult):
        raise TypeError(f"result must be a fitting.FitResult, got {type(result).__name__}")
    check_prior_bounds(prior_bounds)
    problem = _sampled_problem(result)
    scale = 1.0 if problem.noise_known else result.residual_scale
    return LogPosterior(
        problem,
        scale,
        prior or _log_uniform_prior(problem.names, prior_bounds),
        compress,
        centre=result.params,
    )


def _to_sigma_units(names, flat):
    """Samples in sigma units from parameter samples: ``log_sigma_*[c]`` -> exp, ``atanh_g`` ->
    tanh, ``log_scale`` -> exp; keyed ``sigma_a`` (one medium) or ``core.sigma_a`` (regions)."""
    samples = {}
    prefixes = dict.fromkeys(n.rsplit(".", 1)[0] + "." if "." in n else "" for n in names)
    for prefix in prefixes:
        for key in ("sigma_a", "sigma_s"):
            columns = [i for i, n in enumerate(names) if n.startswith(f"{prefix}log_{key}[")]
            if columns:
                samples[f"{prefix}{key}"] = np.exp(flat[:, columns])
        if f"{prefix}atanh_g" in names:
            samples[f"{prefix}g"] = np.tanh(flat[:, [names.index(f"{prefix}atanh_g")]])
    columns = [i for i, n in enumerate(names) if n.startswith("log_scale")]
    if columns:
        samples["scale"] = np.exp(flat[:, columns])
    return samples


def sample(
    log_prob,
    start,
    n_steps: int,
    names=None,
    seed: int = 0,
    progress: bool = True,
    likelihood: str = "custom",
    max_steps: int | None = None,
    moves=None,
) -> MCMCResult:
    """Run emcee's ensemble sampler (``vectorize=True``) from ``start`` (n_walkers, p).

    ``log_prob``: (n, p) -> (n,) (e.g. a :class:`LogPosterior`).  ``names``: parameter names
    (``log_sigma_a[R]`` ... as in :class:`FitResult`), which decide the sigma-unit samples.
    The chain runs ``n_steps``, then on until it is 50 integrated autocorrelation times long
    (emcee's own rule of thumb; with 10% to spare for the estimate's noise), at most
    ``max_steps`` (default 10 x ``n_steps``; ``n_steps`` for a fixed length).  A chain that
    reaches the cap still short warns (:class:`ChainTooShortWarning`), saying how long it
    would need.  Burn-in is twice, thinning half the autocorrelation time.

    ``moves``: emcee's moves (default :func:`default_moves`: differential evolution with 20%
    snooker updates, emcee's own recommended mix; measured on the demo's 6-coefficient posterior:
    autocorrelation time 18-24 steps against 57-66 with emcee's stretch move, the same 16/84%
    quantiles, the chain long enough in 2.0-2.4x less time at 16-32 walkers; ``emcee.moves.StretchMove()`` for emcee's
    default).
    """
    start = np.asarray(start, np.float64)
    if start.ndim != 2:
        raise ValueError(f"start must have shape (n_walkers, n_params), got {start.shape}")
    n_walkers, ndim = start.shape
    names = list(names) if names is not None else [f"theta[{i}]" for i in range(ndim)]
    if n_walkers < 2 * ndim:
        raise ValueError(f"n_walkers must be >= 2 x the {ndim} parameters, got {n_walkers}")
    if int(n_steps) != n_steps or n_steps < 10:
        raise ValueError(f"n_steps must be an integer >= 10, got {n_steps}")
    n_steps = int(n_steps)
    max_steps = 10 * n_steps if max_steps is None else int(max_steps)
    if max_steps < n_steps:
        raise ValueError(f"max_steps must be >= n_steps ({n_steps}), got {max_steps}")
    rng = np.random.default_rng(seed)
    log_prob(start[:2])  # compile outside the timed run
    moves = default_moves() if moves is None else moves
    sampler = emcee.EnsembleSampler(n_walkers, ndim, log_prob, vectorize=True, moves=moves)
    # emcee draws its moves from a RandomState carried by the initial State: this seeds them
    moves_state = np.random.RandomState(int(rng.integers(2**31))).get_state()
    t0 = time.perf_counter()
    state = sampler.run_mcmc(emcee.State(start, random_state=moves_state), n_steps, progress=progress)
    while True:
        tau = np.asarray(sampler.get_autocorr_time(tol=0, quiet=True), np.float64)
        tau_max = float(np.nanmax(tau)) if np.all(np.isfinite(tau)) else float(n_steps)
        done = sampler.iteration
        wanted = int(np.ceil(55 * tau_max))  # 50 times, and 10% for the estimate's own noise
        if done >= wanted or done >= max_steps:
            break
        state = sampler.run_mcmc(state, min(wanted, max_steps) - done, progress=progress)
    seconds = time.perf_counter() - t0
    n_steps = sampler.iteration
    notes = []
    if n_steps < 50 * tau_max:
        notes.append(
            f"chain of {n_steps} steps (its cap, max_steps) is shorter than 50 autocorrelation times "
            f"({tau_max:.0f} steps): the estimates are unreliable; run it with max_steps >= {wanted}"
        )
    burn = min(int(np.ceil(2 * tau_max)), n_steps // 2)
    thin = max(1, int(0.5 * np.nanmin(tau))) if np.all(np.isfinite(tau)) else 1
    flat = sampler.get_chain(discard=burn, thin=thin, flat=True)
    acceptance = float(np.mean(sampler.acceptance_fraction))
    if not 0.15 < acceptance < 0.7:
        notes.append(f"mean acceptance fraction {acceptance:.2f} is outside the healthy 0.15-0.7 range")
    samples = _to_sigma_units(names, flat)
    summary = _summarise(samples)
    for message in notes:
        warnings.warn(message, ChainTooShortWarning, stacklevel=2)
    return MCMCResult(
        chain=sampler.get_chain(),
        log_prob=sampler.get_log_prob(),
        names=names,
        samples=samples,
        summary=summary,
        acceptance_fraction=acceptance,
        autocorr_time=tau,
        burn_in=burn,
        thin=thin,
        seconds=seconds,
        warnings=notes,
        likelihood=likelihood,
    )


def default_moves():
    """Differential evolution (80%) and its snooker variant (20%), as emcee's documentation
    recommends for correlated, near-Gaussian posteriors (:func:`sample`)."""
    return [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]


def start_ball(center, covariance, n_walkers: int, init_scale: float, rng) -> np.ndarray:
    """(n_walkers, n_params) walker starts: a Gaussian ball of ``init_scale`` times the Laplace
    standard deviation (its variance clipped to [1e-12, 1]; 1e-2 where the covariance is not
    finite) around ``center``."""
    center = np.asarray(center, np.float64)
    cov = np.asarray(covariance, np.float64)
    ndim = center.shape[0]
    std = np.sqrt(np.clip(np.diag(cov), 1e-12, 1.0)) if np.all(np.isfinite(cov)) else np.full(ndim, 1e-2)
    return center + init_scale * std * rng.standard_normal((n_walkers, ndim))


def check_prior_bounds(prior_bounds) -> tuple[float, float]:
    """(low, high) of a log-uniform prior in mm^-1; a clear error unless 0 < low < high."""
    low, high = prior_bounds
    if not (np.isfinite(low) and np.isfinite(high) and 0 < low < high):
        raise ValueError(f"prior_bounds must satisfy 0 < low < high (mm^-1), got {prior_bounds}")
    return low, high


def mcmc(
    result: FitResult,
    *,
    n_walkers: int = 32,
    n_steps: int = 1000,
    max_steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
    init_scale: float = 0.1,
    prior=None,
    prior_bounds=DEFAULT_PRIOR_BOUNDS,
    compress: bool | None = None,
    moves=None,
) -> MCMCResult:
    """Sample the posterior of the coefficients fitted in ``result`` (whichever rung won) with
    emcee: :func:`log_posterior` then :func:`sample`.

    Walkers start in a Gaussian ball of ``init_scale`` times the Laplace standard deviation
    around the estimate; ``seed`` seeds that ball and emcee's moves.  The chain runs ``n_steps``
    and on until it is 50 autocorrelation times long, at most ``max_steps`` (default 10 x
    ``n_steps``; :func:`sample`, as are ``moves``).  Where the fit carries the
    tables' correlated error (an offset C of the estimate over tables), the chain samples the
    noise's likelihood with each table's per-pixel variance and every sample is then widened by a
    draw of N(0, C) (``chain`` is the raw chain): in the likelihood, as the low-rank covariance of
    the residuals, it flattens chi^2 along the directions it widens so far that chi^2's curvature
    beyond the Laplace approximation decides where walkers go (measured: a 16 px core fit,
    sigma_s 1.41 +- 0.18 mm^-1 by least squares, the chain's median 2.0).  ``prior``,
    ``prior_bounds``, ``compress``: as for :func:`log_posterior`.
    """
    posterior = log_posterior(result, prior, prior_bounds, compress)
    rng = np.random.default_rng(seed)
    start = start_ball(result.params, result.covariance, n_walkers, init_scale, rng)
    chain = sample(
        posterior,
        start,
        n_steps,
        names=posterior.names,
        seed=int(rng.integers(2**31)),
        progress=progress,
        likelihood=posterior.likelihood,
        max_steps=max_steps,
        moves=moves,
    )
    chain = dataclasses.replace(chain, adequacy=result.adequacy)
    extra = None if result.table_error is None else result.table_error.get("covariance")
    if extra is None:
        return chain
    flat = chain.chain[chain.burn_in :: chain.thin].reshape(-1, chain.chain.shape[-1])
    flat = flat + rng.standard_normal(flat.shape) @ psd_root(np.asarray(extra, np.float64)).T
    samples = _to_sigma_units(chain.names, flat)
    return dataclasses.replace(chain, samples=samples, summary=_summarise(samples))


def _summarise(samples) -> dict:
    return {
        key: {
            "mean": values.mean(0).tolist(),
            "std": values.std(0, ddof=1).tolist(),
            "q16": np.quantile(values, 0.16, axis=0).tolist(),
            "q50": np.quantile(values, 0.50, axis=0).tolist(),
            "q84": np.quantile(values, 0.84, axis=0).tolist(),
        }
        for key, values in samples.items()
    }
