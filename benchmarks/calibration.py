"""Are the default intervals honest?  Coverage over many own-model targets (issue 44, item 2).

Scene: the upright cylinder (``data_synth.scenes.cylinder``: not the demo's cube) behind eta 1.5
under its directional light.  Each target's truth is marble's coefficients jittered by a factor
exp(N(0, 0.2^2)) each; its image is the default profile model's (``tabulated``) from one
preparation at ``target_samples`` surface samples (4x the largest fit's in std, shared by every
target), with shot noise.  Each target is fitted on that rung with the default settings at each
sample count in ``counts`` (its own preparation seed per target, so the renderer's sampling error
differs from target to target, as it does between users), and once more at the smallest count
with the renderer's error left out (``Render(renderer_error=None)``: what the intervals were
before it was estimated by default).  Reported per case: the fraction of the 68% and 95% intervals
(or bounds) that hold the truth over all coefficients and targets (goal: 60-76% at 68%), how
often the fit kept the renderer's error, and the median seconds per fit.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

from ._record import parse, write

SETTINGS = {
    "smoke": {"size": 16, "targets": 2, "counts": [4096], "target_samples": 65536, "photons": 2e4},
    "quick": {"size": 40, "targets": 50, "counts": [65536, 262144], "target_samples": 4194304, "photons": 2e4},
    "full": {"size": 40, "targets": 200, "counts": [65536, 262144], "target_samples": 4194304, "photons": 2e4},
}  # fmt: skip
JITTER = 0.2  # log-std of the truths around marble
KEYS = ("sigma_a", "sigma_s")


def _truths(n):
    marble = bj.materials.get("marble")
    rng = np.random.default_rng(2026)
    out = []
    for _ in range(n):
        a = np.asarray(marble.sigma_a, np.float64) * np.exp(JITTER * rng.standard_normal(3))
        s = np.asarray(marble.sigma_s, np.float64) * np.exp(JITTER * rng.standard_normal(3))
        out.append(bj.Material(a, s, 0.0, 1.5))
    return out


def _held(interval, truth, level):
    low, high = (interval.low68, interval.high68) if level == 68 else (interval.low95, interval.high95)
    low = -np.inf if low is None else low
    high = np.inf if high is None else high
    return bool(low <= truth <= high)


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    scene = data_synth.scenes.cylinder(size=s["size"])
    truths = _truths(s["targets"])
    exact = bj.prepare(scene, eta=1.5, n_samples=s["target_samples"], seed=424242, progress=False)
    noise = data_synth.NoiseModel("shot", photons=s["photons"])
    cases = [(n, "auto") for n in s["counts"]] + [(s["counts"][0], None)]
    tallies = {f"{n} samples, renderer error {kind or 'left out'}": [] for n, kind in cases}
    for i, truth in enumerate(truths):
        clean = np.asarray(bj.render(exact, truth), np.float64)
        rng = np.random.default_rng(1000 + i)
        image = np.where(exact.mask[..., None], noise.sample(clean, rng), 0.0)
        target = data_synth.Target(
            image.astype(np.float32), exact.mask, noise.std(clean).astype(np.float32), {}
        )
        for (n, kind), rows in zip(cases, tallies.values(), strict=True):
            render = fitting.Render(n_samples=n, seed=20_000 + i, renderer_error=kind)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = fitting.fit(target, scene, eta=1.5, model="tabulated", render=render)
            seconds = time.perf_counter() - t0
            held68, held95 = [], []
            for key in KEYS:
                for c, channel in enumerate("RGB"):
                    interval = result.intervals[f"{key}[{channel}]"]
                    t = float(np.asarray(getattr(truth, key))[c])
                    held68.append(_held(interval, t, 68))
                    held95.append(_held(interval, t, 95))
            rows.append(
                {
                    "seconds": seconds,
                    "held68": held68,
                    "held95": held95,
                    "kept_renderer_error": result.renderer_error is not None,
                }
            )
        print(f"target {i}: " + ", ".join(f"{sum(r[-1]['held68'])}/6" for r in tallies.values()), flush=True)
    out = {}
    for name, rows in tallies.items():
        h68 = np.array([r["held68"] for r in rows])
        h95 = np.array([r["held95"] for r in rows])
        out[name] = {
            "coverage68": float(h68.mean()),
            "coverage95": float(h95.mean()),
            "coverage68_per_coefficient": h68.mean(0).tolist(),
            "kept_renderer_error": int(sum(r["kept_renderer_error"] for r in rows)),
            "fits": len(rows),
            "median_seconds": float(np.median([r["seconds"] for r in rows])),
        }
    return {"cases": out, "intervals": 6 * len(truths)}


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    n = s["targets"]
    lines = [
        "## Are the default intervals honest? (`benchmarks.calibration`)",
        "",
        f"{n} own-model targets of the upright cylinder ({s['size']} px, η 1.5, directional light; truths "
        f"marble x exp(N(0, {JITTER}²)) per coefficient, shot noise {s['photons']:g}, the target rendered "
        f"from one preparation at {s['target_samples']:,} samples), each fitted on the `tabulated` rung with "
        "the default settings (its own preparation seed per target). Coverage: the fraction of the "
        f"{r['intervals']} intervals (6 per target) that hold the truth; goal (issue 44) 60–76% at 68%. "
        "A count over one set of targets: its own binomial error is about ±"
        f"{100 * np.sqrt(0.68 * 0.32 / max(r['intervals'], 1)):.0f} points (and more, as a target's six "
        "coefficients are not independent).",
        "",
        "| fit samples, renderer's error | 68% coverage | 95% coverage | renderer's error kept | median time per fit |",
        "|---|---|---|---|---|",
    ]
    for name, row in r["cases"].items():
        samples, _, kind = name.partition(" samples, renderer error ")
        lines.append(
            f"| {int(samples):,}, {'estimated (default)' if kind == 'auto' else 'left out'} | "
            f"{100 * row['coverage68']:.0f}% | {100 * row['coverage95']:.0f}% | "
            f"{row['kept_renderer_error']} of {row['fits']} | {row['median_seconds']:.1f} s |"
        )
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("calibration", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
