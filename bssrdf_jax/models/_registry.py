"""Model names: what ``model="..."`` resolves to wherever a model is accepted."""

from __future__ import annotations

from ._base import ProfileModel
from ._better_dipole import BetterDipole
from ._dipole import Jensen2001
from ._pbd import PhotonBeamDiffusion
from ._tabulated import TabulatedHalfSpace

__all__ = ["DEFAULT_MODEL", "MODELS", "describe_models", "resolve_model"]

_REGISTRY = {
    "jensen2001": (Jensen2001, "the seed's classical dipole + exact single scattering (counts it twice)"),
    "better_dipole": (BetterDipole, "d'Eon 2012: every order in one closed-form profile"),
    "pbd": (PhotonBeamDiffusion, "photon beam diffusion (Habel et al. 2013) + exact single scattering"),
    "tabulated": (
        TabulatedHalfSpace,
        "exact half-space transport, Monte Carlo table per (g, eta) + exact single scattering",
    ),
}
MODELS = tuple(_REGISTRY)
DEFAULT_MODEL = "pbd"


def resolve_model(model) -> ProfileModel:
    """A :class:`ProfileModel` from a name in :data:`MODELS` (default settings) or a model object.

    Raises:
        ValueError: an unknown name or an object that is not a ProfileModel (before any work).
    """
    if isinstance(model, ProfileModel):
        return model
    if isinstance(model, str) and model in _REGISTRY:
        return _REGISTRY[model][0]()
    raise ValueError(
        f"model must be one of {MODELS} or a bssrdf_jax.models.ProfileModel instance, got {model!r}"
    )


def describe_models() -> list[tuple[str, str]]:
    """(name, one-line description) of every named model."""
    return [(name, text) for name, (_, text) in _REGISTRY.items()]
