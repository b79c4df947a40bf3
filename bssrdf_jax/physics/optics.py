"""Dielectric boundary optics: Fresnel reflectance, diffuse Fresnel reflectance, A(eta).

Conventions: ``eta`` is the relative index of refraction ``n_transmitted / n_incident`` of the
interface as seen by the light; for a material, ``eta = n_inside / n_outside >= 1``.  Cosines are
measured from the surface normal on the incident side and must lie in [0, 1].
"""

from __future__ import annotations

import jax.numpy as jnp

from ._numerics import gauss_legendre, safe_sqrt

__all__ = [
    "boundary_factor",
    "diffuse_fresnel_reflectance",
    "fresnel_moment",
    "fresnel_reflectance",
    "fresnel_transmittance",
    "refracted_cosine",
]

_FRESNEL_METHODS = ("polynomial", "exact")
# Gauss-Legendre nodes on [0, 1] for the hemispherical Fresnel integrals (smooth integrands).
_HEMISPHERE_NODES = 64


def refracted_cosine(cos_theta_i, eta):
    """Cosine of the transmitted angle by Snell's law, 0 under total internal reflection.

    Args:
        cos_theta_i: cosine of the incident angle, in [0, 1].
        eta: relative index ``n_t / n_i``.
    """
    sin2_t = (1.0 - cos_theta_i * cos_theta_i) / (eta * eta)
    return safe_sqrt(1.0 - sin2_t)


def fresnel_reflectance(cos_theta_i, eta):
    """Exact unpolarized Fresnel reflectance of a smooth dielectric interface.

    Total internal reflection (``sin(theta_t) >= 1``) gives 1.  ``eta = 1`` gives 0 at every angle,
    grazing included.  Differentiable everywhere (the TIR boundary uses a double ``where``).

    Args:
        cos_theta_i: cosine of the incident angle, in [0, 1] (array).
        eta: relative index ``n_t / n_i`` (> 0, broadcastable).
    Returns:
        Reflectance in [0, 1], the broadcast shape of the arguments.
    """
    cos_i = jnp.clip(cos_theta_i, 0.0, 1.0)
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    tir = (sin2_t >= 1.0) & (eta < 1.0)
    cos_t = safe_sqrt(1.0 - sin2_t)
    parallel_den = eta * cos_i + cos_t
    perpendicular_den = cos_i + eta * cos_t
    # Both denominators vanish only at grazing incidence with eta = 1, where R = 0 in the limit
    # used here (no interface); guard them so no 0/0 reaches the gradient.
    degenerate = (parallel_den <= 0.0) | (perpendicular_den <= 0.0)
    r_parallel = (eta * cos_i - cos_t) / jnp.where(degenerate, 1.0, parallel_den)
    r_perpendicular = (cos_i - eta * cos_t) / jnp.where(degenerate, 1.0, perpendicular_den)
    reflectance = 0.5 * (r_parallel**2 + r_perpendicular**2)
    reflectance = jnp.where(degenerate, jnp.where(eta == 1.0, 0.0, 1.0), reflectance)
    return jnp.where(tir, 1.0, reflectance)


def fresnel_transmittance(cos_theta_i, eta):
    """1 - :func:`fresnel_reflectance` (energy transmittance, no radiance scaling)."""
    return 1.0 - fresnel_reflectance(cos_theta_i, eta)


def diffuse_fresnel_reflectance(eta, method: str = "polynomial"):
    """Diffuse Fresnel reflectance F_dr of the boundary for light inside the medium.

    The hemispherical average ``F_dr = int_0^1 2 mu F_r(mu, 1/eta) d mu`` of the reflectance seen
    by diffuse light arriving from inside a medium of relative index ``eta`` (total internal
    reflection included).

    Args:
        eta: relative index ``n_inside / n_outside`` (>= 1).
        method: ``"polynomial"``: the fit used by Jensen et al. 2001 (eq. after 4, after Egan &
            Hilgeman), ``-1.440/eta^2 + 0.710/eta + 0.668 + 0.0636 eta``; ``"exact"``: the
            integral, computed as ``1 - (1/eta^2) int_0^1 2t (1 - F_r(t, eta)) dt`` (the same
            integral written over the outside angle, smooth, 64-point Gauss-Legendre).
    """
    if method not in _FRESNEL_METHODS:
        raise ValueError(f"method must be one of {_FRESNEL_METHODS}, got {method!r}")
    eta = jnp.asarray(eta)
    if method == "polynomial":
        return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
    t, w = _hemisphere_rule(eta)
    transmitted = 1.0 - fresnel_reflectance(t, eta[..., None])
    return 1.0 - jnp.sum(w * 2.0 * t * transmitted, axis=-1) / eta**2


def _hemisphere_rule(eta):
    x, w = gauss_legendre(_HEMISPHERE_NODES)
    t = jnp.asarray(x, dtype=eta.dtype if jnp.issubdtype(eta.dtype, jnp.floating) else None)
    return t, jnp.asarray(w, dtype=t.dtype)


def boundary_factor(eta, method: str = "polynomial"):
    """A(eta) = (1 + F_dr) / (1 - F_dr), the dipole's boundary-condition factor (Jensen 2001)."""
    f_dr = diffuse_fresnel_reflectance(eta, method)
    return (1.0 + f_dr) / (1.0 - f_dr)


def fresnel_moment(eta, order: int):
    """Fresnel moment of the boundary for light inside the medium (pbrt-v3 sec. 11.4.1).

    ``FM_i(eta) = int_0^1 F_r(mu, 1/eta) mu^i d mu`` over the inside cosine ``mu`` (total internal
    reflection included), so that ``F_dr = 2 FM_1`` (:func:`diffuse_fresnel_reflectance`,
    ``"exact"``).  Computed exactly, as ``1/(i+1) - int mu^i T d mu`` with the transmitted part
    written over the outside cosine (a smooth integrand, 64-point Gauss-Legendre), not with
    pbrt's polynomial fits.  Used by the better dipole and photon beam diffusion (d'Eon 2012,
    eqs. for C_1, C_2; Habel et al. 2013).

    Args:
        eta: relative index ``n_inside / n_outside`` (>= 1).
        order: 1 or 2.
    """
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    eta = jnp.asarray(eta)
    t, w = _hemisphere_rule(eta)
    e = eta[..., None]
    transmitted = 1.0 - fresnel_reflectance(t, e)
    # inside cosine mu of the ray leaving at outside cosine t; mu dmu = t dt / eta^2
    mu = jnp.sqrt(1.0 - (1.0 - t * t) / (e * e))
    integrand = transmitted * t / (e * e) * mu ** (order - 1)
    return 1.0 / (order + 1) - jnp.sum(w * integrand, axis=-1)
