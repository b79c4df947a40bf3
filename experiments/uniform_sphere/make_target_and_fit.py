import time, warnings, sys, numpy as np
import bssrdf_jax as bj, data_synth, fitting

size = int(sys.argv[1]) if len(sys.argv) > 1 else 24
marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
base = data_synth.scenes.sphere(size=size)
scene = data_synth.scenes.relit(base, [bj.EnvironmentLight(1.0)])
t0 = time.perf_counter()
target = data_synth.make_target(
    scene, truth, backend="mitsuba", spp=128, passes=8, noise="shot:1e5", seed=7, progress=False
)
print("target", time.perf_counter() - t0)
import pickle

pickle.dump(target, open(f"/tmp/uniform_sphere_uni_target{size}.pkl", "wb"))
t0 = time.perf_counter()
result = fitting.fit(target, scene, model="own-shape", eta=1.5, tables=fitting.Tables(spp=64), progress=True)
print("fit", time.perf_counter() - t0)
print(result.summary() if not callable(getattr(result, "summary", None)) else result.summary())
print("truth", truth.sigma_a, truth.sigma_s)
for k, iv in result.intervals.items():
    print(k, iv.describe())
print(getattr(result, "notes", None))
