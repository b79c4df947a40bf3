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
error within 1.5x the exact rung's at no more than 2x the cheapest adequate rung's time; each
recovery row also reports the fit's efficiency (its widest interval against the image's own, the
tables' noise left out) so that paths, time and width can be traded; (6) the same 64 px target
fitted with ``auto`` and every default (issue 60's goal: <= 60 s, sigma_s within 5%, sigma_a within
10%, 6 of 6 truths in 95%), with where its time went (the fit's own record: each table traced and
why, the fits on the tables' splits, the intervals; XLA's compiles from ``jax.monitoring``);
(7) a two-layer sphere (1 mm of skin1 behind eta 1.3 over a marble core, uniform light), its
per-channel Mitsuba 3 target, the core fitted from a guess 1.4x off (issue 60's goal: <= 180 s,
every truth held).  The 64 px targets are 16 passes (the targets' own error is estimated from the
passes' spread: 8 give its std 7 degrees of freedom).  Times are wall seconds in one process, the
first fit including its compiles (with the persistent compilation cache as found), the second the
same call again.
"""

from __future__ import annotations

import time
import warnings

import jax
import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

from ._record import ROOT, parse, write

FORCED = ("tabulated", "own-shape")  # the rungs the Mitsuba case is also fitted on by name

SETTINGS = {
    "smoke": {"profile_size": 16, "n_samples": 4096, "exact_size": 12, "spp": 16, "mitsuba_spp": 32,
              "passes": 4, "paths": 32, "scale": False, "recovery_size": 12, "recovery_paths": [16],
              "recovery_mitsuba": [16, 4], "layered_size": 12, "layered_mitsuba": [16, 4]},
    "quick": {"profile_size": 64, "n_samples": 65536, "exact_size": 32, "spp": 64, "mitsuba_spp": 128,
              "passes": 8, "paths": 64, "scale": True, "recovery_size": 64, "recovery_paths": [64, 256, 1024],
              "recovery_mitsuba": [64, 16], "layered_size": 64, "layered_mitsuba": [64, 16]},
    "full": {"profile_size": 128, "n_samples": 262144, "exact_size": 64, "spp": 256, "mitsuba_spp": 256,
             "passes": 16, "paths": 128, "scale": True, "recovery_size": 64, "recovery_paths": [32, 64, 256, 1024],
             "recovery_mitsuba": [64, 16], "layered_size": 64, "layered_mitsuba": [128, 16]},
}  # fmt: skip
COMPILE_SECONDS = [0.0]  # XLA's backend compiles so far in this process (jax.monitoring)


def _count_compiles(event, duration, **kwargs):
    if event.endswith("backend_compile_duration"):
        COMPILE_SECONDS[0] += duration


jax.monitoring.register_event_duration_secs_listener(_count_compiles)


def _errors(result, truth, region="medium"):
    m = result.materials[region]
    prefix = "" if region == "medium" else f"{region}."
    out = {}
    for key in ("sigma_a", "sigma_s"):
        fitted, true = np.asarray(getattr(m, key), np.float64), np.asarray(getattr(truth, key), np.float64)
        out[f"{key}_error"] = (fitted / true - 1.0).tolist()
        inside = []
        for c, channel in enumerate("RGB"):
            interval = result.intervals.get(f"{prefix}{key}[{channel}]")
            inside.append(None if interval is None else bool(interval.contains(float(true[c]))))
        out[f"{key}_in_95"] = inside
        out[f"{key}_kinds"] = [result.intervals[f"{prefix}{key}[{ch}]"].kind for ch in "RGB"]
    return out


def _row(result, truth, timing, region="medium"):
    row = {"rung": result.rung, "seconds": timing["seconds"], "trace_seconds": result.trace_seconds}
    row["rungs_tried"] = [r["name"] for r in result.rungs]
    row.update(_errors(result, truth, region))
    row["compile_seconds"] = timing["compile"]
    if result.efficiency is not None:
        row["efficiency"] = result.efficiency.to_dict()
    return row


def _breakdown(result, timing) -> dict:
    """Where a fit's time went, from its own record (FitResult.rungs)."""
    exact = result.rungs[-1]
    return {
        "profile rungs": sum(r["seconds"] for r in result.rungs[:-1]),
        "exact rung": exact["seconds"],
        "tables traced": [
            {k: t[k] for k in ("why", "spp", "splits", "seconds", "pixels")} for t in exact.get("traces", [])
        ],
        "fits on the tables' splits (their error)": exact.get("table_error_seconds"),
        "intervals (with any wider tables)": exact.get("interval_seconds"),
        "XLA compiles, inside the above": timing["compile"],
    }


def _timed(*args, **kwargs):
    t0 = time.perf_counter()
    compiled = COMPILE_SECONDS[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(*args, **kwargs)
    return result, {"seconds": time.perf_counter() - t0, "compile": COMPILE_SECONDS[0] - compiled}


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
    out["profile_cube"] = {**_row(first, marble, t_first), "second_seconds": t_second["seconds"]}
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
    spp, passes = s["recovery_mitsuba"]
    big_target = data_synth.make_target(big, skin, backend="mitsuba", spp=spp, passes=passes,
                                        noise="shot:1e5", seed=2, progress=False)  # fmt: skip
    result, seconds = _timed(big_target, big, eta=1.0)
    name = f"{s['recovery_size']} px, auto, every default"
    out[name] = {**_row(result, skin, seconds), "breakdown": _breakdown(result, seconds)}
    print(name, out[name], flush=True)
    for paths in s["recovery_paths"]:
        result, seconds = _timed(
            big_target, big, eta=1.0, model="own-shape", tables=fitting.Tables(spp=paths)
        )
        name = f"recovery {s['recovery_size']} px, Tables(spp={paths})" + (
            " (default)" if paths == 256 else ""
        )
        out[name] = {**_row(result, skin, seconds), "forced": True, "breakdown": _breakdown(result, seconds)}
        print(name, out[name], flush=True)
    if s["scale"]:
        result, seconds = _timed(target, scene, eta=1.0, tables=tables, free=("sigma_a", "sigma_s", "scale"))
        out["mitsuba_skin_cube_free_scale"] = {
            **_row(result, skin, seconds),
            "scale": np.asarray(result.scale).tolist(),
        }
        print("free scale", out["mitsuba_skin_cube_free_scale"], flush=True)
    out.update(_layered(s))
    return out


def _layered(s) -> dict:
    """The two-layer sphere's core, fitted from a guess 1.4x off in each coefficient."""
    shell = bj.materials.get("skin1")
    shell = bj.Material(shell.sigma_a, shell.sigma_s, 0.0, 1.3)
    core = bj.materials.get("marble")
    core = bj.Material(core.sigma_a, core.sigma_s, 0.0, 1.3)
    scene = data_synth.scenes.two_layer_sphere(size=s["layered_size"], outer=shell, core=core)
    spp, passes = s["layered_mitsuba"]
    t0 = time.perf_counter()
    target = data_synth.make_target(scene, None, backend="mitsuba", spp=spp, passes=passes, noise="shot:1e5",
                                    seed=4, progress=False)  # fmt: skip
    target_seconds = time.perf_counter() - t0
    guess = bj.Material(np.asarray(core.sigma_a) * 1.4, np.asarray(core.sigma_s) / 1.4, 0.0, 1.3)
    result, seconds = _timed(target, scene, free="core", init={"core": guess})
    name = f"two-layer sphere {s['layered_size']} px, the core free"
    row = {**_row(result, core, seconds, region="core"), "breakdown": _breakdown(result, seconds)}
    row["target_seconds"] = target_seconds
    print(name, row, flush=True)
    return {name: row}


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
        f"{s['paths']} paths); a Mitsuba target at {s['recovery_size']} px "
        f"({s.get('recovery_mitsuba', [s['mitsuba_spp'], s['passes']])[0]} spp x "
        f"{s.get('recovery_mitsuba', [0, s['passes']])[1]} passes) for the 64 px rows (issue 60's goal for auto with "
        "every default: ≤ 60 s, σ_s within 5%, σ_a within 10%, 6 of 6 in 95%; the first of them includes the "
        "compiles of its image size). Errors in % (R, G, B); 'in 95%': how many of the six 95% intervals or bounds "
        "hold the truth.",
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
    lines += _breakdown_section(r)
    lines += _trade_section(r)
    return "\n".join(lines)


BEFORE = ROOT / "experiments" / "exact_fit" / "breakdown_64.json"  # issue 60's first look, before splits


def _breakdown_section(r) -> list[str]:
    rows = [(name, row) for name, row in r.items() if "breakdown" in row]
    if not rows:
        return []
    lines = [
        "",
        "### Where an exact fit's time goes",
        "",
        "From each fit's own record (`FitResult.rungs`: every table traced and why, the fits on the tables' "
        "splits that measure their error, the intervals); XLA's compiles from `jax.monitoring`, counted inside "
        "the parts. Each table is traced once, in 4 splits of its paths: the tables' error is the spread of fits "
        "on the splits, so no path is traced twice.",
        "",
        "| case | total | profile rungs | tables traced (why: seconds) | fits on the splits | intervals | "
        "XLA compiles | widest interval / the image's own |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in rows:
        b = row["breakdown"]
        traced = "; ".join(f"{t['why']}: {t['seconds']:.1f} s" for t in b["tables traced"]) or "none"
        efficiency = row.get("efficiency")
        ratio = f"{efficiency['worst']:.2f}x" if efficiency else "-"
        error = b["fits on the tables' splits (their error)"]
        lines.append(
            f"| {name} | {row['seconds']:.1f} s | {b['profile rungs']:.1f} s | {traced} | "
            f"{0.0 if error is None else error:.1f} s | {b['intervals (with any wider tables)'] or 0.0:.1f} s | "
            f"{b['XLA compiles, inside the above']:.1f} s | {ratio} |"
        )
    if BEFORE.exists():
        import json

        before = json.loads(BEFORE.read_text())
        sec = before["seconds"]
        error_seconds = sec["the tables' correlated error (table_error)"]
        lines += [
            "",
            f"Before (`experiments/exact_fit/breakdown.py` at {before['commit']}, the same cube at "
            f"{before['size']} px from a 128 spp x 8 passes target, every default): {before['fit_seconds']:.0f} s, of "
            f"which {sec['tables traced']:.0f} s traced {len(before['traces'])} tables of 256 paths (three only to "
            f"measure the tables' error), {error_seconds:.0f} s in the tables' "
            f"error (tracing included), XLA compiles {sec['XLA compile (backend)']:.0f} s; {before['held_95']} of 6 "
            "truths in 95%.",
        ]
    return lines


def _trade_section(r) -> list[str]:
    rows = [(name, row) for name, row in r.items() if name.startswith("recovery") and "efficiency" in row]
    if not rows:
        return []
    lines = [
        "",
        '### Paths against time against width (the 64 px cube, `model="own-shape"`)',
        "",
        "The efficiency: each coefficient's standard error over the one the image alone would give (the same "
        "pixels and Jacobian, the tables' noise left out; `FitResult.efficiency`); the fit also names the paths "
        "that would bring the widest within 1.2x (the tables' share of the variance falls as 1 / paths).",
        "",
        "| paths per pixel and node | time | widest / the image's own | median | truths in 95% | "
        "paths for 1.2x (the fit's own estimate) |",
        "|---|---|---|---|---|---|",
    ]
    for _, row in rows:
        e = row["efficiency"]
        held = [x for x in row["sigma_a_in_95"] + row["sigma_s_in_95"] if x is not None]
        lines.append(
            f"| {e['spp']} | {row['seconds']:.1f} s | {e['worst']:.2f}x | {np.median(list(e['ratio'].values())):.2f}x | "
            f"{sum(held)} of {len(held)} | {e['spp_for_target'] or '-'} |"
        )
    return lines


def main(argv=None):
    args = parse(__doc__, argv)
    started = time.perf_counter()
    return write("fit", args.tier, SETTINGS[args.tier], run(args.tier), args.out, started)


if __name__ == "__main__":
    main()
