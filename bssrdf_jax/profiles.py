"""Radial profiles R(r) of a semi-infinite medium under a normally incident pencil beam.

Units: r in mm, R in mm^-2 (exitance per unit flux entering the medium, per unit area),
integrals dimensionless.  Channels are the last axis (RGB, size 3).

Two layers:

* the classical dipole of Jensen et al. 2001 in closed form (:func:`dipole`,
  :func:`total_reflectance`, :func:`disk_reflectance`: seed eq. 10 and its exact integrals);
* named profile models (:data:`MODELS`) behind one interface, :func:`radial_profile` and
  :func:`reflectance`, used by the renderer and the fits:

  ``"jensen2001"``   classical dipole (all orders, approximately) + exact single scattering: the
                     seed's model, which counts single scattering twice;
  ``"better_dipole"`` d'Eon 2012: Grosjean's diffusion coefficient, the extrapolated boundary
                     from the Fresnel moments and the fluence + flux exitance; all orders in one
                     term, no separate single scattering;
  ``"pbd"``          photon beam diffusion (Habel, Christensen & Jarosz 2013; pbrt-v3 sec. 15.5):
                     better-dipole sources integrated along the refracted beam for multiple
                     scattering, with exact single scattering kept separate.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import optics, single
from ._material import Material
from ._numerics import disk_term, expm1_ratio, falloff

__all__ = [
    "DEFAULT_MODEL",
    "MODELS",
    "better_dipole",
    "bin_reflectance",
    "dipole",
    "disk_reflectance",
    "model_disk_reflectance",
    "photon_beam_diffusion",
    "radial_profile",
    "reflectance",
    "separates_single",
    "single_scattering_profile",
    "total_reflectance",
]

MODELS = ("jensen2001", "better_dipole", "pbd")
DEFAULT_MODEL = "pbd"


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
    real = z_r * falloff(s, d_r) / d_r**3
    virtual = z_v * falloff(s, d_v) / d_v**3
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
    x = jnp.sqrt(3.0 * material.sigma_a) / jnp.sqrt(material.sigma_t_reduced)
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


# --------------------------------------------------------------------------------------------
# Named models
# --------------------------------------------------------------------------------------------


def _check_model(model: str) -> str:
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    return model


def _check_orders(model: str, orders: str) -> None:
    _check_model(model)
    if orders not in ("all", "multiple"):
        raise ValueError(f"orders must be 'all' or 'multiple', got {orders!r}")
    if orders == "multiple" and not separates_single(model):
        raise ValueError(f"model {model!r} does not separate single scattering; use orders='all'")


def separates_single(model: str) -> bool:
    """Whether ``model`` keeps single scattering as its own term (then the renderer adds it)."""
    return _check_model(model) in ("jensen2001", "pbd")


def _better_dipole_terms(material: Material):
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


def _point_source_exitance(r, z_r, diffusion, s, extrapolation, c_phi, c_e):
    """Exitance at radius r of a unit isotropic point source at depth z_r (d'Eon 2012 eq. 10).

    ``C_phi phi(r) + C_E E(r)``: fluence ``phi = (e^{-s_tr d_r}/d_r - e^{-s_tr d_v}/d_v)/(4 pi D)``
    and flux ``E = (z_r (1 + s_tr d_r) e^{-s_tr d_r}/d_r^3 + z_v (1 + s_tr d_v) e^{-s_tr d_v}/d_v^3)/(4 pi)``
    with ``z_v = z_r + 2 z_b`` above the surface.  Broadcasts r against the source axis.
    """
    z_v = z_r + extrapolation
    d_r = jnp.sqrt(r * r + z_r * z_r)
    d_v = jnp.sqrt(r * r + z_v * z_v)
    root = jnp.sqrt(s)
    fluence = (jnp.exp(-root * d_r) / d_r - jnp.exp(-root * d_v) / d_v) / (4.0 * jnp.pi * diffusion)
    flux = (z_r * falloff(s, d_r) / d_r**3 + z_v * falloff(s, d_v) / d_v**3) / (4.0 * jnp.pi)
    return c_phi * fluence + c_e * flux, d_r


def _point_source_disk(radius, z_r, diffusion, s, extrapolation, c_phi, c_e):
    """``int_0^R`` of :func:`_point_source_exitance` ``2 pi r dr`` in closed form (R finite).

    Fluence: ``(1/(2 D)) [e^{-s_tr z} delta h(s_tr delta)]_{z_v}^{z_r}`` with ``delta = d(R) - z``;
    flux: ``(1/2) (disk_term(z_r) + disk_term(z_v))`` as for the classical dipole.
    """
    z_v = z_r + extrapolation
    root = jnp.sqrt(s)

    def fluence_part(z):
        d = jnp.sqrt(radius * radius + z * z)
        delta = radius * radius / (d + z)
        return jnp.exp(-root * z) * delta * expm1_ratio(root * delta)

    fluence = (fluence_part(z_r) - fluence_part(z_v)) / (2.0 * diffusion)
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
    diffusion, s, extrapolation, c_phi, c_e = _better_dipole_terms(material)
    value, _ = _point_source_exitance(r, material.z_r, diffusion, s, extrapolation, c_phi, c_e)
    return material.albedo_reduced * value


def _beam_depths(material: Material, n_depth: int):
    """Depths (3, K) of the beam's sources: midpoints in probability of sigma_t' e^{-sigma_t' z} (pbrt)."""
    u = (np.arange(n_depth) + 0.5) / n_depth
    quantile = jnp.asarray(-np.log1p(-u), material.sigma_a.dtype)  # (K,)
    return quantile[None, :] / material.sigma_t_reduced[:, None]


def photon_beam_diffusion(r, material: Material, n_depth: int = 64):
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
    diffusion, s, extrapolation, c_phi, c_e = _better_dipole_terms(material)
    z = _beam_depths(material, n_depth)
    diffusion, s, extrapolation = diffusion[:, None], s[:, None], extrapolation[:, None]
    value, d_r = _point_source_exitance(r, z, diffusion, s, extrapolation, c_phi, c_e)
    kappa = -jnp.expm1(-2.0 * material.sigma_t_reduced[:, None] * (d_r + z))
    return material.albedo_reduced**2 * jnp.mean(kappa * value, axis=-1)


# Gauss-Legendre nodes on [0, 1] for the angular single-scattering integral.
_SS_X, _SS_W = np.polynomial.legendre.leggauss(96)
_SS_X = 0.5 * (_SS_X + 1.0)
_SS_W = 0.5 * _SS_W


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
    x = jnp.asarray(_SS_X, material.sigma_a.dtype)
    w = jnp.asarray(_SS_W, material.sigma_a.dtype)
    theta = theta_c * x  # (n,)
    cos_t = jnp.cos(theta)
    transmit = optics.fresnel_transmittance(cos_t, 1.0 / eta)
    phase = single.hg_phase(-cos_t, material.g[:, None])  # (3, n)
    sigma_t = material.sigma_t[:, None]
    # (1 + cos)/sin = cot(theta/2); grows without bound at theta -> 0, where the exponential -> 0
    attenuation = jnp.exp(-sigma_t * r / jnp.tan(0.5 * jnp.maximum(theta, 1e-30)))
    integrand = phase * transmit * cos_t * attenuation
    return material.sigma_s * theta_c * jnp.sum(w * integrand, axis=-1) / r[..., 0]


def radial_profile(r, material: Material, model: str = DEFAULT_MODEL, orders: str = "all", n_depth: int = 64):
    """Exitance per unit entering flux at distance r from a normally incident pencil beam, mm^-2.

    Args:
        r: distance (mm), any shape (...), > 0.
        material: the medium (mm^-1).
        model: one of :data:`MODELS`.
        orders: ``"all"`` (every order the model includes) or ``"multiple"`` (without single
            scattering; only for models that keep it separate).
        n_depth: depth quadrature of ``"pbd"``.
    Returns:
        shape (..., 3).
    """
    _check_orders(model, orders)
    if model == "jensen2001":
        multiple = dipole(r, material)
    elif model == "better_dipole":
        return better_dipole(r, material)
    else:
        multiple = photon_beam_diffusion(r, material, n_depth)
    if orders == "multiple":
        return multiple
    return multiple + single_scattering_profile(r, material)


# composite Gauss-Legendre over r = R u^2 (u in [0, 1]): smooths the near-origin behaviour r R(r)
_DISK_X, _DISK_W = np.polynomial.legendre.leggauss(16)
_DISK_X = 0.5 * (_DISK_X + 1.0)
_DISK_W = 0.5 * _DISK_W


def _quadrature_disk(profile, inner, outer, dtype):
    """``int_inner^outer profile(r) 2 pi r dr`` (shapes (...)) with r = a + (b - a) u^2, 16 nodes."""
    u = jnp.asarray(_DISK_X, dtype)
    w = jnp.asarray(_DISK_W, dtype)
    inner = jnp.asarray(inner, dtype)[..., None]
    span = jnp.asarray(outer, dtype)[..., None] - inner
    r = inner + span * u * u  # (..., n)
    jac = 2.0 * span * u * w * 2.0 * jnp.pi * r
    return jnp.sum(profile(r) * jac[..., None], axis=-2)


_BIN_X, _BIN_W = np.polynomial.legendre.leggauss(2)
_BIN_X = 0.5 * (_BIN_X + 1.0)
_BIN_W = 0.5 * _BIN_W


def bin_reflectance(edges, material: Material, model: str = DEFAULT_MODEL, n_depth: int = 64):
    """Integrals ``int R 2 pi r dr`` over the consecutive annuli of ``edges`` (B + 1,) -> (B, 3).

    The renderer's radial bins.  Closed forms for the dipoles; for ``"pbd"``
    Gauss-Legendre per annulus (2 points), accurate for the renderer's thin geometric bins (outer/inner
    radius ratio well below 2), not for wide annuli (use :func:`model_disk_reflectance`).
    """
    _check_model(model)
    edges = jnp.asarray(edges)
    if model != "pbd":
        disks = model_disk_reflectance(edges, material, model)
        return disks[1:] - disks[:-1]
    u = jnp.asarray(_BIN_X, edges.dtype)
    w = jnp.asarray(_BIN_W, edges.dtype)
    inner, span = edges[:-1, None], (edges[1:] - edges[:-1])[:, None]
    r = inner + span * u  # (B, 4)
    profile = photon_beam_diffusion(r, material, n_depth)  # (B, 4, 3)
    return jnp.sum(profile * (span * w * 2.0 * jnp.pi * r)[..., None], axis=1)


def model_disk_reflectance(
    radius, material: Material, model: str = DEFAULT_MODEL, inner=0.0, n_depth: int = 64
):
    """Multiple-scattering (all orders for ``better_dipole``) reflectance of an annulus, ``int R 2 pi r dr``.

    Closed form for ``"jensen2001"`` (classical dipole) and ``"better_dipole"``; 16-point
    Gauss-Legendre in ``r = inner + (radius - inner) u^2`` for ``"pbd"`` (its kappa factor has no
    closed-form integral).  This is what the renderer integrates over its near-field disk and
    radial bins.

    Args:
        radius: outer radius (mm), any shape (...), finite.
        inner: inner radius (mm), broadcastable, <= radius.
    Returns:
        shape (..., 3).
    """
    _check_model(model)
    radius = jnp.asarray(radius)
    if model == "jensen2001":
        return disk_reflectance(radius, material) - disk_reflectance(
            jnp.broadcast_to(inner, radius.shape), material
        )
    if model == "better_dipole":
        terms = _better_dipole_terms(material)

        def disk(rad):
            return material.albedo_reduced * _point_source_disk(rad[..., None], material.z_r, *terms)

        return disk(radius) - disk(jnp.broadcast_to(jnp.asarray(inner, radius.dtype), radius.shape))
    return _quadrature_disk(
        lambda r: photon_beam_diffusion(r, material, n_depth), inner, radius, material.sigma_a.dtype
    )


def reflectance(material: Material, model: str = DEFAULT_MODEL, orders: str = "all", n_depth: int = 64):
    """Total reflectance ``int_0^inf R(r) 2 pi r dr`` of a model under normal incidence, shape (3,).

    Closed forms for the dipoles; for ``"pbd"`` composite Gauss-Legendre over log-spaced panels out
    to 60 diffusion lengths.  Single scattering (``orders="all"``, models that separate it) is the
    exact planar integral :func:`single.total_reflectance` at normal incidence, times the entering
    fraction's inverse (per unit entering flux, like the profiles).
    """
    _check_orders(model, orders)
    if model == "jensen2001":
        multiple = total_reflectance(material)
    elif model == "better_dipole":
        diffusion, s, extrapolation, c_phi, c_e = _better_dipole_terms(material)
        root = jnp.sqrt(s)
        z_r = material.z_r
        z_v = z_r + extrapolation
        # (e^{-s z_r} - e^{-s z_v}) / s, finite at s = 0
        fluence = jnp.exp(-root * z_r) * extrapolation * expm1_ratio(root * extrapolation) / (2.0 * diffusion)
        flux = 0.5 * (jnp.exp(-root * z_r) + jnp.exp(-root * z_v))
        return material.albedo_reduced * (c_phi * fluence + c_e * flux)
    else:
        multiple = _pbd_total(material, n_depth)
    if orders == "multiple":
        return multiple
    entering = optics.fresnel_transmittance(jnp.ones((), material.sigma_a.dtype), material.eta)
    return multiple + single.total_reflectance(material, 1.0) / entering


def _pbd_total(material: Material, n_depth: int):
    dtype = material.sigma_a.dtype
    scale = 1.0 / material.sigma_t_reduced  # (3,)
    # the profile's range: reduced mfp up to 60 diffusion lengths (1/sigma_tr can be huge)
    diffusion = _better_dipole_terms(material)[0]
    far = jnp.minimum(60.0 * jnp.sqrt(diffusion / jnp.maximum(material.sigma_a, 1e-30)), 1e7 * scale)
    n_panels = 48
    frac = jnp.asarray(np.concatenate([[0.0], np.geomspace(1e-6, 1.0, n_panels)]), dtype)
    edges = frac[None, :] * far[:, None]  # (3, n_panels + 1), one radial range per channel
    part = _quadrature_disk(
        lambda r: photon_beam_diffusion(r, material, n_depth), edges[:, :-1], edges[:, 1:], dtype
    )
    return jnp.sum(jnp.diagonal(part, axis1=0, axis2=2), axis=0)  # (3 ranges, panels, 3 channels)
