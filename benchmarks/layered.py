"""Layered objects (nested media) against Mitsuba 3, forward and inverse.

    python -m benchmarks.layered [--size 32] [--spp 1024] [--mitsuba-spp 32] [--passes 64]
                                 [--fit-spp 256,1024] [--joint-spp 192] [--calibration 4]
                                 [--mcmc-steps 3000] [--table-error 4] [--unscreened outer,joint]

Forward: the exact walk through the regions (:func:`bssrdf_jax.transport.walk_direct`, ``spp``
paths per pixel) against Mitsuba volpath with nested media (a dielectric per interface, interior
and exterior media; ``passes`` x ``mitsuba-spp``, each channel a grey medium), for
- the glass of milk: clear eta 1.5 glass (1 mm wall) around lowfat milk (eta 1.33), environment;
- the two-layer sphere: 1 mm of skin1 over skin2, eta 1.3, environment;
- the same sphere index-matched (eta 1) under the directional light (the inverse's set-up).
Per case: mean radiance ratio per channel; per-pixel z-scores of the difference over the
combined Monte Carlo std, over the pixels where either estimate has a relative std of 1e-3 or
more (below it a pixel's paths nearly all miss the media: there Mitsuba's image lies up to 5e-4
below the exact 1 of a clear path (float32 leaks at mesh edges), many sigma of a near-zero
error); and over all pixels; and the same with both variances from independent renders (another
walk and another Mitsuba render, other seeds), which z over each image's own variance estimate
is not (a heavy-tailed pixel's variance estimate rises and falls with its value).

Inverse: Mitsuba targets of the index-matched sphere (shot noise 1e5), fitted by
:func:`fitting.fit_layers` from 1.3 x the truth's sigma_a and sigma_s / 1.3: the core with the
outer layer known, the outer layer with the core known (each at every ``fit-spp``), and both
together (a joint table at ``joint-spp``): bias, Laplace z-score, reduced chi^2, the
identifiability report, tables traced, seconds; emcee on each (``mcmc-steps``, 32 walkers):
whether its 68% and 95% intervals cover the truth.  Calibration: ``calibration`` more targets
(other Mitsuba seeds), each with its own table (other seeds), per single-region case at the first
``fit-spp``: the Laplace z-scores, the fraction of 68% and 95% intervals covering the truth, and
the same for emcee's intervals.
The fits at the first ``fit-spp``, the joint fit and the calibration carry the tables' correlated
error (``fit_layers(..., table_error=...)``, ``--table-error`` tables; 0: none); their z-scores
without it are reported beside.
``--unscreened``: the cases (``core``, ``outer``, ``joint``) fitted a second time without the pixel
screen (``fit_layers(..., max_table_relative_std=None)``, ``fit_layers``' default since these
figures; the other fits here leave out pixels whose table estimate's relative std exceeds 0.1,
:data:`fitting.TABLE_RELATIVE_STD`): the joint fit, and the calibration on the same targets and
tables.  The core's calibration without the screen is also benchmarks.layered_tables' arm
``own:4:noscreen`` (the same targets, tables and code), so the default leaves it out.
Writes benchmarks/results/layered.json after every stage (``"complete": false`` until the last).
"""

from __future__ import annotations

import argparse
import gc
import time
import warnings

import jax
import numpy as np

from benchmarks._common import machine, peak_rss_mb, write_json


def _z_subsets(values, ref, variance, prefix) -> dict:
    """z = (values - ref) / sqrt(variance) per channel, over the pixels whose relative std is at
    least 1e-3 (``<prefix>_noisy``) and over all with a positive variance (``<prefix>_all``)."""
    out = {}
    for label, keep in (
        ("noisy", np.all(np.sqrt(variance) >= 1e-3 * np.abs(ref), axis=1) & np.all(variance > 0, axis=1)),
        ("all", np.all(variance > 0, axis=1)),
    ):
        z = (values - ref)[keep] / np.sqrt(variance[keep])
        out[f"{prefix}_{label}"] = {
            "pixels": int(keep.sum()),
            "mean": z.mean(0).tolist(),
            "std": z.std(0).tolist(),
        }
    return out


