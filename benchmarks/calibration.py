"""Calibration of the fit's error bars: the renderer's own sampling error, then simulation-based
calibration (Talts et al. 2018) of the least-squares (Laplace) intervals.

    python -m benchmarks.calibration            # 50 targets per material (~25 minutes on 2 cores)
    python -m benchmarks.calibration --quick    # 12 targets per material, fewer seeds

Part 1, sampling error (the demo's scene, 96 px marble cube, shot noise 2e4): the fit renderer's
error from its finite set of surface samples, for several sample counts.  Each of ``--seeds``
independent preparations renders the truth; the difference from a converged render (the mean of
two preparations at ``--reference-samples``) is projected through the least-squares solution at
the truth, (J^T J)^-1 J^T W (render - converged): the coefficient error it causes, in posterior
standard deviations.  Its mean over seeds is the bias, its spread the variance.  The implied
coverage of a 68% interval is P(|b + s Z + Z'| < 1) for standard normal Z, Z': what a user gets
when the error is left out of the likelihood.  A low-rank covariance of the spread (re-preparations,
Woodbury) would remove s but not b, and costs ``seeds`` preparations; more samples reduce both.

Part 2, SBC: per material (marble, skin1), ``--targets`` truths drawn from the prior, log sigma ~
N(log preset, 0.2^2) per coefficient; each target is its own renderer's image with independent
surface samples (``--target-samples``) and shot noise, fitted from the brightness guess with an
independent preparation (``--fit-samples``).  Per coefficient: the fraction of 68% and 95% Laplace
intervals that contain the truth, and the rank of the truth among 99 draws of the Laplace
posterior (uniform when calibrated: chi-square test over 10 bins).  The prior is 40 posterior
widths or more across, so the posterior is the likelihood's (the fit has no prior).

Part 3, single-scattering nodes (per material, the SBC's scene at the preset, shot noise 2e4): the
shift of the fitted coefficients when the fit's ``n_single_nodes`` drops from 64 to 4-32 (the
target renders 32), in posterior standard deviations, and the steady least-squares time.  Too few
nodes bias the fit (4 nodes: skin1 sigma_a[R] +0.6 sigma, measured while writing this part), at
no saving in the fit (with g fixed the single term is tabulated over path length whatever the
node count).

Part 4, the renderer's error in the likelihood (issue 15, item 1): the SBC at ``--low-samples``
(65,536) fit samples, each target fitted with the noise only and then with
fitting.renderer_error (``--preparations`` re-preparations: a low-rank covariance, Woodbury) in
the likelihood, on the same preparation; coverage of both and the cost per target, beside part
2's plain fits at 4x the samples.

Writes benchmarks/results/calibration.json and docs/calibration.png (rank histograms).
"""

from __future__ import annotations

import argparse
import sys
import time
import types
import warnings
from math import erf, sqrt

import numpy as np

from benchmarks._common import ROOT, machine, write_json

MATERIALS = ("marble", "skin1")
PRIOR_LOG_STD = 0.2
RANK_DRAWS = 99
RANK_BINS = 10


def _phi(x):
    return 0.5 * (1.0 + erf(x / sqrt(2.0)))


def implied_coverage(bias: float, spread: float, width: float = 1.0) -> float:
    """Coverage of a +-width posterior-sigma interval when the estimate carries an extra error
    N(bias, spread^2) (in posterior sigmas) besides the noise's N(0, 1)."""
    scale = sqrt(1.0 + spread**2)
    return _phi((width - bias) / scale) - _phi((-width - bias) / scale)


