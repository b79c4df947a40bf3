"""Is ``fit``'s choice of rung right?  Scene by scene, ``model="auto"`` beside every rung forced.

Scenes from "large slab, diffuse length much smaller than its size" to "small cube, diffuse
length about its size" (edge / diffuse mean free path from about 0.6 to 150 over the channels),
ketchup, skin1 and marble, index-matched under a directional light and behind eta 1.4-1.5 under an
environment map with a bright window (``data_synth.scenes.window_environment``; the exact rung
cannot see a delta light through a dielectric).  Each target is a per-channel Mitsuba 3 render
with shot noise; each scene is fitted from the brightness guess with ``model="auto"`` and with
each rung forced (``"tabulated"``, the cheapest profile rung, and ``"own-shape"``, exact).

Issue 46's goal, per scene: auto adequate, at no more than 2x the time of the cheapest rung that
is adequate there.  A rung is adequate where its 95% intervals or bounds hold all six truths, or
five and its worst coefficient error is within 1.5x the exact rung's (errors over the coefficients
auto reports constrained, an ``"interval"``: a bound or "unconstrained" is scored by whether it
holds the truth, as its error says nothing).
"""

from __future__ import annotations

import resource
import time
import warnings

import numpy as np
import trimesh

import bssrdf_jax as bj
import data_synth
import fitting

from ._record import parse, write

RUNGS = ("tabulated", "own-shape")  # forced, cheapest first

SETTINGS = {
    "smoke": {"size": 12, "mitsuba_spp": 32, "passes": 4, "paths": 16, "scenes": ["skin1_cube_20mm"]},
    "quick": {"size": 32, "mitsuba_spp": 128, "passes": 8, "paths": 64, "scenes": "all"},
    "full": {"size": 64, "mitsuba_spp": 256, "passes": 16, "paths": 128, "scenes": "all"},
}


def _material(name, eta):
    m = bj.materials.get(name)
    return bj.Material(m.sigma_a, m.sigma_s, 0.0, eta)


def _top_lit_slab(size):
    """A 60 x 60 x 10 mm slab lit and seen from above: nearly all the image is its lit face, where
    a half-space model is exact but for a diffuse length from the edges."""
    mesh = trimesh.creation.box(extents=(60.0, 10.0, 60.0))
    camera = data_synth.scenes.framing_camera(mesh, size, direction=(0.0, 1.0, 0.25), margin=1.05)
    return bj.Scene(mesh, camera, [bj.DirectionalLight((0.0, -1.0, 0.2), 1.0)])


def scenes(size):
    """name -> (scene, material, light description)."""
    window = data_synth.scenes.window_environment()
    sphere = data_synth.scenes.sphere(size=size)
    return {
        "skin1_slab_60mm_top": (_top_lit_slab(size), _material("skin1", 1.0), "directional"),
        "ketchup_cube_60mm": (data_synth.scenes.cube(size=size, edge_mm=60.0), _material("ketchup", 1.0), "directional"),
        "skin1_cube_20mm": (data_synth.scenes.cube(size=size), _material("skin1", 1.0), "directional"),
        "marble_cube_5mm": (data_synth.scenes.cube(size=size, edge_mm=5.0), _material("marble", 1.0), "directional"),
        "skin1_cube_20mm_eta1.4": (
            data_synth.scenes.relit(data_synth.scenes.cube(size=size), [window]), _material("skin1", 1.4), "window map"
        ),
        "marble_sphere_20mm_eta1.5": (data_synth.scenes.relit(sphere, [window]), _material("marble", 1.5), "window map"),
    }  # fmt: skip


def _edge(scene):
    return float(np.max(scene.mesh.bounds[1] - scene.mesh.bounds[0]))


def _score(result, truth):
    m = result.materials["medium"]
    errors, held, kinds = [], [], []
    for key in ("sigma_a", "sigma_s"):
        fitted, true = np.asarray(getattr(m, key), np.float64), np.asarray(getattr(truth, key), np.float64)
        for c, channel in enumerate("RGB"):
            interval = result.intervals[f"{key}[{channel}]"]
            errors.append(float(fitted[c] / true[c] - 1.0))
            held.append(bool(interval.contains(float(true[c]))))
            kinds.append(interval.kind)
    return {"errors": errors, "held": held, "kinds": kinds}


def _fit(target, scene, truth, paths, model):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(
            target, scene, eta=float(truth.eta), model=model, tables=fitting.Tables(spp=paths)
        )
    seconds = time.perf_counter() - t0
    return {"rung": result.rung, "rungs_tried": [r["name"] for r in result.rungs], "seconds": seconds,
            **_score(result, truth)}  # fmt: skip


