"""The independent reference renderer: Mitsuba 3 volumetric path tracing of the same scene.

Conventions map one to one (see ``bssrdf_jax.scene._lights``): ``perspective`` sensor with
``fov_axis="x"`` and ``look_at``; ``directional.irradiance``; ``point.intensity``;
``constant.radiance``; ``envmap`` (the image as a bitmap, ``scale``); a ``sphere`` or a
``rectangle`` (``to_world``) with an ``area`` emitter's ``radiance`` and a black ``diffuse`` BSDF.  The object is a homogeneous medium (sigma_t, albedo, HG phase) inside a
``null`` boundary for eta = 1 or a smooth ``dielectric`` for eta != 1.  A
:class:`bssrdf_jax.LayeredScene` maps to Mitsuba's nested media: one shape per region, its BSDF a
``dielectric`` with the region's index inside and the enclosing region's outside (``null`` where
they are equal), its ``interior`` the region's medium and its ``exterior`` the enclosing one's.
"""

from __future__ import annotations

import glob
import os
import tempfile

import numpy as np

import bssrdf_jax as bj

INSTALL_HINT = (
    "the mitsuba backend needs Mitsuba 3: pip install 'bssrdf-jax[reference]' (or pip install mitsuba). "
    "Its llvm_ad_rgb variant needs a recent libLLVM: on Debian, apt-get install libllvm19 and "
    "export DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM-19.so; without it scalar_rgb is used."
)


# volpath's Russian roulette (by default from depth 5) survives with min(max(throughput), 0.95): in
# a medium of albedo ~1 the survivors' weights grow by albedo / 0.95 per scattering and the estimate
# is so heavy-tailed that it converges from below.  Measured against Chandrasekhar's exact
# reflection of a 400 mfp cube at albedo 0.999 (tests/test_transport.py's set-up, 16 x 8192 spp):
# 4.8% and 2.6% low at views of 30 and 60 degrees, with pass-spread errors of 0.6% and 1.6%; with
# roulette off, +0.6% and +0.7% (16 x 256 spp, errors 0.2%).  On the 20 mm marble cube (G, 32 px,
# 8 x 1024 spp) roulette off costs 5.3x the time for a 6x smaller error.  So roulette stays off:
# paths end by absorption weights and escape, and their weights never exceed 1.
RR_DEPTH = 2**30


def _find_llvm() -> str | None:
    path = os.environ.get("DRJIT_LIBLLVM_PATH")
    if path and os.path.exists(path):
        return path
    for candidate in sorted(glob.glob("/usr/lib/x86_64-linux-gnu/libLLVM-1[89]*.so*"), reverse=True):
        return candidate
    return None


def load_mitsuba(variant: str | None = None):
    """Import mitsuba and select ``variant`` (default: llvm_ad_rgb when a recent libLLVM is found,
    else scalar_rgb).  Raises ImportError with install instructions when it is missing."""
    if variant is None:
        llvm = _find_llvm()
        if llvm:
            os.environ.setdefault("DRJIT_LIBLLVM_PATH", llvm)
            variant = "llvm_ad_rgb"
        else:
            variant = "scalar_rgb"
    try:
        import mitsuba as mi
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    try:
        mi.set_variant(variant)
    except Exception:
        if variant == "scalar_rgb":
            raise
        mi.set_variant("scalar_rgb")
    return mi


def _rgb(value):
    return {"type": "rgb", "value": [float(v) for v in np.asarray(value)]}


def _medium(material: bj.Material) -> dict:
    sigma_t = np.asarray(material.sigma_t, float)
    albedo = np.asarray(material.albedo, float)
    g = np.asarray(material.g, float)
    if np.ptp(g) > 0:
        raise ValueError("the mitsuba backend supports one HG g for all channels")
    scale = float(np.max(sigma_t))  # RGB textures must lie in [0, 1]: carry the magnitude in scale
    return {
        "type": "homogeneous",
        "scale": scale,
        "sigma_t": _rgb(sigma_t / scale),
        "albedo": _rgb(albedo),
        "phase": {"type": "hg", "g": float(g[0])},
    }


