"""Profile models: the radial profile R(r) the renderer sums, behind one interface.

``ProfileModel`` is the interface (an abstract equinox module); ``Jensen2001``, ``BetterDipole``
and ``PhotonBeamDiffusion`` implement it; :func:`resolve_model` turns a name from :data:`MODELS`
into a model; :mod:`profiles` has the same quantities as plain functions.  ``TwoLayerDiffusion``
(a planar layer over a base, the fast layered approximation) is built with its layer's thickness
and the fixed material, so it has no name.  ``IncidenceTabulatedHalfSpace`` (the table over the
light's entry angle too, ``"tabulated_incidence"``) is in :data:`OPT_IN_MODELS`: a scene is
prepared with its ``incidence_nodes``, and its oblique tables are walked on first use.
"""

from . import profiles
from ._base import EXIT_NODES, ProfileModel
from ._better_dipole import BetterDipole
from ._dipole import Jensen2001
from ._pbd import PhotonBeamDiffusion
from ._registry import DEFAULT_MODEL, MODELS, OPT_IN_MODELS, describe_models, resolve_model
from ._tabulated import TableSettings, TabulatedHalfSpace, half_space_table
from ._tabulated_incidence import INCIDENCE_NODES, IncidenceTabulatedHalfSpace
from ._two_layer import TwoLayerDiffusion

__all__ = [
    "DEFAULT_MODEL",
    "EXIT_NODES",
    "INCIDENCE_NODES",
    "MODELS",
    "OPT_IN_MODELS",
    "BetterDipole",
    "IncidenceTabulatedHalfSpace",
    "Jensen2001",
    "PhotonBeamDiffusion",
    "ProfileModel",
    "TableSettings",
    "TabulatedHalfSpace",
    "TwoLayerDiffusion",
    "describe_models",
    "half_space_table",
    "profiles",
    "resolve_model",
]
