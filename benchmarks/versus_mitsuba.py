"""This library against the brute-force alternative, Mitsuba 3 (llvm_ad_rgb), on the marble cube.

    python -m benchmarks.versus_mitsuba [--size 64] [--quick]

Index-matched (eta = 1: Mitsuba cannot take a directional light through a smooth dielectric), top
light, data_synth's cube.  Same machine, same run.

Forward, two ratios of Mitsuba's time to ours (steady-state binned forward time at the default
settings; prepare reported separately: it is paid once per geometry).  Accuracy: both images
against the same reference, a converged Mitsuba render; Mitsuba's time to reach our error (which
the profile model's error dominates) is interpolated on its measured RMSE ~ spp^-1/2 line, or is
the fewest samples measured if those already reach it.  Precision: each renderer against its *own*
converged image (how fast each converges to its own answer, not how right that answer is).

Inverse: time to reach 5% error on every coefficient (sigma_a and sigma_s, each channel) from the
same initial guess (fitting's brightness-based default).  Ours: fitting.fit on a target of this
model (no model error), timed per solver step through optimistix.  Mitsuba: prbvolpath + Adam
(lr 0.02, 8 spp per step, as in Mitsuba's volumetric inverse-rendering tutorial) on albedo and
sigma_t against a Mitsuba target, for at most --budget seconds.  Both are also run on the other
renderer's target to show the model error.  Writes benchmarks/results/versus_mitsuba.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings

import numpy as np

from benchmarks._common import machine, write_json


def _rel_rmse(image, reference, mask):
    diff = image[mask] - reference[mask]
    return float(np.sqrt(np.mean(diff**2)) / np.sqrt(np.mean(reference[mask] ** 2)))


def coefficient_error(material, truth):
    errors = []
    for key in ("sigma_a", "sigma_s"):
        errors.append(
            np.abs(np.asarray(getattr(material, key), np.float64) / np.asarray(getattr(truth, key)) - 1)
        )
    return float(np.max(errors))


def forward(scene, truth, args):
    import jax

    import bssrdf_jax as bj
    from data_synth._mitsuba import render_mitsuba

    t0 = time.perf_counter()
    prepared = bj.prepare(scene, eta=1.0, n_samples=args.samples, seed=0, progress=False)
    prepare_s = time.perf_counter() - t0
    # the default model, bound to the material's g and eta before tracing (tabulated needs it)
    model = bj.models.resolve_model(bj.models.DEFAULT_MODEL).for_material(truth)
    fn = jax.jit(lambda m: bj.render(prepared, m, model=model))
    t0 = time.perf_counter()
    ours = np.asarray(jax.block_until_ready(fn(truth)))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(truth))
        times.append(time.perf_counter() - t0)
    forward_s = float(np.median(times))
    converged_prep = bj.prepare(
        scene, eta=1.0, n_samples=4 * args.samples, seed=7, n_single_nodes=64, progress=False
    )
    ours_converged = np.asarray(bj.render(converged_prep, truth))
    mask = prepared.mask & converged_prep.mask
    ours_err = _rel_rmse(ours, ours_converged, mask)  # precision: against our own converged image

    reference, _ = render_mitsuba(scene, truth, spp=args.reference_spp, passes=4, seed=1000)
    render_mitsuba(scene, truth, spp=1, passes=1, seed=999)  # warm up: kernel compilation
    sweep = []
    for spp in args.spp_sweep:
        t0 = time.perf_counter()
        image, _ = render_mitsuba(scene, truth, spp=spp, passes=1, seed=spp)
        seconds = time.perf_counter() - t0
        sweep.append({"spp": spp, "seconds": seconds, "rel_rmse": _rel_rmse(image, reference, mask)})
        print(f"  mitsuba {spp} spp: {seconds:.2f} s, rel RMSE {sweep[-1]['rel_rmse']:.4f}", flush=True)
    # fit rmse = c / sqrt(spp) on the higher half, seconds = s * spp
    hi = sweep[len(sweep) // 2 :]
    c = float(np.exp(np.mean([np.log(p["rel_rmse"] * np.sqrt(p["spp"])) for p in hi])))
    per_spp = float(np.mean([p["seconds"] / p["spp"] for p in hi]))
    spp_needed = (c / ours_err) ** 2
    mitsuba_s = spp_needed * per_spp
    # accuracy: both against the same reference (the converged Mitsuba image).  Ours is limited by
    # the profile model's error, so Mitsuba needs far fewer samples to be as accurate
    ours_accuracy = _rel_rmse(ours, reference, mask)
    lowest = min(sweep, key=lambda p: p["spp"])
    if lowest["rel_rmse"] <= ours_accuracy:  # already as accurate at the fewest samples measured
        accuracy_spp, accuracy_s = lowest["spp"], lowest["seconds"]
    else:
        accuracy_spp = (c / ours_accuracy) ** 2
        accuracy_s = accuracy_spp * per_spp
    return {
        "ours": {
            "prepare_s": prepare_s,
            "compile_s": compile_s,
            "forward_s": forward_s,
            "rel_rmse_vs_own_converged": ours_err,
            "n_samples": args.samples,
        },
        "mitsuba": {
            "sweep": sweep,
            "reference_spp": 4 * args.reference_spp,
            "rmse_constant": c,
            "seconds_per_spp": per_spp,
            "spp_to_match": spp_needed,
            "seconds_to_match": mitsuba_s,
        },
        "speed_ratio_forward": mitsuba_s / forward_s,
        "speed_ratio_including_prepare": mitsuba_s / (forward_s + prepare_s),
        "accuracy": {
            "ours_rel_rmse_vs_mitsuba_reference": ours_accuracy,
            "mitsuba_spp_to_match": accuracy_spp,
            "mitsuba_seconds_to_match": accuracy_s,
            "speed_ratio_forward": accuracy_s / forward_s,
            "speed_ratio_including_prepare": accuracy_s / (forward_s + prepare_s),
        },
    }


def ours_inverse(scene, truth, target, args, label):
    import bssrdf_jax as bj
    import fitting

    t0 = time.perf_counter()
    prepared = bj.prepare(scene, eta=1.0, n_samples=args.samples, seed=0, n_single_nodes=16, progress=False)
    prepare_s = time.perf_counter() - t0
    trace = []
    for steps in (1, 2, 4, 8, 16, 32, 64, 200):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fitting.fit(target, prepared, max_steps=steps)  # max_steps is static: compile first
            t0 = time.perf_counter()
            result = fitting.fit(target, prepared, max_steps=steps)
        trace.append(
            {
                "max_steps": steps,
                "seconds": time.perf_counter() - t0,
                "error": coefficient_error(result.material, truth),
                "iterations": result.iterations,
            }
        )
        if result.converged:
            break
    reached = [p["seconds"] for p in trace if p["error"] <= 0.05]
    print(
        f"  ours on {label}: final error {trace[-1]['error']:.3f} in {trace[-1]['seconds']:.2f} s", flush=True
    )
    return {
        "prepare_s": prepare_s,
        "trace": trace,
        "seconds_to_5pct": reached[0] if reached else None,
        "final_error": trace[-1]["error"],
    }


def mitsuba_inverse(scene, truth, init, target_image, mask, args, label):
    import drjit as dr

    import bssrdf_jax as bj
    from data_synth._mitsuba import load_mitsuba, scene_dict

    mi = load_mitsuba("llvm_ad_rgb")
    tmp = tempfile.mkdtemp()
    path = os.path.join(tmp, "mesh.ply")
    scene.mesh.export(path)
    d = scene_dict(scene, init, path, -1, args.opt_spp)
    d["integrator"] = {"type": "prbvolpath", "max_depth": -1}
    loaded = mi.load_dict(d)
    params = mi.traverse(loaded)
    k_albedo = "object.interior_medium.albedo.value.value"
    k_sigma = "object.interior_medium.sigma_t.value.value"
    scale = float(params["object.interior_medium.scale"])
    target = mi.TensorXf(np.asarray(target_image, np.float32))
    opt = mi.ad.Adam(lr=args.lr)
    opt[k_albedo] = params[k_albedo]
    opt[k_sigma] = params[k_sigma]
    params.update(opt)
    trace = []
    t_start = time.perf_counter()
    it = 0
    while time.perf_counter() - t_start < args.budget:
        image = mi.render(loaded, params, spp=args.opt_spp, seed=it)
        loss = dr.mean(dr.square(image - target))
        dr.backward(loss)
        opt.step()
        opt[k_albedo] = dr.clip(opt[k_albedo], 1e-4, 0.99999)
        opt[k_sigma] = dr.clip(opt[k_sigma], 1e-6, 10.0)
        params.update(opt)
        it += 1
        albedo = np.array(opt[k_albedo]).reshape(-1)[:3]
        sigma_t = np.array(opt[k_sigma]).reshape(-1)[:3] * scale
        m = bj.Material(sigma_t * (1 - albedo), sigma_t * albedo, truth.g, 1.0)
        trace.append(
            {
                "iteration": it,
                "seconds": time.perf_counter() - t_start,
                "error": coefficient_error(m, truth),
                "albedo": albedo.tolist(),
                "sigma_t": sigma_t.tolist(),
            }
        )
    reached = [p["seconds"] for p in trace if p["error"] <= 0.05]
    print(
        f"  mitsuba on {label}: {it} Adam steps in {trace[-1]['seconds']:.1f} s, final error "
        f"{trace[-1]['error']:.3f}, best {min(p['error'] for p in trace):.3f}",
        flush=True,
    )
    return {
        "trace": trace[:: max(1, len(trace) // 200)],
        "iterations": it,
        "seconds_to_5pct": reached[0] if reached else None,
        "final_error": trace[-1]["error"],
        "best_error": min(p["error"] for p in trace),
        "budget_s": args.budget,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--reference-spp", type=int, default=4096, help="per pass, 4 passes")
    parser.add_argument("--spp-sweep", default="4,16,64,256")
    parser.add_argument("--opt-spp", type=int, default=8)
    parser.add_argument("--lr", type=float, default=0.02)
    parser.add_argument(
        "--budget", type=float, default=300.0, help="seconds of Mitsuba optimisation per target"
    )
    parser.add_argument("--quick", action="store_true", help="1024-spp reference, 60 s Mitsuba budget")
    args = parser.parse_args(argv)
    if args.quick:
        args.reference_spp, args.budget, args.spp_sweep = 1024, 60.0, "4,16,64"
    args.spp_sweep = [int(s) for s in args.spp_sweep.split(",")]

    import bssrdf_jax as bj
    import data_synth
    import fitting

    preset = bj.materials.get("marble")
    truth = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
    scene = data_synth.scenes.cube(size=args.size)
    report = {"machine": machine(), "settings": vars(args), "material": "marble (eta = 1)"}
    print("forward", flush=True)
    report["forward"] = forward(scene, truth, args)
    print(f"  forward speed ratio {report['forward']['speed_ratio_forward']:.0f}x", flush=True)

    print("inverse", flush=True)
    own = data_synth.make_target(scene, truth, backend="bssrdf", noise="shot:1e5", seed=3, progress=False)
    mit = data_synth.make_target(
        scene,
        truth,
        backend="mitsuba",
        noise="shot:1e5",
        spp=args.reference_spp // 4,
        passes=4,
        seed=4,
        progress=False,
    )
    prepared = bj.prepare(scene, eta=1.0, n_samples=args.samples, seed=0, n_single_nodes=16, progress=False)
    init = fitting.default_initial_material([own.image], [prepared], g=float(truth.g[0]), eta=1.0)
    report["inverse"] = {
        "initial_error": coefficient_error(init, truth),
        "ours_on_own_target": ours_inverse(scene, truth, own, args, "own-model target"),
        "ours_on_mitsuba_target": ours_inverse(scene, truth, mit, args, "Mitsuba target"),
        "mitsuba_on_mitsuba_target": mitsuba_inverse(
            scene, truth, init, mit.image, mit.mask, args, "Mitsuba target"
        ),
    }
    # at equal accuracy against the same reference (the Mitsuba target): the error both reach
    inv = report["inverse"]
    ours_m, mit_m = inv["ours_on_mitsuba_target"], inv["mitsuba_on_mitsuba_target"]
    common = max(ours_m["final_error"], mit_m["best_error"])

    def time_to(trace, error):
        reached = [p["seconds"] for p in trace if p["error"] <= error]
        return reached[0] if reached else None

    ours_t, mit_t = time_to(ours_m["trace"], common), time_to(mit_m["trace"], common)
    report["inverse_same_reference"] = {
        "common_error": common,
        "ours_seconds": ours_t,
        "mitsuba_seconds": mit_t,
        "speed_ratio": None if not (ours_t and mit_t) else mit_t / ours_t,
    }
    # precision only: each on a target of its own model (no model error for either)
    own_t = inv["ours_on_own_target"]["seconds_to_5pct"]
    mit_5 = mit_m["seconds_to_5pct"]
    if own_t and mit_5:
        report["speed_ratio_inverse"] = mit_5 / own_t
        report["speed_ratio_inverse_bound"] = "exact"
    elif own_t:
        report["speed_ratio_inverse"] = args.budget / own_t
        report["speed_ratio_inverse_bound"] = "lower bound: Mitsuba did not reach 5% within its budget"
    print(f"  inverse at equal accuracy: {report['inverse_same_reference']}")
    print(f"wrote {write_json('versus_mitsuba.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