def _layered_shapes(scene: bj.LayeredScene, mesh_paths: dict) -> dict:
    """One Mitsuba shape per region: nested dielectrics with interior and exterior media."""
    shapes = {}
    for k, region in enumerate(scene.regions):
        parent = None if region.inside is None else scene.region(region.inside)
        eta_out = 1.0 if parent is None else parent.eta
        if region.eta == eta_out:
            bsdf = {"type": "null"}
        else:
            bsdf = {"type": "dielectric", "int_ior": float(region.eta), "ext_ior": float(eta_out)}
        shape = {"type": "ply", "filename": mesh_paths[region.name], "face_normals": True, "bsdf": bsdf}
        if region.medium is not None:
            shape["interior"] = _medium(region.medium)
        if parent is not None and parent.medium is not None:
            shape["exterior"] = _medium(parent.medium)
        shapes[f"region{k}"] = shape
    return shapes


def scene_dict(scene, material, mesh_path, max_depth: int, spp: int, seed: int = 0):
    """The Mitsuba scene dictionary equivalent to ``scene`` with ``material`` (a
    :class:`bssrdf_jax.LayeredScene`: ``material`` None and ``mesh_path`` a dict of each
    region's mesh file)."""
    cam = scene.camera
    import mitsuba as mi

    if isinstance(scene, bj.LayeredScene):
        objects = _layered_shapes(scene, mesh_path)
    elif isinstance(material, bj.Material):
        medium = _medium(material)
        eta = float(material.eta)
        bsdf = {"type": "null"} if eta == 1.0 else {"type": "dielectric", "int_ior": eta, "ext_ior": 1.0}
        objects = {
            "object": {
                "type": "ply",
                "filename": mesh_path,
                "face_normals": True,
                "bsdf": bsdf,
                "interior": medium,
            }
        }
    else:
        bsdf = {"type": "diffuse", "reflectance": _rgb(material)}
        objects = {"object": {"type": "ply", "filename": mesh_path, "face_normals": True, "bsdf": bsdf}}
    d = {
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": int(max_depth), "rr_depth": int(RR_DEPTH)},
        "sensor": {
            "type": "perspective",
            "fov": float(cam.fov_deg),
            "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(
                origin=[float(v) for v in cam.origin],
                target=[float(v) for v in cam.target],
                up=[float(v) for v in cam.up],
            ),
            "film": {
                "type": "hdrfilm",
                "width": cam.width,
                "height": cam.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
            },
            "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
        },
        **objects,
    }
    for i, light in enumerate(scene.lights):
        if isinstance(light, bj.DirectionalLight):
            d[f"light{i}"] = {
                "type": "directional",
                "direction": [float(v) for v in light.direction],
                "irradiance": _rgb(light.irradiance),
            }
        elif isinstance(light, bj.PointLight):
            d[f"light{i}"] = {
                "type": "point",
                "position": [float(v) for v in light.position],
                "intensity": _rgb(light.intensity),
            }
        elif isinstance(light, bj.SphereLight):
            d[f"light{i}"] = {
                "type": "sphere",
                "center": [float(v) for v in light.center],
                "radius": float(light.radius),
                "emitter": {"type": "area", "radiance": _rgb(light.radiance)},
                "bsdf": _BLACK,
            }
        elif isinstance(light, bj.RectLight):
            d[f"light{i}"] = {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f(light.to_world().tolist()),
                "emitter": {"type": "area", "radiance": _rgb(light.radiance)},
                "bsdf": _BLACK,
            }
        elif light.is_constant:
            d[f"light{i}"] = {"type": "constant", "radiance": _rgb(light.radiance * light.scale)}
        else:
            d[f"light{i}"] = {
                "type": "envmap",
                "bitmap": mi.Bitmap(np.ascontiguousarray(light.radiance, np.float32)),
                "scale": float(light.scale),
            }
    return d


# an area light's shape is black: it absorbs what reaches it (Mitsuba's default is diffuse 0.5)
_BLACK = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}


def _grey(material: bj.Material, c: int) -> bj.Material:
    """Channel ``c``'s coefficients in all three channels."""
    return bj.Material(
        np.full(3, float(material.sigma_a[c])),
        np.full(3, float(material.sigma_s[c])),
        float(np.asarray(material.g)[c]),
        float(material.eta),
    )


