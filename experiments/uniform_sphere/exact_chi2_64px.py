"""The 64 px uniform-light marble sphere: chi^2 of the exact walk (4,096 paths, the walk's variance in the
denominator) against its per-channel Mitsuba target (256 spp x 8, shot noise 1e5) at the truth and at the
fit that default_paths_64px.py returned.  python experiments/uniform_sphere/exact_chi2_64px.py"""

import numpy as np, time, os
import bssrdf_jax as bj, data_synth

marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
fit = bj.Material(
    np.asarray(truth.sigma_a) * [0.94, 0.886, 0.802],
    np.asarray(truth.sigma_s) * [0.252, 0.341, 0.290],
    0.0,
    1.5,
)
scene = data_synth.scenes.relit(data_synth.scenes.sphere(size=64), [bj.EnvironmentLight(1.0)])
p = "/tmp/q/sphere64_target"
if not os.path.exists(p + ".exr"):
    t0 = time.perf_counter()
    target = data_synth.make_target(
        scene, truth, backend="mitsuba", spp=256, passes=8, noise="shot:1e5", seed=7, progress=False
    )
    data_synth.save_target(target, p)
    print("target", time.perf_counter() - t0, flush=True)
target = data_synth.load_target(p)
rows = np.flatnonzero(np.asarray(target.mask).reshape(-1))
y = np.asarray(target.image).reshape(-1, 3)[rows]
s2 = np.asarray(target.noise_std).reshape(-1, 3)[rows] ** 2
print("pixels", len(rows), flush=True)
for name, m in (("truth", truth), ("fit", fit)):
    t0 = time.perf_counter()
    v, var = bj.transport.walk_direct(scene, m, spp=4096, seed=5, pixels=rows, alpha0=0.999999)
    chi = ((v - y) ** 2 / (s2 + var)).sum(0)
    print(
        name,
        "chi2",
        chi.round(1),
        chi.sum().round(1),
        "n",
        3 * len(rows),
        "var share",
        np.median(var / s2).round(3),
        "ratio",
        (v.sum(0) / y.sum(0)).round(5),
        round(time.perf_counter() - t0),
        flush=True,
    )
    np.savez(f"/tmp/q/walk64_{name}.npz", v=v, var=var)
