"""The core's calibration in benchmarks.layered, taken apart: are its narrow 95% intervals and
low estimates (z mean -0.74) the few tables behind the tables' error, the targets' own
variance estimate, or the screen on the tables' own noise?

    python -m benchmarks.layered_tables [--arms independent:4,own:4,own:8,own:4:noscreen] [--targets 4]
                                        [--spp 256] [--mcmc-steps 3000] [--keep]

benchmarks.layered's calibration of the core (the index-matched two-layer sphere, the outer layer
known; the same Mitsuba targets, seeds 2000 + k, and table seeds 1 + k), fitted with
``fit_layers(..., table_error=N)``, one arm per ``<variance>:<N>``:
- ``own``: the target's noise std as data_synth.make_target gives it, shot noise and the
  Mitsuba render's own pass-spread std.  A pixel's own variance estimate rises and falls with its
  value (heavy-tailed paths), so a weighted fit leans on the pixels that came out low;
- ``independent``: the same image with the std of another Mitsuba render (seed 3000 + k, the
  same settings), which does not know the image's noise.
Per arm: the Laplace z of every coefficient with and without the tables' error, the share of each
coefficient's variance that is the tables' error (1 - (z / z_without)^2), the z of the pooled
estimate less its estimated bias b (a Richardson step: the bias falls as 1 / paths), and emcee's
coverage.  The tables' covariance is estimated from N tables (N - 1 degrees of freedom): where it
dominates a coefficient's variance, normal intervals over it are too narrow (a Student t with 3
degrees of freedom lies outside ±1.96 14% of the time, not 5%).  Writes
benchmarks/results/layered_tables.json after every arm (``"complete": false`` until the last).
An arm ``...:noscreen`` fits with ``max_table_relative_std=None``: every pixel of the object,
where the other arms leave out those whose table estimate's relative std exceeds 0.1
(:data:`fitting.TABLE_RELATIVE_STD`, ``fit``'s default; ``fit_layers`` keeps every pixel by
default since these figures).  That std is estimated from the table's own paths, so the screen
depends on the fitted table's own noise; how that moves the fit is not yet established (at the
truth, the pixels it drops are not consistently the ones whose table came out high).
``--keep``: keep the arms of the existing file that this run does not redo, where its settings
are these and the package's sources (bssrdf_jax, fitting, data_synth, benchmarks/_common.py,
pyproject.toml) are unchanged since the commit that made them; each arm records its own machine
and commit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from benchmarks._common import RESULTS, SOURCES, _git, machine, peak_rss_mb, write_json


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--arms",
        default="independent:4,own:4,own:8,own:4:noscreen",
        help="<own|independent>:<tables>[:noscreen], ...",
    )
    parser.add_argument("--targets", type=int, default=4)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--spp", type=int, default=256, help="table paths per pixel and node")
    parser.add_argument("--mitsuba-spp", type=int, default=32)
    parser.add_argument("--passes", type=int, default=64)
    parser.add_argument("--mcmc-steps", type=int, default=3000)
    parser.add_argument("--keep", action="store_true", help="keep the existing file's other arms")
    args = parser.parse_args(argv)
    import bssrdf_jax as bj
    import data_synth
    from benchmarks.layered import _fit_case

    skin1, skin2 = bj.materials.get("Skin1"), bj.materials.get("Skin2")
    scene = data_synth.scenes.two_layer_sphere(
        size=args.size,
        outer=bj.Material(skin1.sigma_a, skin1.sigma_s, 0.0, 1.0),
        core=bj.Material(skin2.sigma_a, skin2.sigma_s, 0.0, 1.0),
    )
    truth = scene.region("core").medium
    true = np.concatenate([np.asarray(truth.sigma_a, np.float64), np.asarray(truth.sigma_s, np.float64)])
    arms = [_arm(v) for v in args.arms.split(",")]

    def target_of(seed):
        return data_synth.make_target(
            scene,
            None,
            backend="mitsuba",
            noise="shot:1e5",
            spp=args.mitsuba_spp,
            passes=args.passes,
            seed=seed,
            progress=False,
        )

    targets = {"own": [target_of(2000 + k) for k in range(args.targets)]}
    if any(variance == "independent" for _, variance, *_ in arms):
        targets["independent"] = [
            dataclasses.replace(t, noise_std=target_of(3000 + k).noise_std)
            for k, t in enumerate(targets["own"])
        ]
    settings = dict(vars(args))  # a copy: the kept arms' names are written into it below
    report = {"machine": machine(), "settings": settings, "free": "core", "arms": {}, "complete": False}
    kept = _kept_arms(args, {key for key, *_ in arms}) if args.keep else {}
    for done, (key, variance, n, screen) in enumerate(arms, 1):
        fits = []
        for k, target in enumerate(targets[variance]):
            entry = _fit_case(
                target, scene, ("core",), args.spp, 1 + k, args.mcmc_steps, n, screened=screen is not None
            )
            region = entry["regions"]["core"]
            fitted = np.array(region["sigma_a"]["fitted"] + region["sigma_s"]["fitted"])
            z = np.array(region["sigma_a"]["z"] + region["sigma_s"]["z"])
            plain = np.array(
                region["sigma_a"]["z_without_table_error"] + region["sigma_s"]["z_without_table_error"]
            )
            stderr = (fitted - true) / z
            fit = {
                "fitted": fitted.tolist(),
                "z": z.tolist(),
                "z_without_table_error": plain.tolist(),
                "table_share": (1 - (z / plain) ** 2).tolist(),
                "pooled": entry["pooled_estimates"]["chosen"] if entry["pooled_estimates"] else None,
                "notes": entry["notes"],
                "fitted_pixels": entry["fitted_pixels"],
                "seconds": entry["seconds"],
            }
            if entry["table_bias_log"] is not None:
                fit["z_bias_removed"] = (
                    (fitted * np.exp(-np.array(entry["table_bias_log"])) - true) / stderr
                ).tolist()
            if "mcmc" in entry:
                for level in ("68", "95"):
                    fit[f"mcmc_covered_{level}"] = [
                        v
                        for key in ("core.sigma_a", "core.sigma_s")
                        for v in entry["mcmc"][f"covered_{level}"][key]
                    ]
            fits.append(fit)
            print(
                key,
                "target",
                k,
                "z",
                np.round(z, 2),
                "table share",
                np.round(fit["table_share"], 2),
                flush=True,
            )
        z = np.array([f["z"] for f in fits])
        summary = {
            "fits": fits,
            "z_mean": float(z.mean()),
            "z_std": float(z.std()),
            "covered_68": float(np.mean(np.abs(z) <= 1)),
            "covered_95": float(np.mean(np.abs(z) <= 1.96)),
            "table_share_median": float(np.median([f["table_share"] for f in fits])),
            "seconds_per_fit": float(np.mean([f["seconds"] for f in fits])),
        }
        if all("z_bias_removed" in f for f in fits):
            zb = np.array([f["z_bias_removed"] for f in fits])
            summary.update(
                z_bias_removed_mean=float(zb.mean()),
                covered_68_bias_removed=float(np.mean(np.abs(zb) <= 1)),
                covered_95_bias_removed=float(np.mean(np.abs(zb) <= 1.96)),
            )
        if all("mcmc_covered_68" in f for f in fits):
            for level in ("68", "95"):
                summary[f"mcmc_covered_{level}"] = float(np.mean([f[f"mcmc_covered_{level}"] for f in fits]))
        summary.update(variance=variance, tables=n, max_table_relative_std=screen, machine=machine())
        report["arms"][key] = summary
        print(key, {k: v for k, v in summary.items() if k != "fits"}, flush=True)
        report["complete"] = done == len(arms)
        report["arms"].update({k: v for k, v in kept.items() if k not in report["arms"]})
        report["settings"]["arms"] = ",".join(report["arms"])
        report["peak_rss_mb"] = peak_rss_mb()
        print(f"wrote {write_json('layered_tables.json', report)}", flush=True)


def _arm(spec: str):
    """(key, variance, tables, max_table_relative_std) of ``<own|independent>:<N>[:noscreen]``."""
    from fitting import TABLE_RELATIVE_STD

    parts = spec.split(":")
    if len(parts) not in (2, 3) or parts[0] not in ("own", "independent") or not parts[1].isdigit():
        raise SystemExit(f"--arms: each arm is <own|independent>:<tables>[:noscreen], got {spec!r}")
    if len(parts) == 3 and parts[2] != "noscreen":
        raise SystemExit(f"--arms: an arm's third part can only be 'noscreen', got {spec!r}")
    return spec, parts[0], int(parts[1]), None if len(parts) == 3 else TABLE_RELATIVE_STD


def _kept_arms(args, redone) -> dict:
    """The existing file's arms that this run does not redo, each with the machine that made it,
    or {} (saying why) where its settings differ or the package changed since its commit."""
    path = RESULTS / "layered_tables.json"
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    ours = {k: v for k, v in vars(args).items() if k not in ("arms", "keep")}
    theirs = {k: v for k, v in old.get("settings", {}).items() if k not in ("arms", "keep")}
    if ours != theirs:
        print(f"--keep: not keeping {path.name}'s arms: its settings {theirs} are not {ours}", flush=True)
        return {}
    kept = {}
    for key, arm in old.get("arms", {}).items():
        made = arm.get("machine", old.get("machine", {}))
        commit = made.get("commit")
        changed = (
            commit is None or made.get("dirty") or _git("diff", "--name-only", commit, "HEAD", "--", *SOURCES)
        )
        if key in redone or changed:
            continue
        kept[key] = {**arm, "machine": made}
    print(f"--keep: keeping {sorted(kept)} from {path.name}", flush=True)
    return kept


if __name__ == "__main__":
    main()
