"""Benchmark of fitting on a 128x128 target of the marble cube (6 parameters).

    python -m benchmarks.fit [--size 128] [--steps 5000] [--walkers 32] [--quick]

Least squares from the default initial guess (first call incl. compile, then steady state) and
emcee sampling (compile excluded) with the default likelihood (QR-compressed linear form), then,
side by side, a shorter chain with the direct likelihood (every pixel rendered per walker).
Writes benchmarks/results/fit.json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--walkers", type=int, default=32)
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--single-nodes", type=int, default=8)
    parser.add_argument("--quick", action="store_true", help="64 px, 300 steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.steps = 64, 300

    import bssrdf_jax as bj
    import data_synth
    import fitting

    truth = bj.materials.get("marble")
    scene = data_synth.scenes.cube(size=args.size)
    t0 = time.perf_counter()
    target = data_synth.make_target(scene, truth, noise="shot:1e4", seed=1, n_samples=131072, progress=False)
    synth_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    prepared = bj.prepare(
        scene, eta=1.5, n_samples=args.samples, n_single_nodes=args.single_nodes, progress=False
    )
    prepare_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fitting.fit(target, prepared)  # first call: includes compilation
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = fitting.fit(target, prepared)
    steady_s = time.perf_counter() - t0
    rel = {
        k: (np.asarray(getattr(result.material, k)) / np.asarray(getattr(truth, k)) - 1).tolist()
        for k in ("sigma_a", "sigma_s")
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chain = fitting.mcmc(
            target, prepared, result, n_walkers=args.walkers, n_steps=args.steps, progress=False
        )
        direct_steps = min(args.steps, 300)
        direct = fitting.mcmc(
            target,
            prepared,
            result,
            n_walkers=args.walkers,
            n_steps=direct_steps,
            progress=False,
            compress=False,
        )
    covered = {
        k: [
            bool(
                chain.summary[k]["q16"][c]
                <= float(np.asarray(getattr(truth, k))[c])
                <= chain.summary[k]["q84"][c]
            )
            for c in range(3)
        ]
        for k in ("sigma_a", "sigma_s")
    }
    report = {
        "machine": machine(),
        "size": args.size,
        "pixels": prepared.n_pixels,
        "fit_samples": args.samples,
        "single_nodes": args.single_nodes,
        "synth_s": synth_s,
        "prepare_s": prepare_s,
        "least_squares_first_call_s": first_s,
        "least_squares_steady_s": steady_s,
        "least_squares_iterations": result.iterations,
        "least_squares_relative_error": rel,
        "mcmc_walkers": args.walkers,
        "mcmc_steps": args.steps,
        "mcmc_s": chain.seconds,
        "mcmc_ms_per_step": 1e3 * chain.seconds / args.steps,
        "mcmc_likelihood": chain.likelihood,
        "mcmc_direct_steps": direct_steps,
        "mcmc_direct_ms_per_step": 1e3 * direct.seconds / direct_steps,
        "mcmc_compressed_speedup": (direct.seconds / direct_steps) / (chain.seconds / args.steps),
        "mcmc_acceptance": chain.acceptance_fraction,
        "mcmc_autocorr_time": chain.autocorr_time.tolist(),
        "mcmc_68_covers_truth": covered,
        "mcmc_warnings": chain.warnings,
        "peak_rss_mb": peak_rss_mb(),
    }
    print(report)
    print(f"wrote {write_json('fit_quick.json' if args.quick else 'fit.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