def _forward(scene, args, seed):
    import bssrdf_jax as bj
    import data_synth
    from bssrdf_jax.transport._path_table import _pixels_of_object

    t0 = time.perf_counter()
    values, variance = bj.transport.walk_direct(scene, spp=args.spp, seed=seed + 101)
    walk_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    reference, stderr = data_synth.render_mitsuba(
        scene, None, spp=args.mitsuba_spp, passes=args.passes, seed=seed
    )
    mitsuba_seconds = time.perf_counter() - t0
    rows = _pixels_of_object(scene.outer_mesh, scene.camera)
    ref = reference.reshape(-1, 3)[rows].astype(np.float64)
    ref_var = stderr.reshape(-1, 3)[rows].astype(np.float64) ** 2
    total = variance + ref_var
    entry = {
        "pixels": int(len(rows)),
        "mean_ratio": (values.mean(0) / ref.mean(0)).tolist(),
        "mean_ratio_error": (np.sqrt(total.sum(0)) / ref.sum(0)).tolist(),
        "walk_seconds": walk_seconds,
        "mitsuba_seconds": mitsuba_seconds,
        "walk_spp": args.spp,
        "mitsuba_spp": args.mitsuba_spp * args.passes,
    }
    entry.update(_z_subsets(values, ref, total, "z"))
    # the same z with both variances from independent renders (other seeds): a heavy-tailed
    # pixel's own variance estimate rises and falls with its value, which biases z (own_shape.py)
    t0 = time.perf_counter()
    _, walk_var = bj.transport.walk_direct(scene, spp=args.spp, seed=seed + 202)
    _, other_stderr = data_synth.render_mitsuba(
        scene, None, spp=args.mitsuba_spp, passes=args.passes, seed=seed + 1
    )
    independent = walk_var + other_stderr.reshape(-1, 3)[rows].astype(np.float64) ** 2
    entry.update(_z_subsets(values, ref, independent, "independent_z"))
    entry["independent_variance_seconds"] = time.perf_counter() - t0
    return entry


def _coefficients(fitted, truth, stderr):
    out = {}
    for key in ("sigma_a", "sigma_s"):
        value = np.asarray(getattr(fitted, key), np.float64)
        true = np.asarray(getattr(truth, key), np.float64)
        out[key] = {
            "fitted": value.tolist(),
            "truth": true.tolist(),
            "bias": (value / true - 1).tolist(),
            "z": ((value - true) / stderr[key]).tolist(),
        }
    return out


def _start(material, factor=1.3):
    import bssrdf_jax as bj

    return bj.Material(
        np.asarray(material.sigma_a) * factor, np.asarray(material.sigma_s) / factor, material.g, material.eta
    )


