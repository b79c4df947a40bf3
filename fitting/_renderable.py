"""What a fit renders: one small protocol over the rungs of the ladder.

A fit never asks what kind of scene it holds; it asks a :class:`Renderable` for the radiance of
its pixels at the free regions' materials, for the Monte Carlo variance of that radiance, and
whether a material lies inside what it can evaluate.  Three kinds implement it:

- :class:`ProfileRenderable`: a :func:`bssrdf_jax.prepare`-d scene and a profile model (the fast
  rungs; exact algebra in the material, no variance of its own);
- :class:`TableRenderable`: a :class:`bssrdf_jax.PathTable` (exact transport in the object's own
  shape, or one region of a layered object): its Monte Carlo variance, a domain (the ladder and
  the albedo grid);
- :class:`JointTableRenderable`: a :class:`bssrdf_jax.JointPathTable` (two regions at once).

Each is an immutable pytree (equinox): its arrays are leaves, its settings static, so a fit's
compiled programs take it as data.  Units: mm^-1; radiance in the lights' units.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import numpy as np

import bssrdf_jax as bj
from bssrdf_jax.transport import JointPathTable, PathTable

__all__ = ["JointTableRenderable", "ProfileRenderable", "Renderable", "TableRenderable", "as_renderable"]


class Renderable(eqx.Module):
    """The protocol (module docstring).  ``materials`` are the free regions' materials, in
    ``regions`` order (one for a single medium)."""

    @property
    @abc.abstractmethod
    def regions(self) -> tuple:
        """The names of the regions whose materials it takes (``("medium",)`` for one medium)."""

    @property
    @abc.abstractmethod
    def pixel_index(self) -> jax.Array:
        """(P,) rows of the flattened (H * W) image its pixels are (padding rows H * W)."""

    @property
    @abc.abstractmethod
    def shape(self) -> tuple[int, int]:
        """(H, W) of the image."""

    @property
    @abc.abstractmethod
    def n_pixels(self) -> int:
        """P, its pixels (without padding)."""

    @abc.abstractmethod
    def render_pixels(self, materials) -> jax.Array:
        """(P, 3) radiance, traceable, without checks (a solver's trial steps may leave the domain)."""

    def pixel_variance(self, materials) -> jax.Array | None:
        """(P, 3) the Monte Carlo variance of :meth:`render_pixels`, or None (exact algebra)."""
        del materials
        return None

    def outside(self, materials) -> str | None:
        """Why concrete ``materials`` lie outside what it can evaluate, or None."""
        del materials
        return None

    @property
    def is_table(self) -> bool:
        return False

    @property
    def fixed_g(self) -> bool:
        """Whether g is fixed by its data (a table walked at one g)."""
        return True


class ProfileRenderable(Renderable):
    """A prepared scene rendered by a profile model (``bssrdf_jax.render_pixels``)."""

    prepared: bj.Prepared
    model: bj.models.ProfileModel
    single_table: bj.SingleScatteringTable | None
    mode: str = eqx.field(static=True)
    terms: tuple | None = eqx.field(static=True)

    @property
    def regions(self):
        return ("medium",)

    @property
    def pixel_index(self):
        return self.prepared.pixel_index

    @property
    def shape(self):
        return self.prepared.height, self.prepared.width

    @property
    def n_pixels(self):
        return self.prepared.n_pixels

    @property
    def fixed_g(self):
        return bool(self.model.fixed_g) or self.single_table is not None

    def render_pixels(self, materials):
        return bj.render_pixels(
            self.prepared, materials[0], terms=self.terms, mode=self.mode, model=self.model,
            single_table=self.single_table,
        )  # fmt: skip


class _TableBacked(Renderable):
    """What a path table's renderables share: the table's pixels and image shape."""

    @property
    def pixel_index(self):
        return self.table.pixel_index

    @property
    def shape(self):
        return self.table.height, self.table.width

    @property
    def n_pixels(self):
        return self.table.n_pixels

    @property
    def is_table(self):
        return True


class TableRenderable(_TableBacked):
    """A :class:`bssrdf_jax.PathTable` (one medium, or one region of a layered object)."""

    table: PathTable

    @property
    def regions(self):
        return (self.table.region or "medium",)

    def render_pixels(self, materials):
        return self.table.render_pixels(materials[0], check=False)

    def pixel_variance(self, materials):
        return self.table.pixel_variance(materials[0])

    def outside(self, materials):
        try:
            self.table.check_material(materials[0])
        except ValueError as error:
            return str(error)
        return None


class JointTableRenderable(_TableBacked):
    """A :class:`bssrdf_jax.JointPathTable`: two regions of a layered object at once."""

    table: JointPathTable

    @property
    def regions(self):
        return tuple(self.table.regions)

    def render_pixels(self, materials):
        return self.table.render_pixels(list(materials), check=False)

    def pixel_variance(self, materials):
        return self.table.pixel_variance(list(materials))

    def outside(self, materials):
        try:
            self.table.check_materials(list(materials))
        except ValueError as error:
            return str(error)
        return None


def as_renderable(item, model=None, mode: str = "binned", terms=None, single_table=None) -> Renderable:
    """A :class:`Renderable` of a prepared scene (with ``model``), a path table or a joint table;
    a Renderable itself unchanged."""
    if isinstance(item, Renderable):
        return item
    if isinstance(item, PathTable):
        return TableRenderable(item)
    if isinstance(item, JointPathTable):
        return JointTableRenderable(item)
    if isinstance(item, bj.Prepared):
        return ProfileRenderable(item, model, single_table, mode, terms)
    raise TypeError(
        "a fit renders a bssrdf_jax.Scene, LayeredScene, Prepared, PathTable or JointPathTable, got "
        f"{type(item).__name__}"
    )


def table_of(renderable: Renderable):
    """The path table (or joint table) inside a table renderable."""
    return renderable.table


def pixel_rows(renderable: Renderable) -> np.ndarray:
    """(P,) the rows of its pixels, without padding."""
    return np.asarray(renderable.pixel_index)[: renderable.n_pixels]
