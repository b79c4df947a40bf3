"""bssrdf: render translucent materials and recover their coefficients (mm, mm^-1)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

# bssrdf_jax.profiles.MODELS / DEFAULT_MODEL, repeated so that --help does not import JAX
# (tests/test_io_cli.py checks they agree)
MODELS = ("jensen2001", "better_dipole", "pbd")
DEFAULT_MODEL = "pbd"

MESHES = ("cube", "sphere", "cylinder")


def builtin_mesh(name: str):
    """The built-in meshes, in mm: a 20 mm cube, a 10 mm radius sphere, a 16 x 24 mm cylinder."""
    import trimesh

    if name == "cube":
        return trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    if name == "sphere":
        return trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    if name == "cylinder":
        return trimesh.creation.cylinder(radius=8.0, height=24.0, sections=96).apply_transform(
            trimesh.transformations.rotation_matrix(-np.pi / 2, (1, 0, 0))
        )
    raise ValueError(f"unknown mesh {name!r}")


def load_mesh(spec: str):
    import trimesh

    if spec in MESHES:
        return builtin_mesh(spec)
    path = Path(spec)
    if not path.is_file():
        raise SystemExit(f"--mesh: {spec!r} is neither one of {MESHES} nor a mesh file")
    mesh = trimesh.load(path, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh):
        raise SystemExit(f"--mesh: {spec} holds no triangle mesh")
    return mesh


def parse_light(spec: str):
    """``dir:DX,DY,DZ[:E]``, ``point:X,Y,Z[:I]`` or ``env[:L]``; E, I, L scalar or R,G,B."""
    import bssrdf_jax as bj

    parts = spec.split(":")
    kind = parts[0]

    def triple(text, name):
        values = [float(v) for v in text.split(",")]
        if len(values) == 1:
            values *= 3
        if len(values) != 3:
            raise SystemExit(f"--light {spec!r}: {name} needs 1 or 3 numbers")
        return values

    try:
        if kind == "dir" and len(parts) in (2, 3):
            return bj.DirectionalLight(
                triple(parts[1], "direction"), triple(parts[2], "irradiance") if len(parts) == 3 else 1.0
            )
        if kind == "point" and len(parts) in (2, 3):
            return bj.PointLight(
                triple(parts[1], "position"), triple(parts[2], "intensity") if len(parts) == 3 else 1000.0
            )
        if kind == "env" and len(parts) in (1, 2):
            return bj.EnvironmentLight(triple(parts[1], "radiance") if len(parts) == 2 else 1.0)
    except ValueError as error:
        raise SystemExit(f"--light {spec!r}: {error}") from None
    raise SystemExit(f"--light {spec!r}: expected dir:DX,DY,DZ[:E], point:X,Y,Z[:I] or env[:L]")


def default_camera(mesh, size: int, fov_deg: float = 40.0, direction=(1.0, 0.9, 1.3)):
    """A camera looking at the mesh's centre from ``direction``, framing its bounding sphere."""
    import bssrdf_jax as bj

    center = mesh.bounds.mean(axis=0)
    radius = 0.5 * float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    distance = 1.15 * radius / np.sin(np.radians(fov_deg) / 2)
    return bj.Camera(center + distance * direction, center, (0, 1, 0), fov_deg, size, size)


def auto_exposure(image: np.ndarray, mask=None) -> float:
    """Stops that bring the 99th percentile of the covered pixels to 0.9."""
    values = image[mask] if mask is not None else image.reshape(-1, image.shape[-1])
    level = float(np.percentile(values.max(axis=-1), 99)) if values.size else 0.0
    return float(np.log2(0.9 / level)) if level > 0 else 0.0


def _material(name: str):
    from bssrdf_jax import materials

    try:
        return materials.get(name)
    except KeyError as error:
        raise SystemExit(f"--material: {error.args[0]}") from None


