"""Issue 45's inverse cases: fit sigma_a, sigma_s from a per-channel Mitsuba 3 target on the exact rung.
python experiments/area_light/inverse.py SIZE PATHS MITSUBA_SPP PASSES OBJECT LIGHT [MAX_SPP]
(e.g. 32 256 256 16 sphere softbox); OBJECT: cube (skin1, 20 mm, eta 1.4) or sphere (marble, radius
10 mm, eta 1.5); LIGHT: softbox, window (data_synth.scenes.window_environment) or uniform.
Shot noise 1e5, the fit from the brightness guess with fitting.Tables(spp=PATHS, max_spp=MAX_SPP)."""

import subprocess
import sys
import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

size, paths, mitsuba_spp, passes = (int(a) for a in sys.argv[1:5])
which, light = sys.argv[5:7]
max_spp = int(sys.argv[7]) if len(sys.argv) > 7 else None
name, eta = ("skin1", 1.4) if which == "cube" else ("marble", 1.5)
m = bj.materials.get(name)
truth = bj.Material(m.sigma_a, m.sigma_s, 0.0, eta)
base = data_synth.scenes.cube(size=size) if which == "cube" else data_synth.scenes.sphere(size=size)
lamp = {
    "softbox": lambda: data_synth.scenes.softbox(base.mesh),
    "window": data_synth.scenes.window_environment,
    "uniform": lambda: bj.EnvironmentLight(1.0),
}[light]()
scene = data_synth.scenes.relit(base, [lamp])
commit = subprocess.run(
    ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
).stdout.strip()
print(f"commit {commit}: {which} ({name}, eta {eta}), {light}, {size} px, {paths} paths, "
      f"Mitsuba {mitsuba_spp} spp x {passes}, max_spp {max_spp}", flush=True)  # fmt: skip
t0 = time.perf_counter()
target = data_synth.make_target(scene, truth, backend="mitsuba", spp=mitsuba_spp, passes=passes, noise="shot:1e5",
                                seed=7, progress=False)  # fmt: skip
print("target", round(time.perf_counter() - t0, 1), "s", flush=True)
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    result = fitting.fit(
        target, scene, model="own-shape", eta=eta, tables=fitting.Tables(spp=paths, max_spp=max_spp)
    )
print("fit", round(time.perf_counter() - t0, 1), "s; rung", result.rung, flush=True)
for key in ("sigma_a", "sigma_s"):
    true = np.asarray(getattr(truth, key), np.float64)
    for c, channel in enumerate("RGB"):
        iv = result.intervals[f"{key}[{channel}]"]
        print(f"{key}[{channel}] truth {true[c]:.4g} estimate {iv.estimate:.4g} ({iv.estimate / true[c] - 1:+.1%}) "
              f"{iv.kind} 95% [{iv.low95}, {iv.high95}] holds the truth: {iv.contains(float(true[c]))}"
              + (f" ({iv.reason})" if iv.reason else ""))  # fmt: skip
for note in result.warnings:
    print("note:", note[:300])
