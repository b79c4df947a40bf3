"""Issue 57's done-when case: a skin1 cube behind eta 1.4 under a point light (Mitsuba's volpath
renders it black), target by this package's walk (backend="paths", its own seed stream), fitted
with the defaults (auto).  Usage: python experiments/connections/point_cube_fit.py [SIZE] [TARGET_SPP] [PHOTONS]"""

import subprocess
import sys
import time

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

size = int(sys.argv[1]) if len(sys.argv) > 1 else 32
target_spp = int(sys.argv[2]) if len(sys.argv) > 2 else 4096
photons = sys.argv[3] if len(sys.argv) > 3 else "1e5"
commit = subprocess.run(
    ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
).stdout.strip()
print(f"commit {commit}; size {size}, target spp {target_spp}, shot noise {photons}")
skin = bj.materials.get("skin1")
truth = bj.Material(skin.sigma_a, skin.sigma_s, skin.g, 1.4)
cube = data_synth.scenes.mesh("cube")
camera = data_synth.scenes.framing_camera(cube, size)
scene = bj.Scene(cube, camera, [bj.PointLight((18.0, 36.0, 4.0), 2000.0)])
t0 = time.perf_counter()
target = data_synth.make_target(
    scene, truth, backend="paths", spp=target_spp, noise=f"shot:{photons}", seed=1, progress=False
)
print(f"target {time.perf_counter() - t0:.1f} s; mean {target.image[target.mask].mean(0)}")
t0 = time.perf_counter()
result = fitting.fit(target, scene, eta=1.4)
print(
    f"fit {time.perf_counter() - t0:.1f} s (tracing {result.trace_seconds:.1f} s), rung {result.rung}; rungs {[(r['name'], round(r['seconds'], 1)) for r in result.rungs]}"
)
for name, interval in result.intervals.items():
    print(interval.describe())
held = 0
for c, coef in enumerate(("sigma_a", "sigma_s")):
    for k, ch in enumerate("RGB"):
        iv = result.intervals[f"{coef}[{ch}]"]
        t = float(np.asarray(getattr(truth, coef))[k])
        held += iv.contains(t)
        print(
            f"{coef}[{ch}] truth {t:.4g} estimate {iv.estimate:.4g} error {100 * (iv.estimate / t - 1):+.1f}% kind {iv.kind}"
        )
print(f"held {held} of 6")
for note in result.identifiability + result.warnings:
    print("note:", note)