def _fit_case(target, scene, free, spp, seed, mcmc_steps, table_error=0, screened=True):
    import fitting

    screen = fitting.TABLE_RELATIVE_STD if screened else None

    init = {name: _start(scene.region(name).medium) for name in free}
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = fitting.fit_layers(
            target,
            scene,
            free,
            init=init,
            spp=spp,
            seed=seed,
            progress=False,
            table_error=table_error,
            max_table_relative_std=screen,
        )
    seconds = time.perf_counter() - t0
    entry = {
        "free": list(free),
        "spp": spp,
        "max_table_relative_std": screen,
        "seconds": seconds,
        "trace_seconds": out.trace_seconds,
        "fit_seconds": out.seconds,
        "rounds": out.rounds,
        "reduced_chi2": out.adequacy.reduced_chi2,
        "verdict": out.adequacy.verdict,
        "condition_number": out.condition_number,
        "notes": out.warnings,
        "fitted_pixels": int(sum(int(s.shape[0]) for s in out.problem.select)),
        "regions": {
            name: _coefficients(out.materials[name], scene.region(name).medium, out.stderr[name])
            for name in free
        },
        "table_error_tables": table_error,
        "table_error_pooled": out.table_bias is not None,
        "table_bias_log": None if out.table_bias is None else np.asarray(out.table_bias).tolist(),
        "pooled_estimates": None
        if out.pooled_estimates is None
        else {
            k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v
            for k, v in out.pooled_estimates.items()
        },
    }
    if out.table_error is not None:  # z with the noise and per-pixel table variance only
        plain_var = np.diag(out.covariance) - np.diag(out.table_error)
        for i, name in enumerate(free):
            truth = scene.region(name).medium
            for j, key in enumerate(("sigma_a", "sigma_s")):
                fitted = np.asarray(getattr(out.materials[name], key), np.float64)
                t = np.asarray(getattr(truth, key), np.float64)
                var = plain_var[6 * i + 3 * j : 6 * i + 3 * j + 3]
                entry["regions"][name][key]["z_without_table_error"] = (
                    (fitted - t) / (fitted * np.sqrt(var))
                ).tolist()
    if mcmc_steps:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            chain = fitting.mcmc_layers(out, n_steps=mcmc_steps, progress=False, seed=seed)
        entry["mcmc"] = {
            "seconds": time.perf_counter() - t0,
            "acceptance": chain.acceptance_fraction,
            "max_autocorr_steps": float(np.nanmax(chain.autocorr_time)),
            "covered_68": {},
            "covered_95": {},
        }
        for name in free:
            truth = scene.region(name).medium
            for key in ("sigma_a", "sigma_s"):
                samples = chain.samples[f"{name}.{key}"]
                t = np.asarray(getattr(truth, key), np.float64)
                for level, (lo, hi) in {"68": (0.16, 0.84), "95": (0.025, 0.975)}.items():
                    q_lo, q_hi = np.quantile(samples, lo, axis=0), np.quantile(samples, hi, axis=0)
                    entry["mcmc"][f"covered_{level}"][f"{name}.{key}"] = ((q_lo <= t) & (t <= q_hi)).tolist()
    # every fit compiles its own tables' programs: without this the run at 96c1af9 died after
    # 117 min in its 10th fit, the first outer calibration (LLVM "Cannot allocate memory" with 20 GB free: the
    # kernel's limit of 65,530 memory mappings, as tests/conftest.py explains)
    jax.clear_caches()
    gc.collect()
    return entry


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=1024, help="forward: paths per pixel of the exact walk")
    # many short passes: with 16 of 128 spp the pass-spread std of skin's heavy-tailed blue pixels
    # was itself noisy enough to shift the per-pixel z mean by +0.2 (64 of 32 spp: within 0.1)
    parser.add_argument("--mitsuba-spp", type=int, default=32)
    parser.add_argument("--passes", type=int, default=64)
    parser.add_argument(
        "--fit-spp", default="256,1024", help="single-region fits: table paths per pixel and node"
    )
    parser.add_argument(
        "--joint-spp", type=int, default=192, help="both regions: joint table paths (0: skip)"
    )
    parser.add_argument("--calibration", type=int, default=4, help="more targets per single-region case")
    parser.add_argument("--mcmc-steps", type=int, default=3000)
    parser.add_argument(
        "--table-error", type=int, default=4, help="tables for the tables' own error; 0: none"
    )
    parser.add_argument(
        "--unscreened",
        default="outer,joint",
        help="cases (core, outer, joint) fitted again with max_table_relative_std=None",
    )
    args = parser.parse_args(argv)
    unscreened = [v for v in args.unscreened.split(",") if v]
    if unknown := sorted(set(unscreened) - {"core", "outer", "joint"}):
        parser.error(f"--unscreened: unknown case(s) {unknown}; allowed: core, outer, joint")

    import bssrdf_jax as bj
    import data_synth

    report = {
        "machine": machine(),
        "settings": dict(vars(args)),
        "forward": {},
        "inverse": [],
        "calibration": {},
        "complete": False,
    }
    skin1, skin2 = bj.materials.get("Skin1"), bj.materials.get("Skin2")
    matched = data_synth.scenes.two_layer_sphere(
        size=args.size,
        outer=bj.Material(skin1.sigma_a, skin1.sigma_s, 0.0, 1.0),
        core=bj.Material(skin2.sigma_a, skin2.sigma_s, 0.0, 1.0),
    )
    cases = {
        "glass of milk (eta 1.5 glass, 1.33 milk), environment": data_synth.scenes.glass_of_milk(
            size=args.size
        ),
        "two-layer sphere (skin1 1 mm over skin2, eta 1.3), environment": data_synth.scenes.two_layer_sphere(
            size=args.size
        ),
        "two-layer sphere, index-matched, directional light": matched,
    }
    for k, (label, scene) in enumerate(cases.items()):
        report["forward"][label] = entry = _forward(scene, args, seed=10 * k)
        print(
            label,
            "mean ratio",
            np.round(entry["mean_ratio"], 4),
            "z",
            np.round(entry["z_noisy"]["mean"], 2),
            np.round(entry["z_noisy"]["std"], 2),
            flush=True,
        )
    write_json("layered.json", report)

    def target_of(seed):
        return data_synth.make_target(
            matched,
            None,
            backend="mitsuba",
            noise="shot:1e5",
            spp=args.mitsuba_spp,
            passes=args.passes,
            seed=seed,
            progress=False,
        )

    target = target_of(1000)
    spps = [int(v) for v in args.fit_spp.split(",") if v]
    for free in (("core",), ("outer",)):
        for spp in spps:
            entry = _fit_case(
                target,
                matched,
                free,
                spp,
                0,
                args.mcmc_steps,
                args.table_error if spp == spps[0] else 0,
            )
            report["inverse"].append(entry)
            print(
                free,
                spp,
                {
                    n: {k: np.round(v["bias"], 3).tolist() for k, v in r.items()}
                    for n, r in entry["regions"].items()
                },
                f"{entry['seconds']:.0f} s",
                flush=True,
            )
            write_json("layered.json", report)
    for screened in (True, False) if args.joint_spp else ():
        if not screened and "joint" not in unscreened:
            continue
        entry = _fit_case(
            target,
            matched,
            ("outer", "core"),
            args.joint_spp,
            0,
            args.mcmc_steps,
            args.table_error,
            screened=screened,
        )
        report["inverse"].append(entry)
        print(
            "joint" + ("" if screened else ", unscreened"),
            {
                n: {k: np.round(v["bias"], 3).tolist() for k, v in r.items()}
                for n, r in entry["regions"].items()
            },
            f"{entry['seconds']:.0f} s",
            flush=True,
        )
        print("  notes", entry["notes"], flush=True)
        write_json("layered.json", report)
    cases = [(free, True) for free in (("core",), ("outer",))]
    cases += [((name,), False) for name in ("core", "outer") if name in unscreened]
    for free, screened in cases if spps and args.calibration else ():
        zs, plain, seconds, chain_68, chain_95, pixels = [], [], [], [], [], []
        for k in range(args.calibration):
            entry = _fit_case(
                target_of(2000 + k),
                matched,
                free,
                spps[0],
                1 + k,
                args.mcmc_steps,
                args.table_error,
                screened=screened,
            )
            region = entry["regions"][free[0]]
            if "mcmc" in entry:
                for level, store in (("68", chain_68), ("95", chain_95)):
                    store.extend(v for cover in entry["mcmc"][f"covered_{level}"].values() for v in cover)
            zs.append(region["sigma_a"]["z"] + region["sigma_s"]["z"])
            if args.table_error:
                plain.append(
                    region["sigma_a"]["z_without_table_error"] + region["sigma_s"]["z_without_table_error"]
                )
            seconds.append(entry["seconds"])
            pixels.append(entry["fitted_pixels"])
        z = np.asarray(zs)
        name = free[0] if screened else f"{free[0]}, unscreened"
        report["calibration"][name] = {
            "free": free[0],
            "max_table_relative_std": entry["max_table_relative_std"],
            "fitted_pixels": pixels,
            "spp": spps[0],
            "targets": args.calibration,
            "table_error_tables": args.table_error,
            "z": z.tolist(),
            "z_mean": float(z.mean()) if z.size else None,
            "z_std": float(z.std()) if z.size else None,
            "covered_68": float(np.mean(np.abs(z) <= 1)) if z.size else None,
            "covered_95": float(np.mean(np.abs(z) <= 1.96)) if z.size else None,
            "seconds_per_fit": float(np.mean(seconds)) if seconds else None,
            "mcmc_covered_68": float(np.mean(chain_68)) if chain_68 else None,
            "mcmc_covered_95": float(np.mean(chain_95)) if chain_95 else None,
        }
        if plain:
            p = np.asarray(plain)
            report["calibration"][name]["without_table_error"] = {
                "z_std": float(p.std()),
                "covered_68": float(np.mean(np.abs(p) <= 1)),
                "covered_95": float(np.mean(np.abs(p) <= 1.96)),
            }
        print("calibration", name, report["calibration"][name]["covered_68"], flush=True)
        write_json("layered.json", report)
    report["peak_rss_mb"] = peak_rss_mb()
    report["complete"] = True
    print(f"wrote {write_json('layered.json', report)}")


if __name__ == "__main__":
    main()
