"""Refracted next-event connections through a smooth dielectric: what they buy, side by side.

Noise: per scene, the exact walk at the truth (:func:`bssrdf_jax.transport.walk_direct`, what one
extinction node of a path table walks) with the connections (the default) and by escaping paths
alone (``connections=False``), the same number of paths, in one run: the median over the lit
pixels (the object's pixels above 5% of the brightest in every channel, by the connected
estimate) of the relative Monte Carlo
std of a ``paths``-path estimate (worst channel), the ratio of the variance of the lit pixels'
sum (escape / connections, per channel: per path, as both walk the same paths), and the walks'
times (the connections' cost per path).  A point light
is reached by no escaping path at all.

Fits: each scene from a per-channel target (Mitsuba 3 for the lamp and the map; this package's
walk, ``backend="paths"``, for the point light, which Mitsuba's volpath renders black behind a
dielectric), shot noise 1e5, ``fitting.fit(target, scene, eta=...)`` with the defaults.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

from ._record import coefficient_rows, parse, write

SETTINGS = {
    "smoke": {
        "size": 8,
        "paths": 16,
        "mitsuba_spp": 16,
        "passes": 2,
        "target_spp": 64,
        "fits": ["point_cube"],
    },
    "quick": {
        "size": 32,
        "paths": 256,
        "mitsuba_spp": 256,
        "passes": 16,
        "target_spp": 4096,
        "fits": ["skin1_cube/softbox", "marble_sphere/softbox", "marble_sphere/window", "point_cube"],
    },  # fmt: skip
    "full": {
        "size": 64,
        "paths": 256,
        "mitsuba_spp": 256,
        "passes": 32,
        "target_spp": 8192,
        "fits": ["skin1_cube/softbox", "marble_sphere/softbox", "marble_sphere/window", "point_cube"],
    },  # fmt: skip
}
POINT = bj.PointLight((18.0, 36.0, 4.0), 2000.0)  # above, beside the framing camera


def _material(name, eta):
    m = bj.materials.get(name)
    return bj.Material(m.sigma_a, m.sigma_s, m.g, eta)


def scenes(size: int) -> dict:
    """name -> (scene, truth, target backend)."""
    cube, sphere = data_synth.scenes.mesh("cube"), data_synth.scenes.mesh("sphere")

    def framed(mesh, lights):
        return bj.Scene(mesh, data_synth.scenes.framing_camera(mesh, size), lights)

    return {
        "skin1_cube/softbox": (framed(cube, [data_synth.scenes.softbox(cube)]), _material("skin1", 1.4), "mitsuba"),
        "marble_sphere/softbox": (framed(sphere, [data_synth.scenes.softbox(sphere)]), _material("marble", 1.5), "mitsuba"),
        "marble_sphere/window": (framed(sphere, [data_synth.scenes.window_environment()]), _material("marble", 1.5), "mitsuba"),
        "point_cube": (framed(cube, [POINT]), _material("skin1", 1.4), "paths"),
    }  # fmt: skip


def noise(s) -> dict:
    out = {}
    for name, (scene, truth, _) in scenes(s["size"]).items():
        origins, directions = scene.camera.rays()
        rows = np.flatnonzero(scene.mesh.ray.intersects_any(origins, directions))  # the object's pixels
        bj.transport.walk_direct(scene, truth, spp=2, seed=9, pixels=rows[:4])  # compile outside the timing
        t0 = time.perf_counter()
        connected, c_var = bj.transport.walk_direct(scene, truth, spp=s["paths"], seed=1, pixels=rows)
        c_seconds = time.perf_counter() - t0
        lit = np.all(connected > 0.05 * connected.max(axis=0), axis=1)
        row = {
            "lit_pixels": int(lit.sum()),
            "connected_relative_std": float(np.median(np.sqrt(c_var[lit]) / connected[lit], axis=0).max()),
            "connected_seconds": c_seconds,
        }
        if any(isinstance(x, bj.PointLight | bj.DirectionalLight) for x in scene.lights):
            row.update({"escape_relative_std": None, "variance_ratio": None, "escape_seconds": None})
        else:
            t0 = time.perf_counter()
            escaped, e_var = bj.transport.walk_direct(
                scene, truth, spp=s["paths"], seed=2, pixels=rows, connections=False
            )
            e_seconds = time.perf_counter() - t0
            e_rel = np.sqrt(e_var[lit]) / connected[lit]  # std over the (unbiased) connected mean
            row.update(
                {
                    "escape_relative_std": float(np.median(e_rel, axis=0).max()),
                    # of the lit pixels' sum: robust where a pixel's few escapes all missed the lamp
                    "variance_ratio": (e_var[lit].sum(0) / c_var[lit].sum(0)).tolist(),
                    "escape_seconds": e_seconds,
                }
            )
        out[name] = row
        print("noise", name, row, flush=True)
    return out


def fits(s) -> dict:
    out = {}
    for name, (scene, truth, backend) in scenes(s["size"]).items():
        if name not in s["fits"]:
            continue
        t0 = time.perf_counter()
        if backend == "mitsuba":
            target = data_synth.make_target(scene, truth, backend="mitsuba", spp=s["mitsuba_spp"], passes=s["passes"],
                                            noise="shot:1e5", seed=7, progress=False)  # fmt: skip
        else:
            target = data_synth.make_target(scene, truth, backend="paths", spp=s["target_spp"], noise="shot:1e5",
                                            seed=7, progress=False)  # fmt: skip
        target_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fitting.fit(target, scene, eta=float(truth.eta))
        row = {"seconds": time.perf_counter() - t0, "target_seconds": target_seconds, "rung": result.rung}
        row.update(coefficient_rows(result, truth))
        out[name] = row
        print("fit", name, row, flush=True)
    return out


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    return {"noise": noise(s), "fits": fits(s)}


def _pct(values):
    return ", ".join(f"{100 * x:+.1f}" for x in values)


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    lines = [
        "## Connections through a dielectric boundary (`benchmarks.connections`)",
        "",
        f"{s['size']} px, the exact walk at the truth with {s['paths']} paths per pixel, with the refracted "
        "connections and by escaping paths alone, one after the other in one run. Relative std: the median over "
        "the lit pixels of a pixel's relative Monte Carlo std (worst channel). Variance ratio: escape / connected "
        "variance of the lit pixels' sum, per path (R, G, B). Efficiency: that ratio over the time ratio (the "
        "connections' gain at equal time). Goal (issue 57): ≥ 10x less variance per path under the area lights "
        "and maps.",
        "",
        "| scene | lit pixels | relative std, connected | relative std, escapes alone | variance ratio | time connected / escapes | efficiency |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in r["noise"].items():
        if row["variance_ratio"] is None:
            lines.append(
                f"| {name} | {row['lit_pixels']} | {100 * row['connected_relative_std']:.1f}% | no path reaches a point light | - | "
                f"{row['connected_seconds']:.1f} s / - | - |"
            )
        else:
            speed = row["escape_seconds"] / row["connected_seconds"]
            lines.append(
                f"| {name} | {row['lit_pixels']} | {100 * row['connected_relative_std']:.1f}% | "
                f"{100 * row['escape_relative_std']:.1f}% | {', '.join(f'{x:.1f}' for x in row['variance_ratio'])} | "
                f"{row['connected_seconds']:.1f} s / {row['escape_seconds']:.1f} s | "
                f"{', '.join(f'{x * speed:.1f}' for x in row['variance_ratio'])} |"
            )
    if r["fits"]:
        lines += [
            "",
            f"Fits at {s['size']} px, shot noise 1e5, `fitting.fit(target, scene, eta=...)` with the defaults "
            f"(256 paths). Targets: per-channel Mitsuba 3 at {s['mitsuba_spp']} spp x {s['passes']} passes; the "
            f"point light's by this package's walk at {s['target_spp']} paths (Mitsuba renders it black). Errors in %. "
            "Goal (issue 57): σ_s within 5% and σ_a within 10% where constrained, every truth held, ≤ 60 s.",
            "",
            "| scene | rung | σ_a error % | σ_s error % | σ_a / σ_s reported as | truths in 95% | fit time |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, row in r["fits"].items():
            held = sum(row["sigma_a_in_95"] + row["sigma_s_in_95"])
            kinds = f"{', '.join(row['sigma_a_kinds'])} / {', '.join(row['sigma_s_kinds'])}"
            lines.append(
                f"| {name} | {row['rung']} | {_pct(row['sigma_a_error'])} | {_pct(row['sigma_s_error'])} | {kinds} | "
                f"{held} of 6 | {row['seconds']:.0f} s |"
            )
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("connections", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
