"""Photon beam diffusion (Habel, Christensen & Jarosz 2013; pbrt-v3 sec. 15.5): ``"pbd"``."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..physics._material import Material
from ..physics._numerics import gauss_legendre
from ._base import ProfileModel
from ._better_dipole import better_dipole_terms, point_source_exitance

__all__ = ["PhotonBeamDiffusion", "photon_beam_diffusion"]

DEFAULT_DEPTH_NODES = 32
# Gauss-Legendre points per radial bin: the renderer's bins are thin (outer/inner radius << 2)
_BIN_NODES = 2
# nodes of the log-radius table through which the exact mode evaluates the profile
_TABLE_NODES = 2048


def _beam_depths(material: Material, n_depth: int):
    """Depths (3, K) of the beam's sources: midpoints in probability of sigma_t' e^{-sigma_t' z} (pbrt)."""
    u = (np.arange(n_depth) + 0.5) / n_depth
    quantile = jnp.asarray(-np.log1p(-u), material.sigma_a.dtype)  # (K,)
    return quantile[None, :] / material.sigma_t_reduced[:, None]


def photon_beam_diffusion(r, material: Material, n_depth: int = DEFAULT_DEPTH_NODES):
    """Multiple scattering of photon beam diffusion (Habel et al. 2013; pbrt-v3 BeamDiffusionMS), mm^-2.

    The refracted beam is a line of better-dipole sources at depths z with density
    ``sigma_s' e^{-sigma_t' z}``; each source's exitance is weighted by pbrt's
    ``kappa = 1 - e^{-2 sigma_t' (d_r + z)}`` (suppresses the sources' unphysical near-field
    singularity) and ``alpha'^2``:
    ``R_ms(r) = alpha'^2 <kappa(r, z) (C_phi phi(r; z) + C_E E(r; z))>_z``,
    averaged over ``n_depth`` equal-probability depths (accuracy/speed knob).  Excludes single
    scattering, which :func:`single_scattering_profile` gives exactly.

    Args:
        r: distance (mm), any shape (...), >= 0.
        n_depth: depth quadrature nodes.
    Returns:
        shape (..., 3), mm^-2.
    """
    r = jnp.asarray(r)[..., None, None]  # (..., 1, 1) against (3, K)
    diffusion, s, extrapolation, c_phi, c_e = better_dipole_terms(material)
    z = _beam_depths(material, n_depth)
    diffusion, s, extrapolation = diffusion[:, None], s[:, None], extrapolation[:, None]
    value, d_r = point_source_exitance(r, z, diffusion, s, extrapolation, c_phi, c_e)
    kappa = -jnp.expm1(-2.0 * material.sigma_t_reduced[:, None] * (d_r + z))
    return material.albedo_reduced**2 * jnp.mean(kappa * value, axis=-1)


class LogRadiusTable(eqx.Module):
    """A profile tabulated on a log-radius grid, interpolated linearly in log r (clamped)."""

    log_nodes: jnp.ndarray  # (T,)
    values: jnp.ndarray  # (T, 3)

    def __call__(self, r):
        x = jnp.log(jnp.clip(r, jnp.exp(self.log_nodes[0]), jnp.exp(self.log_nodes[-1])))
        return jnp.stack([jnp.interp(x, self.log_nodes, self.values[:, c]) for c in range(3)], axis=-1)


class PhotonBeamDiffusion(ProfileModel):
    """Photon beam diffusion: better-dipole sources integrated along the refracted beam for
    multiple scattering, with exact single scattering kept separate (the renderer adds it).

    Args:
        n_depth: depth quadrature nodes (accuracy/speed knob; the maximum profile error against
            1,024 nodes over 0.05-20 mean free paths is measured in docs/validation.md).
    """

    n_depth: int = eqx.field(static=True, default=DEFAULT_DEPTH_NODES)
    name: ClassVar[str] = "pbd"
    separates_single: ClassVar[bool] = True

    def __check_init__(self):
        if int(self.n_depth) != self.n_depth or self.n_depth < 1:
            raise ValueError(f"PhotonBeamDiffusion.n_depth must be an integer >= 1, got {self.n_depth}")

    def profile(self, r, material: Material):
        return photon_beam_diffusion(r, material, self.n_depth)

    def bins(self, edges, material: Material):
        # its kappa factor has no closed-form integral: 2-point Gauss-Legendre per thin bin
        edges = jnp.asarray(edges)
        x, w = gauss_legendre(_BIN_NODES)
        u, w = jnp.asarray(x, edges.dtype), jnp.asarray(w, edges.dtype)
        inner, span = edges[:-1, None], (edges[1:] - edges[:-1])[:, None]
        r = inner + span * u  # (B, n)
        values = self.profile(r, material)  # (B, n, 3)
        return jnp.sum(values * (span * w * 2.0 * jnp.pi * r)[..., None], axis=1)

    def pointwise(self, material: Material, r_min, r_max):
        # n_depth dipoles per point: tabulate once per material on a fine log grid spanning the
        # distances needed (relative interpolation error ~1e-5 at 2,048 nodes)
        dtype = material.sigma_a.dtype
        log_nodes = jnp.linspace(
            jnp.log(jnp.asarray(r_min, dtype)), jnp.log(jnp.asarray(r_max, dtype)), _TABLE_NODES
        )
        return LogRadiusTable(log_nodes, self.profile(jnp.exp(log_nodes), material))
