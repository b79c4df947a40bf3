"""Lights, with Mitsuba 3's emitters' conventions and units (one scene renders alike in both).

- :class:`DirectionalLight`: ``directional``; ``direction`` of travel, ``irradiance`` on a surface
  facing the beam.
- :class:`PointLight`: ``point``; ``intensity`` (W/sr: radiance units x mm^2).
- :class:`EnvironmentLight`: ``constant`` (``radiance`` RGB from every direction) or ``envmap``
  (``radiance`` an equirectangular (H, W, 3) image, times ``scale``): row 0 is the +y pole, and
  the image's u runs with ``atan2(d_x, -d_z)``, as in Mitsuba (:meth:`EnvironmentLight.eval`).
- :class:`SphereLight`: a ``sphere`` shape with an ``area`` emitter: uniform ``radiance`` leaving
  its surface outward.
- :class:`RectLight`: a ``rectangle`` shape with an ``area`` emitter: the rectangle ``center +
  s u + t v`` (s, t in [-1, 1]; ``u`` and ``v`` its perpendicular half edges, mm), emitting
  ``radiance`` on the side of ``u x v`` only.

Area lights are black: they absorb what reaches them (Mitsuba: ``diffuse`` of reflectance 0).
Units: mm; radiance in the same (arbitrary) units for every light.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

__all__ = [
    "AREA_LIGHTS",
    "DirectionalLight",
    "EnvironmentLight",
    "PointLight",
    "RectLight",
    "SphereLight",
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


def _text(values) -> str:
    return ",".join(f"{float(v):.9g}" for v in np.atleast_1d(values))


@dataclasses.dataclass(frozen=True, eq=False)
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

    @property
    def spec(self) -> str:
        """The light's text form (:func:`parse_light`)."""
        return f"dir:{_text(self.direction)}:{_text(self.irradiance)}"


@dataclasses.dataclass(frozen=True, eq=False)
class PointLight:
    """Isotropic point light at ``position`` (mm) with radiant ``intensity`` (RGB, W/sr)."""

    position: np.ndarray
    intensity: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "position", _vector("PointLight.position", self.position))
        object.__setattr__(self, "intensity", _color("PointLight.intensity", self.intensity))

    @property
    def spec(self) -> str:
        return f"point:{_text(self.position)}:{_text(self.intensity)}"