def _render(args) -> int:
    import bssrdf_jax as bj
    from bssrdf_jax import io

    material = _material(args.material)
    mesh = load_mesh(args.mesh)
    lights = [parse_light(s) for s in (args.light or ["dir:0,-1,0:1"])]
    scene = bj.Scene(mesh, default_camera(mesh, args.size), lights)
    t0 = time.perf_counter()
    prepared = bj.prepare(
        scene, eta=float(material.eta), n_samples=args.samples, seed=args.seed, n_bins=args.bins
    )
    t1 = time.perf_counter()
    terms = None if args.terms is None else tuple(args.terms.split(","))
    try:
        image = np.asarray(bj.render(prepared, material, terms=terms, mode=args.mode, model=args.model))
    except ValueError as error:
        raise SystemExit(f"bssrdf render: {error}") from None
    t2 = time.perf_counter()
    settings = {
        "material": args.material,
        "sigma_a_per_mm": np.asarray(material.sigma_a).tolist(),
        "sigma_s_per_mm": np.asarray(material.sigma_s).tolist(),
        "g": np.asarray(material.g).tolist(),
        "eta": float(material.eta),
        "mesh": args.mesh,
        "lights": args.light or ["dir:0,-1,0:1"],
        "terms": args.terms,
        "mode": args.mode,
        "model": args.model,
        **prepared.settings_dict(),
    }
    io.write_image(args.out, image, attributes={"bssrdf_settings": json.dumps(settings)})
    if args.png:
        exposure = args.exposure if args.exposure is not None else auto_exposure(image, prepared.mask)
        io.write_image(args.png, image, exposure=exposure)
    print(
        f"prepare {t1 - t0:.1f} s, render (incl. compile) {t2 - t1:.2f} s -> {args.out}"
        + (f", {args.png}" if args.png else "")
    )
    return 0


def _materials(args) -> int:
    from bssrdf_jax import materials

    for name in materials.names():
        m = materials.get(name)
        print(
            f"{name:28s} sigma_a={np.round(np.asarray(m.sigma_a), 6).tolist()} "
            f"sigma_s'={np.round(np.asarray(m.sigma_s_reduced), 6).tolist()} eta={float(m.eta)}"
        )
    return 0


# ---------------- synthetic targets ----------------


def _synth_one(scene_name, material_name, backend, out, args, eta=None, progress=True):
    import bssrdf_jax as bj
    import data_synth

    material = _material(material_name)
    if eta is not None:
        material = bj.Material(material.sigma_a, material.sigma_s, material.g, eta)
    spec = {"name": scene_name, "kwargs": {"size": args.size}}
    scene = data_synth.scenes.get(scene_name, size=args.size)
    if args.environment:
        scene = bj.Scene(scene.mesh, scene.camera, [bj.EnvironmentLight(1.0)])
        spec["environment"] = True
    target = data_synth.make_target(
        scene,
        material,
        backend=backend,
        noise=args.noise,
        seed=args.seed,
        spp=args.spp,
        passes=args.passes,
        n_samples=args.samples,
        progress=progress,
        scene_spec=spec,
        model=args.model,
    )
    target.metadata["material_name"] = material_name
    return data_synth.save_target(target, out), target


# index-matched (eta = 1) so that both backends render the scene's directional light
SUITE_SMALL = [("cube", "marble"), ("cube", "skin1"), ("sphere", "ketchup"), ("cylinder", "wholemilk")]


def _synth(args) -> int:
    from bssrdf_jax import io

    try:
        if args.suite:
            if args.suite != "small":
                raise SystemExit("--suite: only 'small' is defined")
            root = Path(args.out)
            manifest = []
            for scene_name, material_name in SUITE_SMALL:
                for backend in ("bssrdf", "mitsuba"):
                    out = root / f"{material_name}_{scene_name}_{backend}"
                    path, _ = _synth_one(scene_name, material_name, backend, out, args, eta=1.0)
                    manifest.append(
                        {
                            "scene": scene_name,
                            "material": material_name,
                            "eta": 1.0,
                            "backend": backend,
                            "path": str(path),
                        }
                    )
                    print(path)
            (root / "manifest.json").write_text(json.dumps(manifest, indent=2))
            return 0
        path, target = _synth_one(args.scene, args.material, args.backend, Path(args.out), args, eta=args.eta)
    except (ValueError, ImportError) as error:
        raise SystemExit(f"bssrdf synth: {error}") from None
    if args.png:
        io.write_image(args.png, target.image, exposure=auto_exposure(target.image, target.mask))
    print(path)
    return 0


