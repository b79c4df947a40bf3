"""Scenes in mm: the seed's marble cube and glass of milk, a sphere, a torus, a back-lit slab; and
layered objects: the glass of milk with real glass, a sphere of two layers.

Each function returns a :class:`bssrdf_jax.Scene` (or :class:`bssrdf_jax.LayeredScene`) with a
sensible camera and lights.
"""

from __future__ import annotations

import numpy as np
import trimesh

import bssrdf_jax as bj

__all__ = [
    "LAYERED",
    "MESHES",
    "SCENES",
    "cube",
    "cylinder",
    "framing_camera",
    "get",
    "glass_of_milk",
    "layered_from_spec",
    "mesh",
    "relit",
    "slab",
    "softbox",
    "sphere",
    "torus",
    "two_layer_sphere",
    "window_environment",
]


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


def softbox(mesh, toward=(1.0, 1.2, 0.0), distance: float = 0.8, half_edge: float = 0.9, radiance=1.0):
    """A square :class:`bssrdf_jax.RectLight` facing the mesh's centre from ``toward``: its centre
    ``distance`` bounding radii beyond the bounding sphere, its half edge ``half_edge`` bounding
    radii (the default subtends about 1 sr from the centre: light that varies across the object,
    bright enough for a path that leaves through a dielectric to find it).

    The default direction lies about 45 degrees from :func:`framing_camera`'s, above and to its
    side: it lights two of the faces a cube shows the camera and grazes the third, and it hides
    none of the default scenes' pixels from the camera (the earlier default, (0.3, 1, 0.6), sat
    between the camera and a cube and hid 284 of its 393 pixels at 32 px)."""
    center = mesh.bounds.mean(axis=0)
    radius = 0.5 * float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    axis = np.asarray(toward, float) / np.linalg.norm(toward)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, axis)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)  # u x v = -axis: the front faces the object
    return bj.RectLight(
        center + axis * radius * (1 + distance), half_edge * radius * u, -half_edge * radius * v, radiance
    )


def window_environment(
    height: int = 64,
    width: int = 128,
    sky: float = 0.2,
    window: float = 8.0,
    center_deg=(40.0, 30.0),
    size_deg=(40.0, 30.0),
) -> bj.EnvironmentLight:
    """An equirectangular :class:`bssrdf_jax.EnvironmentLight` of a dim uniform ``sky`` with one
    bright rectangular ``window`` (radiance), centred at (azimuth, elevation) ``center_deg`` (Mitsuba's
    envmap angles: azimuth atan2(d_x, -d_z), elevation above the horizon, +y up) and ``size_deg``
    wide and tall: light from one side, as through a window."""
    v = (np.arange(height) / (height - 1))[:, None]
    u = ((np.arange(width) + 0.5) / width)[None, :]
    azimuth = np.degrees(u * 2 * np.pi)
    elevation = 90.0 - np.degrees(v * np.pi)
    offset = (azimuth - center_deg[0] + 180.0) % 360.0 - 180.0
    inside = (np.abs(offset) <= size_deg[0] / 2) & (np.abs(elevation - center_deg[1]) <= size_deg[1] / 2)
    image = np.where(inside, window, sky)[..., None] * np.ones(3)
    return bj.EnvironmentLight(image)


def relit(scene, lights):
    """``scene`` (a :class:`bssrdf_jax.Scene` or :class:`bssrdf_jax.LayeredScene`) under other lights."""
    lights = list(lights) if isinstance(lights, list | tuple) else [lights]
    if isinstance(scene, bj.LayeredScene):
        return bj.LayeredScene(scene.regions, scene.camera, lights)
    return bj.Scene(scene.mesh, scene.camera, lights)


def get(name: str, **kwargs):
    """A scene by name (``cube``, ``cylinder``, ``sphere``, ``torus``, ``slab``; layered:
    ``glass_of_milk``, ``two_layer_sphere``)."""
    if name in LAYERED:
        return LAYERED[name](**kwargs)
    if name not in SCENES:
        raise KeyError(f"unknown scene {name!r}; choose from {sorted(SCENES) + sorted(LAYERED)}")
    return SCENES[name](**kwargs)


