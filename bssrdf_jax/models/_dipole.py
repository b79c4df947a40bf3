"""The classical dipole of Jensen et al. 2001 (seed eq. 10) and its exact integrals: ``"jensen2001"``."""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from ..physics import optics
from ..physics._material import Material
from ..physics._numerics import disk_term, falloff, sqrt0
from ._base import ProfileModel

__all__ = ["Jensen2001", "dipole", "disk_reflectance", "total_reflectance"]


def _sources(material: Material, fresnel: str):
    """Depths z_r, z_v (mm) and s = sigma_tr^2 (mm^-2) of the classical dipole."""
    z_r = 1.0 / material.sigma_t_reduced
    a = optics.boundary_factor(material.eta, fresnel)
    z_v = z_r * (1.0 + 4.0 * a / 3.0)
    return z_r, z_v, material.sigma_tr_squared


def dipole(r, material: Material, fresnel: str = "polynomial"):
    """The classical dipole diffuse reflectance profile (seed eq. 10; Jensen et al. 2001, sec. 2.4).

    ``R_d(r) = alpha'/(4 pi) [z_r (1 + sigma_tr d_r) e^{-sigma_tr d_r} / d_r^3
                              + z_v (1 + sigma_tr d_v) e^{-sigma_tr d_v} / d_v^3]``
    with ``d_{r,v} = sqrt(r^2 + z_{r,v}^2)``, ``z_r = 1/sigma_t'``, ``z_v = z_r (1 + 4A/3)``.

    Args:
        r: distance between entry and exit points, mm, any shape (...), >= 0.
        material: the medium.
        fresnel: how F_dr in A(eta) is computed (``"polynomial"`` as in the paper, or ``"exact"``).
    Returns:
        R_d in mm^-2, shape (..., 3).  Finite for every r >= 0, including underflow at large r.
    """
    r = jnp.asarray(r)[..., None]
    z_r, z_v, s = _sources(material, fresnel)
    d_r = jnp.sqrt(r * r + z_r * z_r)
    d_v = jnp.sqrt(r * r + z_v * z_v)
    # z / d^3 as (z / d) / d^2: no d^6 in the derivative (float32 overflow for mean free paths ~1e7 mm)
    real = (z_r / d_r) * falloff(s, d_r) / (d_r * d_r)
    virtual = (z_v / d_v) * falloff(s, d_v) / (d_v * d_v)
    return material.albedo_reduced / (4.0 * jnp.pi) * (real + virtual)


def total_reflectance(material: Material, fresnel: str = "polynomial"):
    """Closed-form total diffuse reflectance ``int_0^inf R_d(r) 2 pi r dr`` (exact integral of eq. 10).

    ``R_d = (alpha'/2) (1 + e^{-(4/3) A sqrt(3(1 - alpha'))}) e^{-sqrt(3(1 - alpha'))}``.

    Returns:
        shape (3,), in [0, 1].  Its sigma_a-derivative is -inf at sigma_a = 0 exactly.
    """
    a = optics.boundary_factor(material.eta, fresnel)
    # sqrt(3 (1 - alpha')) = sqrt(3 sigma_a / sigma_t'): split the roots so that only the
    # sigma_a path carries the (true) infinite derivative at sigma_a = 0.
    x = sqrt0(3.0 * material.sigma_a) / jnp.sqrt(material.sigma_t_reduced)
    return 0.5 * material.albedo_reduced * (1.0 + jnp.exp(-4.0 / 3.0 * a * x)) * jnp.exp(-x)


def disk_reflectance(radius, material: Material, fresnel: str = "polynomial"):
    """Closed-form partial integral ``int_0^R R_d(r) 2 pi r dr`` over a disk of radius R (mm).

    Integrating seed eq. 10 exactly, with ``d(R) = sqrt(R^2 + z^2)``:
    ``(alpha'/2) sum_{z in {z_r, z_v}} [e^{-sigma_tr z} - (z / d(R)) e^{-sigma_tr d(R)}]``.

    Args:
        radius: disk radius R in mm, any shape (...), finite and >= 0.
    Returns:
        shape (..., 3); tends to :func:`total_reflectance` as R -> inf.  Derivatives are finite
        everywhere, sigma_a = 0 included.
    """
    radius = jnp.asarray(radius)[..., None]
    z_r, z_v, s = _sources(material, fresnel)
    return 0.5 * material.albedo_reduced * (disk_term(s, z_r, radius) + disk_term(s, z_v, radius))


class Jensen2001(ProfileModel):
    """The seed's model: the classical dipole (all orders, approximately) with exact single
    scattering added on top by the renderer, so single scattering is counted twice.

    The dipole's A(eta) uses Jensen et al.'s polynomial F_dr; its radiance is the seed's
    ``F_t(cos_o) R_d / pi`` (exit scale 1)."""

    name: ClassVar[str] = "jensen2001"
    separates_single: ClassVar[bool] = True

    def profile(self, r, material: Material):
        return dipole(r, material)

    def disk(self, radius, material: Material, inner=0.0):
        radius = jnp.asarray(radius)
        inner = jnp.broadcast_to(jnp.asarray(inner, radius.dtype), radius.shape)
        return disk_reflectance(radius, material) - disk_reflectance(inner, material)

    def total(self, material: Material):
        return total_reflectance(material)

    def exit_scale(self, material: Material):
        return jnp.ones((), material.sigma_a.dtype)
