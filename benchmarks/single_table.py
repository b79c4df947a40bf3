"""Single scattering tabulated over path length (``single_intervals``) vs the direct evaluation.

    python -m benchmarks.single_table [--size 128] [--quick]

On data_synth's marble cube (eta 1.5) and skin1 cube (eta 1.3), 8 single-scattering nodes per
view ray (the fit benchmark's setting): for the direct segment integrals and for tables of 16 to
256 path-length intervals, side by side in one run: tabulation time, the time of one batched
likelihood render of 16 walkers (what each half-step of emcee's stretch move costs; compile
excluded, median of 30), and the error of the single-scattering term and of the whole image
against the direct evaluation (pixels above 1% of the brightest single-scattered value for the
term, above 0.1% of the brightest pixel for the image).  Then the least-squares fit of each setting on one noisy target:
wall time after compile and the recovered coefficients' difference from the direct fit's; and
1,000 emcee steps of 32 walkers (the QR-compressed likelihood where the table makes the render
linear; the direct render per walker without one).
Writes benchmarks/results/single_table.json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json

INTERVALS = [16, 32, 64, 128, 256]


def _median_time(fn, repeat=30):
    import jax

    jax.block_until_ready(fn())
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(name, size, walkers=16):
    import jax
    import jax.numpy as jnp

    import bssrdf_jax as bj
    import data_synth
    import fitting

    truth = bj.materials.get(name)
    scene = data_synth.scenes.cube(size=size)
    prepared = bj.prepare(scene, eta=float(truth.eta), n_samples=16384, n_single_nodes=8, progress=False)
    n = prepared.n_pixels
    # the default model, bound to the material's g and eta before tracing (tabulated needs it)
    model = bj.models.resolve_model(bj.models.DEFAULT_MODEL).for_material(truth)
    scales = jnp.asarray(np.linspace(0.9, 1.1, walkers), prepared.position.dtype)
    materials = jax.vmap(lambda s: bj.Material(truth.sigma_a * s, truth.sigma_s / s, truth.g, truth.eta))(
        scales
    )

    direct_single = np.asarray(bj.render_pixels(prepared, truth, terms=("single",)) - prepared.constant)[:n]
    direct_full = np.asarray(bj.render_pixels(prepared, truth))[:n]
    bright = direct_single > 1e-2 * direct_single.max(0)
    target = data_synth.make_target(scene, truth, noise="shot:1e4", seed=3, n_samples=32768, progress=False)

    rows = []
    for intervals in [None, *INTERVALS]:
        t0 = time.perf_counter()
        table = None if intervals is None else bj.tabulate_single_scattering(prepared, truth.g, intervals)
        tabulate_s = time.perf_counter() - t0
        batched = jax.jit(
            jax.vmap(lambda m, t=table: bj.render_pixels(prepared, m, single_table=t, model=model))
        )
        row = {
            "single_intervals": intervals,
            "tabulate_s": tabulate_s,
            "batched_render_ms": 1e3 * _median_time(lambda b=batched: b(materials)),
        }
        if table is not None:
            single = np.asarray(bj.render_pixels(prepared, truth, terms=("single",), single_table=table))
            single = single[:n] - np.asarray(prepared.constant)[:n]
            full = np.asarray(bj.render_pixels(prepared, truth, single_table=table))[:n]
            row["single_total_rel_error"] = float(np.max(np.abs(single.sum(0) / direct_single.sum(0) - 1)))
            rel = np.abs(single - direct_single)[bright] / direct_single[bright]
            row["single_pixel_rel_error_p99"] = float(np.percentile(rel, 99))
            row["single_pixel_rel_error_max"] = float(rel.max())
            # over pixels above 1e-3 of the brightest (the unlit face's are down to 1e-11 of it)
            lit = direct_full > 1e-3 * direct_full.max(0)
            row["image_pixel_rel_error_max"] = float(
                np.max(np.abs(full - direct_full)[lit] / direct_full[lit])
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fitting.fit(target, prepared, single_intervals=intervals)  # compile
            t0 = time.perf_counter()
            result = fitting.fit(target, prepared, single_intervals=intervals)
            row["fit_s"] = time.perf_counter() - t0
            chain = fitting.mcmc(target, prepared, result, n_steps=1000, progress=False)
            row["mcmc_ms_per_step"] = 1e3 * chain.seconds / 1000
            row["mcmc_likelihood"] = chain.likelihood
        row["fit_sigma"] = np.concatenate([result.material.sigma_a, result.material.sigma_s]).tolist()
        rows.append(row)
        print(name, {k: v for k, v in row.items() if k != "fit_sigma"}, flush=True)
    reference = np.asarray(rows[0]["fit_sigma"])
    for row in rows:
        row["fit_rel_difference_vs_direct"] = float(
            np.max(np.abs(np.asarray(row["fit_sigma"]) / reference - 1))
        )
        row["batched_speedup_vs_direct"] = rows[0]["batched_render_ms"] / row["batched_render_ms"]
    return {"material": name, "size": size, "pixels": n, "walkers": walkers, "rows": rows}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--quick", action="store_true", help="64 px")
    args = parser.parse_args(argv)
    if args.quick:
        args.size = 64
    report = {"machine": machine(), "cases": [run(name, args.size) for name in ("marble", "skin1")]}
    report["peak_rss_mb"] = peak_rss_mb()
    print(f"wrote {write_json('single_table_quick.json' if args.quick else 'single_table.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
