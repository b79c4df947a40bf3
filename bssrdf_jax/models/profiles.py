"""Radial profiles R(r) of a semi-infinite medium under a normally incident pencil beam: functions.

Units: r in mm, R in mm^-2 (exitance per unit flux entering the medium, per unit area),
integrals dimensionless.  Channels are the last axis (RGB, size 3).

``model`` is a name from :data:`MODELS` or a :class:`bssrdf_jax.models.ProfileModel` object:

  ``"jensen2001"``   classical dipole (all orders, approximately) + exact single scattering: the
                     seed's model, which counts single scattering twice;
  ``"better_dipole"`` d'Eon 2012: Grosjean's diffusion coefficient, the extrapolated boundary
                     from the Fresnel moments and the fluence + flux exitance; all orders in one
                     term, no separate single scattering;
  ``"pbd"``          photon beam diffusion (Habel, Christensen & Jarosz 2013; pbrt-v3 sec. 15.5):
                     better-dipole sources integrated along the refracted beam for multiple
                     scattering, with exact single scattering kept separate;
  ``"tabulated"``    exact half-space transport (the default): a Monte Carlo table per (g, eta)
                     of every order >= 2, with exact single scattering kept separate.

``orders="all"`` is every order the model describes (for a model that separates single
scattering, its diffusion term plus :func:`single_scattering_profile`); ``"multiple"`` is the
diffusion term alone (only for models that separate single scattering).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..physics import optics, single
from ..physics._material import Material
from ._better_dipole import better_dipole
from ._dipole import dipole, disk_reflectance, total_reflectance
from ._pbd import photon_beam_diffusion
from ._registry import DEFAULT_MODEL, MODELS, resolve_model
from ._single_profile import single_scattering_profile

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


def _bound(model, material):
    return resolve_model(model).for_material(material)


def _orders(model, orders: str, material):
    model = _bound(model, material)
    if orders not in ("all", "multiple"):
        raise ValueError(f"orders must be 'all' or 'multiple', got {orders!r}")
    if orders == "multiple" and not model.separates_single:
        raise ValueError(f"model {model.name!r} does not separate single scattering; use orders='all'")
    return model, orders == "all" and model.separates_single


def separates_single(model) -> bool:
    """Whether ``model`` keeps single scattering as its own term (then the renderer adds it)."""
    return resolve_model(model).separates_single


def radial_profile(r, material: Material, model=DEFAULT_MODEL, orders: str = "all"):
    """Exitance per unit entering flux at distance r from a normally incident pencil beam, mm^-2.

    Args:
        r: distance (mm), any shape (...), > 0.
        material: the medium (mm^-1).
        model: a name from :data:`MODELS` or a ProfileModel.
        orders: ``"all"`` or ``"multiple"`` (module docstring).
    Returns:
        shape (..., 3).
    """
    model, add_single = _orders(model, orders, material)
    value = model.profile(r, material)
    return value + single_scattering_profile(r, material) if add_single else value


def bin_reflectance(edges, material: Material, model=DEFAULT_MODEL):
    """Integrals ``int R 2 pi r dr`` of the model's diffusion term over the consecutive annuli of
    ``edges`` (B + 1,) mm -> (B, 3): the renderer's radial bins (for ``"pbd"`` 2-point
    Gauss-Legendre per annulus, accurate for thin bins only; closed forms for the dipoles)."""
    return _bound(model, material).bins(edges, material)


def model_disk_reflectance(radius, material: Material, model=DEFAULT_MODEL, inner=0.0):
    """``int_inner^radius R 2 pi r dr`` of the model's diffusion term (multiple scattering, or all
    orders for ``better_dipole``) -> (..., 3); radius (...) mm finite, inner broadcastable."""
    return _bound(model, material).disk(radius, material, inner=inner)


def reflectance(material: Material, model=DEFAULT_MODEL, orders: str = "all"):
    """Total reflectance ``int_0^inf R(r) 2 pi r dr`` of a model under normal incidence, shape (3,).

    Single scattering (``orders="all"``, models that separate it) is the exact planar integral
    :func:`single.total_reflectance` at normal incidence, per unit entering flux like the profiles.
    """
    model, add_single = _orders(model, orders, material)
    value = model.total(material)
    if not add_single:
        return value
    entering = optics.fresnel_transmittance(jnp.ones((), material.sigma_a.dtype), material.eta)
    return value + single.total_reflectance(material, 1.0) / entering
