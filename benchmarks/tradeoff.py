"""The speed/accuracy trade of every knob, the fit-level trade, and scaling.

    python -m benchmarks.tradeoff [--quick]

Forward trade: marble (eta 1.5) and skin1 (eta 1.3) on data_synth's cube at two sizes (full:
128 and 256 px; quick: 64 and 128).  Around a base setting (n_samples, 64 bins, 32 single-scattering
nodes, pbd with 32 depth nodes, float32, binned) one knob moves at a time: n_samples, n_bins,
n_single_nodes, n_depth, model, dtype, mode.  Each case reports prepare / compile / forward /
value+Jacobian (6 coefficients, jacfwd) time and its error against this model's converged render
(4x the samples, 128 bins, 64 nodes, 256 depth nodes, exact mode for the diffusion sum at the
smaller size).  Error against the Mitsuba 3 ground truth (index-matched copy of the scene, eta = 1,
high spp) for the samples and model knobs.  Peak RSS of the process is recorded after each case
(monotone: a per-case figure is in benchmarks/render.py).

Fit trade: n_samples x model, least-squares wall time (after compile) and the recovered
coefficients' max relative error, on a target of this renderer (pbd, more samples, other seed)
and on a Mitsuba target (eta = 1).

Scaling: binned and exact forward time vs pixels and vs samples, with fitted log-log exponents.
Writes benchmarks/results/tradeoff.json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json

BASE = {
    "n_samples": 65536,
    "n_bins": 64,
    "n_single_nodes": 32,
    "n_depth": 32,
    "model": "pbd",
    "dtype": "float32",
    "mode": "binned",
}


def _errors(image, reference, mask):
    ref = reference[mask]
    keep = ref.max(-1) > 1e-3 * ref.max()
    diff = image[mask] - ref
    return {
        "mean_rel": float(np.mean(np.abs(diff[keep]) / ref[keep])),
        "rel_rmse": float(np.sqrt(np.mean(diff**2)) / np.sqrt(np.mean(ref**2))),
    }


def _model(settings):
    """The profile model of a case; ``n_depth`` is photon beam diffusion's own setting."""
    import bssrdf_jax as bj

    if settings["model"] == "pbd":
        return bj.models.PhotonBeamDiffusion(n_depth=settings["n_depth"])
    return bj.models.resolve_model(settings["model"])


