"""emcee (the default sampler) against NUTS (blackjax) on the 128 px fit: effective samples per second.

    pip install ".[nuts]"      # blackjax, for this benchmark only
    python -m benchmarks.samplers [--size 128] [--quick]

The fit benchmark's problem (marble cube, eta 1.5, shot noise 1e4, 65,536 fit samples, pbd, g
fixed, 6 parameters), least squares first, then both samplers on the same posterior (flat prior,
the QR-compressed likelihood of fitting.log_posterior):

- emcee: fitting.mcmc, 32 walkers x 5,000 steps (its ensemble moves need no gradient);
- NUTS: blackjax's window adaptation (Stan's warm-up: step size and a diagonal mass matrix), then
  sampling, for 4 chains one after another; the log-density is the compressed chi^2 written in
  JAX (the weights of bssrdf_jax.linear_weights times each channel's R factor) so that it has a
  gradient, in the working precision (float32).

Per sampler: wall time (compile excluded and reported apart), ArviZ bulk and tail ESS (emcee:
walkers as chains, after its burn-in), R-hat, ESS per second (sampling only, and with NUTS's
warm-up or emcee's burn-in counted), and the agreement of the two posteriors (mean difference in
posterior stds, std ratio).  Writes benchmarks/results/samplers.json.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np

from benchmarks._common import machine, write_json


def _nuts(logdensity, start, chains, warmup, draws, seed):
    import blackjax
    import jax

    def run(key, position):
        warm_key, sample_key = jax.random.split(key)
        adaptation = blackjax.window_adaptation(blackjax.nuts, logdensity, target_acceptance_rate=0.8)
        (state, parameters), _ = adaptation.run(warm_key, position, num_steps=warmup)
        kernel = blackjax.nuts(logdensity, **parameters)

        def one(state, key):
            state, info = kernel.step(key, state)
            return state, (
                state.position,
                info.num_integration_steps,
                info.acceptance_rate,
                info.is_divergent,
            )

        _, trace = jax.lax.scan(one, state, jax.random.split(sample_key, draws))
        return trace, parameters["step_size"]

    def warm_only(key, position):
        adaptation = blackjax.window_adaptation(blackjax.nuts, logdensity, target_acceptance_rate=0.8)
        (state, _), _ = adaptation.run(key, position, num_steps=warmup)
        return state.position

    keys = jax.random.split(jax.random.PRNGKey(seed), chains)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(keys[0], start[0]).compile()
    compiled_warm = jax.jit(warm_only).lower(keys[0], start[0]).compile()
    compile_s = time.perf_counter() - t0
    positions, steps, acceptance, divergent, step_sizes = [], [], [], [], []
    total_s = warm_s = 0.0
    for c in range(chains):
        t0 = time.perf_counter()
        trace, step_size = compiled(keys[c], start[c])
        jax.block_until_ready(trace)
        total_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(compiled_warm(keys[c], start[c]))  # the warm-up alone, for its share
        warm_s += time.perf_counter() - t0
        positions.append(np.asarray(trace[0], np.float64))
        steps.append(np.asarray(trace[1]))
        acceptance.append(float(np.mean(trace[2])))
        divergent.append(int(np.sum(trace[3])))
        step_sizes.append(float(step_size))
    return {
        "positions": np.stack(positions),  # (chains, draws, p)
        "compile_s": compile_s,
        "total_s": total_s,
        "warmup_s": warm_s,
        "sampling_s": max(total_s - warm_s, 1e-9),
        "gradient_evaluations": int(np.sum(steps)),
        "mean_leapfrog_steps": float(np.mean(steps)),
        "acceptance": float(np.mean(acceptance)),
        "divergences": int(np.sum(divergent)),
        "step_size": step_sizes,
    }


def _diagnostics(draws, names):
    """ArviZ bulk/tail ESS and R-hat per parameter of (chains, draws, p) samples."""
    import arviz as az

    data = az.from_dict(posterior={name: draws[:, :, i] for i, name in enumerate(names)})
    table = az.summary(data, kind="diagnostics")
    return {name: {k: float(table.loc[name][k]) for k in ("ess_bulk", "ess_tail", "r_hat")} for name in names}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=5000, help="emcee steps")
    parser.add_argument("--walkers", type=int, default=32)
    parser.add_argument("--chains", type=int, default=4, help="NUTS chains")
    parser.add_argument("--warmup", type=int, default=500, help="NUTS warm-up steps per chain")
    parser.add_argument("--draws", type=int, default=1000, help="NUTS draws per chain")
    parser.add_argument("--samples", type=int, default=65536)
    parser.add_argument("--single-nodes", type=int, default=8)
    parser.add_argument("--quick", action="store_true", help="64 px, 1,000 emcee steps, 200 + 300 NUTS")
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.steps, args.warmup, args.draws = 64, 1000, 200, 300
    try:
        import blackjax
    except ImportError:
        print('this benchmark needs blackjax: pip install ".[nuts]"', file=sys.stderr)
        return 2
    import jax.numpy as jnp

    import bssrdf_jax as bj
    import data_synth
    import fitting
    from fitting._compressed import CompressedChiSquare

    truth = bj.materials.get("marble")
    scene = data_synth.scenes.cube(size=args.size)
    target = data_synth.make_target(scene, truth, noise="shot:1e4", seed=1, n_samples=131072, progress=False)
    prepared = bj.prepare(
        scene, eta=1.5, n_samples=args.samples, n_single_nodes=args.single_nodes, progress=False
    )
    result = fitting.fit(target, prepared)
    names = result.names

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        chain = fitting.mcmc(
            target, prepared, result, n_walkers=args.walkers, n_steps=args.steps, progress=False
        )
        emcee_wall = time.perf_counter() - t0
    kept = chain.chain[chain.burn_in :].transpose(1, 0, 2)  # (walkers, draws, p)
    emcee_diag = _diagnostics(kept, names)

    # the same compressed chi^2 in JAX, for gradients
    posterior = fitting.log_posterior(target, prepared, result)
    compressed = CompressedChiSquare(posterior.problem)
    dtype = jnp.result_type(float)
    factors = [[jnp.asarray(f, dtype) for f in per_form] for per_form in compressed.r_factors]
    projected = [[jnp.asarray(y, dtype) for y in per_form] for per_form in compressed.projected]
    forms, problem = tuple(compressed.forms), posterior.problem

    def logdensity(theta):
        material = problem.material(theta)
        chi2 = 0.0
        for form, fs, ys in zip(forms, factors, projected, strict=True):
            weights = bj.linear_weights(form, material)
            for c in range(3):
                chi2 = chi2 + jnp.sum((weights[c] @ fs[c] - ys[c]) ** 2)
        return -0.5 * chi2

    # the two forms agree (float64 numpy vs working-precision JAX), up to the constant part
    probe = chain.chain[-1, :4]
    difference = np.asarray([float(logdensity(jnp.asarray(t, dtype))) for t in probe]) - (
        -0.5 * (compressed(probe) - compressed.unreachable)
    )
    rng = np.random.default_rng(0)
    std = np.sqrt(np.diag(result.covariance))
    start = jnp.asarray(result.params + 0.1 * std * rng.standard_normal((args.chains, len(names))), dtype)
    nuts = _nuts(logdensity, start, args.chains, args.warmup, args.draws, seed=2)
    nuts_diag = _diagnostics(nuts["positions"], names)

    emcee_flat = kept.reshape(-1, kept.shape[-1])
    nuts_flat = nuts["positions"].reshape(-1, len(names))
    sd = emcee_flat.std(0)
    agreement = {
        "mean_difference_in_std": ((nuts_flat.mean(0) - emcee_flat.mean(0)) / sd).tolist(),
        "std_ratio_nuts_over_emcee": (nuts_flat.std(0) / sd).tolist(),
    }
    emcee_min = min(d["ess_bulk"] for d in emcee_diag.values())
    nuts_min = min(d["ess_bulk"] for d in nuts_diag.values())
    emcee_kept_share = (args.steps - chain.burn_in) / args.steps
    report = {
        "machine": machine(),
        "settings": {
            "size": args.size,
            "pixels": prepared.n_pixels,
            "fit_samples": args.samples,
            "single_nodes": args.single_nodes,
            "emcee": {"walkers": args.walkers, "steps": args.steps},
            "nuts": {"chains": args.chains, "warmup": args.warmup, "draws": args.draws},
            "precision": str(np.dtype(dtype)),
            "blackjax": blackjax.__version__,
            "quick": args.quick,
        },
        "names": names,
        "jax_form_minus_numpy_form_logp": difference.tolist(),
        "emcee": {
            "wall_s": emcee_wall,
            "sampling_s": chain.seconds,
            "burn_in": chain.burn_in,
            "acceptance": chain.acceptance_fraction,
            "autocorr_time": chain.autocorr_time.tolist(),
            "log_prob_evaluations": args.walkers * args.steps,
            "diagnostics": emcee_diag,
            "min_ess_bulk": emcee_min,
            "min_ess_bulk_per_s": emcee_min / (chain.seconds * emcee_kept_share),
            "min_ess_bulk_per_s_with_burn_in": emcee_min / chain.seconds,
        },
        "nuts": {
            **{k: v for k, v in nuts.items() if k != "positions"},
            "diagnostics": nuts_diag,
            "min_ess_bulk": nuts_min,
            "min_ess_bulk_per_s": nuts_min / nuts["sampling_s"],
            "min_ess_bulk_per_s_with_warmup": nuts_min / nuts["total_s"],
        },
        "agreement": agreement,
    }
    for name in ("emcee", "nuts"):
        r = report[name]
        print(
            f"{name}: min bulk ESS {r['min_ess_bulk']:.0f}, "
            f"{r['min_ess_bulk_per_s']:.0f} per s sampling, "
            f"max R-hat {max(d['r_hat'] for d in r['diagnostics'].values()):.3f}",
            flush=True,
        )
    print("agreement:", {k: np.round(v, 2).tolist() for k, v in agreement.items()})
    print(f"wrote {write_json('samplers_quick.json' if args.quick else 'samplers.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
