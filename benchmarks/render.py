"""The ladder's cost and error: each profile model and the exact rung on one scene.

A 20 mm cube of marble's coefficients, index-matched (eta = 1) under a directional light, so the
exact walk (the reference here: :func:`bssrdf_jax.transport.walk_direct`, its own seed) sees the
same light.  Per model: the render's compile time, its steady time, the time of its value and
Jacobian in the six log coefficients, and its error against the walk (mean radiance over the
object, and the per-pixel rms relative difference where the walk is precise).  The exact rung: the
path table's trace time, its render and its error.  Prepare's time at the tier's sample count.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj
import data_synth

from ._record import parse, write

# big_size / big_samples: a large preparation (issue 47: 1,048,576 samples at 256 px), timed after
# the first one compiled what preparing needs
SETTINGS = {
    "smoke": {"size": 16, "n_samples": 4096, "spp": 16, "reference_spp": 64, "repeats": 2,
              "big_size": 32, "big_samples": 16384},
    "quick": {"size": 64, "n_samples": 65536, "spp": 64, "reference_spp": 512, "repeats": 5,
              "big_size": 256, "big_samples": 1048576},
    "full": {"size": 128, "n_samples": 262144, "spp": 256, "reference_spp": 2048, "repeats": 10,
             "big_size": 256, "big_samples": 1048576},
}  # fmt: skip
PROFILE_MODELS = ("jensen2001", "better_dipole", "pbd", "tabulated")


def _material():
    marble = bj.materials.get("marble")
    return bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.0)


def _steady(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _errors(image, exact, variance):
    values = np.asarray(image, np.float64)
    mean_ratio = values.sum(0) / exact.sum(0)
    precise = np.all(variance < (0.1 * exact) ** 2, axis=1) & np.all(exact > 0, axis=1)
    rel = values[precise] / exact[precise] - 1.0
    return {
        "mean_ratio": mean_ratio.tolist(),
        "rms_pixel_error": float(np.sqrt(np.mean(rel**2))) if precise.any() else None,
        "pixels_compared": int(precise.sum()),
    }


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    material = _material()
    scene = data_synth.scenes.cube(size=s["size"])
    origins, directions = scene.camera.rays()
    rows = np.flatnonzero(scene.mesh.ray.intersects_any(origins, directions))
    t0 = time.perf_counter()
    exact, variance = bj.transport.walk_direct(scene, material, spp=s["reference_spp"], seed=11, pixels=rows)
    reference_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    prepared = bj.prepare(scene, eta=1.0, n_samples=s["n_samples"], progress=False)
    prepare_seconds = time.perf_counter() - t0
    big = data_synth.scenes.cube(size=s["big_size"])
    t0 = time.perf_counter()
    bj.prepare(big, eta=1.0, n_samples=s["big_samples"], progress=False)
    big_prepare_seconds = time.perf_counter() - t0
    theta0 = jnp.log(jnp.concatenate([material.sigma_a, material.sigma_s]))
    out = {
        "prepare_seconds": prepare_seconds,
        "big_prepare_seconds": big_prepare_seconds,
        "reference_seconds": reference_seconds,
        "models": {},
    }
    for name in PROFILE_MODELS:

        def image(theta, name=name):
            m = bj.Material(jnp.exp(theta[:3]), jnp.exp(theta[3:]), 0.0, 1.0)
            return bj.render(prepared, m, model=name)

        forward = jax.jit(image)
        jacobian = jax.jit(jax.jacfwd(lambda t, f=image: f(t).reshape(-1)))
        t0 = time.perf_counter()
        first = jax.block_until_ready(forward(theta0))
        compile_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(jacobian(theta0))
        jacobian_compile = time.perf_counter() - t0
        row = {
            "compile_seconds": compile_seconds,
            "render_seconds": _steady(lambda f=forward: f(theta0), s["repeats"]),
            "jacobian_compile_seconds": jacobian_compile,
            "jacobian_seconds": _steady(lambda j=jacobian: j(theta0), s["repeats"]),
        }
        row.update(_errors(np.asarray(first).reshape(-1, 3)[rows], exact, variance))
        out["models"][name] = row
        print(name, {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}, flush=True)
    t0 = time.perf_counter()
    table = bj.trace_paths(scene, around=material, spp=s["spp"], progress=False, seed=1)
    trace_seconds = time.perf_counter() - t0
    forward = jax.jit(lambda t: bj.render(table, bj.Material(jnp.exp(t[:3]), jnp.exp(t[3:]), 0.0, 1.0)))
    t0 = time.perf_counter()
    first = jax.block_until_ready(forward(theta0))
    compile_seconds = time.perf_counter() - t0
    row = {
        "trace_seconds": trace_seconds,
        "compile_seconds": compile_seconds,
        "render_seconds": _steady(lambda: forward(theta0), s["repeats"]),
    }
    row.update(_errors(np.asarray(first).reshape(-1, 3)[rows], exact, variance))
    out["models"]["own-shape"] = row
    print("own-shape", row, flush=True)
    return out


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    lines = [
        "## The ladder: cost and error (`benchmarks.render`)",
        "",
        f"{s['size']} px cube (20 mm) of marble's coefficients, eta = 1, directional light; profile models "
        f"prepared with {s['n_samples']:,} samples ({r['prepare_seconds']:.1f} s; at {s['big_size']} px with "
        f"{s['big_samples']:,} samples {r['big_prepare_seconds']:.1f} s), the exact rung traced at "
        f"{s['spp']} paths per pixel and node; error against the exact walk at {s['reference_spp']} spp "
        f"(another seed): mean radiance over the object (R, G, B) and rms per-pixel relative difference "
        "where the walk is within 10% (its own error is in the figure).",
        "",
        "| rung | compile | render | value + Jacobian | trace | mean ratio to exact (R, G, B) | rms pixel error |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in r["models"].items():
        ratio = ", ".join(f"{x:.3f}" for x in row["mean_ratio"])
        jac = f"{row['jacobian_seconds'] * 1e3:.1f} ms" if "jacobian_seconds" in row else "-"
        trace = f"{row['trace_seconds']:.1f} s" if "trace_seconds" in row else "-"
        rms = "-" if row["rms_pixel_error"] is None else f"{100 * row['rms_pixel_error']:.1f}%"
        lines.append(
            f"| {name} | {row['compile_seconds']:.2f} s | {row['render_seconds'] * 1e3:.2f} ms | {jac} | {trace} | "
            f"{ratio} | {rms} |"
        )
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("render", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
