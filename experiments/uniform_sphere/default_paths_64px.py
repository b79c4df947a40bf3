"""The 64 px uniform-light marble sphere (eta 1.5, per-channel Mitsuba target 256 spp x 8) fitted at
the default path count: python experiments/uniform_sphere/default_paths_64px.py 64 256 (size, spp)."""

import warnings, time, sys, numpy as np
import bssrdf_jax as bj, data_synth, fitting

marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
size, spp = int(sys.argv[1]), int(sys.argv[2])
scene = data_synth.scenes.relit(data_synth.scenes.sphere(size=size), [bj.EnvironmentLight(1.0)])
t0 = time.perf_counter()
target = data_synth.make_target(
    scene, truth, backend="mitsuba", spp=256, passes=8, noise="shot:1e5", seed=7, progress=False
)
print("target", time.perf_counter() - t0, flush=True)
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    r = fitting.fit(target, scene, model="own-shape", eta=1.5, tables=fitting.Tables(spp=spp), progress=True)
print("fit", time.perf_counter() - t0)
tv = {"sigma_a": np.asarray(truth.sigma_a), "sigma_s": np.asarray(truth.sigma_s)}
for n, iv in r.intervals.items():
    k, c = n[:7], "RGB".index(n[8])
    print(
        n,
        iv.kind,
        "est/truth %.3f" % (iv.estimate / tv[k][c]),
        iv.low95,
        iv.high95,
        "holds",
        iv.contains(float(tv[k][c])),
        iv.reason[:40],
    )
