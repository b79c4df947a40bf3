"""Scene description: mesh (mm), camera, lights.  Conventions follow Mitsuba 3.

- ``Camera``: Mitsuba's ``perspective`` sensor with ``fov_axis="x"`` and ``to_world =
  look_at(origin, target, up)``; pixel (0, 0) is the top-left; images are (H, W, 3) float32
  linear radiance.
- ``DirectionalLight``: Mitsuba's ``directional``: ``direction`` is the direction of travel,
  ``irradiance`` is received by a surface facing the beam.
- ``PointLight``: Mitsuba's ``point``: ``intensity`` in W/sr (per unit of radiance units).
- ``EnvironmentLight``: Mitsuba's ``constant``: uniform ``radiance`` from every direction.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

__all__ = [
    "Camera",
    "DirectionalLight",
    "EnvironmentLight",
    "PointLight",
    "Scene",
    "open_edge_count",
    "parse_light",
]


def _vector(name: str, value, size: int = 3) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape == () and size == 3:
        array = np.full(3, float(array))
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    return array


def _color(name: str, value) -> np.ndarray:
    array = _vector(name, value)
    if np.any(array < 0):
        raise ValueError(f"{name} must be >= 0 in every channel, got {array.tolist()}")
    return array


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


@dataclasses.dataclass(frozen=True)
class DirectionalLight:
    """Collimated light travelling along ``direction``; ``irradiance`` (RGB) on a facing surface."""

    direction: np.ndarray
    irradiance: np.ndarray

    def __post_init__(self):
        direction = _vector("DirectionalLight.direction", self.direction)
        if np.linalg.norm(direction) == 0:
            raise ValueError("DirectionalLight.direction must be non-zero")
        object.__setattr__(self, "direction", direction / np.linalg.norm(direction))
        object.__setattr__(self, "irradiance", _color("DirectionalLight.irradiance", self.irradiance))


@dataclasses.dataclass(frozen=True)
class PointLight:
    """Isotropic point light at ``position`` (mm) with radiant ``intensity`` (RGB, W/sr)."""

    position: np.ndarray
    intensity: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "position", _vector("PointLight.position", self.position))
        object.__setattr__(self, "intensity", _color("PointLight.intensity", self.intensity))


@dataclasses.dataclass(frozen=True)
class EnvironmentLight:
    """Constant environment of uniform ``radiance`` (RGB) from every direction."""

    radiance: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "radiance", _color("EnvironmentLight.radiance", self.radiance))


def parse_light(spec: str):
    """A light from its text form (the command line's ``--light``):

    ``dir:DX,DY,DZ[:E]`` (:class:`DirectionalLight`, direction of travel, irradiance E, default 1),
    ``point:X,Y,Z[:I]`` (:class:`PointLight`, mm, intensity I, default 1000) or ``env[:L]``
    (:class:`EnvironmentLight`, radiance L, default 1); E, I, L one number or R,G,B.

    Raises:
        ValueError: naming the part of ``spec`` that is wrong.
    """
    parts = str(spec).split(":")
    kind = parts[0]

    def triple(text, name):
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise ValueError(f"light {spec!r}: {name} must be numbers, got {text!r}") from None
        if len(values) == 1:
            values *= 3
        if len(values) != 3:
            raise ValueError(f"light {spec!r}: {name} needs 1 or 3 numbers")
        return values

    if kind == "dir" and len(parts) in (2, 3):
        return DirectionalLight(
            triple(parts[1], "direction"), triple(parts[2], "irradiance") if len(parts) == 3 else 1.0
        )
    if kind == "point" and len(parts) in (2, 3):
        return PointLight(
            triple(parts[1], "position"), triple(parts[2], "intensity") if len(parts) == 3 else 1000.0
        )
    if kind == "env" and len(parts) in (1, 2):
        return EnvironmentLight(triple(parts[1], "radiance") if len(parts) == 2 else 1.0)
    raise ValueError(f"light {spec!r}: expected dir:DX,DY,DZ[:E], point:X,Y,Z[:I] or env[:L]")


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
        for light in lights:
            if not isinstance(light, DirectionalLight | PointLight | EnvironmentLight):
                raise TypeError(f"unsupported light {type(light).__name__}")
        object.__setattr__(self, "lights", lights)
        if bool(self.mesh.contains(self.camera.origin[None, :])[0]):
            raise ValueError("Scene.camera.origin is inside the mesh")
