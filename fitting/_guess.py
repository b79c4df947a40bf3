"""A robust first guess from the images' mean brightness, and the rungs' own error on a scene."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj

from ._problem import as_target
from ._renderable import pixel_rows

__all__ = ["brightness_guess", "model_error"]

# the closed-form total reflectance the brightness guess inverts, whatever model is fitted (it is
# within ~15% of every model here; a quadrature model's own total costs ~1.5 s per 257 albedos)
_GUESS_PROXY = bj.models.BetterDipole()


@functools.partial(jax.jit, static_argnames=("g", "eta"))
def _reflectance_sweep(albedos, sigma_t_reduced, g, eta):
    """Red-channel total reflectance of the proxy at each albedo, for a fixed sigma_t' (mm^-1)."""

    def one(a):
        sigma_a = jnp.broadcast_to(sigma_t_reduced * (1 - a), (3,))
        sigma_s = jnp.broadcast_to(sigma_t_reduced * a / (1 - g), (3,))
        material = bj.Material.unchecked(sigma_a, sigma_s, np.full(3, g), np.asarray(eta))
        return bj.profiles.reflectance(material, _GUESS_PROXY)[0]

    return jax.vmap(one)(albedos)


@functools.partial(jax.jit, static_argnames=("g", "eta"))
def _proxy_reflectance(sigma_a, sigma_s, g, eta):
    material = bj.Material.unchecked(sigma_a, sigma_s, np.full(3, g), np.asarray(eta))
    return bj.profiles.reflectance(material, _GUESS_PROXY)


def brightness_guess(targets, renderables, g: float, eta: float, sigma_t_reduced: float = 1.0) -> bj.Material:
    """A first guess from the images' mean brightness (per channel).

    A reference render fixes the geometry's brightness factor; the observed ratio to it gives a
    total reflectance, inverted through the better dipole's closed-form total reflectance
    (tabulated over 257 albedos in one vectorised call) for the albedo at a reduced extinction of
    ``sigma_t_reduced`` mm^-1 (the images' mean alone does not constrain the mean free path)."""
    reference = bj.Material(0.01, 1.0, g, eta)
    ratio_num, ratio_den = np.zeros(3), np.zeros(3)
    for target, renderable in zip(targets, renderables, strict=True):
        image, mask, _ = as_target(target)
        rows = pixel_rows(renderable)
        use = np.ones(len(rows), bool) if mask is None else mask.reshape(-1)[rows]
        rendered = np.asarray(renderable.render_pixels((reference,)))[: len(rows)][use]
        ratio_num += image.reshape(-1, 3)[rows[use]].sum(0)
        ratio_den += rendered.sum(0)
    dtype = jnp.result_type(float)
    total_ref = np.asarray(
        _proxy_reflectance(jnp.full(3, 0.01, dtype), jnp.ones(3, dtype), float(g), float(eta)), np.float64
    )
    wanted = np.clip(total_ref * ratio_num / np.maximum(ratio_den, 1e-30), 1e-3, 0.98)
    # reflectance is monotone in the albedo: tabulate it once and interpolate the inverse
    grid = 1.0 - np.geomspace(1.0, 1e-4, 257)[::-1]  # dense near albedo 1
    grid = np.concatenate([[1e-3], grid[grid > 1e-3]])
    table = _reflectance_sweep(jnp.asarray(grid, dtype), float(sigma_t_reduced), float(g), float(eta))
    table = np.maximum.accumulate(np.asarray(table, np.float64))
    albedo = np.interp(wanted, table, grid)
    sigma_a = np.maximum(sigma_t_reduced * (1 - albedo), 1e-6)
    sigma_s = sigma_t_reduced * albedo / (1.0 - g)
    return bj.Material(sigma_a, sigma_s, g, eta)


def model_error(
    scene, material, renderable, target, n_pixels: int = 192, spp: int = 32, seed: int = 7
) -> dict:
    """The rung's own error on ``scene`` at ``material``, in units of the target's noise, from a
    cheap exact walk (:func:`bssrdf_jax.transport.walk_direct`) of a random subset of the fitted
    pixels: with d = rung - exact and the walk's variance v, the estimated RMS of d / noise std
    is sqrt(max(mean((d^2 - v) / std^2), 0)) (the walk's own noise removed); also the mean
    relative error per channel.  None where the target has no noise model."""
    image, mask, std = as_target(target)
    if std is None or not np.any(std > 0):
        return None
    rows = pixel_rows(renderable)
    use = np.ones(len(rows), bool) if mask is None else mask.reshape(-1)[rows]
    pixel_std = std.reshape(-1, 3)[rows]
    use &= np.all(pixel_std > 0, axis=1)
    candidates = np.flatnonzero(use)
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(candidates, size=min(n_pixels, len(candidates)), replace=False))
    exact, variance = bj.transport.walk_direct(scene, material, spp=spp, seed=seed, pixels=rows[chosen])
    fast = np.asarray(renderable.render_pixels((material,)), np.float64)[: len(rows)][chosen]
    sigma2 = pixel_std[chosen] ** 2
    excess = ((fast - exact) ** 2 - variance) / sigma2
    mean_exact = np.maximum(exact.mean(axis=0), 1e-300)
    return {
        "rms_noise_sigma": float(np.sqrt(max(float(np.mean(excess)), 0.0))),
        "mean_relative": (fast.mean(axis=0) / mean_exact - 1).tolist(),
        "pixels": int(len(chosen)),
        "spp": int(spp),
    }
