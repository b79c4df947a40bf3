"""Benchmark of the forward model on the marble cube (the `bssrdf render` default scene).

    python -m benchmarks.render [--size 256] [--samples 4096,16384,65536] [--quick]

Prints a table and writes benchmarks/results/render.json.  Each case runs in its own process so
that its peak RSS is its own.  Steady-state times exclude compilation (reported separately).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, machine, peak_rss_mb, run_child, timed, write_json

HERE = Path(__file__).parent


def _scene(size: int):
    """The `bssrdf render` default scene: the 20 mm cube lit from straight above."""
    import bssrdf_jax as bj
    import data_synth

    mesh = data_synth.scenes.mesh("cube")
    camera = data_synth.scenes.framing_camera(mesh, size)
    return bj.Scene(mesh, camera, [bj.DirectionalLight((0, -1, 0), (1, 1, 1))])


def _default_model(material):
    """The default profile model, bound to the material's g and eta before tracing (the tabulated
    model loads its table for them, so it cannot bind to a traced material)."""
    import bssrdf_jax as bj

    return bj.models.resolve_model(bj.models.DEFAULT_MODEL).for_material(material)


def _params_to_material(theta, base):
    import jax.numpy as jnp

    import bssrdf_jax as bj

    return bj.Material(jnp.exp(theta[:3]), jnp.exp(theta[3:]), base.g, base.eta)


def _relative_error(image, reference, mask):
    ref = reference[mask]
    keep = ref.max(-1) > 1e-3 * ref.max()
    return float(np.mean(np.abs(image[mask][keep] - ref[keep]) / ref[keep]))


def _compile_c_loop():
    lib_dir = Path(tempfile.mkdtemp())
    lib = lib_dir / "dipole_loop.so"
    cmd = [
        "cc",
        "-O3",
        "-march=native",
        "-ffast-math",
        "-fopenmp",
        "-shared",
        "-fPIC",
        str(HERE / "dipole_loop.c"),
        "-o",
        str(lib),
        "-lm",
    ]
    subprocess.run(cmd, check=True)
    return ctypes.CDLL(str(lib)), " ".join(cmd[:-3])


def _c_loop(prepared, material):
    lib, flags = _compile_c_loop()
    f32 = np.float32
    n = prepared.n_pixels
    pix = np.ascontiguousarray(np.asarray(prepared.position)[:n], f32)
    samp = np.ascontiguousarray(np.asarray(prepared.sample_position), f32)
    power = np.ascontiguousarray(np.asarray(prepared.sample_power), f32)
    albedo = np.asarray(material.albedo_reduced, f32)
    z_r = np.asarray(material.z_r, f32)
    z_v = np.asarray(material.z_v, f32)
    s_tr = np.asarray(material.sigma_tr, f32)
    out = np.zeros((n, 3), f32)
    ptr = lambda a: a.ctypes.data_as(ctypes.POINTER(ctypes.c_float))  # noqa: E731
    args = (
        ctypes.c_int(n),
        ptr(pix),
        ctypes.c_int(len(samp)),
        ptr(samp),
        ptr(power),
        ptr(albedo),
        ptr(z_r),
        ptr(z_v),
        ptr(s_tr),
        ctypes.c_float(prepared.near_radius),
        ptr(out),
    )
    lib.dipole_sum(*args)  # warm-up
    t0 = time.perf_counter()
    lib.dipole_sum(*args)
    seconds = time.perf_counter() - t0
    return seconds, out, flags


def case(
    size: int, samples: int, seed: int, exact: bool, exact_jacobian: bool, c_loop: bool, reference: str | None
):
    import jax
    import jax.numpy as jnp

    import bssrdf_jax as bj

    marble = bj.materials.get("marble")
    model = _default_model(marble)
    t0 = time.perf_counter()
    prepared = bj.prepare(_scene(size), eta=float(marble.eta), n_samples=samples, seed=seed, progress=False)
    out = {
        "size": size,
        "samples": samples,
        "model": bj.models.DEFAULT_MODEL,
        "pixels": prepared.n_pixels,
        "prepare_s": time.perf_counter() - t0,
    }
    theta = jnp.log(jnp.concatenate([marble.sigma_a, marble.sigma_s]))
    ref = np.load(reference) if reference else None
    mask = prepared.mask
    modes = ["binned"] + (["exact"] if exact else [])
    images = {}
    for mode in modes:
        render = jax.jit(
            lambda t, mode=mode: bj.render(prepared, _params_to_material(t, marble), mode=mode, model=model)
        )
        first, best, image = timed(lambda: render(theta), repeat=2 if mode == "exact" else 5)
        images[mode] = np.asarray(image)
        out[f"{mode}_compile_s"] = first - best
        out[f"{mode}_forward_s"] = best
        if mode == "binned" or exact_jacobian:
            jac = jax.jit(
                lambda t, mode=mode: jax.jacfwd(
                    lambda u: bj.render_pixels(
                        prepared, _params_to_material(u, marble), mode=mode, model=model
                    ),
                    has_aux=False,
                )(t)
            )
            value_and_jac = jax.jit(
                lambda t, mode=mode: (
                    bj.render_pixels(prepared, _params_to_material(t, marble), mode=mode, model=model),
                    jac(t),
                )
            )
            first, best, _ = timed(lambda: value_and_jac(theta), repeat=2 if mode == "exact" else 5)
            out[f"{mode}_value_jacobian_compile_s"] = first - best
            out[f"{mode}_value_jacobian_s"] = best
        if ref is not None:
            out[f"{mode}_error_vs_converged"] = _relative_error(images[mode], ref, mask)
    if exact:
        out["binned_error_vs_exact"] = _relative_error(images["binned"], images["exact"], mask)
        if c_loop:
            # the C loop sums the classical dipole: compare it with the same model's exact sum
            dipole = {"terms": ("diffusion",), "mode": "exact", "model": "jensen2001"}
            diffusion_exact = np.asarray(bj.render(prepared, marble, **dipole))
            seconds, summed, flags = _c_loop(prepared, marble)
            n = prepared.n_pixels
            exit_ = np.asarray(prepared.diffuse_exit)[:n, None]
            # the near-field disk as the renderer takes it: bin 0's control-variate power times
            # the profile's disk average
            near = (
                np.asarray(prepared.histogram)[:, :n, 0].T
                * np.asarray(bj.profiles.disk_reflectance(prepared.near_radius, marble))
                / (np.pi * prepared.near_radius**2)
            )
            c_image = exit_ * (summed + near)
            jax_pixels = diffusion_exact.reshape(-1, 3)[np.asarray(prepared.pixel_index)[:n]]
            run = jax.jit(lambda: bj.render(prepared, marble, **dipole))
            _, jax_seconds, _ = timed(run, repeat=2)
            pairs = n * samples
            out["c_loop_s"] = seconds
            out["c_loop_flags"] = flags
            out["c_loop_pairs_per_s"] = pairs / seconds
            out["exact_diffusion_forward_s"] = jax_seconds
            out["exact_pairs_per_s"] = pairs / jax_seconds
            out["exact_fraction_of_c_loop"] = seconds / jax_seconds
            out["c_loop_max_rel_diff"] = float(
                np.max(np.abs(c_image - jax_pixels) / np.maximum(np.abs(jax_pixels), 1e-6))
            )
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def grad_memory(size: int, samples: int):
    """Peak RSS of reverse-mode AD of an exact-mode render (the memory bound)."""
    import jax
    import jax.numpy as jnp

    import bssrdf_jax as bj

    marble = bj.materials.get("marble")
    model = _default_model(marble)
    prepared = bj.prepare(_scene(size), eta=float(marble.eta), n_samples=samples, progress=False)
    before = peak_rss_mb()
    theta = jnp.log(jnp.concatenate([marble.sigma_a, marble.sigma_s]))
    grad = jax.jit(
        jax.grad(
            lambda t: jnp.sum(bj.render(prepared, _params_to_material(t, marble), mode="exact", model=model))
        )
    )
    first, best, g = timed(lambda: grad(theta), repeat=1)
    return {
        "size": size,
        "samples": samples,
        "grad_exact_s": best,
        "grad_exact_compile_s": first - best,
        "peak_rss_mb_after_prepare": before,
        "peak_rss_mb": peak_rss_mb(),
        "grad_finite": bool(np.all(np.isfinite(np.asarray(g)))),
    }


def converged(size: int, samples: int, path: str):
    import bssrdf_jax as bj

    marble = bj.materials.get("marble")
    prepared = bj.prepare(_scene(size), eta=float(marble.eta), n_samples=samples, seed=12345, progress=False)
    np.save(path, np.asarray(bj.render(prepared, marble)))
    return {"size": size, "samples": samples, "path": path}


_CHILDREN = {"case": case, "grad_memory": grad_memory, "converged": converged}


def _child(fn: str, *args) -> list[str]:
    return ["--child", json.dumps({"fn": fn, "args": list(args)})]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--samples", default="2048,16384,65536")
    parser.add_argument("--reference-samples", type=int, default=131072)
    parser.add_argument("--quick", action="store_true", help="128 px, fewer samples")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:  # internal: one case in a fresh process, {"fn": name, "args": [...]} as JSON
        call = json.loads(args.child)
        print(json.dumps(_CHILDREN[call["fn"]](*call["args"])))
        return 0
    size = 128 if args.quick else args.size
    samples = [int(s) for s in ("2048,8192" if args.quick else args.samples).split(",")]
    ref_samples = 32768 if args.quick else args.reference_samples
    ref_path = str(RESULTS / f"render_converged_{size}.npy")
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = {"machine": machine(), "scene": "marble cube, 20 mm, light from the top", "cases": []}
    report["converged"] = run_child("benchmarks.render", _child("converged", size, ref_samples, ref_path))
    for n in samples:
        exact_jac = n <= 2048  # jacfwd through the rematerialised exact sum is slow: see the notes
        c_loop = n == max(samples)
        result = run_child("benchmarks.render", _child("case", size, n, 0, True, exact_jac, c_loop, ref_path))
        report["cases"].append(result)
        print(json.dumps(result))
    report["grad_memory"] = run_child("benchmarks.render", _child("grad_memory", size, max(samples)))
    print(json.dumps(report["grad_memory"]))
    path = write_json("render.json" if not args.quick else "render_quick.json", report)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