def run_case(scene, material, settings, reference=None, mitsuba=None, jacobian=True):
    import jax
    import jax.numpy as jnp

    import bssrdf_jax as bj

    x64 = settings["dtype"] == "float64"
    with jax.enable_x64(x64):
        m = bj.Material(material.sigma_a, material.sigma_s, material.g, material.eta)
        t0 = time.perf_counter()
        prepared = bj.prepare(
            scene,
            eta=float(material.eta),
            n_samples=settings["n_samples"],
            n_bins=settings["n_bins"],
            n_single_nodes=settings["n_single_nodes"],
            seed=0,
            progress=False,
        )
        prepare_s = time.perf_counter() - t0
        kw = {"model": _model(settings), "mode": settings["mode"]}
        fn = jax.jit(lambda mat: bj.render(prepared, mat, **kw))
        t0 = time.perf_counter()
        image = np.asarray(jax.block_until_ready(fn(m)), np.float64)
        compile_s = time.perf_counter() - t0
        reps = 5 if settings["mode"] == "binned" else 1
        t0 = time.perf_counter()
        for _ in range(reps):
            jax.block_until_ready(fn(m))
        forward_s = (time.perf_counter() - t0) / reps
        out = {**settings, "prepare_s": prepare_s, "compile_s": compile_s, "forward_s": forward_s}
        if jacobian:
            theta = jnp.log(jnp.concatenate([m.sigma_a, m.sigma_s]))

            def of_theta(t):
                return bj.render_pixels(
                    prepared, bj.Material(jnp.exp(t[:3]), jnp.exp(t[3:]), m.g, m.eta), **kw
                )

            jac = jax.jit(jax.jacfwd(of_theta))
            t0 = time.perf_counter()
            jax.block_until_ready(jac(theta))
            out["jacobian_compile_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(jac(theta))
            out["jacobian_s"] = time.perf_counter() - t0
    if reference is not None:
        out["error_vs_converged"] = _errors(image, reference, prepared.mask)
    if mitsuba is not None:
        out["error_vs_mitsuba"] = _errors(image, mitsuba, prepared.mask)
    out["peak_rss_mb"] = peak_rss_mb()
    return out, image


def converged(scene, material, settings, size_small):
    import bssrdf_jax as bj

    prepared = bj.prepare(
        scene,
        eta=float(material.eta),
        n_samples=4 * settings["n_samples"],
        n_bins=128,
        n_single_nodes=64,
        seed=12345,
        progress=False,
    )
    mode = "exact" if size_small else "binned"
    model = _model({**settings, "n_depth": 256})
    return np.asarray(bj.render(prepared, material, model=model, mode=mode), np.float64)


def forward_trade(args, report):
    import bssrdf_jax as bj
    import data_synth
    from data_synth._mitsuba import render_mitsuba

    sweeps = {
        "n_samples": [4096, 16384, 65536] if not args.quick else [4096, 16384],
        "n_bins": [16, 32, 64, 128],
        "n_single_nodes": [4, 8, 16, 32],
        "n_depth": [8, 16, 32, 64],
        "model": ["jensen2001", "better_dipole", "pbd"],
        "dtype": ["float32", "float64"],
        "mode": ["binned", "exact"],
    }
    base = dict(BASE, n_samples=args.base_samples)
    rows = []
    for name in args.materials.split(","):
        preset = bj.materials.get(name)
        for size in args.sizes:
            scene = data_synth.scenes.cube(size=size)
            small = size == min(args.sizes)
            t0 = time.perf_counter()
            references = {
                model: converged(scene, preset, {**base, "model": model}, small) for model in sweeps["model"]
            }
            print(f"{name} {size}px: converged references in {time.perf_counter() - t0:.0f} s", flush=True)
            matched = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
            ground_truth = None
            if small and args.mitsuba:
                t0 = time.perf_counter()
                ground_truth, _ = render_mitsuba(scene, matched, spp=args.mitsuba_spp, passes=4, seed=77)
                ground_truth = np.asarray(ground_truth, np.float64)
                print(
                    f"  mitsuba ground truth {4 * args.mitsuba_spp} spp in {time.perf_counter() - t0:.0f} s",
                    flush=True,
                )
            for knob, values in sweeps.items():
                for value in values:
                    settings = {**base, knob: value}
                    if knob != "n_samples" and value == base[knob] and knob != "model":
                        continue  # the base case is run once, under "model"
                    if settings["mode"] == "exact" and not small:
                        continue
                    if knob == "mode" and value == "exact":
                        settings["n_samples"] = min(settings["n_samples"], 16384)
                    row, _ = run_case(
                        scene,
                        preset,
                        settings,
                        references[settings["model"]],
                        jacobian=settings["mode"] == "binned",
                    )
                    row.update({"material": name, "size": size, "knob": knob, "value": value})
                    if ground_truth is not None and knob in ("n_samples", "model"):
                        gt_row, _ = run_case(scene, matched, settings, None, ground_truth, jacobian=False)
                        row["error_vs_mitsuba_eta1"] = gt_row["error_vs_mitsuba"]
                    rows.append(row)
                    err = row["error_vs_converged"]["mean_rel"]
                    print(
                        f"  {knob}={value}: forward {1e3 * row['forward_s']:.1f} ms, jac "
                        f"{row.get('jacobian_s', float('nan')):.2f} s, err {100 * err:.2f}%"
                        + (
                            f", vs mitsuba {100 * row['error_vs_mitsuba_eta1']['mean_rel']:.1f}%"
                            if "error_vs_mitsuba_eta1" in row
                            else ""
                        ),
                        flush=True,
                    )
    report["forward"] = rows


def fit_trade(args, report):
    import bssrdf_jax as bj
    import data_synth
    import fitting

    preset = bj.materials.get("marble")
    truth = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
    scene = data_synth.scenes.cube(size=args.fit_size)
    targets = {
        "own (pbd)": data_synth.make_target(
            scene, truth, backend="bssrdf", noise="shot:1e5", seed=5, progress=False
        )
    }
    if args.mitsuba:
        targets["mitsuba"] = data_synth.make_target(
            scene,
            truth,
            backend="mitsuba",
            noise="shot:1e5",
            spp=args.mitsuba_spp,
            passes=4,
            seed=6,
            progress=False,
        )
    rows = []
    for n_samples in [4096, 16384, 65536] if not args.quick else [4096, 16384]:
        prepared = bj.prepare(scene, eta=1.0, n_samples=n_samples, n_single_nodes=16, seed=0, progress=False)
        for model in bj.profiles.MODELS:
            for label, target in targets.items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    fitting.fit(target, prepared, model=model, max_steps=2)  # compile
                    t0 = time.perf_counter()
                    result = fitting.fit(target, prepared, model=model)
                seconds = time.perf_counter() - t0
                errs = {
                    k: np.abs(
                        np.asarray(getattr(result.material, k)) / np.asarray(getattr(truth, k)) - 1
                    ).tolist()
                    for k in ("sigma_a", "sigma_s")
                }
                worst = max(max(v) for v in errs.values())
                rows.append(
                    {
                        "n_samples": n_samples,
                        "model": model,
                        "target": label,
                        "fit_s": seconds,
                        "iterations": result.iterations,
                        "max_rel_error": worst,
                        "rel_errors": errs,
                    }
                )
                print(
                    f"fit {label} n={n_samples} {model}: {seconds:.2f} s, max coefficient error {100 * worst:.1f}%",
                    flush=True,
                )
    report["fit"] = rows


def scaling(args, report):
    import bssrdf_jax as bj
    import data_synth

    preset = bj.materials.get("marble")
    rows = []
    sizes = [32, 64, 128] if args.quick else [32, 64, 128, 256]
    for size in sizes:
        scene = data_synth.scenes.cube(size=size)
        for n_samples in [4096, 16384, 65536]:
            for mode in ("binned", "exact"):
                if mode == "exact" and size * size * n_samples > 128 * 128 * 16384:
                    continue
                settings = {**BASE, "n_samples": n_samples, "mode": mode, "n_single_nodes": 8}
                row, _ = run_case(scene, preset, settings, jacobian=False)
                row.update({"size": size, "pixels": size * size})
                rows.append(row)
    fits = {}
    for mode in ("binned", "exact"):
        for var, fixed in (("n_samples", "size"), ("pixels", "n_samples")):
            exps = []
            for f in sorted({r[fixed] for r in rows if r["mode"] == mode}):
                sub = [r for r in rows if r["mode"] == mode and r[fixed] == f]
                if len(sub) >= 2:
                    x = np.log([r[var] for r in sub])
                    exps.append(
                        {
                            fixed: f,
                            "forward": float(np.polyfit(x, np.log([r["forward_s"] for r in sub]), 1)[0]),
                            "prepare": float(np.polyfit(x, np.log([r["prepare_s"] for r in sub]), 1)[0]),
                        }
                    )
            fits[f"{mode}_vs_{var}"] = exps
    print("scaling exponents:", fits, flush=True)
    report["scaling"] = {"rows": rows, "exponents": fits}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--no-mitsuba", dest="mitsuba", action="store_false")
    parser.add_argument("--parts", default="forward,fit,scaling")
    parser.add_argument("--materials", default="marble,skin1")
    parser.add_argument("--sizes", help="comma-separated image sizes of the forward trade")
    args = parser.parse_args(argv)
    if args.sizes:
        args.sizes = [int(x) for x in args.sizes.split(",")]
    else:
        args.sizes = [64, 128] if args.quick else [128, 256]
    args.base_samples = 16384 if args.quick else 65536
    args.mitsuba_spp = 256 if args.quick else 1024
    args.fit_size = 64
    report = {"machine": machine(), "settings": {k: v for k, v in vars(args).items()}, "base": BASE}
    if args.mitsuba:
        try:
            from data_synth._mitsuba import load_mitsuba

            load_mitsuba()
        except ImportError:
            args.mitsuba = False
    for part in args.parts.split(","):
        {"forward": forward_trade, "fit": fit_trade, "scaling": scaling}[part](args, report)
    print(f"wrote {write_json('tradeoff.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