def glass_of_milk(
    size: int = 64,
    milk: bj.Material | None = None,
    radius_mm: float = 8.0,
    height_mm: float = 24.0,
    wall_mm: float = 1.0,
    glass_eta: float = 1.5,
    radiance: float = 1.0,
    camera_direction=(0.0, 0.6, 1.0),
) -> bj.LayeredScene:
    """The seed's glass of milk with real glass: a closed clear glass cylinder (index
    ``glass_eta``) of wall ``wall_mm`` around a milk cylinder (default: Narasimhan et al.'s
    lowfat milk, index 1.33, g 0), under a uniform environment of ``radiance`` (a delta light
    cannot be seen through glass)."""
    if milk is None:
        milk = bj.materials.get("Lowfat Milk")
    if not 0 < wall_mm < min(radius_mm, height_mm / 2):
        raise ValueError(f"wall_mm must lie in (0, {min(radius_mm, height_mm / 2)}) mm, got {wall_mm}")
    glass = _upright_cylinder(radius_mm, height_mm)
    inner = _upright_cylinder(radius_mm - wall_mm, height_mm - 2 * wall_mm)
    regions = [
        bj.Region("glass", glass, None, eta=glass_eta),
        bj.Region("milk", inner, milk, inside="glass"),
    ]
    return bj.LayeredScene(
        regions, framing_camera(glass, size, camera_direction), [bj.EnvironmentLight(radiance)]
    )


def two_layer_sphere(
    size: int = 64,
    outer: bj.Material | None = None,
    core: bj.Material | None = None,
    radius_mm: float = 10.0,
    thickness_mm: float = 1.0,
    light_direction=(0.5, -1.0, -0.4),
    strength: float = 1.0,
    environment: float | None = None,
    camera_direction=(0.0, 0.3, 1.0),
) -> bj.LayeredScene:
    """A sphere of two layers: an outer layer of ``thickness_mm`` (default: skin1) over a core
    (default: skin2), both at eta 1.3.  Lit by a directional light when every index is 1
    (``outer`` and ``core`` with eta 1), else (or with ``environment``) by a uniform environment
    of that radiance (default 1)."""
    outer = bj.materials.get("Skin1") if outer is None else outer
    core = bj.materials.get("Skin2") if core is None else core
    if not 0 < thickness_mm < radius_mm:
        raise ValueError(f"thickness_mm must lie in (0, {radius_mm}) mm, got {thickness_mm}")
    shell = _sphere(radius_mm)
    inner = _sphere(radius_mm - thickness_mm)
    regions = [bj.Region("outer", shell, outer), bj.Region("core", inner, core, inside="outer")]
    matched = float(np.asarray(outer.eta)) == 1.0 and float(np.asarray(core.eta)) == 1.0
    if environment is not None or not matched:
        lights = [bj.EnvironmentLight(1.0 if environment is None else environment)]
    else:
        lights = [_light(light_direction, strength)]
    return bj.LayeredScene(regions, framing_camera(shell, size, camera_direction), lights)


LAYERED = {"glass_of_milk": glass_of_milk, "two_layer_sphere": two_layer_sphere}


def _spec_material(value, where: str) -> bj.Material:
    if isinstance(value, str):
        try:
            return bj.materials.get(value)
        except KeyError as error:
            raise ValueError(f"{where}: {error.args[0]}") from None
    if not isinstance(value, dict):
        raise ValueError(
            f"{where} must be a preset name or {{'sigma_a': ..., 'sigma_s': ..., 'g': ..., 'eta': ...}}"
        )
    unknown = set(value) - {"preset", "sigma_a", "sigma_s", "g", "eta"}
    if unknown:
        raise ValueError(
            f"{where}: unknown keys {sorted(unknown)} (allowed: preset, sigma_a, sigma_s, g, eta; mm^-1)"
        )
    if "preset" in value:
        base = _spec_material(value["preset"], where)
        sigma_a, sigma_s, g, eta = base.sigma_a, base.sigma_s, base.g, base.eta
    else:
        for key in ("sigma_a", "sigma_s"):
            if key not in value:
                raise ValueError(f"{where} needs {key} (mm^-1) or a preset")
        sigma_a, sigma_s, g, eta = None, None, 0.0, 1.0
    try:
        return bj.Material(
            value.get("sigma_a", sigma_a),
            value.get("sigma_s", sigma_s),
            value.get("g", np.asarray(g).tolist() if g is not None else 0.0),
            value.get("eta", float(np.asarray(eta))),
        )
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


