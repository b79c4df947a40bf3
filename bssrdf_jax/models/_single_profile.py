"""Exact single scattering of a normally incident pencil beam as a radial profile (pbrt-v3 BeamDiffusionSS)."""

from __future__ import annotations

import jax.numpy as jnp

from ..physics import optics, single
from ..physics._material import Material
from ..physics._numerics import gauss_legendre

__all__ = ["single_scattering_profile"]

# Gauss-Legendre nodes on [0, pi/2] for the angular integral (a bounded, smooth integrand)
_ANGLE_NODES = 96


def single_scattering_profile(r, material: Material):
    """Exact single scattering of a normally incident pencil beam, mm^-2 (pbrt-v3 BeamDiffusionSS).

    Light scattered once at depth t reaches the surface at radius r along the inside angle
    theta (``tan theta = r / t``) and leaves at the outside angle psi (``sin psi = eta sin
    theta``).  Substituting psi for t (``cos theta d theta = cos psi d psi / eta``),
    ``R_ss(r) = (sigma_s / (eta r)) int_0^{pi/2} p(-cos theta) T(cos psi) cos psi
    e^{-sigma_t r (1 + cos theta) / sin theta} d psi``
    with T the Fresnel transmittance and p the HG phase at the backscattering cosine.  Over the
    outside angle the limits do not depend on eta and the integrand is smooth (over the inside
    angle it has a square-root edge at the critical angle, which spoils the eta-derivative of a
    quadrature): 96-point Gauss-Legendre.

    Args:
        r: distance (mm), any shape (...), > 0 (the profile is infinite at r = 0).
    Returns:
        shape (..., 3), mm^-2.
    """
    r = jnp.asarray(r)[..., None, None]  # (..., 1, 1) against (3, n)
    eta = material.eta
    x, w = gauss_legendre(_ANGLE_NODES)
    psi = 0.5 * jnp.pi * jnp.asarray(x, material.sigma_a.dtype)  # (n,)
    w = 0.5 * jnp.pi * jnp.asarray(w, material.sigma_a.dtype)
    cos_psi, sin_psi = jnp.cos(psi), jnp.sin(psi)
    sin_t = sin_psi / eta
    # cos^2 theta = (eta^2 - 1 + cos^2 psi) / eta^2: no cancellation near grazing (and > 0 at nodes)
    cos_t = jnp.sqrt(eta * eta - 1.0 + cos_psi * cos_psi) / eta
    transmit = optics.fresnel_transmittance(cos_psi, eta)
    phase = single.hg_phase(-cos_t, material.g[:, None])  # (3, n)
    sigma_t = material.sigma_t[:, None]
    # (1 + cos)/sin grows without bound at psi -> 0, where the exponential -> 0
    attenuation = jnp.exp(-sigma_t * r * (1.0 + cos_t) / jnp.maximum(sin_t, 1e-30))
    integrand = phase * transmit * cos_psi * attenuation
    return material.sigma_s * jnp.sum(w * integrand, axis=-1) / (eta * r[..., 0])
