"""Issue 47: how long a 64 px exact-rung recovery from a per-channel Mitsuba target takes here, and
what the tables' path count (the main lever) costs in accuracy.  Run from the repository root:
python experiments/recovery64/probe.py  (prints one line per fit)."""

import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

skin = bj.materials.get("skin1")
skin = bj.Material(skin.sigma_a, skin.sigma_s, 0.0, 1.0)
scene = data_synth.scenes.cube(size=64)
t0 = time.perf_counter()
target = data_synth.make_target(scene, skin, backend="mitsuba", spp=128, passes=8, noise="shot:1e5", seed=2,
                                progress=False)  # fmt: skip
print(f"mitsuba target {time.perf_counter() - t0:.1f} s", flush=True)
for model, spp in (("own-shape", 32), ("own-shape", 64), ("auto", 64), ("own-shape", 256)):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(target, scene, eta=1.0, model=model, tables=fitting.Tables(spp=spp))
    seconds = time.perf_counter() - t0
    m = result.material
    ea = 100 * (np.asarray(m.sigma_a) / np.asarray(skin.sigma_a) - 1)
    es = 100 * (np.asarray(m.sigma_s) / np.asarray(skin.sigma_s) - 1)
    held = [result.intervals[f"{k}[{c}]"].contains(float(np.asarray(getattr(skin, k))[i]))
            for k in ("sigma_a", "sigma_s") for i, c in enumerate("RGB")]  # fmt: skip
    print(f"{model} spp {spp}: {seconds:.1f} s (trace {result.trace_seconds:.1f} s), rung {result.rung}, "
          f"sigma_a {np.round(ea, 1)} %, sigma_s {np.round(es, 1)} %, in 95% {sum(held)}/6", flush=True)  # fmt: skip
