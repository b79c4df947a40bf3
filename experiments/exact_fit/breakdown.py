"""Issue 60 item 1, a first look: where a default exact fit's time goes.

A skin1 cube, index-matched under the default directional light, its per-channel Mitsuba 3
target (128 spp x 8 passes unless given, shot noise 1e4), fitted with ``fitting.fit(target, scene, eta=1.0)``
(auto, every default).  Each traced table (``Tracer.trace``: its seed, paths and pixels), the
tables' correlated error, the intervals (the widened tables inside them), the solves, the
Laplace Jacobians and JAX's tracing and compiling are timed by wrapping them (inclusive seconds;
a wrapped call inside another counts in both).  Run: python experiments/exact_fit/breakdown.py
[SIZE [SUFFIX [MITSUBA_SPP PASSES]]] (default 64, none, 128 8); prints and writes
breakdown_<SIZE><SUFFIX>.json.
"""

import collections
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax

import bssrdf_jax as bj
import data_synth
import fitting
from fitting import _fit, _tables

size = int(sys.argv[1]) if len(sys.argv) > 1 else 64
suffix = sys.argv[2] if len(sys.argv) > 2 else ""
mitsuba_spp, passes = (int(v) for v in (sys.argv[3:5] if len(sys.argv) > 4 else (128, 8)))
seconds = collections.defaultdict(float)
calls = collections.Counter()
traces = []


def timed(module, name, label):
    original = getattr(module, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            seconds[label] += time.perf_counter() - t0
            calls[label] += 1

    setattr(module, name, wrapper)


original_trace = _tables.Tracer.trace


def trace(self, around, seed, ranges=None, progress=None, spp=None, **kwargs):
    t0 = time.perf_counter()
    out = original_trace(self, around, seed, ranges, progress, spp, **kwargs)
    traces.append({"seed": int(seed), "spp": spp, "why": kwargs.get("why"), "seconds": time.perf_counter() - t0,
                   "pixels": [int(r.table.n_pixels) for r in out]})  # fmt: skip
    seconds["tables traced"] += traces[-1]["seconds"]
    calls["tables traced"] += 1
    return out


_tables.Tracer.trace = trace
timed(_fit, "table_error", "the tables' correlated error (table_error)")
timed(_fit, "_widened", "widened tables (_widened)")
timed(_fit, "_noisier_tables", "_noisier_tables")
timed(_fit, "profile_intervals", "profile intervals (profile_intervals)")
timed(_fit, "_profile_rung", "the profile rung")
timed(_fit, "laplace", "Laplace (value and Jacobian), from fit")
timed(_fit, "solve", "solves, from fit")
timed(_tables, "irls", "solves on tables (irls)")
timed(_fit, "fit_on_tables", "fits on tables (fit_on_tables)")


def listener(event, duration, **kwargs):
    if event.endswith("backend_compile_duration"):
        seconds["XLA compile (backend)"] += duration
    elif event.endswith("jaxpr_trace_duration"):
        seconds["JAX tracing"] += duration


jax.monitoring.register_event_duration_secs_listener(listener)
truth = bj.materials.get("skin1")
truth = bj.Material(truth.sigma_a, truth.sigma_s, truth.g, 1.0)
scene = data_synth.scenes.cube(size=size)
t0 = time.perf_counter()
target = data_synth.make_target(scene, truth, backend="mitsuba", noise="shot:1e4", seed=1, spp=mitsuba_spp,
                                passes=passes, progress=False)  # fmt: skip
target_seconds = time.perf_counter() - t0
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    result = fitting.fit(target, scene, eta=1.0, progress=False)
total = time.perf_counter() - t0
errors = {k: (getattr(result.material, k) / getattr(truth, k) - 1).tolist() for k in ("sigma_a", "sigma_s")}
out = {
    "size": size, "mitsuba_spp": mitsuba_spp, "passes": passes, "target_seconds": target_seconds, "fit_seconds": total, "rung": result.rung,
    "rungs": [{k: v for k, v in r.items() if isinstance(v, int | float | str | bool | None)} for r in result.rungs],
    "seconds": dict(seconds), "calls": dict(calls), "traces": traces, "errors": errors,
    "intervals": {k: {**v.to_dict(), "truth": float(getattr(truth, k[:7])["RGB".index(k[8])])}
                  for k, v in result.intervals.items()},
    "table_error": None if result.table_error is None else {"chosen": result.table_error["pooled"]["chosen"]},
    "warnings": result.warnings,
    "efficiency": None if result.efficiency is None else result.efficiency.to_dict(),
    "held_95": sum(result.intervals[f"{k}[{c}]"].contains(float(getattr(truth, k)[i]))
                   for k in ("sigma_a", "sigma_s") for i, c in enumerate("RGB")),
    "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip(),
}  # fmt: skip
print(json.dumps(out, indent=1, default=float))
Path(__file__).with_name(f"breakdown_{size}{suffix}.json").write_text(json.dumps(out, indent=1, default=float))
