"""Exact single scattering of a normally incident pencil beam as a radial profile (pbrt-v3 BeamDiffusionSS)."""

from __future__ import annotations

import jax.numpy as jnp

from ..physics import optics, single
from ..physics._material import Material
from ..physics._numerics import gauss_legendre

__all__ = ["single_scattering_profile"]

# Gauss-Legendre nodes on [0, theta_c] for the angular integral (a bounded, smooth integrand)
_ANGLE_NODES = 96


def single_scattering_profile(r, material: Material):
    """Exact single scattering of a normally incident pencil beam, mm^-2 (pbrt-v3 BeamDiffusionSS).

    Light scattered once at depth t reaches the surface at radius r along the inside angle
    theta (``tan theta = r / t``); substituting theta for t,
    ``R_ss(r) = (sigma_s / r) int_0^{theta_c} p(-cos theta) T(cos theta) cos theta
    e^{-sigma_t r (1 + cos theta) / sin theta} d theta``
    with ``theta_c`` the critical angle, T the Fresnel transmittance leaving the medium and p the
    HG phase at the backscattering cosine.  A bounded integrand (96-point Gauss-Legendre).

    Args:
        r: distance (mm), any shape (...), > 0 (the profile is infinite at r = 0).
    Returns:
        shape (..., 3), mm^-2.
    """
    r = jnp.asarray(r)[..., None, None]  # (..., 1, 1) against (3, n)
    eta = material.eta
    theta_c = jnp.arcsin(jnp.minimum(1.0, 1.0 / eta))
    x, w = gauss_legendre(_ANGLE_NODES)
    x = jnp.asarray(x, material.sigma_a.dtype)
    w = jnp.asarray(w, material.sigma_a.dtype)
    theta = theta_c * x  # (n,)
    cos_t = jnp.cos(theta)
    transmit = optics.fresnel_transmittance(cos_t, 1.0 / eta)
    phase = single.hg_phase(-cos_t, material.g[:, None])  # (3, n)
    sigma_t = material.sigma_t[:, None]
    # (1 + cos)/sin = cot(theta/2); grows without bound at theta -> 0, where the exponential -> 0
    attenuation = jnp.exp(-sigma_t * r / jnp.tan(0.5 * jnp.maximum(theta, 1e-30)))
    integrand = phase * transmit * cos_t * attenuation
    return material.sigma_s * theta_c * jnp.sum(w * integrand, axis=-1) / r[..., 0]