def sampling_error(size, sample_counts, seeds, reference_samples, noise_photons, single_nodes):
    import bssrdf_jax as bj
    import data_synth
    import fitting

    truth = bj.materials.get("marble")
    scene = data_synth.scenes.cube(size=size)

    def prepare(n, seed):
        t0 = time.perf_counter()
        prep = bj.prepare(
            scene, eta=float(truth.eta), n_samples=n, n_single_nodes=single_nodes, seed=seed, progress=False
        )
        return prep, time.perf_counter() - t0

    converged = np.mean(
        [np.asarray(bj.render(prepare(reference_samples, s)[0], truth), np.float64) for s in (11, 12)], axis=0
    )
    mask = converged.sum(-1) > 0
    std = np.sqrt(np.maximum(converged * noise_photons, 1.0)) / noise_photons
    base, _ = prepare(sample_counts[0], 13)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(
            types.SimpleNamespace(image=converged, mask=mask, noise_std=std), base, init=truth
        )
    jac = np.asarray(result.jacobian, np.float64)
    covered = np.asarray(base.pixel_index)[: base.n_pixels]
    rows = covered[mask.reshape(-1)[covered]]  # the fit's pixels, in its residuals' order
    posterior = np.linalg.inv(jac.T @ jac)
    sigma = np.sqrt(np.diag(posterior))
    solve = posterior @ jac.T
    weight = 1.0 / std.reshape(-1, 3)[rows]
    cases = []
    for n in sample_counts:
        errors, seconds, per_pixel = [], [], []
        for s in range(seeds):
            prep, t = prepare(n, 100 + s)
            seconds.append(t)
            image = np.asarray(bj.render(prep, truth), np.float64)
            residual = (image.reshape(-1, 3)[rows] - converged.reshape(-1, 3)[rows]) * weight
            per_pixel.append(residual)
            errors.append(solve @ residual.reshape(-1) / sigma)
        errors = np.array(errors)
        per_pixel = np.array(per_pixel)
        spread_pixel = np.mean(np.var(per_pixel, axis=0, ddof=1))
        bias, spread = errors.mean(0), errors.std(0, ddof=1)
        cases.append(
            {
                "samples": n,
                "prepare_s": float(np.median(seconds)),
                "pixel_variance_over_noise": float(spread_pixel),
                "bias_sigma": bias.tolist(),
                "bias_stderr_sigma": (spread / np.sqrt(seeds)).tolist(),
                "spread_sigma": spread.tolist(),
                "implied_coverage_68": [implied_coverage(b, s) for b, s in zip(bias, spread, strict=True)],
            }
        )
        print(
            f"samples {n}: prepare {np.median(seconds):.1f} s, bias {np.round(bias, 2)}, spread {np.round(spread, 2)}",
            flush=True,
        )
    return {"names": result.names, "posterior_sigma_log": sigma.tolist(), "cases": cases}


