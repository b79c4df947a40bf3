"""Scenes in mm: the seed's marble cube and glass of milk, a sphere, a torus, a back-lit slab.

Each function returns a :class:`bssrdf_jax.Scene` with a sensible camera and lights.
"""

from __future__ import annotations

import numpy as np
import trimesh

import bssrdf_jax as bj

__all__ = ["MESHES", "SCENES", "cube", "cylinder", "framing_camera", "get", "mesh", "slab", "sphere", "torus"]


def framing_camera(mesh, size: int, direction=(1.0, 0.9, 1.3), fov_deg: float = 40.0, margin: float = 1.15):
    """A square ``size`` px camera looking at the mesh's centre from ``direction``, framing its
    bounding sphere (times ``margin``) in a horizontal field of view of ``fov_deg``."""
    center = mesh.bounds.mean(axis=0)
    radius = 0.5 * float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    distance = margin * radius / np.sin(np.radians(fov_deg) / 2)
    return bj.Camera(center + distance * direction, center, (0, 1, 0), fov_deg, size, size)


def _light(direction, strength):
    return bj.DirectionalLight(direction, strength)


def _box(edge_mm: float = 20.0):
    return trimesh.creation.box(extents=(edge_mm,) * 3)


def _upright_cylinder(radius_mm: float = 8.0, height_mm: float = 24.0):
    mesh = trimesh.creation.cylinder(radius=radius_mm, height=height_mm, sections=96)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    return mesh


def _sphere(radius_mm: float = 10.0):
    return trimesh.creation.icosphere(subdivisions=4, radius=radius_mm)


def _torus(major_mm: float = 10.0, minor_mm: float = 4.0):
    mesh = trimesh.creation.torus(
        major_radius=major_mm, minor_radius=minor_mm, major_sections=64, minor_sections=32
    )
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0)))
    return mesh


# the built-in meshes (mm): a 20 mm cube, a 16 x 24 mm upright cylinder, a 10 mm radius
# sphere, a 10/4 mm torus
MESHES = {"cube": _box, "cylinder": _upright_cylinder, "sphere": _sphere, "torus": _torus}


def mesh(name: str) -> trimesh.Trimesh:
    """A built-in mesh by name (:data:`MESHES`), in mm."""
    if name not in MESHES:
        raise KeyError(f"unknown mesh {name!r}; choose from {sorted(MESHES)}")
    return MESHES[name]()


def cube(
    size: int = 128,
    edge_mm: float = 20.0,
    light_direction=(0.0, -1.0, 0.35),
    strength: float = 1.0,
    camera_direction=(1.0, 0.9, 1.3),
) -> bj.Scene:
    """The seed's marble cube lit from the top.  With the default light the top face is lit and
    both visible side faces are not: the light bleeding across their edges constrains the mean
    free path."""
    mesh = _box(edge_mm)
    return bj.Scene(mesh, framing_camera(mesh, size, camera_direction), [_light(light_direction, strength)])


def cylinder(
    size: int = 128,
    radius_mm: float = 8.0,
    height_mm: float = 24.0,
    light_direction=(0.3, -1.0, -0.2),
    strength: float = 1.0,
    camera_direction=(0.0, 0.6, 1.0),
) -> bj.Scene:
    """The seed's cylinder ("glass of milk"), upright along y."""
    mesh = _upright_cylinder(radius_mm, height_mm)
    return bj.Scene(mesh, framing_camera(mesh, size, camera_direction), [_light(light_direction, strength)])


def sphere(
    size: int = 128,
    radius_mm: float = 10.0,
    light_direction=(0.5, -1.0, -0.4),
    strength: float = 1.0,
    camera_direction=(0.0, 0.3, 1.0),
) -> bj.Scene:
    mesh = _sphere(radius_mm)
    return bj.Scene(mesh, framing_camera(mesh, size, camera_direction), [_light(light_direction, strength)])


def torus(
    size: int = 128,
    major_mm: float = 10.0,
    minor_mm: float = 4.0,
    light_direction=(0.3, -1.0, -0.5),
    strength: float = 1.0,
    camera_direction=(0.0, 1.0, 1.2),
) -> bj.Scene:
    """A non-convex shape: concavities and self-shadowing."""
    mesh = _torus(major_mm, minor_mm)
    return bj.Scene(mesh, framing_camera(mesh, size, camera_direction), [_light(light_direction, strength)])


def slab(
    size: int = 128,
    width_mm: float = 30.0,
    thickness_mm: float = 3.0,
    strength: float = 1.0,
    camera_direction=(0.0, 0.25, 1.0),
) -> bj.Scene:
    """A thin slab lit from behind (translucency): the camera sees the unlit front face."""
    mesh = trimesh.creation.box(extents=(width_mm, width_mm, thickness_mm))
    return bj.Scene(
        mesh, framing_camera(mesh, size, camera_direction, margin=0.8), [_light((0.0, 0.0, 1.0), strength)]
    )


SCENES = {"cube": cube, "cylinder": cylinder, "sphere": sphere, "torus": torus, "slab": slab}


def get(name: str, **kwargs) -> bj.Scene:
    """A scene by name (``cube``, ``cylinder``, ``sphere``, ``torus``, ``slab``)."""
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; choose from {sorted(SCENES)}")
    return SCENES[name](**kwargs)
