"""Fit the uniform-light marble sphere from a saved per-channel Mitsuba target with the default fit
(own-shape rung, Tables(spp=PATHS)) and print each interval, whether it holds the truth and its
rise noise.  python experiments/uniform_sphere/fit_saved_target.py SIZE PATHS (24: /tmp/p/sphere_target,
64: /tmp/q/sphere64_target, which exact_chi2_64px.py writes)."""

import time, warnings, sys, numpy as np
import bssrdf_jax as bj, data_synth, fitting

size, spp = int(sys.argv[1]), int(sys.argv[2])
target = data_synth.load_target({24: "/tmp/p/sphere_target", 64: "/tmp/q/sphere64_target"}[size])
marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
scene = data_synth.scenes.relit(data_synth.scenes.sphere(size=size), [bj.EnvironmentLight(1.0)])
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    r = fitting.fit(target, scene, model="own-shape", eta=1.5, tables=fitting.Tables(spp=spp))
print("fit", round(time.perf_counter() - t0, 1), "s")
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
        "noise %.1f" % iv.rise_noise,
        iv.reason[:50],
    )
for w in r.warnings:
    print("W:", w[:300])
