"""Many targets that share one prepared scene, fitted in one vmapped, jitted solve."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import bssrdf_jax as bj

from ._least_squares import RESIDUAL_SCALE_ATOL, _solver, residual_resolution
from ._problem import (
    DEFAULT_SINGLE_INTERVALS,
    build_problem,
    check_single_intervals,
    default_initial_material,
)


@dataclasses.dataclass(frozen=True)
class BatchFitResult:
    """``params`` (N, p) in the fit's parameters (``names``), ``sigma_a``/``sigma_s`` (N, 3) mm^-1,
    ``converged`` (N,), ``iterations`` (N,), ``residual_norm`` (N,), ``devices``: how many
    devices the batch was sharded over (1: not sharded)."""

    params: np.ndarray
    names: list
    sigma_a: np.ndarray
    sigma_s: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    residual_norm: np.ndarray
    devices: int


@eqx.filter_jit
def _solve_batch(theta0, data, weight, problem, solver, max_steps):
    def one(theta0, data, weight):
        p = eqx.tree_at(lambda q: (q.data, q.weight), problem, ((data,), (weight,)))
        scale = RESIDUAL_SCALE_ATOL / residual_resolution(p.data, p.weight, p.noise_known)
        sol = optx.least_squares(
            lambda t, args: p.residuals(t) * scale, solver, theta0, max_steps=max_steps, throw=False
        )
        r = p.residuals(sol.value)
        return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"], jnp.linalg.norm(r)

    return jax.vmap(one)(theta0, data, weight)


def fit_batch(
    images,
    prepared: bj.Prepared,
    noise_std=None,
    init: bj.Material | None = None,
    solver: str = "lm",
    free=("sigma_a", "sigma_s"),
    mode: str = "binned",
    terms=None,
    model=bj.models.DEFAULT_MODEL,
    max_steps: int = 200,
    rtol: float | None = None,
    atol: float | None = None,
    single_intervals: int | None = DEFAULT_SINGLE_INTERVALS,
) -> BatchFitResult:
    """Fit N images (N, H, W, 3) of one prepared scene, each to its own material, in one solve.

    The batch is vmapped through optimistix and, with several devices, sharded over
    ``jax.devices()`` along N.  ``noise_std``: None, or (N, H, W, 3) per-pixel std.  ``init``:
    one starting material for all (default: the brightness guess of the batch mean image).
    ``single_intervals``: as for :func:`fitting.fit`.
    """
    if not isinstance(prepared, bj.Prepared):
        raise TypeError(f"prepared must be one bssrdf_jax.Prepared, got {type(prepared).__name__}")
    images = np.asarray(images, np.float64)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must have shape (N, H, W, 3), got {images.shape}")
    if noise_std is not None and np.shape(noise_std) != images.shape:
        raise ValueError(f"noise_std must have the images' shape {images.shape}, got {np.shape(noise_std)}")
    build_problem(images[0], prepared, free, bj.Material(1.0, 1.0, 0.0, prepared.eta), mode, terms, model)
    check_single_intervals(single_intervals)
    if init is not None and abs(float(init.eta) - prepared.eta) > 1e-6:
        raise ValueError(f"init.eta = {float(init.eta)} differs from the prepared eta ({prepared.eta})")
    if init is None:
        init = default_initial_material([images.mean(0)], [prepared], eta=prepared.eta, model=model)
    problem = build_problem(images[0], prepared, free, init, mode, terms, model, single_intervals)
    rows = np.asarray(prepared.pixel_index)[: prepared.n_pixels][np.asarray(problem.select[0])]
    dtype = jnp.result_type(float)
    data = jnp.asarray(images.reshape(len(images), -1, 3)[:, rows], dtype)
    if not np.all(np.isfinite(np.asarray(data))):
        raise ValueError("images have NaN or inf pixels inside the object")
    if noise_std is None:
        weight = jnp.ones_like(data)
    else:
        std = np.asarray(noise_std, np.float64).reshape(len(images), -1, 3)[:, rows]
        if not np.all(np.isfinite(std) & (std > 0)):
            raise ValueError("noise_std must be finite and > 0 at every pixel inside the object")
        weight = jnp.asarray(1.0 / std, dtype)
    theta_init = problem.theta_of(init)
    if not np.all(np.isfinite(theta_init)):
        raise ValueError(
            "init must have sigma_a > 0 and sigma_s > 0 in every channel (the fit works in logs)"
        )
    theta0 = jnp.tile(jnp.asarray(theta_init, dtype), (len(images), 1))
    devices = jax.devices()
    sharded = len(devices) > 1 and len(images) % len(devices) == 0
    if sharded:
        mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
        spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        theta0, data, weight = (jax.device_put(x, spec) for x in (theta0, data, weight))
        # each device solves its share of the batch over the whole image: the scene's arrays
        # (sharded over pixels by prepare) are replicated on the batch's mesh
        replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        arrays, static = eqx.partition(problem, eqx.is_array)
        problem = eqx.combine(jax.device_put(arrays, replicated), static)
    theta, ok, steps, norm = _solve_batch(
        theta0, data, weight, problem, _solver(solver, rtol, atol), max_steps
    )
    theta = np.asarray(theta, np.float64)
    materials = [problem.material(jnp.asarray(t)) for t in theta]
    return BatchFitResult(
        params=theta,
        names=problem.names,
        sigma_a=np.stack([np.asarray(m.sigma_a) for m in materials]),
        sigma_s=np.stack([np.asarray(m.sigma_s) for m in materials]),
        converged=np.asarray(ok),
        iterations=np.asarray(steps),
        residual_norm=np.asarray(norm),
        devices=len(devices) if sharded else 1,
    )
