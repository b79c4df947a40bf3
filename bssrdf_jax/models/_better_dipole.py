"""d'Eon's better dipole (2012): ``"better_dipole"``, every order in one closed-form profile.

The point-source exitance here is also the building block of photon beam diffusion (``_pbd``).
"""

from __future__ import annotations

from typing import ClassVar

import jax.numpy as jnp

from ..physics import optics
from ..physics._material import Material
from ..physics._numerics import disk_fluence_pair, disk_term, expm1_ratio, falloff, fluence_pair, sqrt0
from ._base import ProfileModel

__all__ = ["BetterDipole", "better_dipole"]


def better_dipole_terms(material: Material):
    """Grosjean D (mm), s = sigma_tr^2 (mm^-2), extrapolation 2 z_b (mm), C_phi, C_E (d'Eon 2012)."""
    sigma_s_reduced = material.sigma_s_reduced
    sigma_t_reduced = material.sigma_t_reduced
    diffusion = (2.0 * material.sigma_a + sigma_s_reduced) / (3.0 * sigma_t_reduced**2)
    s = material.sigma_a / diffusion
    c1 = optics.fresnel_moment(material.eta, 1)
    c2 = optics.fresnel_moment(material.eta, 2)
    extrapolation = 4.0 * diffusion * (1.0 + 3.0 * c2) / (1.0 - 2.0 * c1)  # z_v - z_r = 2 z_b
    c_phi = 0.25 * (1.0 - 2.0 * c1)
    c_e = 0.5 * (1.0 - 3.0 * c2)
    return diffusion, s, extrapolation, c_phi, c_e


def point_source_exitance(r, z_r, diffusion, s, extrapolation, c_phi, c_e):
    """Exitance at radius r of a unit isotropic point source at depth z_r (d'Eon 2012 eq. 10).

    ``C_phi phi(r) + C_E E(r)``: fluence ``phi = (e^{-s_tr d_r}/d_r - e^{-s_tr d_v}/d_v)/(4 pi D)``
    and flux ``E = (z_r (1 + s_tr d_r) e^{-s_tr d_r}/d_r^3 + z_v (1 + s_tr d_v) e^{-s_tr d_v}/d_v^3)/(4 pi)``
    with ``z_v = z_r + 2 z_b`` above the surface.  Broadcasts r against the source axis.
    Returns (exitance, d_r).
    """
    z_v = z_r + extrapolation
    d_r = jnp.sqrt(r * r + z_r * z_r)
    d_v = jnp.sqrt(r * r + z_v * z_v)
    fluence = fluence_pair(s, d_r, d_v) / (4.0 * jnp.pi * diffusion)  # finite d/ds at s = 0
    # z / d^3 as (z / d) / d^2: no d^6 in the derivative (float32 overflow at huge mean free paths)
    flux = ((z_r / d_r) * falloff(s, d_r) / (d_r * d_r) + (z_v / d_v) * falloff(s, d_v) / (d_v * d_v)) / (
        4.0 * jnp.pi
    )
    return c_phi * fluence + c_e * flux, d_r


def point_source_disk(radius, z_r, diffusion, s, extrapolation, c_phi, c_e):
    """``int_0^R`` of :func:`point_source_exitance` ``2 pi r dr`` in closed form (R finite).

    Fluence: ``(1/(2 D)) [e^{-s_tr z} delta h(s_tr delta)]_{z_v}^{z_r}`` with ``delta = d(R) - z``;
    flux: ``(1/2) (disk_term(z_r) + disk_term(z_v))`` as for the classical dipole.
    """
    z_v = z_r + extrapolation
    fluence = disk_fluence_pair(s, z_r, z_v, radius) / (2.0 * diffusion)
    flux = 0.5 * (disk_term(s, z_r, radius) + disk_term(s, z_v, radius))
    return c_phi * fluence + c_e * flux


def better_dipole(r, material: Material):
    """d'Eon's better dipole (2012): all-orders profile of a source at depth 1/sigma_t', mm^-2.

    ``R(r) = alpha' [C_phi phi(r) + C_E E(r)]`` with Grosjean's ``D = (2 sigma_a + sigma_s') /
    (3 sigma_t'^2)``, ``sigma_tr = sqrt(sigma_a / D)``, ``z_v = z_r + 4 A D``,
    ``A = (1 + 3 C_2) / (1 - 2 C_1)`` and the exact Fresnel moments C_1, C_2
    (:func:`optics.fresnel_moment`).  The exitance is what leaves the medium (boundary
    transmission included).

    Args:
        r: distance (mm), any shape (...), >= 0.
    Returns:
        shape (..., 3), mm^-2.
    """
    r = jnp.asarray(r)[..., None]
    terms = better_dipole_terms(material)
    value, _ = point_source_exitance(r, material.z_r, *terms)
    return material.albedo_reduced * value


class BetterDipole(ProfileModel):
    """d'Eon 2012: Grosjean's D, the extrapolated boundary from the exact Fresnel moments and the
    fluence + flux exitance; every order in one term (no separate single scattering).  Closed-form
    disk and total integrals."""

    name: ClassVar[str] = "better_dipole"
    separates_single: ClassVar[bool] = False

    def profile(self, r, material: Material):
        return better_dipole(r, material)

    def disk(self, radius, material: Material, inner=0.0):
        radius = jnp.asarray(radius)
        inner = jnp.broadcast_to(jnp.asarray(inner, radius.dtype), radius.shape)
        terms = better_dipole_terms(material)

        def disk(rad):
            return material.albedo_reduced * point_source_disk(rad[..., None], material.z_r, *terms)

        return disk(radius) - disk(inner)

    def total(self, material: Material):
        diffusion, _, extrapolation, c_phi, c_e = better_dipole_terms(material)
        # sqrt(sigma_a / D) with the roots split: only the sigma_a path carries the (true)
        # infinite derivative at sigma_a = 0, the others stay finite (not 0 x inf)
        root = sqrt0(material.sigma_a) / jnp.sqrt(diffusion)
        z_r = material.z_r
        z_v = z_r + extrapolation
        # (e^{-s z_r} - e^{-s z_v}) / s, finite at s = 0
        fluence = jnp.exp(-root * z_r) * extrapolation * expm1_ratio(root * extrapolation) / (2.0 * diffusion)
        flux = 0.5 * (jnp.exp(-root * z_r) + jnp.exp(-root * z_v))
        return material.albedo_reduced * (c_phi * fluence + c_e * flux)
