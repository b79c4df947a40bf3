"""Layered objects: nested closed meshes, each region with its own medium (or clear) and index.

The description follows Mitsuba 3's nested media: every region's boundary is one closed mesh, a
smooth dielectric between the region inside it and the region around it (``null`` where the two
indices are equal).  A region lies inside its mesh and outside its children's meshes; regions
nest as a tree (a glass around milk, a layer over a core, two inclusions in one block).

Each region's :class:`Material` gives its coefficients (mm^-1) and its ``eta``: the index of the
region's substance relative to the air around the object.  The index at an interface is the
ratio of the two sides' (milk, 1.33, inside glass, 1.5: 1.33 / 1.5).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from ..physics._material import Material
from ._lights import DirectionalLight, PointLight
from ._scene import Camera, check_lights, open_edge_count

__all__ = ["LayeredScene", "Region"]


@dataclasses.dataclass(frozen=True)
class Region:
    """One region of a layered object.

    Args:
        name: unique name (what fits and the command line refer to).
        mesh: the region's closed outer boundary (mm); the region is inside it and outside its
            children's meshes.
        medium: the region's :class:`Material` (mm^-1; its ``eta`` is the substance's index
            relative to air), or None for a clear substance (no absorption, no scattering) of
            index ``eta``.
        inside: the name of the enclosing region (None: the object's outermost regions).
        eta: a clear region's index (>= 1); with a medium leave it None (the medium's eta).
    """

    name: str
    mesh: trimesh.Trimesh
    medium: Material | None = None
    inside: str | None = None
    eta: float | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Region.name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise TypeError(
                f"Region {self.name!r}: mesh must be a trimesh.Trimesh, got {type(self.mesh).__name__}"
            )
        if len(self.mesh.faces) == 0:
            raise ValueError(f"Region {self.name!r}: mesh has no faces")
        open_edges = open_edge_count(self.mesh)
        if open_edges or not self.mesh.is_watertight:
            raise ValueError(
                f"Region {self.name!r}: mesh must be a closed (watertight) surface; it has {open_edges} open edges"
            )
        if self.medium is None:
            if self.eta is None:
                raise ValueError(
                    f"Region {self.name!r}: a clear region (medium None) needs its index eta (>= 1)"
                )
            if not (np.isfinite(self.eta) and 1.0 <= float(self.eta) <= 3.0):
                raise ValueError(f"Region {self.name!r}: eta must lie in [1, 3], got {self.eta}")
            object.__setattr__(self, "eta", float(self.eta))
        else:
            if not isinstance(self.medium, Material):
                raise TypeError(
                    f"Region {self.name!r}: medium must be a bssrdf_jax.Material or None, got "
                    f"{type(self.medium).__name__}"
                )
            eta = float(np.asarray(self.medium.eta))
            if self.eta is not None and abs(float(self.eta) - eta) > 1e-9:
                raise ValueError(
                    f"Region {self.name!r}: eta {self.eta} differs from its medium's eta {eta}; give one"
                )
            g = np.asarray(self.medium.g, np.float64)
            if np.ptp(g) > 0:
                raise ValueError(
                    f"Region {self.name!r}: the medium needs one g for all channels, got {g.tolist()}"
                )
            object.__setattr__(self, "eta", eta)


@dataclasses.dataclass(frozen=True)
class LayeredScene:
    """Nested regions seen by a camera under lights (units: mm, mm^-1).

    Raises ``ValueError``, before any rendering, for: repeated or unknown region names, a cycle
    in ``inside``, a mesh that is not strictly inside its enclosing region's mesh or that
    crosses a sibling's, a camera inside the object, or delta lights (directional, point) with
    any interface that is not index-matched (a smooth dielectric hides them).
    """

    regions: tuple
    camera: Camera
    lights: tuple

    def __post_init__(self):
        regions = tuple(self.regions) if isinstance(self.regions, list | tuple) else (self.regions,)
        if not regions:
            raise ValueError("LayeredScene.regions must hold at least one Region")
        for region in regions:
            if not isinstance(region, Region):
                raise TypeError(f"LayeredScene.regions must be Regions, got {type(region).__name__}")
        names = [r.name for r in regions]
        if len(set(names)) != len(names):
            raise ValueError(f"LayeredScene: region names must be unique, got {names}")
        by_name = {r.name: r for r in regions}
        for r in regions:
            if r.inside is not None and r.inside not in by_name:
                raise ValueError(f"Region {r.name!r}: inside={r.inside!r} names no region (have {names})")
        # a parent before its children, and no cycle
        ordered, placed = [], set()
        while len(ordered) < len(regions):
            ready = [r for r in regions if r.name not in placed and (r.inside is None or r.inside in placed)]
            if not ready:
                cycle = sorted(set(names) - placed)
                raise ValueError(f"LayeredScene: regions {cycle} enclose each other in a cycle")
            for r in ready:
                ordered.append(r)
                placed.add(r.name)
        regions = tuple(ordered)
        object.__setattr__(self, "regions", regions)
        lights = tuple(self.lights) if isinstance(self.lights, list | tuple) else (self.lights,)
        if not lights:
            raise ValueError("LayeredScene.lights must hold at least one light")
        check_lights(lights, "LayeredScene", [r.mesh for r in regions if r.inside is None])
        object.__setattr__(self, "lights", lights)
        for r in regions:
            siblings = [s for s in regions if s.inside == r.inside and s.name != r.name]
            if r.inside is not None:
                _check_strictly_inside(r, by_name[r.inside])
            for s in siblings:
                if s.name < r.name:
                    _check_apart(r, s)
        outer = [r for r in regions if r.inside is None]
        if any(bool(r.mesh.contains(self.camera.origin[None, :])[0]) for r in outer):
            raise ValueError("LayeredScene.camera.origin is inside the object")
        if any(isinstance(x, DirectionalLight | PointLight) for x in lights):
            for r in regions:
                around = 1.0 if r.inside is None else by_name[r.inside].eta
                if r.eta != around:
                    raise ValueError(
                        f"LayeredScene: region {r.name!r} (eta {r.eta}) meets eta {around} at its boundary: "
                        "a directional or point light cannot be reached through a smooth dielectric; "
                        "light the scene with an EnvironmentLight, a SphereLight or a RectLight, or make "
                        "every interface index-matched"
                    )

    def region(self, name: str) -> Region:
        """The region called ``name`` (``KeyError`` naming the choices)."""
        for r in self.regions:
            if r.name == name:
                return r
        raise KeyError(f"no region {name!r}; the scene has {[r.name for r in self.regions]}")

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.regions]

    @property
    def outer_mesh(self) -> trimesh.Trimesh:
        """The object's outer surface (the outermost regions' meshes together)."""
        outer = [r.mesh for r in self.regions if r.inside is None]
        return outer[0] if len(outer) == 1 else trimesh.util.concatenate(outer)

    def with_medium(self, name: str, medium: Material | None) -> LayeredScene:
        """The same scene with region ``name``'s medium replaced (its index stays: ``medium.eta``
        must equal it)."""
        region = self.region(name)
        if medium is not None and abs(float(np.asarray(medium.eta)) - region.eta) > 1e-9:
            raise ValueError(
                f"region {name!r} has eta {region.eta}; the new medium's eta is {float(np.asarray(medium.eta))}"
            )
        eta = region.eta if medium is None else None
        regions = [
            dataclasses.replace(r, medium=medium, eta=eta) if r.name == name else r for r in self.regions
        ]
        return LayeredScene(regions, self.camera, self.lights)


def _edges_cross(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    """Whether an edge of ``a`` crosses a face of ``b`` (closed meshes intersect iff some edge of
    one crosses the other, in general position)."""
    edges = a.edges_unique
    start = a.vertices[edges[:, 0]]
    vector = a.vertices[edges[:, 1]] - start
    length = np.linalg.norm(vector, axis=1)
    locations, index_ray, _ = b.ray.intersects_location(start, vector / length[:, None], multiple_hits=False)
    if len(index_ray) == 0:
        return False
    distance = np.linalg.norm(locations - start[index_ray], axis=1)
    return bool(np.any(distance < length[index_ray]))


def _check_strictly_inside(child: Region, parent: Region) -> None:
    inside = parent.mesh.contains(child.mesh.vertices)
    if not np.all(inside) or _edges_cross(child.mesh, parent.mesh) or _edges_cross(parent.mesh, child.mesh):
        raise ValueError(
            f"Region {child.name!r}: its mesh must lie strictly inside region {parent.name!r}'s mesh "
            f"({int(np.sum(~inside))} of {len(inside)} vertices are outside it, or the two surfaces cross)"
        )


def _check_apart(a: Region, b: Region) -> None:
    if (
        np.any(a.mesh.contains(b.mesh.vertices))
        or np.any(b.mesh.contains(a.mesh.vertices))
        or _edges_cross(a.mesh, b.mesh)
    ):
        raise ValueError(
            f"Regions {a.name!r} and {b.name!r} share an enclosing region but their meshes overlap: "
            "nest one inside the other (inside=...) or move them apart"
        )
