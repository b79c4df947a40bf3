"""Single scattering (seed eqs. 7-9; Jensen et al. 2001 sec. 2.3, after Hanrahan & Krueger 1993).

Pure functions used by the renderer, and the planar half-space single-scattering reflectance for
validation.  Distances in mm, coefficients in mm^-1.

Radiometry used throughout (exact for a plane, and what the reference path tracer computes):
light of irradiance ``E`` (on a surface facing the beam) entering at incident cosine ``cos_i``
becomes, inside, a collimated beam of flux density ``E T_i cos_i / cos_i'`` along the refracted
direction; the in-scattered radiance is integrated along the refracted view ray and leaves
through the boundary with factor ``T_o / eta^2``.  For a plane this gives the BRDF
``f = alpha T_i T_o p / (eta^2 (cos_i' + cos_o'))``, the seed's ``sigma_s F p / sigma_tc`` with
``sigma_tc = sigma_t (1 + G)``, ``G = cos_o' / cos_i'`` (seed eq. 8) and the eta^2 radiance
scaling made explicit.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import optics
from ._material import Material
from ._numerics import gauss_legendre, safe_sqrt

__all__ = [
    "hg_phase",
    "segment_from_exponentials",
    "segment_integral",
    "total_reflectance",
]


def hg_phase(cos_theta, g):
    """Henyey-Greenstein phase function, 1/sr.

    Args:
        cos_theta: cosine between the propagation directions before and after scattering.
        g: mean cosine in (-1, 1).
    """
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * jnp.pi * denom * jnp.sqrt(denom))


# Below this |x| the segment integral uses its Taylor series (4 terms: error < x^4/24 relative).
_SERIES = 0.1


def segment_from_exponentials(length, x, e0, e1, f0, f1):
    """The segment integral of :func:`segment_integral` from ``e0 = exp(-tau0)``, ``e1 = exp(-tau1)``
    and ``x = tau1 - tau0`` (so a ray's node exponentials are computed once, not per segment).

    ``L [f0 e0 h1(x) + (f1 - f0) e0 h2(x)]`` with ``e0 h1 = (e0 - e1)/x`` and
    ``e0 h2 = ((e0 - e1)/x - e1)/x``; a 4-term series in x near 0, where those cancel.
    """
    small = jnp.abs(x) < _SERIES
    xs = jnp.where(small, 1.0, x)
    a = (e0 - e1) / xs
    exact1 = a
    exact2 = (a - e1) / xs
    x2 = x * x
    series1 = e0 * (1.0 - x / 2.0 + x2 / 6.0 - x2 * x / 24.0)
    series2 = e0 * (0.5 - x / 3.0 + x2 / 8.0 - x2 * x / 30.0)
    h1 = jnp.where(small, series1, exact1)
    h2 = jnp.where(small, series2, exact2)
    return length * (f0 * h1 + (f1 - f0) * h2)


def segment_integral(length, tau0, tau1, f0, f1):
    """Exact integral over one segment of ``f(t) exp(-tau(t))`` with f and tau linear in t.

    ``int_0^L (f0 + (f1 - f0) t/L) exp(-(tau0 + (tau1 - tau0) t/L)) dt`` for optical depths
    ``tau >= 0``.  Exact for the exponential attenuation of a plane at any sigma_t (no sampling of
    the path length, so the nodes can stay fixed while sigma_t changes).
    """
    return segment_from_exponentials(length, tau1 - tau0, jnp.exp(-tau0), jnp.exp(-tau1), f0, f1)


def _planar_nodes(n_mu: int, n_phi: int):
    mu, w_mu = gauss_legendre(n_mu)
    phi = (np.arange(n_phi) + 0.5) * (2.0 * np.pi / n_phi)
    w_phi = np.full(n_phi, 2.0 * np.pi / n_phi)
    return mu, w_mu, phi, w_phi


def total_reflectance(material: Material, cos_theta_i, n_mu: int = 64, n_phi: int = 64):
    """Single-scattering reflectance of a semi-infinite half-space under collimated light.

    ``R^(1)(theta_i) = int_{2 pi} f(w_i, w_o) cos(theta_o) dw_o`` with the planar BRDF of the
    module docstring, integrated over the outgoing directions outside the medium (Gauss-Legendre
    in cos(theta_o), midpoint rule in azimuth, which is spectrally accurate for periodic
    integrands).

    Args:
        material: the medium (sigma_a, sigma_s, g, eta).
        cos_theta_i: cosine of the incident angle outside, in (0, 1]; scalar.
        n_mu, n_phi: quadrature sizes.
    Returns:
        shape (3,), the fraction of the incident flux single-scattered back out.
    """
    mu_o, w_mu, phi, w_phi = _planar_nodes(n_mu, n_phi)
    dtype = material.sigma_s.dtype
    mu_o = jnp.asarray(mu_o, dtype)[:, None]
    w = jnp.asarray(w_mu, dtype)[:, None] * jnp.asarray(w_phi, dtype)[None, :]
    phi = jnp.asarray(phi, dtype)[None, :]
    eta = material.eta
    cos_i = jnp.asarray(cos_theta_i, dtype)
    cos_i_in = optics.refracted_cosine(cos_i, eta)
    # sin' = sin / eta by Snell (no square root, whose derivative is infinite at normal incidence)
    sin_i_in = safe_sqrt(1.0 - cos_i * cos_i) / eta
    cos_o_in = optics.refracted_cosine(mu_o, eta)
    sin_o_in = safe_sqrt(1.0 - mu_o * mu_o) / eta
    # light travels down along (sin_i', 0, -cos_i'); scattered light travels up along w_o'
    cos_scatter = sin_i_in * sin_o_in * jnp.cos(phi) - cos_i_in * cos_o_in
    t_in = optics.fresnel_transmittance(cos_i, eta)
    t_out = optics.fresnel_transmittance(mu_o, eta)
    geometry = t_in * t_out * mu_o / (eta**2 * (cos_i_in + cos_o_in))  # (n_mu, n_phi)
    phase = hg_phase(cos_scatter[..., None], material.g)  # (n_mu, n_phi, 3)
    return material.albedo * jnp.sum((w * geometry)[..., None] * phase, axis=(0, 1))
