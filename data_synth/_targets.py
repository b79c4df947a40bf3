"""Synthetic targets: an image, its object mask, per-pixel noise, and what made it.

Backends: ``"bssrdf"`` (this renderer, with more samples and another seed than a fit uses, so the
fit does not commit the inverse crime of reusing its own samples) and ``"mitsuba"`` (Mitsuba 3
volumetric path tracing of the full radiative transfer: the dipole model's own error shows).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import warnings
from pathlib import Path

import numpy as np

import bssrdf_jax as bj
from bssrdf_jax import io

__all__ = ["NoiseModel", "Target", "load_target", "make_target", "parse_noise", "save_target"]


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Sensor noise.  ``kind``: ``"none"``, ``"gaussian"`` (read noise of std ``read_std``) or
    ``"shot"`` (Poisson counts at ``photons`` per unit radiance, plus Gaussian read noise)."""

    kind: str = "none"
    photons: float = 0.0
    read_std: float = 0.0

    def __post_init__(self):
        if self.kind not in ("none", "gaussian", "shot"):
            raise ValueError(f"NoiseModel.kind must be 'none', 'gaussian' or 'shot', got {self.kind!r}")
        if not np.isfinite(self.read_std) or self.read_std < 0:
            raise ValueError(f"NoiseModel.read_std must be >= 0, got {self.read_std}")
        if self.kind == "shot" and (not np.isfinite(self.photons) or self.photons <= 0):
            raise ValueError(f"NoiseModel.photons must be > 0 for shot noise, got {self.photons}")
        if self.kind == "gaussian" and self.read_std <= 0:
            raise ValueError("NoiseModel.read_std must be > 0 for gaussian noise")

    def std(self, clean: np.ndarray) -> np.ndarray:
        """Per-pixel standard deviation of the noise around a clean image, as the likelihood
        uses it.  Shot noise: sqrt(counts) / photons with counts floored at one.  Below one
        expected photon the Gaussian approximation fails: the pixel reads 0 (or 1) counts whether
        it expects 0.3 counts or 1e-30, so a std of sqrt(1e-30) counts would give a zero reading
        an absurd weight (measured: Mitsuba's estimate of a deep skin1 pixel was 1.7e-39, the
        exact value ~1e-9, a residual of 1e13 sigma that decided the fit)."""
        if self.kind == "none":
            return np.zeros_like(clean)
        if self.kind == "gaussian":
            return np.full_like(clean, self.read_std)
        counts = np.maximum(np.asarray(clean) * self.photons, 1.0)
        return np.sqrt(counts / self.photons**2 + self.read_std**2)

    def floored(self, clean: np.ndarray) -> np.ndarray:
        """Where :meth:`std` is the one-count floor rather than the noise's own std (bool, the
        shape of ``clean``): a pixel expecting lambda < 1 photon has a variance of lambda counts,
        below the floor's one, so its squared weighted residual averages lambda, not 1.  A
        goodness-of-fit test leaves these pixels out of its chi^2 (fitting.adequacy)."""
        if self.kind != "shot":
            return np.zeros(np.shape(clean), bool)
        return np.asarray(clean) * self.photons < 1.0

    def sample(self, clean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.kind == "none":
            return clean.copy()
        if self.kind == "gaussian":
            return clean + rng.normal(0.0, self.read_std, clean.shape)
        counts = rng.poisson(np.maximum(clean, 0.0) * self.photons)
        return (
            counts / self.photons + rng.normal(0.0, self.read_std, clean.shape)
            if self.read_std
            else counts / self.photons
        )

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def parse_noise(text: str | None) -> NoiseModel:
    """``none`` | ``gaussian:STD`` | ``shot:PHOTONS[:READ_STD]``."""
    if not text or text == "none":
        return NoiseModel()
    kind, *values = text.split(":")
    try:
        numbers = [float(v) for v in values]
    except ValueError:
        numbers = None
    if numbers is not None:  # NoiseModel's own errors (e.g. photons must be > 0) pass through
        if kind == "gaussian" and len(numbers) == 1:
            return NoiseModel("gaussian", read_std=numbers[0])
        if kind == "shot" and len(numbers) in (1, 2):
            return NoiseModel("shot", photons=numbers[0], read_std=numbers[1] if len(numbers) == 2 else 0.0)
    raise ValueError(f"noise must be none, gaussian:STD or shot:PHOTONS[:READ_STD], got {text!r}")


@dataclasses.dataclass
class Target:
    """A target image with its mask, per-pixel noise std (0 where noiseless) and metadata.

    ``image`` and ``noise_std``: (H, W, 3) float32 linear radiance; ``mask``: (H, W) bool.
    ``noise_floored``: (H, W, 3) bool, True where ``noise_std`` is the shot-noise floor of one
    count (an upper bound, :meth:`NoiseModel.floored`), or None (every std is the noise's own).
    """

    image: np.ndarray
    mask: np.ndarray
    noise_std: np.ndarray
    metadata: dict
    noise_floored: np.ndarray | None = None


def _versions() -> dict:
    out = {}
    for name in ("bssrdf-jax", "jax", "numpy", "trimesh", "mitsuba"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def _material_dict(material: bj.Material) -> dict:
    return {
        "sigma_a_per_mm": np.asarray(material.sigma_a).tolist(),
        "sigma_s_per_mm": np.asarray(material.sigma_s).tolist(),
        "g": np.asarray(material.g).tolist(),
        "eta": float(material.eta),
    }


def light_description(light) -> dict:
    """A light's fields as JSON (an environment map by its file, shape and mean radiance), with
    its text form (``spec``, :func:`bssrdf_jax.parse_light`) where it has one."""
    entry = {"type": type(light).__name__}
    if isinstance(light, bj.EnvironmentLight) and not light.is_constant:
        entry.update(
            source=light.source,
            shape=list(light.radiance.shape),
            scale=light.scale,
            mean_radiance=light.mean_radiance().tolist(),
        )
    else:
        for field in dataclasses.fields(light):
            value = getattr(light, field.name)
            entry[field.name] = (
                value if value is None or isinstance(value, str) else np.asarray(value).tolist()
            )
    try:
        entry["spec"] = light.spec
    except ValueError:  # a map made from an array: no file to name
        pass
    return entry


def scene_description(scene: bj.Scene) -> dict:
    cam = scene.camera
    lights = []
    for light in scene.lights:
        lights.append(light_description(light))
    if isinstance(scene, bj.LayeredScene):
        geometry = {
            "regions": [
                {
                    "name": r.name,
                    "inside": r.inside,
                    "eta": r.eta,
                    "medium": None if r.medium is None else _material_dict(r.medium),
                    "vertices": len(r.mesh.vertices),
                    "faces": len(r.mesh.faces),
                    "area_mm2": float(r.mesh.area),
                }
                for r in scene.regions
            ]
        }
    else:
        geometry = {
            "mesh": {
                "vertices": len(scene.mesh.vertices),
                "faces": len(scene.mesh.faces),
                "area_mm2": float(scene.mesh.area),
            }
        }
    return {
        "camera": {
            "origin": cam.origin.tolist(),
            "target": cam.target.tolist(),
            "up": cam.up.tolist(),
            "fov_deg": cam.fov_deg,
            "width": cam.width,
            "height": cam.height,
        },
        "lights": lights,
        **geometry,
    }


def make_target(
    scene,
    material: bj.Material | None,
    backend: str = "bssrdf",
    noise: NoiseModel | str | None = None,
    seed: int = 0,
    n_samples: int = 131072,
    spp: int = 256,
    passes: int = 16,
    max_depth: int = -1,
    variant: str | None = None,
    progress: bool = True,
    scene_spec: dict | None = None,
    model=bj.models.DEFAULT_MODEL,
) -> Target:
    """Render a synthetic target of ``material`` in ``scene``.

    A :class:`bssrdf_jax.LayeredScene` carries its media (``material`` None) and renders with
    ``"mitsuba"`` or ``"paths"`` (this package's exact walk through the regions,
    :func:`bssrdf_jax.transport.walk_direct`, ``spp`` paths per pixel).  A :class:`bssrdf_jax.Scene`
    renders with ``"paths"`` too (walk seed ``1_000_003 + seed``): behind a smooth dielectric
    under a directional or point light, which Mitsuba's volpath cannot reach, it is the reference.

    Args:
        backend: ``"bssrdf"`` (this renderer; ``n_samples`` surface samples, sample seed
            ``1_000_003 + seed`` so a fit's own samples are never reused) or ``"mitsuba"``
            (volpath, ``spp`` per pass x ``passes``; ``max_depth=2`` gives single scattering only).
        noise: a :class:`NoiseModel` or its text form (``"shot:1e4"``, ``"gaussian:0.01"``).
        seed: seeds the renderer's samples and the noise draw.
        model: the profile model of the ``"bssrdf"`` backend (a name from
            :data:`bssrdf_jax.models.MODELS` or a :class:`bssrdf_jax.models.ProfileModel`).
        scene_spec: how to rebuild the scene (``{"name": "cube", "kwargs": {...}}`` for
            :func:`data_synth.scenes.get`), stored in the metadata so a fit can re-create it.
    Returns:
        a :class:`Target`; the noise std includes the reference renderer's Monte Carlo error.
    """
    noise = parse_noise(noise) if not isinstance(noise, NoiseModel) else noise
    rng = np.random.default_rng(seed)
    mask = None
    mc_std = None
    layered = isinstance(scene, bj.LayeredScene)
    if layered:
        if material is not None:
            raise ValueError("a LayeredScene carries its media: pass material=None")
        if backend not in ("mitsuba", "paths"):
            raise ValueError(f"a LayeredScene renders with backend 'mitsuba' or 'paths', got {backend!r}")
    if backend == "paths":
        from bssrdf_jax.transport import render_direct

        if layered:
            clean, mc_std = render_direct(scene, spp=spp, seed=seed, progress=progress)
        else:  # behind a dielectric under a delta light, where Mitsuba's volpath sees nothing
            if material is None:
                raise ValueError("backend 'paths' of a Scene needs its material")
            walk_seed = 1_000_003 + seed  # never a table's own paths (tables default to seeds 0, 1, ...)
            clean, mc_std = render_direct(
                scene, spp=spp, seed=walk_seed, progress=progress, material=material
            )
        origins, directions = scene.camera.rays()
        outer = scene.outer_mesh if layered else scene.mesh
        mask = (outer.ray.intersects_first(origins, directions) >= 0).reshape(clean.shape[:2])
        settings = {"spp": spp, "seed": seed}
    elif backend == "bssrdf":
        model = bj.models.resolve_model(model)
        sample_seed = 1_000_003 + seed
        prepared = bj.prepare(
            scene,
            eta=float(material.eta),
            n_samples=n_samples,
            seed=sample_seed,
            progress=progress,
            incidence_nodes=model.incidence_nodes,
        )
        clean = np.asarray(bj.render(prepared, material, model=model), dtype=np.float64)
        mask = prepared.mask
        settings = {
            "n_samples": n_samples,
            "sample_seed": sample_seed,
            "model": model.name,
            **prepared.settings_dict(),
        }
    elif backend == "mitsuba":
        from ._mitsuba import render_mitsuba

        if (
            not layered
            and float(material.eta) != 1.0
            and any(isinstance(x, bj.DirectionalLight | bj.PointLight) for x in scene.lights)
        ):
            raise ValueError(
                "the mitsuba backend cannot render directional or point lights through a smooth dielectric "
                f"boundary (eta = {float(material.eta)}): no sampled path reaches a delta light through a delta "
                "interface. Use backend='paths' (this package's walk connects through the boundary), eta = 1 "
                "(index-matched), an EnvironmentLight, a SphereLight or a RectLight."
            )
        clean, mc_std = render_mitsuba(
            scene,
            material,
            spp=spp,
            max_depth=max_depth,
            passes=passes,
            seed=seed,
            variant=variant,
            progress=progress,
        )
        clean = clean.astype(np.float64)
        origins, directions = scene.camera.rays()
        outer = scene.outer_mesh if layered else scene.mesh
        mask = (outer.ray.intersects_first(origins, directions) >= 0).reshape(
            scene.camera.height, scene.camera.width
        )
        import mitsuba as mi

        settings = {
            "spp": spp,
            "passes": passes,
            "max_depth": max_depth,
            "variant": mi.variant(),
            "seed": seed,
        }
    else:
        raise ValueError(f"backend must be 'bssrdf', 'mitsuba' or 'paths', got {backend!r}")
    noisy = noise.sample(clean, rng)
    std = noise.std(clean)
    floored = noise.floored(clean)
    if mc_std is not None:
        std = np.sqrt(std**2 + mc_std.astype(np.float64) ** 2)
    if noise.kind != "none" or mc_std is not None:
        # a pixel whose noise is estimated as exactly 0 (no sample reached it; shot noise of a
        # zero signal) carries no usable weight: it leaves the mask, said in the metadata
        silent = mask & np.any(std <= 0, axis=-1)
        if np.any(silent):
            warnings.warn(
                f"{int(silent.sum())} object pixels have an estimated noise std of 0 and are left out of the mask",
                stacklevel=2,
            )
            mask = mask & ~silent
        settings["pixels_left_out_zero_noise"] = int(silent.sum())
    noisy = np.where(mask[..., None], noisy, 0.0)
    metadata = {
        "material": None if layered else _material_dict(material),
        "scene": scene_description(scene),
        "scene_spec": scene_spec,
        "backend": backend,
        "settings": settings,
        "noise": noise.to_dict(),
        "seed": seed,
        "versions": _versions(),
    }
    return Target(noisy.astype(np.float32), mask, std.astype(np.float32), metadata, floored & mask[..., None])


_FORMAT = "bssrdf-target/2"
# channels per format: /1 (before the floor mask) is still read
_CHANNELS = {
    "bssrdf-target/1": ("R", "G", "B", "mask", "noise_R", "noise_G", "noise_B"),
    "bssrdf-target/2": (
        "R",
        "G",
        "B",
        "mask",
        "noise_R",
        "noise_G",
        "noise_B",
        "floored_R",
        "floored_G",
        "floored_B",
    ),
}


def save_target(target: Target, path) -> Path:
    """Write ``path``.exr (channels R, G, B, mask, noise R, G, B, noise floored R, G, B) and
    ``path``.json (metadata).

    Both are written atomically; the sidecar records the image's shape and a checksum so that
    :func:`load_target` refuses a mismatched pair."""
    path = Path(path)
    floored = (
        np.zeros(target.image.shape, bool)
        if target.noise_floored is None
        else np.asarray(target.noise_floored, bool)
    )
    stack = np.concatenate(
        [
            target.image,
            target.mask[..., None].astype(np.float32),
            target.noise_std,
            floored.astype(np.float32),
        ],
        axis=-1,
    )
    exr = path.with_suffix(".exr")
    io.write_image(exr, stack)
    sidecar = {
        "format": _FORMAT,
        "shape": list(target.image.shape),
        "channels": list(_CHANNELS[_FORMAT]),
        "checksum": float(np.sum(stack, dtype=np.float64)),
        "metadata": target.metadata,
    }
    io.write_json(path.with_suffix(".json"), sidecar)
    return exr


def load_target(path) -> Target:
    """Read a target written by :func:`save_target`; refuses a sidecar that does not match."""
    path = Path(path)
    json_path, exr = path.with_suffix(".json"), path.with_suffix(".exr")
    try:
        sidecar = json.loads(json_path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no target sidecar at {json_path}") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{json_path} is not valid JSON: {error}") from None
    channels = _CHANNELS.get(sidecar.get("format"))
    if channels is None:
        raise ValueError(
            f"{json_path}: unknown format {sidecar.get('format')!r} (known: {', '.join(_CHANNELS)})"
        )
    stack = io.read_image(exr)
    if list(stack.shape[:2]) + [3] != sidecar.get("shape") or stack.shape[2] != len(channels):
        raise ValueError(
            f"{exr} has shape {stack.shape}, but its sidecar says {sidecar.get('shape')} with {len(channels)} channels"
        )
    checksum = float(np.sum(stack, dtype=np.float64))
    if not np.isclose(checksum, sidecar.get("checksum", np.nan), rtol=1e-6, atol=1e-6):
        raise ValueError(
            f"{exr} does not match its sidecar {json_path} (checksum {checksum} vs {sidecar.get('checksum')})"
        )
    floored = stack[..., 7:10] > 0.5 if len(channels) == 10 else None
    return Target(stack[..., :3], stack[..., 3] > 0.5, stack[..., 4:7], sidecar["metadata"], floored)