def _warm_up(target, scene, truth):
    """Compile this image size's programs (both rungs) with a small untimed fit, so that the timed
    fits compare their work, not who compiled first (compile time is reported apart)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for model, tables in (
            ("tabulated", None),
            ("own-shape", fitting.Tables(spp=4, max_rounds=1, table_error=0, widen=False)),
        ):
            try:
                fitting.fit(target, scene, eta=float(truth.eta), model=model, tables=tables)
            except Exception:  # noqa: BLE001 - a warm-up only; the timed fits report any failure
                pass


def worst(row, kinds):
    """Largest |error| over the coefficients whose kind (in ``kinds``) is "interval" (0 if none)."""
    values = [abs(e) for e, k in zip(row["errors"], kinds, strict=True) if k == "interval"]
    return max(values) if values else 0.0


def adequate(row, exact, kinds) -> bool:
    """A rung is adequate on a scene where all six 95% intervals or bounds hold the truth, or five
    do and its worst error is within 1.5x the exact rung's (both over ``kinds``' constrained ones)."""
    held = sum(row["held"])
    return held == 6 or (held >= 5 and worst(row, kinds) <= 1.5 * worst(exact, kinds))


def verdict(rows: dict) -> dict:
    """Issue 46's goal on one scene (module docstring)."""
    auto, exact = rows["auto"], rows["own-shape"]
    kinds = auto["kinds"]  # every rung judged on the coefficients auto reports constrained
    cheapest = next((name for name in RUNGS if adequate(rows[name], exact, kinds)), "own-shape")
    cost = auto["seconds"] / rows[cheapest]["seconds"]
    return {"auto_worst": worst(auto, kinds), "exact_worst": worst(exact, kinds),
            "accurate": bool(adequate(auto, exact, kinds)), "cheapest_adequate": cheapest, "cost_ratio": cost,
            "cheap_enough": bool(cost <= 2.0)}  # fmt: skip


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    out, targets = {}, {}
    chosen = {name: v for name, v in scenes(s["size"]).items() if s["scenes"] == "all" or name in s["scenes"]}
    # every Mitsuba target first, and each scene's compiled programs released before its fits (they
    # use the process's memory maps: bssrdf_jax.relieve_memory_maps), so no timed fit pays for it
    for name, (scene, truth, _) in chosen.items():
        t0 = time.perf_counter()
        target = data_synth.make_target(scene, truth, backend="mitsuba", spp=s["mitsuba_spp"], passes=s["passes"],
                                        noise="shot:1e5", seed=7, progress=False)  # fmt: skip
        targets[name] = (target, time.perf_counter() - t0)
    for name, (scene, truth, light) in chosen.items():
        target, mitsuba_seconds = targets[name]
        ratio = _edge(scene) / np.asarray(truth.diffuse_mean_free_path, np.float64)
        bj.relieve_memory_maps(share=0.2)
        t0 = time.perf_counter()
        _warm_up(target, scene, truth)
        compile_seconds = time.perf_counter() - t0
        rows = {rung: _fit(target, scene, truth, s["paths"], rung) for rung in RUNGS}
        rows = {"auto": _fit(target, scene, truth, s["paths"], "auto"), **rows}
        out[name] = {"light": light, "eta": float(truth.eta), "size_over_mfp": ratio.tolist(),
                     "mitsuba_seconds": mitsuba_seconds, "warm_up_seconds": compile_seconds, "rows": rows,
                     "verdict": verdict(rows)}  # fmt: skip
        print(
            name,
            out[name]["verdict"],
            {k: (v["rung"], round(v["seconds"], 1)) for k, v in rows.items()},
            "max RSS MB",
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024,
            flush=True,
        )
    return out


def _pct(values):
    return ", ".join(f"{100 * v:+.0f}" for v in values)


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    lines = [
        "## Is `fit`'s choice right? Scene by scene (`benchmarks.choice`)",
        "",
        f"{s['size']} px; per-channel Mitsuba 3 targets at {s['mitsuba_spp']} spp x {s['passes']} passes, shot "
        f"noise 1e5; exact rung at {s['paths']} paths; every fit from the brightness guess, timed after an untimed "
        "small fit of each rung compiled the scene's programs ('warm-up' below). Errors in % "
        "(σ_a R, G, B; σ_s R, G, B); 'held': how many of the six 95% intervals or bounds hold the truth. "
        "'worst': the largest error over the coefficients auto reports constrained. Goal (issue 46): auto "
        "adequate at ≤ 2x the time of the cheapest adequate rung; a rung is adequate where its intervals hold "
        "all six truths, or five and its worst error is within 1.5x the exact rung's.",
        "",
        "| scene | light, η | edge / ℓ_d | fit | rung | time | errors % | held | worst |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    met = 0
    for name, scene in r.items():
        ratio = scene["size_over_mfp"]
        for label, row in scene["rows"].items():
            lines.append(
                f"| {name} | {scene['light']}, {scene['eta']:g} | {min(ratio):.1f}–{max(ratio):.0f} | {label} | "
                f"{' → '.join(row['rungs_tried'])} | {row['seconds']:.1f} s | {_pct(row['errors'])} | "
                f"{sum(row['held'])} of 6 | {100 * worst(row, scene['rows']['auto']['kinds']):.1f}% |"
            )
        met += scene["verdict"]["accurate"] and scene["verdict"]["cheap_enough"]
    lines += ["", "| scene | auto's worst / exact's | cheapest adequate rung | auto's time / its | goal met | warm-up |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for name, scene in r.items():
        v = scene["verdict"]
        lines.append(
            f"| {name} | {100 * v['auto_worst']:.1f}% / {100 * v['exact_worst']:.1f}% | {v['cheapest_adequate']} | "
            f"{v['cost_ratio']:.2f}x | {'yes' if v['accurate'] and v['cheap_enough'] else 'no'} | "
            f"{scene.get('warm_up_seconds', float('nan')):.0f} s |"
        )
    lines += ["", f"Goal met on {met} of {len(r)} scenes."]
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("choice", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