def single_nodes(material_name, size, node_counts, target_samples, fit_samples, noise):
    import bssrdf_jax as bj
    import data_synth
    import fitting

    truth = bj.materials.get(material_name)
    scene = data_synth.scenes.cube(size=size)
    target = data_synth.make_target(
        scene, truth, noise=noise, seed=3, n_samples=target_samples, progress=False
    )
    g = float(np.mean(np.asarray(truth.g)))
    fits = {}
    for nodes in (64, *node_counts):
        prep = bj.prepare(
            scene, eta=float(truth.eta), n_samples=fit_samples, n_single_nodes=nodes, seed=4, progress=False
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fitting.fit(target, prep, g=g)  # compiles
            t0 = time.perf_counter()
            result = fitting.fit(target, prep, g=g)
            seconds = time.perf_counter() - t0
        fits[nodes] = (np.asarray(result.params), np.sqrt(np.diag(result.covariance)), seconds)
    reference, sigma, _ = fits[64]
    rows = []
    for nodes in node_counts:
        params, _, seconds = fits[nodes]
        shift = (params - reference) / sigma
        rows.append({"nodes": nodes, "shift_sigma": shift.tolist(), "fit_s": seconds})
        print(
            f"{material_name} {nodes} nodes: shift {np.round(shift, 2)} sigma, fit {seconds:.2f} s",
            flush=True,
        )
    return {"material": material_name, "reference_nodes": 64, "fit_s_reference": fits[64][2], "rows": rows}


def _targets(material_name, targets, size, target_samples, fit_samples, single_nodes, noise, seed, rng):
    """Per SBC target k: (k, log truth (6,), target, scene, its fit preparation, g, prepare
    seconds).  The truths are log-normal around the preset (PRIOR_LOG_STD), drawn from ``rng``
    as each target is asked for (so a caller's own draws in between stay in order)."""
    import bssrdf_jax as bj
    import data_synth

    preset = bj.materials.get(material_name)
    scene = data_synth.scenes.cube(size=size)
    log_preset = np.log(np.concatenate([np.asarray(preset.sigma_a), np.asarray(preset.sigma_s)]))
    g = float(np.mean(np.asarray(preset.g)))
    for k in range(targets):
        log_truth = log_preset + PRIOR_LOG_STD * rng.standard_normal(6)
        truth = bj.Material(np.exp(log_truth[:3]), np.exp(log_truth[3:]), preset.g, preset.eta)
        target = data_synth.make_target(
            scene, truth, noise=noise, seed=seed * 1000 + k, n_samples=target_samples, progress=False
        )
        t0 = time.perf_counter()
        prep = bj.prepare(
            scene,
            eta=float(preset.eta),
            n_samples=fit_samples,
            n_single_nodes=single_nodes,
            seed=seed * 1000 + k,
            progress=False,
        )
        yield k, log_truth, target, scene, prep, g, time.perf_counter() - t0


def sbc(material_name, targets, size, target_samples, fit_samples, single_nodes, noise, seed):
    import fitting

    rows = []
    t0 = time.perf_counter()
    fit_seconds = 0.0
    rng = np.random.default_rng(seed)
    draws = _targets(
        material_name, targets, size, target_samples, fit_samples, single_nodes, noise, seed, rng
    )
    for k, log_truth, target, _, prep, g, prepare_s in draws:
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fitting.fit(target, prep, g=g)
        if k:  # the first target's time includes compilation
            fit_seconds += (prepare_s + time.perf_counter() - t1) / (targets - 1)
        z = (np.asarray(result.params) - log_truth) / np.sqrt(np.diag(result.covariance))
        draws = rng.multivariate_normal(result.params, result.covariance, size=RANK_DRAWS)
        ranks = np.sum(draws < log_truth[None, :], axis=0)
        rows.append(
            {
                "z": z.tolist(),
                "rank": ranks.tolist(),
                "reduced_chi2": result.adequacy.reduced_chi2,
                "verdict": result.adequacy.verdict,
                "converged": bool(result.converged),
            }
        )
        print(f"{material_name} {k + 1}/{targets}: z {np.round(z, 2)}", flush=True)
    z = np.array([r["z"] for r in rows])
    ranks = np.array([r["rank"] for r in rows])
    from scipy import stats

    bins = np.linspace(0, RANK_DRAWS + 1, RANK_BINS + 1)
    p_values = []
    for j in range(6):
        counts, _ = np.histogram(ranks[:, j], bins=bins)
        p_values.append(float(stats.chisquare(counts).pvalue))
    return {
        "material": material_name,
        "targets": targets,
        "seconds": time.perf_counter() - t0,
        "prepare_and_fit_s_per_target": fit_seconds,
        "names": result.names,
        "covered_68": np.mean(np.abs(z) < 1.0, axis=0).tolist(),
        "covered_95": np.mean(np.abs(z) < 1.959964, axis=0).tolist(),
        "z_mean": z.mean(0).tolist(),
        "z_std": z.std(0, ddof=1).tolist(),
        "rank_uniformity_p": p_values,
        "reduced_chi2_median": float(np.median([r["reduced_chi2"] for r in rows])),
        # the verdicts are "consistent" and "inadequate" (fitting.adequacy)
        "inadequate": int(sum(r["verdict"] == "inadequate" for r in rows)),
        "rows": rows,
    }


def _coverage(z):
    z = np.asarray(z)
    return {
        "covered_68": np.mean(np.abs(z) < 1.0, axis=0).tolist(),
        "covered_95": np.mean(np.abs(z) < 1.959964, axis=0).tolist(),
        "z_mean": z.mean(0).tolist(),
        "z_std": z.std(0, ddof=1).tolist(),
    }


def renderer_error_sbc(
    material_name, targets, size, target_samples, fit_samples, preparations, single_nodes, noise, seed
):
    """Part 4: the same SBC at fewer fit samples, each target fitted twice from one preparation:
    the noise only, then with fitting.renderer_error (``preparations`` re-preparations) in the
    likelihood; paired, with the cost of each."""
    import fitting

    plain, widened, spreads, seconds = (
        [],
        [],
        [],
        {"prepare": 0.0, "fit": 0.0, "renderer_error": 0.0, "refit": 0.0},
    )
    rng = np.random.default_rng(seed)
    draws = _targets(
        material_name, targets, size, target_samples, fit_samples, single_nodes, noise, seed, rng
    )
    for k, log_truth, target, scene, prep, g, prepare_s in draws:
        t1 = time.perf_counter()
        t0 = t1 - prepare_s
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fitting.fit(target, prep, g=g)
            t2 = time.perf_counter()
            error = fitting.renderer_error(
                target, scene, prep, result, n_preparations=preparations, seed=seed * 1000 + k + 500_000
            )
            t3 = time.perf_counter()
            again = fitting.fit(target, prep, init=result.material, renderer_error=error)
            t4 = time.perf_counter()
        if k:  # the first target's times include compilation
            for key, dt in zip(seconds, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                seconds[key] += dt / (targets - 1)
        plain.append((np.asarray(result.params) - log_truth) / np.sqrt(np.diag(result.covariance)))
        widened.append((np.asarray(again.params) - log_truth) / np.sqrt(np.diag(again.covariance)))
        spreads.append(error.spread_sigma)
        print(
            f"{material_name} {k + 1}/{targets} ({fit_samples} samples): z {np.round(plain[-1], 2)}, "
            f"with renderer error {np.round(widened[-1], 2)}",
            flush=True,
        )
    return {
        "material": material_name,
        "targets": targets,
        "fit_samples": fit_samples,
        "preparations": preparations,
        "names": result.names,
        "noise_only": _coverage(plain),
        "with_renderer_error": _coverage(widened),
        "spread_sigma_median": np.median(spreads, axis=0).tolist(),
        "seconds_per_target": seconds,
    }


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bssrdf_jax import io

    sets = results["sbc"]
    fig, axes = plt.subplots(len(sets), 6, figsize=(16, 2.6 * len(sets)), squeeze=False)
    bins = np.linspace(0, RANK_DRAWS + 1, RANK_BINS + 1)
    for i, entry in enumerate(sets):
        ranks = np.array([r["rank"] for r in entry["rows"]])
        expected = len(ranks) / RANK_BINS
        for j, name in enumerate(entry["names"]):
            ax = axes[i, j]
            ax.hist(ranks[:, j], bins=bins, color="#4477aa", edgecolor="white")
            ax.axhline(expected, color="k", lw=1)
            band = 1.96 * np.sqrt(expected * (1 - 1 / RANK_BINS))
            ax.axhspan(expected - band, expected + band, color="0.85", zorder=0)
            ax.set_title(f"{entry['material']} {name}\np = {entry['rank_uniformity_p'][j]:.2f}", fontsize=9)
            ax.set_yticks([])
    fig.suptitle(
        "SBC rank of the truth among 99 Laplace-posterior draws (grey: 95% band of a uniform histogram)"
    )
    fig.tight_layout()
    with io.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--targets", type=int, default=None, help="SBC targets per material (default 50)")
    parser.add_argument("--size", type=int, default=64, help="SBC image size (px)")
    parser.add_argument("--target-samples", type=int, default=1048576)
    parser.add_argument("--fit-samples", type=int, default=262144)
    parser.add_argument("--single-nodes", type=int, default=16, help="the fit's n_single_nodes (the demo's)")
    parser.add_argument("--low-samples", type=int, default=65536, help="part 4's fit samples")
    parser.add_argument("--preparations", type=int, default=8, help="part 4's re-preparations")
    parser.add_argument("--seeds", type=int, default=None, help="preparations per sample count (default 8)")
    args = parser.parse_args(argv)
    targets = args.targets or (12 if args.quick else 50)
    seeds = args.seeds or (4 if args.quick else 8)
    counts = [65536, 262144] if args.quick else [65536, 131072, 262144, 1048576]
    reference = 1048576 if args.quick else 4194304
    t0 = time.perf_counter()
    results = {
        "machine": machine(),
        "settings": {
            "sampling_scene": "cube 96 px, marble, shot:2e4, model pbd",
            "sample_counts": counts,
            "seeds": seeds,
            "reference_samples": reference,
            "sbc_targets": targets,
            "sbc_size": args.size,
            "target_samples": args.target_samples,
            "fit_samples": args.fit_samples,
            "fit_single_nodes": args.single_nodes,
            "low_samples": args.low_samples,
            "preparations": args.preparations,
            "noise": "shot:2e4",
            "prior_log_std": PRIOR_LOG_STD,
            "quick": args.quick,
        },
    }
    results["sampling"] = sampling_error(96, counts, seeds, reference, 2e4, args.single_nodes)
    results["sbc"] = [
        sbc(
            name,
            targets,
            args.size,
            args.target_samples,
            args.fit_samples,
            args.single_nodes,
            "shot:2e4",
            7 + i,
        )
        for i, name in enumerate(MATERIALS)
    ]
    results["renderer_error"] = [
        renderer_error_sbc(
            name,
            targets,
            args.size,
            args.target_samples,
            args.low_samples,
            args.preparations,
            args.single_nodes,
            "shot:2e4",
            17 + i,
        )
        for i, name in enumerate(MATERIALS)
    ]
    results["single_nodes"] = [
        single_nodes(name, args.size, [4, 8, 16, 32], args.target_samples, args.fit_samples, "shot:2e4")
        for name in MATERIALS
    ]
    results["seconds"] = time.perf_counter() - t0
    plot(results, ROOT / "docs" / "calibration.png")
    for entry in results["sbc"]:
        print(
            entry["material"],
            "68%:",
            np.round(entry["covered_68"], 2),
            "95%:",
            np.round(entry["covered_95"], 2),
            "p:",
            np.round(entry["rank_uniformity_p"], 2),
        )
    print(f"wrote {write_json('calibration.json', results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