# ---------------- fitting ----------------


def _load_for_fit(args):
    """(target, prepared, scene name) from a saved target or a plain image plus --scene."""
    import bssrdf_jax as bj
    import data_synth

    path = Path(args.target)
    sidecar = path.with_suffix(".json")
    if sidecar.exists():
        target = data_synth.load_target(path)
        spec = target.metadata.get("scene_spec") or {}
        name = args.scene or spec.get("name")
        kwargs = dict(spec.get("kwargs", {}))
        eta = args.eta if args.eta is not None else target.metadata["material"]["eta"]
    else:
        from bssrdf_jax import io

        image = io.read_image(path)[..., :3]
        target = image
        name = args.scene
        kwargs = {"size": image.shape[1]}
        eta = args.eta
    if not name:
        raise SystemExit("the scene is unknown: pass --scene (cube, cylinder, sphere, torus, slab)")
    if eta is None:
        raise SystemExit("eta is unknown: pass --eta")
    scene = data_synth.scenes.get(name, **kwargs)
    if sidecar.exists() and (target.metadata.get("scene_spec") or {}).get("environment"):
        scene = bj.Scene(scene.mesh, scene.camera, [bj.EnvironmentLight(1.0)])
    prepared = bj.prepare(
        scene, eta=float(eta), n_samples=args.samples, n_single_nodes=args.single_nodes, seed=args.seed
    )
    return target, prepared


def _fit(args) -> int:
    import fitting

    target, prepared = _load_for_fit(args)
    result = fitting.fit(target, prepared, solver=args.solver, model=args.model)
    summary = result.summary()
    _write_json(args.out, summary)
    print(json.dumps(summary["material_per_mm"]))
    print(f"stderr: {json.dumps(summary['stderr_per_mm'])}")
    return 0


def _mcmc(args) -> int:
    import fitting

    target, prepared = _load_for_fit(args)
    result = fitting.fit(target, prepared, model=args.model)
    chain = fitting.mcmc(
        target, prepared, result, n_walkers=args.walkers, n_steps=args.steps, seed=args.seed, model=args.model
    )
    out = Path(args.out)
    chain.save(out / "chain.npz")
    chain.corner_plot(out / "corner.png")
    _write_json(
        out / "summary.json",
        {
            "summary": chain.summary,
            "acceptance_fraction": chain.acceptance_fraction,
            "autocorr_time": chain.autocorr_time.tolist(),
            "burn_in": chain.burn_in,
            "thin": chain.thin,
            "seconds": chain.seconds,
            "warnings": chain.warnings,
        },
    )
    print(json.dumps(chain.summary))
    return 0


def _write_json(path, payload):
    import os
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(payload, f, indent=2)
    os.replace(tmp, path)


