"""Exact transport in the object's own shape (path tables) against Mitsuba 3, forward and inverse.

    python -m benchmarks.own_shape [--size 64] [--spp 256] [--mitsuba-spp 256] [--passes 16]
                                   [--dielectric marble] [--dielectric-mitsuba-spp 64]
                                   [--materials marble,skin1] [--table-error 5]

The data_synth cube (20 mm) under its directional light, index-matched; and (``--dielectric``)
behind a smooth eta = 1.5 boundary under a uniform environment (Mitsuba: a dielectric BSDF,
``--dielectric-mitsuba-spp`` per pass).  Per case:
- reference: Mitsuba 3 volpath, each channel rendered with a grey medium (``passes`` x
  ``mitsuba-spp``), its error from the passes' spread; the target adds shot noise (1e5);
- forward: the path table traced around the truth, evaluated at the truth, against the
  reference: mean radiance ratio per channel, per-pixel z-scores (difference over the combined
  Monte Carlo std) over the pixels where the reference is positive, and over those of them a fit
  keeps (table relative std <= fitting.TABLE_RELATIVE_STD); and (``--independent-variance``) the
  same with the variances from two more tables and a second Mitsuba render (other seeds), so
  that no image is divided by its own variance estimate (which biases z for heavy-tailed pixels);
- interpolation: the table at the truth against a direct walk at the truth's exact extinction
  and albedo with the same random numbers (mean and RMS error over the table's own noise; the
  table is smoothed in sigma_t, so this includes the noise the smoothing removed);
- inverse: ``fitting.fit_own_shape`` from the pbd brightness guess (tracing included), with the
  tables' correlated error estimated from ``--table-error`` tables (0: none) and the fit
  repeated on those tables pooled (fitting.pool_table_error: least squares or the noise-corrected
  objective, whichever has the smaller estimated mean square error): bias of every coefficient
  (and of the first single-table fit, and of both pooled estimates), Laplace z-score with and
  without the table error, reduced chi^2, rounds, seconds; the fast models' error on
  this scene at the fitted material; ``fitting.mcmc`` on the (pooled) table (``--mcmc-steps``, 32
  walkers): whether each 68% interval covers the truth; Mitsuba prbvolpath + Adam (lr 0.02, 8 spp
  per step, benchmarks/versus_mitsuba.py) on the same target from the same start for the same
  wall time (``--no-adam`` skips it): its largest coefficient error, final and best;
- cost: trace seconds, scattering events per second, steady evaluation ms (compile separately),
  peak memory.
Writes benchmarks/results/own_shape.json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

from benchmarks._common import machine, peak_rss_mb, timed, write_json


def _independent_z(args, scene, truth, mitsuba_spp, image, ref, rows) -> dict:
    """Forward z-scores whose variances come from renders independent of the two images.

    A heavy-tailed Monte Carlo pixel's variance estimate rises and falls with its value (a pixel
    that missed its rare bright paths also looks less noisy), so a z-score over its own variance
    is biased low: the table's own variance pulls z below 0, the reference's pulls it above.  Here
    the table's variance is the mean of two tables traced with other seeds at the same settings,
    and the reference's the pass spread of a second Mitsuba render (another seed), both
    independent of the difference they divide: z's mean is then 0 for unbiased images.
    """
    import bssrdf_jax as bj
    import data_synth
    import fitting

    t0 = time.perf_counter()
    variance = np.mean(
        [
            np.asarray(
                bj.trace_paths(scene, truth, spp=args.spp, seed=seed, progress=False).pixel_variance(truth),
                np.float64,
            )
            for seed in (2, 3)
        ],
        axis=0,
    )
    _, mc_std = data_synth.render_mitsuba(scene, truth, spp=mitsuba_spp, passes=args.passes, seed=12)
    ref_var = np.asarray(mc_std, np.float64).reshape(-1, 3)[rows] ** 2
    positive = np.all(ref > 0, axis=1) & np.all(ref_var + variance > 0, axis=1)
    z = (image - ref)[positive] / np.sqrt(ref_var[positive] + variance[positive])
    # the pixels a fit would keep, judged by the independent variance against the reference
    reliable = positive & np.all(np.sqrt(variance) <= fitting.TABLE_RELATIVE_STD * np.abs(ref), axis=1)
    z_reliable = (image - ref)[reliable] / np.sqrt(ref_var[reliable] + variance[reliable])
    return {
        "independent_variance_seconds": time.perf_counter() - t0,
        "independent_z_mean": z.mean(0).tolist(),
        "independent_z_std": z.std(0).tolist(),
        "independent_pixels": int(positive.sum()),
        "independent_reliable_pixels": int(reliable.sum()),
        "independent_reliable_z_mean": z_reliable.mean(0).tolist(),
        "independent_reliable_z_std": z_reliable.std(0).tolist(),
    }


def _pooled_choice(estimates, theta_true) -> dict:
    """Which pooled estimate the fit reports (fitting.pool_table_error), each one's relative
    bias against the truth, and the mean-square-error criterion that chose."""
    if not estimates:
        return {}
    out = {"pooled_estimate": estimates["chosen"]}
    if "corrected" in estimates:
        out["pooled_corrected_relative_bias"] = np.expm1(estimates["corrected"] - theta_true).tolist()
        out["uncorrected_squared_bias"] = float(estimates["uncorrected_squared_bias"])
        out["correction_added_variance"] = float(estimates["correction_added_variance"])
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--mitsuba-spp", type=int, default=256)
    parser.add_argument("--passes", type=int, default=16)
    parser.add_argument("--materials", default="marble,skin1")
    parser.add_argument(
        "--dielectric",
        default="marble",
        help="materials also run behind an eta = 1.5 boundary under a uniform environment ('' for none)",
    )
    parser.add_argument("--dielectric-mitsuba-spp", type=int, default=64)
    parser.add_argument("--mcmc-steps", type=int, default=5000, help="emcee steps (32 walkers); 0: none")
    parser.add_argument(
        "--table-error", type=int, default=5, help="tables the tables' own error is estimated from; 0: none"
    )
    parser.add_argument(
        "--independent-variance", action=argparse.BooleanOptionalAction, default=True,
        help="forward z-scores also with variances from independent renders (2 tables, 1 Mitsuba)",
    )  # fmt: skip
    parser.add_argument(
        "--adam", action=argparse.BooleanOptionalAction, default=True,
        help="Mitsuba prbvolpath + Adam from the same start for the same wall time",
    )  # fmt: skip
    args = parser.parse_args(argv)

    import jax

    import bssrdf_jax as bj
    import data_synth
    import fitting

    report = {"machine": machine(), "settings": vars(args), "materials": {}}
    cases = [(name, 1.0) for name in args.materials.split(",") if name]
    cases += [(name, 1.5) for name in args.dielectric.split(",") if name]
    for name, eta in cases:
        preset = bj.materials.get(name)
        truth = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, eta)
        scene = data_synth.scenes.cube(size=args.size)
        mitsuba_spp = args.mitsuba_spp
        label = name
        if eta != 1.0:  # a delta light cannot be reached through a smooth dielectric
            scene = bj.Scene(scene.mesh, scene.camera, [bj.EnvironmentLight(1.0)])
            mitsuba_spp = args.dielectric_mitsuba_spp
            label = f"{name}, eta {eta}, environment"
        t0 = time.perf_counter()
        reference, mc_std = data_synth.render_mitsuba(
            scene, truth, spp=mitsuba_spp, passes=args.passes, seed=11
        )
        synth_s = time.perf_counter() - t0
        reference, mc_std = np.asarray(reference, np.float64), np.asarray(mc_std, np.float64)
        noise = data_synth.parse_noise("shot:1e5")
        std = np.sqrt(noise.std(reference) ** 2 + mc_std**2)
        mask = np.all(std > 0, axis=-1)  # pixels no Mitsuba sample reached carry no weight
        noisy = np.where(mask[..., None], noise.sample(reference, np.random.default_rng(11)), 0.0)
        target = data_synth.Target(noisy.astype(np.float32), mask, std.astype(np.float32), {})

        table = bj.trace_paths(scene, truth, spp=args.spp, seed=1, progress=False)
        stats = table.stats_dict()
        rows = np.asarray(table.pixel_index)
        image = np.asarray(table.render_pixels(truth), np.float64)
        table_var = np.asarray(table.pixel_variance(truth), np.float64)
        ref = reference.reshape(-1, 3)[rows]
        ref_std = mc_std.reshape(-1, 3)[rows]
        # (a pixel that only sees the environment is exact in both: no z-score)
        positive = np.all(ref > 0, axis=1) & np.all(ref_std**2 + table_var > 0, axis=1)
        z = (image - ref)[positive] / np.sqrt(ref_std[positive] ** 2 + table_var[positive])
        # the pixels a fit keeps (table relative std <= fitting.TABLE_RELATIVE_STD): elsewhere the
        # table's estimate is heavy-tailed and its z-scores are not normal
        reliable = np.all(np.sqrt(table_var) <= fitting.TABLE_RELATIVE_STD * np.abs(image), axis=1)
        keep = positive & reliable
        z_reliable = (image - ref)[keep] / np.sqrt(ref_std[keep] ** 2 + table_var[keep])
        forward = {
            "mean_ratio": (image.sum(0) / ref.sum(0)).tolist(),
            "z_mean": z.mean(0).tolist(),
            "z_std": z.std(0).tolist(),
            "pixels": int(positive.sum()),
            "reliable_pixels": int((positive & reliable).sum()),
            "reliable_mean_ratio": (
                image[positive & reliable].sum(0) / ref[positive & reliable].sum(0)
            ).tolist(),
            "reliable_z_mean": z_reliable.mean(0).tolist(),
            "reliable_z_std": z_reliable.std(0).tolist(),
        }
        if args.independent_variance:
            forward.update(_independent_z(args, scene, truth, mitsuba_spp, image, ref, rows))
        direct, _ = bj.transport.walk_direct(scene, truth, spp=args.spp, seed=1, alpha0=table.alpha0)
        lit = direct.mean(1) > 0
        interpolation = {
            "mean_relative_error": (image.sum(0) / direct.sum(0) - 1).tolist(),
            "rms_error_over_table_std": (
                np.sqrt(np.mean((image - direct)[lit] ** 2, 0)) / np.sqrt(np.mean(table_var[lit], 0))
            ).tolist(),
        }
        evaluate = jax.jit(lambda m, t=table: t.render_pixels(m, check=False))
        t0 = time.perf_counter()
        evaluate(truth).block_until_ready()
        compile_s = time.perf_counter() - t0
        _, eval_s, _ = timed(lambda: evaluate(truth), repeat=20)
        print(label, "forward", forward, "interpolation", interpolation, flush=True)

        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = fitting.fit_own_shape(
                target,
                scene,
                g=float(np.asarray(truth.g)[0]),
                eta=eta,
                spp=args.spp,
                progress=False,
                table_error=args.table_error,
            )
        fit_s = time.perf_counter() - t0
        result = out.result
        inverse = {"seconds_with_tracing": fit_s, "rounds": out.rounds, "iterations": result.iterations}
        # the noise's (and per-pixel table variance's) covariance alone: the fit's minus the
        # table error's C (Woodbury: the fit's covariance is exactly their sum)
        plain_var = np.diag(result.covariance)
        if out.table_error is not None:
            plain_var = plain_var - np.diag(out.table_error.parameter_covariance)
            inverse["table_error"] = {
                "tables": out.table_error.n_preparations,
                "seconds": out.table_error.seconds,
                "spread_over_noise_sigma": out.table_error.spread_sigma.tolist(),
                "pooled": out.table_error.bias is not None,
            }
            if out.table_error.bias is not None:
                theta_true = np.log(np.concatenate([np.asarray(truth.sigma_a), np.asarray(truth.sigma_s)]))
                bias = out.table_error.bias
                inverse["table_error"].update(
                    {
                        # the first single-table fit (what the fit was before pooling)
                        "single_table_relative_bias": np.expm1(
                            out.table_error.estimates[0] - theta_true
                        ).tolist(),
                        "mean_single_table_relative_bias": np.expm1(
                            out.table_error.estimates.mean(axis=0) - theta_true
                        ).tolist(),
                        # the pooled least squares without the noise correction (from the bias
                        # estimate's definition, b = (mean single - pooled) / (N - 1))
                        "pooled_uncorrected_relative_bias": np.expm1(
                            out.table_error.estimates.mean(axis=0)
                            - (out.table_error.n_preparations - 1) * bias
                            - theta_true
                        ).tolist(),
                        **_pooled_choice(out.table_error.pooled_estimates, theta_true),
                        "estimated_uncorrected_bias": np.expm1(bias).tolist(),
                        "estimated_uncorrected_bias_over_sigma": (
                            bias / np.sqrt(np.diag(result.covariance))
                        ).tolist(),
                    }
                )
        for i, key in enumerate(("sigma_a", "sigma_s")):
            true = np.asarray(getattr(truth, key), np.float64)
            fitted = np.asarray(getattr(result.material, key), np.float64)
            guess = np.asarray(getattr(out.guess.material, key), np.float64)
            start = np.asarray(getattr(out.start, key), np.float64)
            inverse[key] = {
                "true": true.tolist(),
                "fitted": fitted.tolist(),
                "relative_bias": (fitted / true - 1).tolist(),
                "guess_relative_bias": (guess / true - 1).tolist(),
                "start_relative_bias": (start / true - 1).tolist(),
                "z": ((fitted - true) / result.stderr[key]).tolist(),
                "z_without_table_error": (
                    (fitted - true) / (fitted * np.sqrt(plain_var[3 * i : 3 * i + 3]))
                ).tolist(),
            }
        if args.mcmc_steps:
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as chain_caught:
                warnings.simplefilter("always")
                chain = fitting.mcmc(
                    target, out.tables[0], result, n_steps=args.mcmc_steps, seed=5, progress=False
                )
            inverse["mcmc_s"] = time.perf_counter() - t0
            inverse["mcmc_acceptance"] = float(np.mean(chain.acceptance_fraction))
            inverse["mcmc_warnings"] = sorted({str(w.message)[:200] for w in chain_caught})
            for key in ("sigma_a", "sigma_s"):
                q16, q84 = chain.summary[key]["q16"], chain.summary[key]["q84"]
                true = inverse[key]["true"]
                inverse[key]["mcmc_q16"] = q16
                inverse[key]["mcmc_q84"] = q84
                inverse[key]["mcmc_68_covers_truth"] = [
                    bool(lo <= t <= hi) for lo, t, hi in zip(q16, true, q84, strict=True)
                ]
        if args.adam:  # the brute-force alternative, given the same wall time and start
            from benchmarks.versus_mitsuba import mitsuba_inverse

            # the same wall time as the recovery itself (the table error's extra tables excluded)
            budget = fit_s - (out.table_error.seconds if out.table_error is not None else 0.0)
            settings = argparse.Namespace(opt_spp=8, lr=0.02, budget=budget)
            brute = mitsuba_inverse(scene, truth, out.start, noisy, mask, settings, label)
            ours = max(abs(b) for key in ("sigma_a", "sigma_s") for b in inverse[key]["relative_bias"])
            inverse["adam"] = {
                "budget_s": budget,
                "iterations": brute["iterations"],
                "final_max_error": brute["final_error"],
                "best_max_error": brute["best_error"],
                "own_shape_max_error": ours,
            }
        inverse["reduced_chi2"] = float(result.adequacy.reduced_chi2)
        inverse["verdict"] = result.adequacy.verdict
        inverse["fast_model_error"] = out.fast_model_error
        inverse["warnings"] = sorted({str(w.message)[:200] for w in caught})
        print(label, "inverse", inverse, flush=True)
        report["materials"][label] = {
            "eta": eta,
            "light": "environment" if eta != 1.0 else "directional",
            "mitsuba_spp": mitsuba_spp,
            "synth_s": synth_s,
            "trace": {
                "seconds": stats["trace_seconds"],
                "sigma_t_nodes": len(stats["sigma_t_nodes"]),
                "albedo_nodes": stats["n_albedos"],
                "alpha0": stats["alpha0"],
                "pixels": table.n_pixels,
                "paths": stats["paths"],
                "events_per_second": stats["scattering_events"] / stats["trace_seconds"],
                "table_mb": float(np.asarray(table.image.f).nbytes * 2 / 2**20),
            },
            "forward": forward,
            "interpolation": interpolation,
            "evaluation_ms": 1e3 * eval_s,
            "evaluation_compile_s": compile_s,
            "inverse": inverse,
        }
    report["peak_rss_mb"] = peak_rss_mb()
    print(f"wrote {write_json('own_shape.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
