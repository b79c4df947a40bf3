"""Model names: what ``model="..."`` resolves to wherever a model is accepted."""

from __future__ import annotations

from ._base import ProfileModel
from ._better_dipole import BetterDipole
from ._dipole import Jensen2001
from ._pbd import PhotonBeamDiffusion
from ._tabulated import TabulatedHalfSpace
from ._tabulated_incidence import IncidenceTabulatedHalfSpace

__all__ = ["DEFAULT_MODEL", "MODELS", "OPT_IN_MODELS", "describe_models", "resolve_model"]

_REGISTRY = {
    "jensen2001": (Jensen2001, "the seed's classical dipole + exact single scattering (counts it twice)"),
    "better_dipole": (BetterDipole, "d'Eon 2012: every order in one closed-form profile"),
    "pbd": (PhotonBeamDiffusion, "photon beam diffusion (Habel et al. 2013) + exact single scattering"),
    "tabulated": (
        TabulatedHalfSpace,
        "exact half-space transport, Monte Carlo table per (g, eta) + exact single scattering",
    ),
    "tabulated_incidence": (
        IncidenceTabulatedHalfSpace,
        "the tabulated model per entry angle of the light (scenes prepared with its incidence_nodes)",
    ),
}
# the models every scene and comparison takes; the opt-in ones need their own preparation
# (prepare(..., incidence_nodes=model.incidence_nodes)) and walk their oblique tables on first use
OPT_IN_MODELS = ("tabulated_incidence",)
MODELS = tuple(name for name in _REGISTRY if name not in OPT_IN_MODELS)
# the exact half-space table: as fast as pbd in a render, exact where pbd errs by up to 23%
# (docs/profiles.md); pbd stays the default choice where g is fitted (a table has one g)
DEFAULT_MODEL = "tabulated"


def resolve_model(model) -> ProfileModel:
    """A :class:`ProfileModel` from a name in :data:`MODELS` or :data:`OPT_IN_MODELS` (default
    settings) or a model object.

    Raises:
        ValueError: an unknown name or an object that is not a ProfileModel (before any work).
    """
    if isinstance(model, ProfileModel):
        return model
    if isinstance(model, str) and model in _REGISTRY:
        return _REGISTRY[model][0]()
    raise ValueError(
        f"model must be one of {MODELS + OPT_IN_MODELS} or a bssrdf_jax.models.ProfileModel instance, got {model!r}"
    )


def describe_models() -> list[tuple[str, str]]:
    """(name, one-line description) of every named model."""
    return [(name, text) for name, (_, text) in _REGISTRY.items()]