def _demo(args) -> int:
    from bssrdf_cli.demo import run_demo

    run_demo(Path(args.out), size=args.size, steps=args.steps, model=args.model)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bssrdf", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    render = sub.add_parser("render", help="render a translucent mesh to EXR (and PNG)")
    render.add_argument("--mesh", default="cube", help=f"one of {', '.join(MESHES)} or a mesh file in mm")
    render.add_argument("--material", default="marble", help="a preset name (see `bssrdf materials`)")
    render.add_argument("--size", type=int, default=256, help="image width and height, pixels")
    render.add_argument("--samples", type=int, default=65536, help="surface samples of the diffusion sum")
    render.add_argument("--bins", type=int, default=64, help="radial bins of the accelerated evaluation")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument(
        "--light",
        action="append",
        help="dir:DX,DY,DZ[:E] | point:X,Y,Z[:I] | env[:L] (repeatable); default dir:0,-1,0:1",
    )
    render.add_argument(
        "--terms", default=None, help="comma-separated: diffusion, single (default: every term of the model)"
    )
    render.add_argument("--mode", default="binned", choices=("binned", "exact"))
    render.add_argument("--out", required=True, help="output EXR (linear radiance)")
    render.add_argument("--model", default=DEFAULT_MODEL, choices=MODELS, help="profile model")
    render.add_argument("--png", help="also write an sRGB PNG")
    render.add_argument("--exposure", type=float, help="PNG exposure in stops (default: automatic)")
    render.set_defaults(run=_render)

    synth = sub.add_parser("synth", help="make a synthetic target (image + mask + noise + JSON sidecar)")
    synth.add_argument("--scene", default="cube", help="cube, cylinder, sphere, torus or slab")
    synth.add_argument("--material", default="marble")
    synth.add_argument("--backend", default="bssrdf", choices=("bssrdf", "mitsuba"))
    synth.add_argument("--size", type=int, default=128)
    synth.add_argument("--noise", default="none", help="none | gaussian:STD | shot:PHOTONS[:READ_STD]")
    synth.add_argument("--spp", type=int, default=1024, help="mitsuba samples per pixel per pass")
    synth.add_argument("--passes", type=int, default=4, help="mitsuba passes (their spread is the MC error)")
    synth.add_argument("--samples", type=int, default=131072, help="bssrdf backend surface samples")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--eta", type=float, help="override the preset's relative index (1: index-matched)")
    synth.add_argument("--environment", action="store_true", help="light with a constant environment instead")
    synth.add_argument("--suite", help="'small': several materials x scenes, both backends, with a manifest")
    synth.add_argument(
        "--out", required=True, help="output path (without extension), or a folder with --suite"
    )
    synth.add_argument("--png", help="also write an sRGB PNG of the target")
    synth.add_argument(
        "--model", default=DEFAULT_MODEL, choices=MODELS, help="profile model of the bssrdf backend"
    )
    synth.set_defaults(run=_synth)

    for name, runner, help_text in (
        ("fit", _fit, "least-squares fit of sigma_a, sigma_s to a target"),
        ("mcmc", _mcmc, "MCMC posterior of sigma_a, sigma_s for a target"),
    ):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("target", help="a saved target (path of its .exr/.json) or a plain EXR with --scene")
        p.add_argument("--scene", help="scene of a plain image (cube, cylinder, sphere, torus, slab)")
        p.add_argument("--eta", type=float, help="relative index (default: the target's)")
        p.add_argument("--samples", type=int, default=16384, help="surface samples of the fit's renderer")
        p.add_argument("--single-nodes", type=int, default=16, help="single-scattering nodes per view ray")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--out", required=True)
        p.add_argument("--model", default=DEFAULT_MODEL, choices=MODELS, help="profile model of the fit")
        if name == "fit":
            p.add_argument("--solver", default="lm", choices=("lm", "gauss_newton", "bfgs"))
        else:
            p.add_argument("--walkers", type=int, default=32)
            p.add_argument("--steps", type=int, default=2000)
        p.set_defaults(run=runner)

    demo = sub.add_parser(
        "demo", help="the main job: synthesise a noisy marble cube, fit it, run MCMC, report"
    )
    demo.add_argument("--out", default="demo_out")
    demo.add_argument("--size", type=int, default=96)
    demo.add_argument("--steps", type=int, default=4000)
    demo.add_argument("--model", default=DEFAULT_MODEL, choices=MODELS, help="profile model (target and fit)")
    demo.set_defaults(run=_demo)

    materials = sub.add_parser("materials", help="list the measured material presets (mm^-1)")
    materials.set_defaults(run=_materials)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
