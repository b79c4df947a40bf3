"""Posterior sampling of the material coefficients with emcee, in the fit's parameterisation."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import emcee
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj

from ._compressed import CompressedChiSquare, compressible
from ._least_squares import FitResult, fit
from ._problem import DEFAULT_SINGLE_INTERVALS, Problem, build_problem

DEFAULT_PRIOR_BOUNDS = (1e-6, 1e3)  # mm^-1, log-uniform for sigma_a and sigma_s


class ChainTooShortWarning(UserWarning):
    """The chain is shorter than 50 integrated autocorrelation times."""


@dataclasses.dataclass(frozen=True)
class MCMCResult:
    """Posterior samples and diagnostics of :func:`mcmc`.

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
        likelihood: ``"compressed"`` (QR-reduced linear form) or ``"direct"`` (every pixel rendered).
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

    def save(self, path) -> Path:
        """Write the chain and diagnostics to ``path`` (.npz), atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
        os.close(fd)
        np.savez(
            tmp,
            chain=self.chain,
            log_prob=self.log_prob,
            names=np.array(self.names),
            autocorr_time=self.autocorr_time,
            burn_in=self.burn_in,
            thin=self.thin,
            summary=json.dumps(self.summary),
        )
        os.replace(tmp, path)
        return path

    def corner_plot(self, path, truth=None) -> Path:
        """A corner plot of the posterior in sigma units (PNG); ``truth``: a Material to mark."""
        import corner
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        columns, labels, truths = [], [], []
        for key in ("sigma_a", "sigma_s"):
            if key in self.samples:
                for c, channel in enumerate("RGB"):
                    columns.append(self.samples[key][:, c])
                    labels.append(f"{key}[{channel}]")
                    truths.append(None if truth is None else float(np.asarray(getattr(truth, key))[c]))
        data = np.stack(columns, axis=1)
        fig = corner.corner(
            data, labels=labels, truths=truths if truth is not None else None, quantiles=[0.16, 0.5, 0.84]
        )
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
        os.close(fd)
        fig.savefig(tmp, dpi=80)
        plt.close(fig)
        os.replace(tmp, path)
        return path


@eqx.filter_jit
def _log_likelihood_batch(thetas, problem: Problem, scale):
    def one(theta):
        r = problem.residuals(theta)
        return -0.5 * jnp.sum(r * r) / scale

    return jax.vmap(one)(thetas)


def _log_uniform_prior(names, bounds):
    low, high = np.log(bounds[0]), np.log(bounds[1])
    is_log = np.array([n.startswith("log_") for n in names])

    def prior(thetas):
        inside = np.all(~is_log | ((thetas >= low) & (thetas <= high)), axis=1)
        return np.where(inside, 0.0, -np.inf)

    return prior


def mcmc(
    targets,
    prepared,
    fit_result: FitResult | None = None,
    n_walkers: int = 32,
    n_steps: int = 5000,
    prior=None,
    prior_bounds=DEFAULT_PRIOR_BOUNDS,
    seed: int = 0,
    progress: bool = True,
    free=("sigma_a", "sigma_s"),
    mode: str = "binned",
    terms=None,
    model: str = bj.profiles.DEFAULT_MODEL,
    init_scale: float = 0.1,
    single_intervals: int | None = DEFAULT_SINGLE_INTERVALS,
    compress: bool | None = None,
) -> MCMCResult:
    """Sample the posterior of the coefficients with emcee's ensemble sampler.

    The likelihood is the targets' Gaussian noise model (``-chi^2 / 2`` of the weighted
    residuals); when the targets carry no noise model, the residual variance of the least-squares
    fit stands in for it.  All walkers' log-probabilities are evaluated in one jitted, vmapped JAX
    call per step (``vectorize=True``).

    Args:
        targets, prepared: as for :func:`fitting.fit`.
        fit_result: a least-squares fit to start from (computed when None).
        n_walkers, n_steps: ensemble size and chain length.
        prior: a callable ``(n_walkers, n_params) array -> (n_walkers,) log prior`` in the fit's
            parameters; default log-uniform over ``prior_bounds`` (mm^-1) for sigma_a, sigma_s.
        seed: seeds the walkers' start and emcee's moves.
        init_scale: walkers start in a Gaussian ball of this fraction of the Laplace std.
        single_intervals: as for :func:`fitting.fit`.
        compress: evaluate the likelihood through the QR-compressed linear form of the binned
            render (exact algebra in float64; K x K numbers per channel instead of every pixel;
            needs ``mode="binned"`` and g fixed).  None: whenever possible; False: render every
            pixel per walker.
    Returns:
        an :class:`MCMCResult`.
    """
    if compress and (mode != "binned" or "g" in free or single_intervals is None):
        raise ValueError("compress=True needs mode='binned', g fixed (not in free) and single_intervals set")
    if fit_result is None:
        fit_result = fit(
            targets,
            prepared,
            free=free,
            mode=mode,
            terms=terms,
            model=model,
            single_intervals=single_intervals,
        )
    problem = build_problem(
        targets, prepared, free, fit_result.material, mode, terms, model, single_intervals
    )
    ndim = len(problem.names)
    if n_walkers < 2 * ndim:
        raise ValueError(f"n_walkers must be >= 2 x the {ndim} parameters, got {n_walkers}")
    if n_steps < 10:
        raise ValueError(f"n_steps must be >= 10, got {n_steps}")
    prior = prior or _log_uniform_prior(problem.names, prior_bounds)
    scale = jnp.asarray(fit_result.residual_scale if not problem.noise_known else 1.0, jnp.result_type(float))
    dtype = jnp.result_type(float)

    chi2 = CompressedChiSquare(problem) if compress is not False and compressible(problem) else None
    scale64 = float(fit_result.residual_scale) if not problem.noise_known else 1.0

    def log_likelihood(thetas):
        thetas = np.asarray(thetas, dtype)  # numpy in: no extra dispatch
        if chi2 is not None:
            return -0.5 * chi2(thetas) / scale64
        return np.asarray(_log_likelihood_batch(thetas, problem, scale), np.float64)

    def log_prob(thetas):
        lp = prior(thetas)
        out = np.full(len(thetas), -np.inf)
        ok = np.isfinite(lp)
        if np.any(ok):
            out = np.where(ok, lp + log_likelihood(thetas), -np.inf)
        return np.where(np.isfinite(out), out, -np.inf)

    rng = np.random.default_rng(seed)
    center = np.asarray(fit_result.params, np.float64)
    cov = np.asarray(fit_result.covariance, np.float64)
    std = np.sqrt(np.clip(np.diag(cov), 1e-12, 1.0)) if np.all(np.isfinite(cov)) else np.full(ndim, 1e-2)
    start = center + init_scale * std * rng.standard_normal((n_walkers, ndim))
    log_prob(start[:2])  # compile outside the timed run
    sampler = emcee.EnsembleSampler(n_walkers, ndim, log_prob, vectorize=True)
    # emcee draws its moves from a RandomState carried by the initial State: this seeds them
    moves_state = np.random.RandomState(int(rng.integers(2**31))).get_state()
    t0 = time.perf_counter()
    sampler.run_mcmc(emcee.State(start, random_state=moves_state), n_steps, progress=progress)
    seconds = time.perf_counter() - t0
    chain = sampler.get_chain()
    tau = np.asarray(sampler.get_autocorr_time(tol=0, quiet=True), np.float64)
    notes = []
    tau_max = float(np.nanmax(tau)) if np.all(np.isfinite(tau)) else float(n_steps)
    if n_steps < 50 * tau_max:
        notes.append(
            f"chain of {n_steps} steps is shorter than 50 autocorrelation times ({tau_max:.0f} steps): "
            "the estimates are unreliable; run longer"
        )
    burn = min(int(np.ceil(2 * tau_max)), n_steps // 2)
    thin = max(1, int(0.5 * np.nanmin(tau))) if np.all(np.isfinite(tau)) else 1
    flat = sampler.get_chain(discard=burn, thin=thin, flat=True)
    acceptance = float(np.mean(sampler.acceptance_fraction))
    if not 0.15 < acceptance < 0.7:
        notes.append(f"mean acceptance fraction {acceptance:.2f} is outside the healthy 0.15-0.7 range")
    samples, summary = {}, {}
    i = 0
    for key in ("sigma_a", "sigma_s"):
        if key in problem.free:
            samples[key] = np.exp(flat[:, i : i + 3])
            i += 3
    if "g" in problem.free:
        samples["g"] = np.tanh(flat[:, i : i + 1])
    for key, values in samples.items():
        summary[key] = {
            "mean": values.mean(0).tolist(),
            "std": values.std(0, ddof=1).tolist(),
            "q16": np.quantile(values, 0.16, axis=0).tolist(),
            "q50": np.quantile(values, 0.50, axis=0).tolist(),
            "q84": np.quantile(values, 0.84, axis=0).tolist(),
        }
    for message in notes:
        warnings.warn(message, ChainTooShortWarning, stacklevel=2)
    return MCMCResult(
        chain=chain,
        log_prob=sampler.get_log_prob(),
        names=problem.names,
        samples=samples,
        summary=summary,
        acceptance_fraction=acceptance,
        autocorr_time=tau,
        burn_in=burn,
        thin=thin,
        seconds=seconds,
        warnings=notes,
        likelihood="direct" if chi2 is None else "compressed",
    )