def render_mitsuba(
    scene,
    material=None,
    spp: int = 256,
    max_depth: int = -1,
    passes: int = 1,
    seed: int = 0,
    variant: str | None = None,
    progress: bool = False,
    per_channel: bool | None = None,
):
    """Render ``scene`` with Mitsuba 3 ``volpath``; returns (mean image (H, W, 3), per-pixel
    standard error of the mean (H, W, 3) estimated from the passes, or None for one pass).

    ``per_channel`` (None: whenever the medium's sigma_t or albedo differ between channels):
    render each channel with a grey medium of that channel's coefficients.  volpath does no
    spectral MIS (mitsuba3 issue #1846): with a chromatic medium each path follows one channel's
    extinction and the others are reweighted, and the estimate is heavy-tailed.  Measured on the
    32 px marble cube, 8 x 1024 spp (with volpath's default roulette): its chromatic render was
    1.6% (R) and 2.6% (B) below the grey renders of the same channels, with pass-spread errors
    of about 1%, and volpathmis differed again by +1.8% (R) and -1.8% (B).  Roulette is off
    here (``RR_DEPTH``).

    The error is the spread of independent passes: with p passes it has p - 1 degrees of
    freedom, so use many short passes (16 gives z-scores within 7% of a normal spread; 4 gave
    t-distributed z-scores of std 1.7).  Mitsuba's own per-pixel moments would be steadier, but
    its ``moment`` integrator records them in XYZ in the RGB variants, and the RGB variance needs
    the cross moments it does not keep.

    A :class:`bssrdf_jax.LayeredScene` carries its media: ``material`` must be None, and
    ``per_channel`` (None: whenever any region's medium is chromatic) renders each channel with
    every medium grey in that channel's coefficients.

    Args:
        spp: samples per pixel of each pass.
        max_depth: volpath depth (-1: unbounded; 2: single scattering only with a null boundary).
        passes: independent passes (their seeds hashed from ``seed``, so that different seeds
            share no pass); their spread gives the Monte Carlo error.
    """
    if isinstance(scene, bj.LayeredScene):
        if material is not None:
            raise ValueError("a LayeredScene carries its media: pass material=None")
        media = [r.medium for r in scene.regions if r.medium is not None]
        chromatic = any(np.ptp(np.asarray(m.sigma_t)) > 0 or np.ptp(np.asarray(m.albedo)) > 0 for m in media)
        if per_channel is None:
            per_channel = chromatic
        if per_channel:
            means, errors = [], []
            for c in range(3):
                grey = scene
                for r in scene.regions:
                    if r.medium is not None:
                        grey = grey.with_medium(r.name, _grey(r.medium, c))
                mean, err = render_mitsuba(
                    grey, None, spp, max_depth, passes, seed + 7919 * c, variant, progress, per_channel=False
                )
                means.append(mean[..., c])
                errors.append(None if err is None else err[..., c])
            stderr = None if errors[0] is None else np.stack(errors, -1)
            return np.stack(means, -1), stderr
    elif isinstance(material, bj.Material):
        sigma_t = np.asarray(material.sigma_t, float)
        albedo = np.asarray(material.albedo, float)
        chromatic = bool(np.ptp(sigma_t) > 0 or np.ptp(albedo) > 0)
        if per_channel is None:
            per_channel = chromatic
        if per_channel:
            means, errors = [], []
            for c in range(3):
                grey = _grey(material, c)
                mean, err = render_mitsuba(
                    scene, grey, spp, max_depth, passes, seed + 7919 * c, variant, progress, per_channel=False
                )
                means.append(mean[..., c])
                errors.append(None if err is None else err[..., c])
            stderr = None if errors[0] is None else np.stack(errors, -1)
            return np.stack(means, -1), stderr
    mi = load_mitsuba(variant)
    from tqdm.auto import tqdm

    with tempfile.TemporaryDirectory() as tmp:
        if isinstance(scene, bj.LayeredScene):
            path = {}
            for k, region in enumerate(scene.regions):
                path[region.name] = os.path.join(tmp, f"region{k}.ply")
                region.mesh.export(path[region.name])
        else:
            path = os.path.join(tmp, "mesh.ply")
            scene.mesh.export(path)
        images = []
        # per-pass seeds hashed from ``seed``: seed + k made the passes of seeds s and s + 1
        # share all but one pass (two "independent" targets nearly the same image)
        pass_seeds = np.random.SeedSequence(int(seed)).generate_state(passes, np.uint32)
        for k in tqdm(range(passes), desc="mitsuba passes", disable=not progress, leave=False):
            pass_seed = int(pass_seeds[k])
            loaded = mi.load_dict(scene_dict(scene, material, path, max_depth, spp, pass_seed))
            images.append(np.array(mi.render(loaded, seed=pass_seed), dtype=np.float64)[..., :3])
    stack = np.stack(images)
    mean = stack.mean(axis=0)
    stderr = stack.std(axis=0, ddof=1) / np.sqrt(passes) if passes > 1 else None
    return mean.astype(np.float32), None if stderr is None else stderr.astype(np.float32)
