"""Area lights and environment maps through a dielectric: forward against Mitsuba 3, and what
they let a fit recover.

Forward: a marble sphere (10 mm, eta 1.5) and a skin1 cube (20 mm, eta 1.4), each under a square
area light (``data_synth.scenes.softbox``: about 1 sr) and under an environment map with a bright
window (``data_synth.scenes.window_environment``), the exact walk
(:func:`bssrdf_jax.transport.walk_direct`) against per-channel Mitsuba 3 renders: mean radiance
ratio per channel and per-pixel z-scores (difference over the two renders' combined standard
error).  Inverse: the marble sphere's per-channel Mitsuba target fitted on the exact rung under the
softbox and under a uniform environment (where sigma_s is expected to be unconstrained).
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
    "smoke": {"size": 12, "spp": 32, "mitsuba_spp": 32, "passes": 4, "fit_size": 0, "paths": 16},
    "quick": {"size": 32, "spp": 256, "mitsuba_spp": 128, "passes": 8, "fit_size": 24, "paths": 64},
    "full": {"size": 64, "spp": 1024, "mitsuba_spp": 256, "passes": 16, "fit_size": 64, "paths": 128},
}


def _objects(size):
    marble = bj.materials.get("marble")
    skin = bj.materials.get("skin1")
    return {
        "marble_sphere_eta1.5": (data_synth.scenes.sphere(size=size), bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)),
        "skin1_cube_eta1.4": (data_synth.scenes.cube(size=size), bj.Material(skin.sigma_a, skin.sigma_s, 0.0, 1.4)),
    }  # fmt: skip


def _lights(scene):
    return {
        "softbox": [data_synth.scenes.softbox(scene.mesh)],
        "window_map": [data_synth.scenes.window_environment()],
    }


def forward(s) -> dict:
    out = {}
    for name, (scene, material) in _objects(s["size"]).items():
        for light_name, lights in _lights(scene).items():
            lit = data_synth.scenes.relit(scene, lights)
            origins, directions = lit.camera.rays()
            rows = np.flatnonzero(lit.mesh.ray.intersects_any(origins, directions))
            t0 = time.perf_counter()
            reference, stderr = data_synth.render_mitsuba(
                lit, material, spp=s["mitsuba_spp"], passes=s["passes"], seed=3
            )
            mitsuba_seconds = time.perf_counter() - t0
            t0 = time.perf_counter()
            values, variance = bj.transport.walk_direct(lit, material, spp=s["spp"], seed=5, pixels=rows)
            walk_seconds = time.perf_counter() - t0
            ref = reference.reshape(-1, 3)[rows].astype(np.float64)
            ref_var = stderr.reshape(-1, 3)[rows].astype(np.float64) ** 2
            combined = np.sqrt(variance + ref_var)
            noisy = np.all(combined > 0, axis=1)
            z = (values - ref)[noisy] / combined[noisy]
            row = {
                "mean_ratio": (values.sum(0) / ref.sum(0)).tolist(),
                # the ratio's own standard error: both renders' Monte Carlo errors of the sum
                "mean_ratio_std": (
                    values.sum(0)
                    / ref.sum(0)
                    * np.sqrt(variance.sum(0) / values.sum(0) ** 2 + ref_var.sum(0) / ref.sum(0) ** 2)
                ).tolist(),
                "z_mean": z.mean(0).tolist(),
                "z_std": z.std(0).tolist(),
                "pixels": int(noisy.sum()),
                "walk_seconds": walk_seconds,
                "mitsuba_seconds": mitsuba_seconds,
            }
            out[f"{name}/{light_name}"] = row
            print(name, light_name, row, flush=True)
    return out


def inverse(s) -> dict:
    out = {}
    marble = bj.materials.get("marble")
    truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
    base = data_synth.scenes.sphere(size=s["fit_size"])
    for light_name, lights in (
        ("softbox", [data_synth.scenes.softbox(base.mesh)]),
        ("uniform", [bj.EnvironmentLight(1.0)]),
    ):
        scene = data_synth.scenes.relit(base, lights)
        target = data_synth.make_target(scene, truth, backend="mitsuba", spp=s["mitsuba_spp"], passes=s["passes"],
                                        noise="shot:1e5", seed=7, progress=False)  # fmt: skip
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fitting.fit(
                target, scene, model="own-shape", eta=1.5, tables=fitting.Tables(spp=s["paths"])
            )
        row = {"seconds": time.perf_counter() - t0}
        row.update(coefficient_rows(result, truth))
        out[light_name] = row
        print("inverse", light_name, row, flush=True)
    return out


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    out = {"forward": forward(s)}
    if s["fit_size"]:
        out["inverse"] = inverse(s)
    return out


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    lines = [
        "## Area lights and environment maps through a dielectric (`benchmarks.lights`)",
        "",
        f"{s['size']} px; the exact walk at {s['spp']} spp against per-channel Mitsuba 3 at "
        f"{s['mitsuba_spp']} spp x {s['passes']} passes. Goal (issue 45): mean within 1%, z mean within "
        "±0.15, z std 0.8–1.25.",
        "",
        "| object / light | mean ratio (R, G, B) ± its standard error | z mean | z std | pixels |",
        "|---|---|---|---|---|",
    ]
    for name, row in r["forward"].items():
        lines.append(
            f"| {name} | {', '.join(f'{x:.3f} ± {e:.3f}' for x, e in zip(row['mean_ratio'], row['mean_ratio_std'], strict=True))} | "
            f"{', '.join(f'{x:+.2f}' for x in row['z_mean'])} | {', '.join(f'{x:.2f}' for x in row['z_std'])} | "
            f"{row['pixels']} |"
        )
    if "inverse" in r:
        lines += [
            "",
            f"Inverse: the marble sphere at {s['fit_size']} px (per-channel Mitsuba target, shot noise 1e5), "
            f"fitted on the exact rung ({s['paths']} paths) from the brightness guess.",
            "",
            "| light | σ_a error % | σ_s error % | σ_s reported as | truths in 95% | time |",
            "|---|---|---|---|---|---|",
        ]
        for light, row in r["inverse"].items():
            held = row["sigma_a_in_95"] + row["sigma_s_in_95"]
            lines.append(
                f"| {light} | {', '.join(f'{100 * x:+.1f}' for x in row['sigma_a_error'])} | "
                f"{', '.join(f'{100 * x:+.1f}' for x in row['sigma_s_error'])} | {', '.join(row['sigma_s_kinds'])} | "
                f"{sum(held)} of 6 | {row['seconds']:.0f} s |"
            )
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("lights", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
