"""bssrdf: render translucent materials and recover their coefficients (mm, mm^-1)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


class UsageError(Exception):
    """Bad usage: reported in one line, exit status 2, no traceback."""


def _positive_int(low: int = 1, high: int | None = None):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"must be an integer {allowed}, got {value}")
        return value

    return parse


def _finite_float(low: float | None = None):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not np.isfinite(value) or (low is not None and value < low):
            raise argparse.ArgumentTypeError(
                f"must be a finite number{'' if low is None else f' >= {low}'}, got {text}"
            )
        return value

    return parse


def _check_writable(path: str, flag: str) -> None:
    """An output's folder, checked before any work (bssrdf_jax.io's check, with the flag named)."""
    from bssrdf_jax import io

    try:
        io.check_writable(path)
    except OSError as error:
        raise UsageError(f"{flag}: {error}") from None


def _check_suffix(path: str | None, suffixes: tuple, flag: str) -> None:
    if path is not None and Path(path).suffix.lower() not in suffixes:
        raise UsageError(f"{flag} must end in {' or '.join(suffixes)}, got {path!r}")


# exact transport in the scene's own mesh (bssrdf_jax.trace_paths), not a profile model
OWN_SHAPE = "own-shape"


def _model(name: str, own_shape: bool = False):
    import bssrdf_jax as bj

    if own_shape and name == OWN_SHAPE:
        return OWN_SHAPE
    try:
        return bj.models.resolve_model(bj.models.DEFAULT_MODEL if name is None else name)
    except ValueError:
        choices = list(bj.models.MODELS + bj.models.OPT_IN_MODELS) + ([OWN_SHAPE] if own_shape else [])
        raise UsageError(f"--model must be one of {', '.join(choices)}, got {name!r}") from None


def _layer_model(args, eta: float):
    """The two-layer diffusion model of ``--layer MATERIAL:THICKNESS_MM`` (the layer known, at the
    scene's eta), or None without the flag."""
    spec = getattr(args, "layer", None)
    if spec is None:
        return None
    import bssrdf_jax as bj

    if args.model is not None:
        raise UsageError("--layer selects the two-layer diffusion model; leave out --model")
    if getattr(args, "layers", None) or getattr(args, "free", None):
        raise UsageError(
            "--layer is a planar layer over a profile model's medium; --layers/--free are exact regions"
        )
    name, sep, thickness = spec.rpartition(":")
    try:
        value = float(thickness)
    except ValueError:
        value = float("nan")
    if not sep or not name or not np.isfinite(value) or value <= 0:
        raise UsageError(f"--layer must be MATERIAL:THICKNESS_MM with a thickness > 0 mm, got {spec!r}")
    layer = _material(name)
    layer = bj.Material(layer.sigma_a, layer.sigma_s, layer.g, eta)
    return bj.models.TwoLayerDiffusion(thickness=value, layer=layer)


def _material(name: str):
    from bssrdf_jax import materials

    try:
        return materials.get(name)
    except KeyError as error:
        raise UsageError(f"--material: {error.args[0]}") from None


def _scene(name: str, **kwargs):
    import data_synth

    try:
        return data_synth.scenes.get(name, **kwargs)
    except KeyError as error:
        raise UsageError(f"--scene: {error.args[0]}") from None


def load_mesh(spec: str):
    """A built-in mesh by name (``data_synth.scenes.MESHES``) or a mesh file, in mm."""
    import trimesh

    import data_synth

    if spec in data_synth.scenes.MESHES:
        return data_synth.scenes.mesh(spec)
    path = Path(spec)
    if not path.is_file():
        raise UsageError(
            f"--mesh: {spec!r} is neither one of {sorted(data_synth.scenes.MESHES)} nor a mesh file"
        )
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as error:  # trimesh raises many kinds for unreadable files
        raise UsageError(f"--mesh: cannot read {spec}: {error}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise UsageError(f"--mesh: {spec} holds no triangle mesh")
    return mesh


def _layers_spec(text: str) -> dict:
    """A layered scene's JSON form from --layers: a built-in name or a JSON file."""
    import data_synth

    if text in data_synth.scenes.LAYERED:
        return {"scene": text}
    path = Path(text)
    if not path.is_file():
        raise UsageError(
            f"--layers: {text!r} is neither one of {sorted(data_synth.scenes.LAYERED)} nor a JSON file"
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise UsageError(f"--layers: {text} is not valid JSON: {error}") from None


def _layered_scene(spec: dict, size: int, lights=None):
    import bssrdf_jax as bj
    import data_synth

    try:
        scene = data_synth.scenes.layered_from_spec(spec, size=size)
    except ValueError as error:
        raise UsageError(f"--layers: {error}") from None
    if lights:
        scene = bj.LayeredScene(scene.regions, scene.camera, [bj.parse_light(x) for x in lights])
    return scene


def _render_layers(args) -> int:
    import bssrdf_jax as bj
    from bssrdf_jax import io

    for flag, value, default in (
        ("--mesh", args.mesh, None),
        ("--material", args.material, None),
        ("--eta", args.eta, None),
    ):
        if value != default:
            raise UsageError(
                f"{flag} does not apply with --layers (the scene file gives every region's mesh and medium)"
            )
    if args.model not in (None, OWN_SHAPE):
        raise UsageError(
            "with --layers the render is exact transport through the regions (--model own-shape)"
        )
    spec = _layers_spec(args.layers)
    scene = _layered_scene(spec, args.size, args.light)
    t0 = time.perf_counter()
    image, _ = bj.transport.render_direct(scene, spp=args.paths, seed=args.seed, progress=True)
    seconds = time.perf_counter() - t0
    settings = {
        "layers": spec,
        "lights": args.light,
        "paths": args.paths,
        "seed": args.seed,
        "model": OWN_SHAPE,
    }
    io.write_image(args.out, image, attributes={"bssrdf_settings": json.dumps(settings)})
    if args.png:
        origins, directions = scene.camera.rays()
        mask = scene.outer_mesh.ray.intersects_any(origins, directions).reshape(image.shape[:2])
        exposure = args.exposure if args.exposure is not None else io.auto_exposure(image, mask)
        io.write_image(args.png, image, exposure=exposure)
    regions = ", ".join(
        f"{r.name} (eta {r.eta:g}{'' if r.medium is not None else ', clear'})" for r in scene.regions
    )
    print(f"{regions}: walk {seconds:.1f} s -> {args.out}" + (f", {args.png}" if args.png else ""))
    return 0


def _render(args) -> int:
    _check_suffix(args.out, (".exr",), "--out")
    _check_suffix(args.png, (".png",), "--png")
    if args.layers:
        if args.layer:
            raise UsageError(
                "--layer is a planar layer over a profile model's medium; --layers are exact regions"
            )
        return _render_layers(args)
    args.mesh = args.mesh or "cube"
    args.material = args.material or "marble"
    import bssrdf_jax as bj
    import data_synth
    from bssrdf_jax import io

    material = _material(args.material)
    if args.eta is not None:
        material = bj.Material(material.sigma_a, material.sigma_s, material.g, args.eta)
    model = _layer_model(args, float(material.eta)) or _model(args.model, own_shape=True)
    terms = None if args.terms is None else tuple(args.terms.split(","))
    lights = [bj.parse_light(s) for s in (args.light or ["dir:0,-1,0:1"])]
    mesh = load_mesh(args.mesh)
    scene = bj.Scene(mesh, data_synth.scenes.framing_camera(mesh, args.size), lights)
    t0 = time.perf_counter()
    if model == OWN_SHAPE:
        if args.terms is not None or args.mode != "binned":
            raise UsageError("--terms and --mode apply to profile models, not to --model own-shape")
        prepared = bj.trace_paths(scene, material, spp=args.paths, seed=args.seed)
        t1 = time.perf_counter()
        image = np.asarray(bj.render(prepared, material))
        model_settings = {"model": OWN_SHAPE, "paths": {k: v for k, v in prepared.stats_dict().items()}}
    else:
        terms = bj.rendering.resolve_terms(terms, model)  # before the expensive prepare
        prepared = bj.prepare(
            scene,
            eta=float(material.eta),
            n_samples=args.samples,
            seed=args.seed,
            n_bins=args.bins,
            incidence_nodes=model.incidence_nodes,
        )
        t1 = time.perf_counter()
        image = np.asarray(bj.render(prepared, material, terms=terms, mode=args.mode, model=model))
        model_settings = {"model": model.name, **prepared.settings_dict()}
        if args.layer:
            model_settings["layer"] = args.layer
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
        **model_settings,
    }
    io.write_image(args.out, image, attributes={"bssrdf_settings": json.dumps(settings)})
    if args.png:
        exposure = args.exposure if args.exposure is not None else io.auto_exposure(image, prepared.mask)
        io.write_image(args.png, image, exposure=exposure)
    print(
        f"{'trace' if model == OWN_SHAPE else 'prepare'} {t1 - t0:.1f} s, render (incl. compile) {t2 - t1:.2f} s -> {args.out}"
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


def _models(args) -> int:
    import bssrdf_jax as bj

    for name, text in bj.models.describe_models():
        default = " (default)" if name == bj.models.DEFAULT_MODEL else ""
        print(f"{name:14s} {text}{default}")
    return 0


# ---------------- synthetic targets ----------------


def _synth_one(scene_name, material_name, backend, out, args, eta=None, progress=True):
    import bssrdf_jax as bj
    import data_synth

    material = _material(material_name)
    if eta is not None:
        material = bj.Material(material.sigma_a, material.sigma_s, material.g, eta)
    if args.environment and args.light:
        raise UsageError("--environment and --light both set the lights: give one")
    spec = {"name": scene_name, "kwargs": {"size": args.size}}
    scene = _scene(scene_name, size=args.size)
    if args.environment:
        scene = bj.Scene(scene.mesh, scene.camera, [bj.EnvironmentLight(1.0)])
        spec["environment"] = True
    if args.light:
        lights = [bj.parse_light(text) for text in args.light]
        scene = bj.Scene(scene.mesh, scene.camera, lights)
        spec["lights"] = [light.spec for light in lights]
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
        model=_model(args.model),
    )
    target.metadata["material_name"] = material_name
    return data_synth.save_target(target, out), target


# index-matched (eta = 1) so that both backends render the scene's directional light
SUITE_SMALL = [("cube", "marble"), ("cube", "skin1"), ("sphere", "ketchup"), ("cylinder", "wholemilk")]


def _synth_layers(args) -> int:
    import data_synth
    from bssrdf_jax import io

    if args.backend not in ("mitsuba", "paths"):
        raise UsageError("--layers renders with --backend mitsuba or paths (exact transport), not bssrdf")
    if args.suite or args.eta is not None or args.environment:
        raise UsageError(
            "--suite, --eta and --environment do not apply with --layers (the scene file gives them)"
        )
    spec = _layers_spec(args.layers)
    if args.light:
        spec = {**spec, "lights": list(args.light)}
    scene = _layered_scene(spec, args.size)
    target = data_synth.make_target(
        scene, None, backend=args.backend, noise=args.noise, seed=args.seed, spp=args.spp, passes=args.passes,
        progress=True, scene_spec={"layers": spec, "size": args.size},
    )  # fmt: skip
    path = data_synth.save_target(target, Path(args.out))
    if args.png:
        io.write_image(args.png, target.image, exposure=io.auto_exposure(target.image, target.mask))
    print(path)
    return 0


def _synth(args) -> int:
    _check_suffix(args.png, (".png",), "--png")
    import data_synth
    from bssrdf_jax import io

    data_synth.parse_noise(args.noise)  # a bad --noise fails here, before any rendering
    if args.layers:
        return _synth_layers(args)
    if args.backend == "paths" and args.suite:
        raise UsageError("--suite renders with both profile and mitsuba backends: leave out --backend paths")
    if args.suite:
        if args.suite != "small":
            raise UsageError("--suite: only 'small' is defined")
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
        io.write_json(root / "manifest.json", manifest)
        return 0
    path, target = _synth_one(args.scene, args.material, args.backend, Path(args.out), args, eta=args.eta)
    if args.png:
        io.write_image(args.png, target.image, exposure=io.auto_exposure(target.image, target.mask))
    print(path)
    return 0


# ---------------- fitting ----------------


def _read_target(args):
    """(target, its stored scene spec) from a saved target (its JSON sidecar beside it; the spec
    {} when it has none), or (the (H, W, 3) image, None) from a plain image file."""
    import data_synth

    path = Path(args.target)
    sidecar = path.with_suffix(".json")
    if sidecar.exists():
        target = data_synth.load_target(path)
        return target, target.metadata.get("scene_spec") or {}
    from bssrdf_jax import io

    if not path.is_file():
        raise UsageError(f"target: no saved target ({sidecar.name}) and no image at {path}")
    return io.read_image(path)[..., :3], None


def _load_scene(args):
    """(target, scene) from a saved target (its sidecar's scene, lights included) or a plain
    image plus --scene; a layered target (or --layers) gives its LayeredScene."""
    import bssrdf_jax as bj

    target, spec = _read_target(args)
    stored_layers = (spec or {}).get("layers")
    if args.layers or stored_layers:
        layers = _layers_spec(args.layers) if args.layers else stored_layers
        image = getattr(target, "image", target)
        return target, _layered_scene(layers, int((spec or {}).get("size") or image.shape[1]))
    if spec is not None:
        name = args.scene or spec.get("name")
        kwargs = dict(spec.get("kwargs", {}))
    else:
        name = args.scene
        kwargs = {"size": target.shape[1]}
    if not name:
        raise UsageError("the scene is unknown: pass --scene (cube, cylinder, sphere, torus, slab)")
    scene = _scene(name, **kwargs)
    if spec is not None and spec.get("environment"):
        scene = bj.Scene(scene.mesh, scene.camera, [bj.EnvironmentLight(1.0)])
    if spec is not None and spec.get("lights"):
        scene = bj.Scene(scene.mesh, scene.camera, [bj.parse_light(text) for text in spec["lights"]])
    if args.light:
        scene = bj.Scene(scene.mesh, scene.camera, [bj.parse_light(text) for text in args.light])
    return target, scene


def _table_error_count(text: str):
    if text == "auto":
        return "auto"
    value = _positive_int(0)(text)
    if value in (1, 2):
        raise argparse.ArgumentTypeError(f"must be 0 (off), auto or an integer >= 3, got {value}")
    return value


def _run_fit(args):
    """(target, FitResult) of ``bssrdf fit`` / ``bssrdf mcmc``: fitting.fit picks the rung unless
    --model names one."""
    import bssrdf_jax as bj
    import fitting

    _layer_model(args, 1.0)  # its usage errors before any loading
    target, scene = _load_scene(args)
    layered = isinstance(scene, bj.LayeredScene)
    free = [x for x in (args.free or "").split(",") if x]
    if layered:
        for name in free:
            if name not in scene.names:
                raise UsageError(f"--free: no region {name!r}; the scene has {scene.names}")
    elif free:
        raise UsageError("--free names the regions of a layered object (--layers)")
    if args.scale:
        free = [*free, "scale"]
    model = "auto" if args.model is None else args.model
    if model not in ("auto", fitting.EXACT):
        model = _model(model)
        if args.table_error is not None:
            raise UsageError("--table-error applies to the exact rungs (--model own-shape, or auto)")
    eta = args.eta
    if not layered and eta is None:
        material = (getattr(target, "metadata", None) or {}).get("material") or {}
        eta = material.get("eta")
    if not layered and eta is None:
        raise UsageError("eta is unknown: pass --eta")
    layer = _layer_model(args, float(eta) if eta is not None else 1.0)
    if layer is not None:
        model = layer
    render = fitting.Render(n_samples=args.samples, seed=args.seed)
    tables = fitting.Tables(
        spp=args.paths, max_spp=args.max_paths, seed=args.seed,
        table_error="auto" if args.table_error is None else args.table_error,
    )  # fmt: skip
    solver = fitting.Solver(name=getattr(args, "solver", "lm"))
    result = fitting.fit(
        target, scene, model=model, free=tuple(free) or ("sigma_a", "sigma_s"),
        eta=None if layered else float(eta), solver=solver, render=render, tables=tables, progress=True,
    )  # fmt: skip
    return target, result


def _print_fit(result) -> None:
    summary = result.summary()
    print(json.dumps(summary["materials_per_mm"]))
    print(f"stderr: {json.dumps(summary['stderr_per_mm'])}")
    for interval in result.intervals.values():
        print(f"  {interval.describe()}")
    chosen = [r for r in result.rungs if not r.get("chosen", True)]
    for rung in chosen:
        print(f"rung {rung['name']}: not enough ({rung.get('why')})")
    print(f"rung {result.rung}: {result.adequacy.message}")
    if result.efficiency is not None:
        print(f"efficiency: {result.efficiency.describe()}")
    for note in result.warnings:
        print(f"note: {note}")


def _fit(args) -> int:
    from bssrdf_jax import io

    _, result = _run_fit(args)
    summary = result.summary()
    if args.layer:
        summary["layer"] = args.layer
    io.write_json(args.out, summary)
    _print_fit(result)
    return 0


def _mcmc(args) -> int:
    import fitting
    from bssrdf_jax import io

    _, result = _run_fit(args)
    chain = fitting.mcmc(result, n_walkers=args.walkers, n_steps=args.steps, seed=args.seed)
    out = Path(args.out)
    chain.save(out / "chain.npz")
    with io.atomic_path(out / "chain.nc") as tmp:
        chain.to_inference_data().to_netcdf(tmp)
    chain.corner_plot(out / "corner.png")
    answers = fitting.answers(result, chain)
    io.write_json(
        out / "summary.json",
        {
            "fit": result.summary(),
            "answers": [a.to_dict() for a in answers],
            "summary": chain.summary,
            "acceptance_fraction": chain.acceptance_fraction,
            "autocorr_time": chain.autocorr_time.tolist(),
            "burn_in": chain.burn_in,
            "thin": chain.thin,
            "seconds": chain.seconds,
            "warnings": chain.warnings,
            "diagnostics": chain.diagnostics(),
            "adequacy": result.adequacy.to_dict(),
        },
    )
    for a in answers:  # one answer per coefficient: the profile's 95% and the chain's, and whether they agree
        low = "-inf" if a.low95 is None else f"{a.low95:.4g}"
        high = "inf" if a.high95 is None else f"{a.high95:.4g}"
        chain_band = (
            ""
            if a.chain_median is None
            else f"; chain {a.chain_median:.4g} [{a.chain_low95:.4g}, {a.chain_high95:.4g}]"
        )
        agreement = "" if a.agree is None else ("; they agree" if a.agree else f"; they DISAGREE: {a.why}")
        print(f"{a.name} = {a.estimate:.4g} ({a.kind}, 95% [{low}, {high}]){chain_band}{agreement}")
    print(f"rung {result.rung}: {result.adequacy.message}")
    return 0


def _demo(args) -> int:
    from bssrdf_cli.demo import run_demo

    run_demo(Path(args.out), size=args.size, steps=args.steps, model=_model(args.model))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bssrdf", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    # the library's DEFAULT_MODEL (not imported here: --help stays fast without jax)
    model_help = "profile model (see `bssrdf models`; default tabulated)"
    own_help = (
        "profile model (see `bssrdf models`; default tabulated), or own-shape: exact transport in the "
        "object's own mesh (path tables; any light, through a smooth boundary by refracted connections)"
    )
    paths_help = "--model own-shape: camera paths per pixel and extinction node"
    light_help = (
        "dir:DX,DY,DZ[:E] | point:X,Y,Z[:I] | env[:L] | envmap:FILE[:SCALE] | area:sphere:X,Y,Z:R[:L] | "
        "area:rect:CX,CY,CZ:UX,UY,UZ:VX,VY,VZ[:L] (mm; E, I, L one number or R,G,B)"
    )
    layers_help = (
        "a layered object: glass_of_milk, two_layer_sphere, or a JSON scene file of nested regions "
        "(see data_synth.scenes.layered_from_spec); rendered with exact transport (--paths per pixel)"
    )

    render = sub.add_parser("render", help="render a translucent mesh to EXR (and PNG)")
    render.add_argument(
        "--mesh", default=None, help="cube (default), cylinder, sphere, torus, or a mesh file in mm"
    )
    render.add_argument(
        "--material", default=None, help="a preset name (see `bssrdf materials`; default marble)"
    )
    render.add_argument("--layers", help=layers_help)
    render.add_argument(
        "--size", type=_positive_int(1, 8192), default=256, help="image width and height, pixels"
    )
    render.add_argument(
        "--samples", type=_positive_int(16), default=65536, help="surface samples of the diffusion sum"
    )
    render.add_argument(
        "--bins", type=_positive_int(2), default=64, help="radial bins of the accelerated evaluation"
    )
    render.add_argument("--seed", type=_positive_int(0), default=0)
    render.add_argument(
        "--light",
        action="append",
        help=f"{light_help} (repeatable); default dir:0,-1,0:1",
    )
    render.add_argument(
        "--terms", default=None, help="comma-separated: diffusion, single (default: every term of the model)"
    )
    render.add_argument("--mode", default="binned", choices=("binned", "exact"))
    render.add_argument("--out", required=True, help="output EXR (linear radiance)")
    render.add_argument("--model", default=None, help=own_help)
    render.add_argument(
        "--layer",
        help="a planar layer MATERIAL:THICKNESS_MM over the medium (the two-layer diffusion model, the layer known)",
    )
    render.add_argument("--paths", type=_positive_int(2), default=256, help=paths_help)
    render.add_argument(
        "--eta", type=_finite_float(1.0), help="override the preset's relative index (1: index-matched)"
    )
    render.add_argument("--png", help="also write an sRGB PNG")
    render.add_argument("--exposure", type=_finite_float(), help="PNG exposure in stops (default: automatic)")
    render.set_defaults(run=_render)

    synth = sub.add_parser("synth", help="make a synthetic target (image + mask + noise + JSON sidecar)")
    synth.add_argument("--scene", default="cube", help="cube, cylinder, sphere, torus or slab")
    synth.add_argument("--material", default="marble")
    synth.add_argument(
        "--backend", default="bssrdf", choices=("bssrdf", "mitsuba", "paths"),
        help="bssrdf (profile model), mitsuba (volpath), paths (this package's exact walk, --spp paths per "
        "pixel: a layered object, or a directional or point light behind --eta != 1, which mitsuba cannot reach)",
    )  # fmt: skip
    synth.add_argument("--layers", help=layers_help.replace("--paths per pixel", "--spp per pixel"))
    synth.add_argument("--size", type=_positive_int(1, 8192), default=128)
    synth.add_argument("--noise", default="none", help="none | gaussian:STD | shot:PHOTONS[:READ_STD]")
    synth.add_argument(
        "--spp",
        type=_positive_int(1),
        default=256,
        help="mitsuba samples per pixel per pass; paths: per pixel",
    )
    synth.add_argument(
        "--passes", type=_positive_int(2), default=16, help="mitsuba passes (their spread is the MC error)"
    )
    synth.add_argument(
        "--samples", type=_positive_int(16), default=131072, help="bssrdf backend surface samples"
    )
    synth.add_argument("--seed", type=_positive_int(0), default=0)
    synth.add_argument(
        "--eta", type=_finite_float(1.0), help="override the preset's relative index (1: index-matched)"
    )
    synth.add_argument("--environment", action="store_true", help="light with a constant environment instead")
    synth.add_argument(
        "--light", action="append", help=f"{light_help} (repeatable; replaces the scene's lights)"
    )
    synth.add_argument("--suite", help="'small': several materials x scenes, both backends, with a manifest")
    synth.add_argument(
        "--out", required=True, help="output path (without extension), or a folder with --suite"
    )
    synth.add_argument("--png", help="also write an sRGB PNG of the target")
    synth.add_argument("--model", default=None, help="profile model of the bssrdf backend")
    synth.set_defaults(run=_synth)

    fit_model_help = (
        "auto (default: the cheapest rung that explains the image; a profile model, else exact "
        "transport), a profile model (see `bssrdf models`), or own-shape (path tables in the object's own mesh)"
    )
    for name, runner, help_text in (
        ("fit", _fit, "fit sigma_a, sigma_s to a target (the rung of the ladder the scene needs)"),
        ("mcmc", _mcmc, "MCMC posterior of sigma_a, sigma_s for a target"),
    ):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("target", help="a saved target (path of its .exr/.json) or a plain EXR with --scene")
        p.add_argument("--scene", help="scene of a plain image (cube, cylinder, sphere, torus, slab)")
        p.add_argument("--light", action="append", help=f"the lights of a plain image's scene: {light_help}")
        p.add_argument("--eta", type=_finite_float(1.0), help="relative index (default: the target's)")
        p.add_argument(
            "--samples",
            type=_positive_int(16),
            default=65536,
            help="surface samples of the profile rungs' renderer",
        )
        p.add_argument("--seed", type=_positive_int(0), default=0)
        p.add_argument("--out", required=True)
        p.add_argument("--model", default=None, help=fit_model_help)
        p.add_argument(
            "--layer",
            help="a planar layer MATERIAL:THICKNESS_MM over the medium (the two-layer diffusion model, the layer known)"
            + "; fits the medium under it",
        )
        p.add_argument(
            "--paths", type=_positive_int(2), default=256, help="exact rungs: camera paths per pixel and node"
        )
        p.add_argument(
            "--max-paths",
            type=_positive_int(2),
            default=None,
            metavar="N",
            help="exact rungs: a pixel noisier than 5%% after --paths gets more, up to N (fitting.Tables(max_spp=N); "
            "through a dielectric under an area light or a map the fit says when it needs them)",
        )
        p.add_argument(
            "--table-error",
            type=_table_error_count,
            default=None,
            metavar="N",
            help="exact rungs: auto (the default: the tables traced in 4 splits of their paths, their own error "
            "estimated from the splits where their noise matters), 0 (off), or N >= 3 splits, always estimated",
        )
        p.add_argument(
            "--scale", action="store_true", help="fit an unknown image scale per channel (exposure)"
        )
        p.add_argument(
            "--layers", help="a layered object's scene (default: the target's own): " + layers_help
        )
        p.add_argument(
            "--free", help="with a layered object: the region(s) to fit, comma-separated (at most two)"
        )
        if name == "fit":
            p.add_argument("--solver", default="lm", choices=("lm", "gauss_newton", "bfgs"))
        else:
            p.add_argument("--walkers", type=_positive_int(2), default=32)
            p.add_argument(
                "--steps", type=_positive_int(10), default=1000,
                help="the chain's first run; it goes on until 50 autocorrelation times long, at most 10x",
            )  # fmt: skip
        p.set_defaults(run=runner)

    demo = sub.add_parser(
        "demo", help="the main job: synthesise a noisy marble cube, fit it, run MCMC, report"
    )
    demo.add_argument("--out", default="demo_out")
    demo.add_argument("--size", type=_positive_int(16, 1024), default=64)
    demo.add_argument(
        "--steps", type=_positive_int(10), default=500,
        help="MCMC's first run; it goes on until 50 autocorrelation times long, at most 10x",
    )  # fmt: skip
    demo.add_argument("--model", default=None, help=model_help)
    demo.set_defaults(run=_demo)

    materials = sub.add_parser("materials", help="list the measured material presets (mm^-1)")
    materials.set_defaults(run=_materials)
    models = sub.add_parser("models", help="list the profile models")
    models.set_defaults(run=_models)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; bad usage prints one line to stderr and returns 2 (no traceback;
    ``BSSRDF_DEBUG=1`` re-raises instead)."""
    args = build_parser().parse_args(argv)
    try:
        for flag in ("out", "png"):
            if getattr(args, flag, None):
                _check_writable(getattr(args, flag), f"--{flag}")
        if args.command not in ("materials", "models"):
            import bssrdf_jax

            bssrdf_jax.enable_compilation_cache()  # compiled programs reused by the next run
        return args.run(args)
    except KeyboardInterrupt:
        return _interrupted(args.command)
    except SystemError as error:
        # Ctrl-C inside a compiled (numba) loop surfaces as a SystemError whose context is the
        # KeyboardInterrupt
        if isinstance(error.__context__, KeyboardInterrupt) or isinstance(error.__cause__, KeyboardInterrupt):
            return _interrupted(args.command)
        raise
    except (UsageError, ValueError, KeyError, TypeError, FileNotFoundError, ImportError, OSError) as error:
        if os.environ.get("BSSRDF_DEBUG"):
            raise
        message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
        print(f"bssrdf {args.command}: error: {message}", file=sys.stderr)
        return 2


def _interrupted(command: str) -> int:
    """Ctrl-C: one line, the shell's status for SIGINT (128 + 2); every file is written atomically,
    so none is left half-written."""
    print(f"bssrdf {command}: interrupted", file=sys.stderr)
    return 130


if __name__ == "__main__":
    sys.exit(main())
