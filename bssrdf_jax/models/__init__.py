"""Profile models: the radial profile R(r) the renderer sums, behind one interface.

``ProfileModel`` is the interface (an abstract equinox module); ``Jensen2001``, ``BetterDipole``
and ``PhotonBeamDiffusion`` implement it; :func:`resolve_model` turns a name from :data:`MODELS`
into a model; :mod:`profiles` has the same quantities as plain functions.
"""

from . import profiles
from ._base import ProfileModel
from ._better_dipole import BetterDipole
from ._dipole import Jensen2001
from ._pbd import PhotonBeamDiffusion
from ._registry import DEFAULT_MODEL, MODELS, describe_models, resolve_model

__all__ = [
    "DEFAULT_MODEL",
    "MODELS",
    "BetterDipole",
    "Jensen2001",
    "PhotonBeamDiffusion",
    "ProfileModel",
    "describe_models",
    "profiles",
    "resolve_model",
]
