"""The one ``fit``: the rung it picks, its time and its errors, on targets of known truth.

Cases: (1) the demo's marble cube, a target of the default profile model's own image, fitted on
that rung (behind its eta 1.5 the exact rung now sees the directional light, and ``auto`` would
climb: a model's own image is no test of the choice); (2) a per-channel Mitsuba 3 target of a skin1 cube, index-matched under
a directional light, where no half-space model is adequate (the fit should climb to the object's
own shape); (3) the same target with a free image scale per channel (what an unknown exposure
costs); (4) the Mitsuba target again with each rung forced (``model="tabulated"``, the cheapest,
and ``model="own-shape"``), to judge the choice; (5) the 64 px recovery of issue 47 (the skin1
cube's Mitsuba target at 64 px, fitted on the exact rung from the brightness guess, tracing
included) at each path count in ``recovery_paths``, the default ``Tables().spp`` (256) among them,
the first fit including the compiles of its image size: issue 46's goal is auto's worst coefficient
error within 1.5x the exact rung's at no more than 2x the cheapest adequate rung's time.  Times are wall seconds in one process, the first fit including its compiles (with the
persistent compilation cache as found), the second the same call again.
"""

from __future__ import annotations

import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

from ._record import parse, write

FORCED = ("tabulated", "own-shape")  # the rungs the Mitsuba case is also fitted on by name

SETTINGS = {
    "smoke": {"profile_size": 16, "n_samples": 4096, "exact_size": 12, "spp": 16, "mitsuba_spp": 32,
              "passes": 4, "paths": 32, "scale": False, "recovery_size": 12, "recovery_paths": [16]},
    "quick": {"profile_size": 64, "n_samples": 65536, "exact_size": 32, "spp": 64, "mitsuba_spp": 128,
              "passes": 8, "paths": 64, "scale": True, "recovery_size": 64, "recovery_paths": [64, 256]},
    "full": {"profile_size": 128, "n_samples": 262144, "exact_size": 64, "spp": 256, "mitsuba_spp": 256,
             "passes": 16, "paths": 128, "scale": True, "recovery_size": 64, "recovery_paths": [32, 64, 256]},
}  # fmt: skip


def _errors(result, truth, region="medium"):
    m = result.materials[region]
    out = {}
    for key in ("sigma_a", "sigma_s"):
        fitted, true = np.asarray(getattr(m, key), np.float64), np.asarray(getattr(truth, key), np.float64)
        out[f"{key}_error"] = (fitted / true - 1.0).tolist()
        inside = []
        for c, channel in enumerate("RGB"):
            interval = result.intervals.get(f"{key}[{channel}]")
            inside.append(None if interval is None else bool(interval.contains(float(true[c]))))
        out[f"{key}_in_95"] = inside
        out[f"{key}_kinds"] = [result.intervals[f"{key}[{ch}]"].kind for ch in "RGB"]
    return out


def _row(result, truth, seconds):
    row = {"rung": result.rung, "seconds": seconds, "trace_seconds": result.trace_seconds}
    row["rungs_tried"] = [r["name"] for r in result.rungs]
    row.update(_errors(result, truth))
    return row


def _timed(*args, **kwargs):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(*args, **kwargs)
    return result, time.perf_counter() - t0