def _spec_mesh(entry: dict, where: str) -> trimesh.Trimesh:
    spec = entry.get("mesh")
    if spec in MESHES:
        result = mesh(spec)
    elif isinstance(spec, str):
        try:
            result = trimesh.load(spec, force="mesh")
        except Exception as error:  # trimesh raises many kinds for unreadable files
            raise ValueError(
                f"{where}.mesh: {spec!r} is neither one of {sorted(MESHES)} nor a readable mesh file ({error})"
            ) from None
        if not isinstance(result, trimesh.Trimesh) or len(result.faces) == 0:
            raise ValueError(f"{where}.mesh: {spec} holds no triangle mesh")
    else:
        raise ValueError(f"{where}.mesh must be one of {sorted(MESHES)} or a mesh file path (mm)")
    scale = np.asarray(entry.get("scale", 1.0), np.float64)
    if scale.shape not in ((), (3,)) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
        raise ValueError(f"{where}.scale must be a positive number or three, got {entry.get('scale')}")
    translate = np.asarray(entry.get("translate", (0.0, 0.0, 0.0)), np.float64)
    if translate.shape != (3,) or not np.all(np.isfinite(translate)):
        raise ValueError(f"{where}.translate must be three numbers (mm), got {entry.get('translate')}")
    matrix = np.diag(np.append(np.broadcast_to(scale, (3,)), 1.0))
    matrix[:3, 3] = translate
    result = result.copy()
    result.apply_transform(matrix)
    return result


def layered_from_spec(spec: dict, size: int = 64) -> bj.LayeredScene:
    """A :class:`bssrdf_jax.LayeredScene` from its JSON form (what ``bssrdf --layers`` reads).

    Either a built-in, ``{"scene": "glass_of_milk" | "two_layer_sphere", "kwargs": {...}}``, or
    Mitsuba-like nested shapes::

        {"regions": [
            {"name": "glass", "mesh": "cylinder", "eta": 1.5},
            {"name": "milk", "mesh": "cylinder", "scale": [0.875, 0.917, 0.875],
             "inside": "glass", "material": "lowfat milk"}],
         "lights": ["env:1"], "camera_direction": [0, 0.6, 1], "fov_deg": 40}

    Each region: ``mesh`` (a built-in name or a mesh file, mm; then ``scale`` and ``translate``
    mm), ``inside`` (the enclosing region), and ``material`` (a preset name, or ``sigma_a``,
    ``sigma_s`` mm^-1, ``g``, ``eta`` relative to air; or ``{"preset": ..., "sigma_a": ...}``)
    or, for clear glass, only ``eta``.  ``lights``: the command line's light strings (default
    ``env:1``).

    Raises:
        ValueError: naming the entry and field that is wrong.
    """
    if not isinstance(spec, dict):
        raise ValueError("a layered scene must be a JSON object with 'regions' or 'scene'")
    if "scene" in spec:
        name = spec["scene"]
        if name not in LAYERED:
            raise ValueError(f"layered scene {name!r} is not built in; choose from {sorted(LAYERED)}")
        kwargs = dict(spec.get("kwargs", {}))
        kwargs.setdefault("size", size)
        for key in ("milk", "outer", "core"):
            if key in kwargs and not isinstance(kwargs[key], bj.Material):
                kwargs[key] = _spec_material(kwargs[key], f"kwargs.{key}")
        try:
            return LAYERED[name](**kwargs)
        except TypeError as error:
            raise ValueError(f"layered scene {name!r}: {error}") from None
    unknown = set(spec) - {"regions", "lights", "camera_direction", "fov_deg", "size"}
    if unknown:
        raise ValueError(
            f"unknown keys {sorted(unknown)} (allowed: regions, lights, camera_direction, fov_deg, size)"
        )
    entries = spec.get("regions")
    if not isinstance(entries, list) or not entries:
        raise ValueError("'regions' must be a non-empty list")
    regions = []
    for k, entry in enumerate(entries):
        where = f"regions[{k}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where} must be an object")
        unknown = set(entry) - {"name", "mesh", "scale", "translate", "inside", "material", "eta"}
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
        if "name" not in entry:
            raise ValueError(f"{where} needs a name")
        medium = (
            None if entry.get("material") is None else _spec_material(entry["material"], f"{where}.material")
        )
        if medium is not None and "eta" in entry:
            medium = bj.Material(medium.sigma_a, medium.sigma_s, medium.g, entry["eta"])
        try:
            regions.append(
                bj.Region(
                    str(entry["name"]),
                    _spec_mesh(entry, where),
                    medium,
                    inside=entry.get("inside"),
                    eta=None if medium is not None else entry.get("eta"),
                )
            )
        except (TypeError, ValueError) as error:
            raise ValueError(f"{where}: {error}") from None
    size = int(spec.get("size", size))
    outer = [r.mesh for r in regions if r.inside is None]
    frame = outer[0] if len(outer) == 1 else trimesh.util.concatenate(outer)
    camera = framing_camera(
        frame, size, spec.get("camera_direction", (0.0, 0.6, 1.0)), float(spec.get("fov_deg", 40.0))
    )
    lights = [bj.parse_light(text) for text in spec.get("lights", ["env:1"])]
    return bj.LayeredScene(regions, camera, lights)
