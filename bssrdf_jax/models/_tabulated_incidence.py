"""The exact half-space profile tabulated over the light's entry angle: ``"tabulated_incidence"``.

One :class:`TabulatedHalfSpace` per outside cosine of the incident beam (:data:`INCIDENCE_NODES`),
each walked with its beam entering along the refracted direction and its exit radii measured from
the entry point (the azimuthal average: the renderer's profile is radial).  The renderer splits each
surface sample's irradiance among the nodes by the cosine it arrives at (linear hats, constant
beyond the end nodes; ``prepare(..., incidence_nodes=...)``) and sums each part with its own
node's profile.  Light entering at 60 degrees leaves up to 22% more multiply scattered light than
a normally incident beam (eta 1, albedo 0.5; docs/profiles.md), which one normal-incidence profile
cannot know.

Everything that does not see the light's direction (``profile``, ``total``, ``disk``, ``bins``,
the exit shape and scale; radial profiles and reflectance reports) is the normal-incidence node's.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax
import numpy as np

from ..physics._material import Material
from ._base import ProfileModel
from ._tabulated import TableSettings, TabulatedHalfSpace

__all__ = ["INCIDENCE_NODES", "IncidenceTabulatedHalfSpace", "check_incidence_nodes"]

# outside cosines: 0, 46, 66 and 84 degrees; linear interpolation between them errs by < 2% of
# the multiple-scattering total at 60 degrees (docs/profiles.md)
INCIDENCE_NODES = (1.0, 0.7, 0.4, 0.1)


def check_incidence_nodes(nodes) -> tuple:
    """``nodes`` as a tuple of floats, or ValueError: strictly decreasing outside cosines in
    (0, 1], the first 1 (normal incidence)."""
    try:
        out = tuple(float(c) for c in nodes)
    except (TypeError, ValueError):
        raise ValueError(f"incidence_nodes must be a sequence of cosines, got {nodes!r}") from None
    if (
        len(out) < 2
        or out[0] != 1.0
        or not all(0.0 < c <= 1.0 for c in out)
        or any(b >= a for a, b in zip(out, out[1:], strict=False))
    ):
        raise ValueError(
            "incidence_nodes must be at least two strictly decreasing outside cosines in (0, 1], "
            f"the first 1.0 (normal incidence), got {nodes!r}"
        )
    return out


class IncidenceTabulatedHalfSpace(ProfileModel):
    """Exact half-space transport tabulated over the entry angle (module docstring).

    Unbound as constructed (the registry's ``"tabulated_incidence"``); the renderer binds it to the
    material's g and eta (:meth:`for_material`), loading or walking one table per node (each about
    1-2 minutes on 2 cores the first time, then cached).  Differentiable in sigma_a and sigma_s.

    Args:
        settings: the tables' settings (:class:`TableSettings`; its ``incidence_cosine`` is set
            per node).
        cosines: the nodes, outside cosines (:func:`check_incidence_nodes`).
    """

    settings: TableSettings = eqx.field(static=True, default=TableSettings())
    cosines: tuple = eqx.field(static=True, default=INCIDENCE_NODES)
    tables: tuple | None = None
    name: ClassVar[str] = "tabulated_incidence"
    separates_single: ClassVar[bool] = True
    fixed_g: ClassVar[bool] = True

    def __check_init__(self):
        check_incidence_nodes(self.cosines)

    @classmethod
    def for_medium(
        cls,
        g: float,
        eta: float,
        settings: TableSettings | None = None,
        cosines=INCIDENCE_NODES,
        progress: bool = True,
    ):
        settings = settings or TableSettings()
        cosines = check_incidence_nodes(cosines)
        tables = tuple(
            TabulatedHalfSpace.for_medium(
                g, eta, dataclasses.replace(settings, incidence_cosine=c), progress=progress
            )
            for c in cosines
        )
        return cls(settings=settings, cosines=cosines, tables=tables)

    @property
    def incidence_nodes(self) -> tuple:
        return self.cosines

    def at_incidence(self, node: int) -> TabulatedHalfSpace:
        return self._normal() if self.tables is None else self.tables[node]

    def for_material(self, material: Material) -> IncidenceTabulatedHalfSpace:
        if isinstance(material.g, jax.core.Tracer) or isinstance(material.eta, jax.core.Tracer):
            if self.tables is None:
                raise ValueError(
                    "the tabulated_incidence model loads tables for the material's g and eta, which are "
                    "traced here: bind it before tracing, model = bssrdf_jax.models.resolve_model("
                    "'tabulated_incidence').for_material(material) (or IncidenceTabulatedHalfSpace.for_medium"
                    "(g, eta))"
                )
            return self
        if self.tables is not None:
            self.tables[0].for_material(material)  # refuses another g or eta
            return self
        g = np.asarray(material.g, np.float64)
        if np.ptp(g) > 1e-9:
            raise ValueError(
                f"the tabulated_incidence model needs one g for all channels, got {g.tolist()}: use "
                "model='pbd' for a g per channel"
            )
        return IncidenceTabulatedHalfSpace.for_medium(
            float(g[0]), float(material.eta), self.settings, self.cosines
        )

    def _normal(self) -> TabulatedHalfSpace:
        if self.tables is None:
            raise ValueError(
                "IncidenceTabulatedHalfSpace is unbound: use .for_material(material) or .for_medium(g, eta)"
            )
        return self.tables[0]

    # what does not see the light's direction: the normal-incidence node's
    def profile(self, r, material: Material):
        return self._normal().profile(r, material)

    def disk(self, radius, material: Material, inner=0.0):
        return self._normal().disk(radius, material, inner)

    def bins(self, edges, material: Material):
        return self._normal().bins(edges, material)

    def total(self, material: Material):
        return self._normal().total(material)

    def exit_scale(self, material: Material):
        return self._normal().exit_scale(material)

    def exit_shape(self, material: Material):
        return self._normal().exit_shape(material)

    def exit_shape_basis(self):
        return self._normal().exit_shape_basis()

    def pointwise(self, material: Material, r_min, r_max):
        return self._normal().pointwise(material, r_min, r_max)