def envmap_uv(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba's latitude-longitude coordinates (u, v) in [0, 1) x [0, 1] of unit ``directions``
    (..., 3): u = atan2(d_x, -d_z) / 2 pi (wrapped), v = acos(d_y) / pi."""
    d = np.asarray(directions, np.float64)
    u = np.arctan2(d[..., 0], -d[..., 2]) / (2 * np.pi)
    v = np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi
    return u - np.floor(u), v


def envmap_direction(u, v) -> np.ndarray:
    """The unit direction (..., 3) of latitude-longitude coordinates (inverse of :func:`envmap_uv`)."""
    theta, phi = np.asarray(v) * np.pi, np.asarray(u) * 2 * np.pi
    return np.stack([np.sin(phi) * np.sin(theta), np.cos(theta), -np.cos(phi) * np.sin(theta)], axis=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class EnvironmentLight:
    """Light from infinitely far away in every direction.

    Args:
        radiance: RGB (3,) (or one number): uniform radiance (Mitsuba's ``constant``); or an
            (H, W, 3) equirectangular image, H >= 3, W >= 2 (Mitsuba's ``envmap``, module
            docstring), evaluated bilinearly as Mitsuba does (:meth:`eval`).
        scale: a factor on the radiance (> 0; Mitsuba's ``scale``).
        source: the file an image came from (:meth:`from_file`), kept for descriptions.
    """

    radiance: np.ndarray
    scale: float = 1.0
    source: str | None = None

    def __post_init__(self):
        array = np.asarray(self.radiance, np.float64)
        if array.ndim == 3:
            if array.shape[2] != 3 or array.shape[0] < 3 or array.shape[1] < 2:
                raise ValueError(
                    "EnvironmentLight.radiance as an image must have shape (H, W, 3) with H >= 3 and "
                    f"W >= 2, got {array.shape}"
                )
            if not np.all(np.isfinite(array)) or np.any(array < 0):
                raise ValueError("EnvironmentLight.radiance image must be finite and >= 0 in every pixel")
            array = array.copy()
            array.setflags(write=False)
        else:
            array = _color("EnvironmentLight.radiance", array)
        scale = float(self.scale)
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"EnvironmentLight.scale must be a finite number > 0, got {self.scale}")
        object.__setattr__(self, "radiance", array)
        object.__setattr__(self, "scale", scale)

    @classmethod
    def from_file(cls, path, scale: float = 1.0) -> EnvironmentLight:
        """An environment map from an equirectangular image file (EXR, HDR, ...; OpenImageIO,
        linear values; alpha dropped).  Raises ``ValueError`` naming the file when it cannot be
        read or has the wrong shape."""
        from .. import io

        path = Path(path)
        if not path.is_file():
            raise ValueError(f"environment map {str(path)!r}: no such file")
        try:
            image = io.read_image(path)
        except Exception as error:  # OpenImageIO raises various kinds for damaged files
            raise ValueError(f"environment map {str(path)!r}: cannot read it ({error})") from None
        if image.ndim == 2:
            image = image[..., None]
        if image.shape[2] == 1:
            image = np.repeat(image, 3, axis=2)
        try:
            return cls(np.asarray(image[..., :3], np.float64), scale, str(path))
        except ValueError as error:
            raise ValueError(f"environment map {str(path)!r}: {error}") from None

    @property
    def is_constant(self) -> bool:
        return self.radiance.ndim == 1

    @property
    def texture(self) -> np.ndarray:
        """(H, W + 1, 3) the map times ``scale`` with its first column repeated at the end (the
        periodic seam, as Mitsuba stores it); (1, 2, 3) for a constant."""
        if self.is_constant:
            return np.broadcast_to(self.radiance * self.scale, (1, 2, 3)).copy()
        image = self.radiance * self.scale
        return np.concatenate([image, image[:, :1]], axis=1)

    def eval(self, directions) -> np.ndarray:
        """Radiance (..., 3) arriving from unit ``directions`` (..., 3) (pointing away from the
        scene, toward the sky).  A map is bilinear between texel centres at u = (i + 1/2) / W and
        v = j / (H - 1), Mitsuba 3's ``envmap`` (its ``eval_spectrum``)."""
        directions = np.asarray(directions, np.float64)
        if self.is_constant:
            return np.broadcast_to(self.radiance * self.scale, directions.shape).copy()
        texture = self.texture
        height, width = texture.shape[0], texture.shape[1] - 1
        u, v = envmap_uv(directions)
        x = (u - 0.5 / width) % 1.0 * width
        y = v * (height - 1)
        col = np.minimum(np.floor(x).astype(np.int64), width - 1)
        row = np.minimum(np.floor(y).astype(np.int64), height - 2)
        fx, fy = (x - col)[..., None], (y - row)[..., None]
        top = texture[row, col] * (1 - fx) + texture[row, col + 1] * fx
        bottom = texture[row + 1, col] * (1 - fx) + texture[row + 1, col + 1] * fx
        return top * (1 - fy) + bottom * fy

    def mean_radiance(self) -> np.ndarray:
        """(3,) the radiance averaged over the sphere of directions (the constant itself)."""
        if self.is_constant:
            return self.radiance * self.scale
        directions = _sphere_grid(max(64, 4 * self.radiance.shape[0]))
        return self.eval(directions).mean(axis=0)

    @property
    def spec(self) -> str:
        if self.is_constant:
            return f"env:{_text(self.radiance * self.scale)}"
        if self.source is None:
            raise ValueError("an EnvironmentLight made from an array has no text form: save it to a file")
        return f"envmap:{self.source}" + ("" if self.scale == 1.0 else f":{self.scale:.9g}")


def _sphere_grid(n_theta: int) -> np.ndarray:
    """Directions equally spaced in cos(theta) and phi (equal solid angle each)."""
    cos_t = (np.arange(n_theta) + 0.5) / n_theta * 2 - 1
    phi = (np.arange(2 * n_theta) + 0.5) / (2 * n_theta) * 2 * np.pi
    c, p = np.meshgrid(cos_t, phi, indexing="ij")
    s = np.sqrt(1 - c**2)
    return np.stack([s * np.cos(p), c, s * np.sin(p)], axis=-1).reshape(-1, 3)


@dataclasses.dataclass(frozen=True, eq=False)
class SphereLight:
    """A spherical lamp: ``radiance`` (RGB) leaves every point of its surface outward, uniformly.

    Args:
        center: mm.  radius: mm, > 0.  radiance: RGB >= 0 (one number for grey).
    """

    center: np.ndarray
    radius: float
    radiance: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "center", _vector("SphereLight.center", self.center))
        radius = float(self.radius)
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"SphereLight.radius must be a finite number > 0 mm, got {self.radius}")
        object.__setattr__(self, "radius", radius)
        object.__setattr__(self, "radiance", _color("SphereLight.radiance", self.radiance))

    @property
    def area(self) -> float:
        return 4 * np.pi * self.radius**2

    @property
    def power(self) -> np.ndarray:
        """(3,) the radiant flux it emits: pi L area."""
        return np.pi * self.radiance * self.area

    def surface_points(self, n: int, rng: np.random.Generator):
        """(points (n, 3), outward normals (n, 3)): uniform on the surface, stratified in cos."""
        cos_t = ((np.arange(n) + rng.random(n)) / n) * 2 - 1
        phi = rng.random(n) * 2 * np.pi
        s = np.sqrt(np.maximum(0.0, 1 - cos_t**2))
        normals = np.stack([s * np.cos(phi), s * np.sin(phi), cos_t], axis=1)
        return self.center + self.radius * normals, normals

    def distance(self, origins, directions) -> np.ndarray:
        """(n,) the distance along each unit ray to the sphere's outside (inf: missed)."""
        oc = np.asarray(origins, np.float64) - self.center
        b = np.einsum("ij,ij->i", oc, directions)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius**2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        near = -b - root
        return np.where((disc >= 0) & (c > 0) & (near > 0), near, np.inf)

    @property
    def spec(self) -> str:
        return f"area:sphere:{_text(self.center)}:{self.radius:.9g}:{_text(self.radiance)}"


@dataclasses.dataclass(frozen=True, eq=False)
class RectLight:
    """A rectangular lamp (a window, a softbox): the rectangle ``center + s u + t v`` (s, t in
    [-1, 1]) emitting ``radiance`` (RGB) uniformly from its front, the side of ``u x v``.

    Args:
        center: mm.  u, v: perpendicular half-edge vectors, mm, non-zero.  radiance: RGB >= 0.
    """

    center: np.ndarray
    u: np.ndarray
    v: np.ndarray
    radiance: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "center", _vector("RectLight.center", self.center))
        u, v = _vector("RectLight.u", self.u), _vector("RectLight.v", self.v)
        if np.linalg.norm(u) == 0 or np.linalg.norm(v) == 0:
            raise ValueError("RectLight.u and RectLight.v must be non-zero half edges (mm)")
        if abs(u @ v) > 1e-9 * np.linalg.norm(u) * np.linalg.norm(v):
            raise ValueError(f"RectLight.u and RectLight.v must be perpendicular, got u = {u}, v = {v}")
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "v", v)
        object.__setattr__(self, "radiance", _color("RectLight.radiance", self.radiance))

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def area(self) -> float:
        return 4 * float(np.linalg.norm(self.u) * np.linalg.norm(self.v))

    @property
    def power(self) -> np.ndarray:
        return np.pi * self.radiance * self.area

    def to_world(self) -> np.ndarray:
        """(4, 4) Mitsuba's ``rectangle`` to_world: the [-1, 1]^2 square of the z = 0 plane to this
        rectangle, +z to its front."""
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = self.u, self.v, self.normal, self.center
        return m

    def surface_points(self, n: int, rng: np.random.Generator):
        """(points (n, 3), normals (n, 3)): uniform over the rectangle (jittered grid)."""
        side = int(np.ceil(np.sqrt(n)))
        cells = np.arange(n)
        s = ((cells % side) + rng.random(n)) / side * 2 - 1
        t = ((cells // side) + rng.random(n)) / np.ceil(n / side) * 2 - 1
        points = self.center + s[:, None] * self.u + t[:, None] * self.v
        return points, np.broadcast_to(self.normal, points.shape).copy()

    def distance(self, origins, directions) -> np.ndarray:
        """(n,) the distance along each unit ray to the rectangle (either side; inf: missed)."""
        n = self.normal
        denom = np.asarray(directions, np.float64) @ n
        safe = np.where(np.abs(denom) < 1e-300, 1e-300, denom)
        t = ((self.center - origins) @ n) / safe
        hit = np.asarray(origins) + t[:, None] * directions - self.center
        s = hit @ self.u / (self.u @ self.u)
        q = hit @ self.v / (self.v @ self.v)
        inside = (np.abs(s) <= 1) & (np.abs(q) <= 1) & (t > 0) & (np.abs(denom) > 0)
        return np.where(inside, t, np.inf)

    @property
    def spec(self) -> str:
        return f"area:rect:{_text(self.center)}:{_text(self.u)}:{_text(self.v)}:{_text(self.radiance)}"


AREA_LIGHTS = (SphereLight, RectLight)
LIGHTS = (DirectionalLight, PointLight, EnvironmentLight, SphereLight, RectLight)


def parse_light(spec: str):
    """A light from its text form (the command line's ``--light``; each light's ``spec``):

    - ``dir:DX,DY,DZ[:E]``: :class:`DirectionalLight` (direction of travel, irradiance E, default 1);
    - ``point:X,Y,Z[:I]``: :class:`PointLight` (mm, intensity I, default 1000);
    - ``env[:L]``: a constant :class:`EnvironmentLight` (radiance L, default 1);
    - ``envmap:FILE[:SCALE]``: an :class:`EnvironmentLight` from an equirectangular image;
    - ``area:sphere:X,Y,Z:R[:L]``: a :class:`SphereLight` (centre, radius mm, radiance L, default 1);
    - ``area:rect:CX,CY,CZ:UX,UY,UZ:VX,VY,VZ[:L]``: a :class:`RectLight` (centre, half edges mm,
      radiance L toward u x v, default 1).

    E, I, L: one number or R,G,B.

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

    def number(text, name):
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"light {spec!r}: {name} must be a number, got {text!r}") from None

    try:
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
        if kind == "envmap" and len(parts) >= 2:
            # a Windows drive letter or a path with colons: the scale is a trailing number only
            path, scale = ":".join(parts[1:]), 1.0
            head, _, tail = path.rpartition(":")
            if head and _is_number(tail):
                path, scale = head, float(tail)
            return EnvironmentLight.from_file(path, scale)
        if kind == "area" and len(parts) >= 2 and parts[1] == "sphere" and len(parts) in (4, 5):
            return SphereLight(
                triple(parts[2], "centre"),
                number(parts[3], "radius"),
                triple(parts[4], "radiance") if len(parts) == 5 else 1.0,
            )
        if kind == "area" and len(parts) >= 2 and parts[1] == "rect" and len(parts) in (5, 6):
            return RectLight(
                triple(parts[2], "centre"),
                triple(parts[3], "u half edge"),
                triple(parts[4], "v half edge"),
                triple(parts[5], "radiance") if len(parts) == 6 else 1.0,
            )
    except ValueError as error:
        message = str(error)
        known = message.startswith(("light ", "environment map"))
        raise ValueError(message if known else f"light {spec!r}: {message}") from None
    raise ValueError(
        f"light {spec!r}: expected dir:DX,DY,DZ[:E], point:X,Y,Z[:I], env[:L], envmap:FILE[:SCALE], "
        "area:sphere:X,Y,Z:R[:L] or area:rect:CX,CY,CZ:UX,UY,UZ:VX,VY,VZ[:L]"
    )


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
