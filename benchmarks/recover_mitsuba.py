"""Recovery of sigma_a, sigma_s from Mitsuba 3 targets (the full radiative transfer), by this model.

    python -m benchmarks.recover_mitsuba [--size 64] [--spp 1024] [--passes 4] [--steps 3000]
                                         [--models pbd,better_dipole,jensen2001] [--out NAME.json]

The cube of data_synth under its directional light, index-matched (eta = 1: Mitsuba cannot render
a delta light through a smooth dielectric), for marble and skin1.  The target's noise std is the
Mitsuba Monte Carlo error (plus shot noise at 1e5 photons per unit radiance).  Reports, per
profile model and coefficient, the least-squares bias vs the truth and whether the MCMC 68%
interval covers it; then the same with a model discrepancy (fitting.model_discrepancy: a smooth
multiplicative field over the surface, polynomials of degree ``--discrepancy-degree`` per
channel, prior RMS ``--discrepancy-std``, marginalised; built at the plain fit, refitted, rebuilt
and refitted once more), with its verdict and whether its MCMC 68% intervals cover the truth.
A model of bssrdf_jax.models.OPT_IN_MODELS (tabulated_incidence) has the scene prepared with its
incidence split (the other models render the same totals from it).
Writes benchmarks/results/recover_mitsuba.json (or ``--out``).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

from benchmarks._common import machine, write_json


def row(truth, result, chain, key):
    """One coefficient's recovery: the least-squares value, its bias, the Laplace stderr and
    whether the chain's 68% interval covers the truth (per channel)."""
    true = np.asarray(getattr(truth, key), np.float64)
    fitted = np.asarray(getattr(result.material, key), np.float64)
    q16, q84 = chain.summary[key]["q16"], chain.summary[key]["q84"]
    return {
        "least_squares": fitted.tolist(),
        "relative_bias": (fitted / true - 1).tolist(),
        "laplace_stderr": result.stderr[key].tolist(),
        "mcmc_q16": q16,
        "mcmc_q84": q84,
        "mcmc_68_covers_truth": [bool(lo <= t <= hi) for lo, t, hi in zip(q16, true, q84, strict=True)],
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--passes", type=int, default=16)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--models", default="tabulated,pbd,better_dipole,jensen2001")
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--materials", default="marble,skin1")
    parser.add_argument("--discrepancy-std", type=float, default=0.2)
    parser.add_argument("--discrepancy-degree", type=int, default=2)
    parser.add_argument("--out", default="recover_mitsuba.json", help="results file name")
    args = parser.parse_args(argv)

    import bssrdf_jax as bj
    import data_synth
    import fitting

    report = {"machine": machine(), "settings": vars(args), "materials": {}}
    for name in args.materials.split(","):
        preset = bj.materials.get(name)
        truth = bj.Material(preset.sigma_a, preset.sigma_s, preset.g, 1.0)
        scene = data_synth.scenes.cube(size=args.size)
        t0 = time.perf_counter()
        target = data_synth.make_target(
            scene,
            truth,
            backend="mitsuba",
            noise="shot:1e5",
            spp=args.spp,
            passes=args.passes,
            seed=11,
            progress=False,
        )
        synth_s = time.perf_counter() - t0
        nodes = [bj.models.resolve_model(m).incidence_nodes for m in args.models.split(",")]
        nodes = next((n for n in nodes if n is not None), None)
        prepared = bj.prepare(
            scene, eta=1.0, n_samples=args.samples, n_single_nodes=16, progress=False, incidence_nodes=nodes
        )
        per_model = {}
        for model in args.models.split(","):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                result = fitting.fit(target, prepared, model=model)
                chain = fitting.mcmc(target, prepared, result, n_steps=args.steps, progress=False)
            rows = {
                key: {"true": np.asarray(getattr(truth, key)).tolist(), **row(truth, result, chain, key)}
                for key in ("sigma_a", "sigma_s")
            }
            chi2 = float(
                result.residual_norm**2 / max(result.jacobian.shape[0] - result.jacobian.shape[1], 1)
            )
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t_disc = time.perf_counter()
                widened = result
                for _ in range(2):
                    discrepancy = fitting.model_discrepancy(
                        target,
                        prepared,
                        widened,
                        relative_std=args.discrepancy_std,
                        degree=args.discrepancy_degree,
                    )
                    widened = fitting.fit(
                        target, prepared, model=model, init=widened.material, discrepancy=discrepancy
                    )
                fit_disc_s = time.perf_counter() - t_disc
                chain_disc = fitting.mcmc(target, prepared, widened, n_steps=args.steps, progress=False)
            discrepancy_row = {"fit_s": fit_disc_s, "mcmc_s": chain_disc.seconds}
            for key in ("sigma_a", "sigma_s"):
                discrepancy_row[key] = row(truth, widened, chain_disc, key)
            discrepancy_row["adequacy"] = widened.adequacy.to_dict()
            per_model[model] = {
                **rows,
                "reduced_chi2": chi2,
                "adequacy": result.adequacy.to_dict(),
                "mcmc_s": chain.seconds,
                "mcmc_likelihood": chain.likelihood,
                "warnings": sorted({str(w.message) for w in caught}),
                "with_discrepancy": discrepancy_row,
            }
            print(name, model, per_model[model], flush=True)
        report["materials"][name] = {"synth_s": synth_s, "models": per_model}
    print(f"wrote {write_json(args.out, report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
