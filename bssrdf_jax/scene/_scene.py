"""Scene description: mesh (mm), camera, lights.  Conventions follow Mitsuba 3.

``Camera`` is Mitsuba's ``perspective`` sensor with ``fov_axis="x"`` and ``to_world =
look_at(origin, target, up)``; pixel (0, 0) is the top-left; images are (H, W, 3) float32 linear
radiance.  The lights and their conventions are in :mod:`._lights`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from ._lights import (
    AREA_LIGHTS,
    LIGHTS,
    DirectionalLight,
    EnvironmentLight,
    PointLight,
    RectLight,
    SphereLight,
    _vector,
    parse_light,
)

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "PointLight",
    "RectLight",
    "Scene",
    "SphereLight",
    "open_edge_count",
    "parse_light",
]


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera (Mitsuba ``perspective``, ``fov_axis="x"``).

    Args:
        origin, target, up: look-at frame, mm.
        fov_deg: horizontal field of view in degrees, in (0, 180).
        width, height: image size in pixels (>= 1).
    """

    origin: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov_deg: float
    width: int
    height: int

    def __post_init__(self):
        object.__setattr__(self, "origin", _vector("Camera.origin", self.origin))
        object.__setattr__(self, "target", _vector("Camera.target", self.target))
        object.__setattr__(self, "up", _vector("Camera.up", self.up))
        if not 0.0 < float(self.fov_deg) < 180.0:
            raise ValueError(f"Camera.fov_deg must lie in (0, 180) degrees, got {self.fov_deg}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"Camera.{name} must be a positive integer, got {value}")
            object.__setattr__(self, name, int(value))
        forward = self.target - self.origin
        if np.linalg.norm(forward) == 0:
            raise ValueError("Camera.target must differ from Camera.origin")
        if np.linalg.norm(np.cross(self.up, forward)) < 1e-9 * np.linalg.norm(forward) * max(
            np.linalg.norm(self.up), 1e-300
        ):
            raise ValueError("Camera.up must not be parallel to the viewing direction")

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(left, up, forward) unit vectors of Mitsuba's look_at."""
        forward = self.target - self.origin
        forward = forward / np.linalg.norm(forward)
        left = np.cross(self.up, forward)
        left = left / np.linalg.norm(left)
        return left, np.cross(forward, left), forward

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions through pixel centres, (H*W, 3) each, row-major."""
        left, up, forward = self.frame()
        tan_half = np.tan(np.radians(self.fov_deg) / 2.0)
        aspect = self.width / self.height
        cols = (np.arange(self.width) + 0.5) / self.width
        rows = (np.arange(self.height) + 0.5) / self.height
        x = (1.0 - 2.0 * cols) * tan_half  # +x (left) at column 0
        y = (1.0 - 2.0 * rows) * tan_half / aspect  # +y (up) at row 0
        xx, yy = np.meshgrid(x, y)
        directions = xx[..., None] * left + yy[..., None] * up + forward
        directions = directions.reshape(-1, 3)
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        return np.broadcast_to(self.origin, directions.shape).copy(), directions


def open_edge_count(mesh: trimesh.Trimesh) -> int:
    """Number of edges used by exactly one face (0 for a closed surface)."""
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.sum(counts == 1))


@dataclasses.dataclass(frozen=True)
class Scene:
    """A closed mesh (mm) seen by a camera under lights.  The material is not part of the scene.

    Raises ``ValueError`` for an open mesh (with its open-edge count), no lights, or a camera
    inside the mesh.
    """

    mesh: trimesh.Trimesh
    camera: Camera
    lights: tuple

    def __post_init__(self):
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise TypeError(f"Scene.mesh must be a trimesh.Trimesh, got {type(self.mesh).__name__}")
        if len(self.mesh.faces) == 0:
            raise ValueError("Scene.mesh has no faces")
        open_edges = open_edge_count(self.mesh)
        if open_edges or not self.mesh.is_watertight:
            raise ValueError(
                "Scene.mesh must be a closed (watertight) surface for the BSSRDF; "
                f"it has {open_edges} open edges"
            )
        lights = tuple(self.lights) if isinstance(self.lights, list | tuple) else (self.lights,)
        if not lights:
            raise ValueError("Scene.lights must hold at least one light")
        check_lights(lights, "Scene", [self.mesh])
        object.__setattr__(self, "lights", lights)
        if bool(self.mesh.contains(self.camera.origin[None, :])[0]):
            raise ValueError("Scene.camera.origin is inside the mesh")


def check_lights(lights, owner: str, meshes) -> None:
    """Refuse unknown light types, more than one environment, and area lights that touch or lie
    inside any of the (closed) ``meshes``."""
    for light in lights:
        if not isinstance(light, LIGHTS):
            raise TypeError(f"{owner}.lights: unsupported light {type(light).__name__}")
    if sum(isinstance(light, EnvironmentLight) for light in lights) > 1:
        raise ValueError(f"{owner}.lights may hold at most one EnvironmentLight")
    rng = np.random.default_rng(0)
    for k, light in enumerate(lights):
        if not isinstance(light, AREA_LIGHTS):
            continue
        points, _ = light.surface_points(256, rng)
        if isinstance(light, SphereLight):
            points = np.concatenate([points, light.center[None]])
        for mesh in meshes:
            inside = np.any(mesh.contains(points))
            if isinstance(light, SphereLight) and not inside:
                # a sphere that cuts the surface between the sampled points: the surface's distance
                triangles = mesh.triangles
                closest = trimesh.triangles.closest_point(
                    triangles, np.broadcast_to(light.center, (len(triangles), 3))
                )
                inside = bool(np.min(np.linalg.norm(closest - light.center, axis=1)) <= light.radius)
            if inside:
                raise ValueError(
                    f"{owner}.lights[{k}] ({type(light).__name__}) lies inside or across the object: an "
                    "area light must be outside every mesh of the scene"
                )