def run(tier: str) -> dict:
    s = SETTINGS[tier]
    out = {}
    marble = bj.materials.get("marble")
    scene = data_synth.scenes.cube(size=s["profile_size"])
    target = data_synth.make_target(
        scene, marble, noise="shot:1e4", seed=1, n_samples=4 * s["n_samples"], progress=False
    )
    render = fitting.Render(n_samples=s["n_samples"])
    # the profile rung on its own image (auto would judge it against exact transport through the
    # boundary and climb: the model's own image is no test of that)
    first, t_first = _timed(target, scene, eta=1.5, render=render, model="tabulated")
    _, t_second = _timed(target, scene, eta=1.5, render=render, model="tabulated")
    out["profile_cube"] = {**_row(first, marble, t_first), "second_seconds": t_second}
    print("profile_cube", out["profile_cube"], flush=True)

    skin = bj.materials.get("skin1")
    skin = bj.Material(skin.sigma_a, skin.sigma_s, 0.0, 1.0)
    scene = data_synth.scenes.cube(size=s["exact_size"])
    target = data_synth.make_target(scene, skin, backend="mitsuba", spp=s["mitsuba_spp"], passes=s["passes"],
                                    noise="shot:1e5", seed=2, progress=False)  # fmt: skip
    tables = fitting.Tables(spp=s["paths"])
    result, seconds = _timed(target, scene, eta=1.0, tables=tables)
    out["mitsuba_skin_cube"] = _row(result, skin, seconds)
    print("mitsuba_skin_cube", out["mitsuba_skin_cube"], flush=True)
    for rung in FORCED:
        forced, seconds = _timed(target, scene, eta=1.0, tables=tables, model=rung)
        out[f"mitsuba_skin_cube, forced {rung}"] = {**_row(forced, skin, seconds), "forced": True}
        print("forced", rung, out[f"mitsuba_skin_cube, forced {rung}"], flush=True)
    big = data_synth.scenes.cube(size=s["recovery_size"])
    big_target = data_synth.make_target(big, skin, backend="mitsuba", spp=s["mitsuba_spp"], passes=s["passes"],
                                        noise="shot:1e5", seed=2, progress=False)  # fmt: skip
    for paths in s["recovery_paths"]:
        result, seconds = _timed(
            big_target, big, eta=1.0, model="own-shape", tables=fitting.Tables(spp=paths)
        )
        name = f"recovery {s['recovery_size']} px, Tables(spp={paths})" + (
            " (default)" if paths == 256 else ""
        )
        out[name] = {**_row(result, skin, seconds), "forced": True}
        print(name, out[name], flush=True)
    if s["scale"]:
        result, seconds = _timed(target, scene, eta=1.0, tables=tables, free=("sigma_a", "sigma_s", "scale"))
        out["mitsuba_skin_cube_free_scale"] = {
            **_row(result, skin, seconds),
            "scale": np.asarray(result.scale).tolist(),
        }
        print("free scale", out["mitsuba_skin_cube_free_scale"], flush=True)
    return out


def _pct(values):
    return ", ".join(f"{100 * v:+.1f}" for v in values)


def section(record: dict) -> str:
    s, r = record["settings"], record["results"]
    lines = [
        "## One `fit`: the rung it picks (`benchmarks.fit`)",
        "",
        f"Marble cube ({s['profile_size']} px, the default model's own target, shot noise 1e4, "
        f"{s['n_samples']:,} fit samples); skin1 cube ({s['exact_size']} px, eta = 1, directional light, "
        f"per-channel Mitsuba 3 target at {s['mitsuba_spp']} spp x {s['passes']} passes, exact rung at "
        f"{s['paths']} paths); the same Mitsuba target at {s['recovery_size']} px for the recovery rows (issue 47's "
        "goal: ≤ 60 s, σ_s within 5%, σ_a within 10%; the first of them includes the compiles of its image size). "
        "Errors in % (R, G, B); 'in 95%': how many of the six 95% intervals or bounds hold the truth.",
        "",
        "| case | rungs tried | fitted on | time (first / again) | σ_a error % | σ_s error % | in 95% |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, row in r.items():
        held = [x for x in row["sigma_a_in_95"] + row["sigma_s_in_95"] if x is not None]
        again = f" / {row['second_seconds']:.1f} s" if "second_seconds" in row else ""
        lines.append(
            f"| {name} | {' → '.join(row['rungs_tried'])} | {row['rung']} | {row['seconds']:.1f} s{again} | "
            f"{_pct(row['sigma_a_error'])} | {_pct(row['sigma_s_error'])} | {sum(held)} of {len(held)} |"
        )
    auto, exact = r.get("mitsuba_skin_cube"), r.get("mitsuba_skin_cube, forced own-shape")
    if auto and exact:

        def worst(row):
            return max(abs(v) for v in row["sigma_a_error"] + row["sigma_s_error"])

        lines += [
            "",
            f"The choice on the Mitsuba cube: auto's worst coefficient error {100 * worst(auto):.1f}% against the "
            f"forced exact rung's {100 * worst(exact):.1f}% (ratio {worst(auto) / max(worst(exact), 1e-12):.2f}; "
            f"goal ≤ 1.5), in {auto['seconds'] / exact['seconds']:.2f}x the forced exact rung's time "
            "(goal ≤ 2x the cheapest adequate rung's, here the exact one).",
        ]
    return "\n".join(lines)


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("fit", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
