"""Is a path table's per-pixel variance estimate honest?  16 tables (64 paths, seeds 100-115) of the
24 px uniform-light marble sphere, each evaluated at the truth, against one walk of 16,384 paths:
the mean relative error, the estimated against the across-seed variance, the correlation of the
error with the estimated std, and z = error / sqrt(estimated variance), for each pixel's own
sample variance (variance_window=1) and for the 3 x 3 neighbourhood's (the default).
python experiments/uniform_sphere/variance_correlation.py  (reads /tmp/p/sphere_target, which
make_target_and_fit.py-style code writes: data_synth.save_target(target, "/tmp/p/sphere_target"))."""

import numpy as np

import bssrdf_jax as bj
import data_synth

marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
scene = data_synth.scenes.relit(data_synth.scenes.sphere(size=24), [bj.EnvironmentLight(1.0)])
target = data_synth.load_target("/tmp/p/sphere_target")
rows = np.flatnonzero(np.asarray(target.mask).reshape(-1))
walk, walk_var = bj.transport.walk_direct(scene, truth, spp=16384, seed=5, pixels=rows)
for window in (1, 3):
    values, variances = [], []
    for seed in range(100, 116):
        table = bj.trace_paths(scene, around=truth, spp=64, seed=seed, progress=False, smooth_sigma_t=False,
                               variance_window=window)  # fmt: skip
        position = {p: k for k, p in enumerate(np.asarray(table.pixel_index))}
        index = np.array([position[r] for r in rows])
        values.append(np.asarray(table.render_pixels(truth), np.float64)[index])
        variances.append(np.asarray(table.pixel_variance(truth), np.float64)[index])
    v, p = np.array(values), np.array(variances)  # (seeds, pixels, 3)
    relative = (v / walk - 1).mean(axis=1)  # per seed and channel
    error = v - walk
    z = error / np.sqrt(p + walk_var)
    print(f"window {window}: mean relative error {np.round(relative.mean(0), 5)} +- "
          f"{np.round(relative.std(0, ddof=1) / np.sqrt(len(v)), 5)}")  # fmt: skip
    print(
        "  estimated / across-seed variance (median)",
        np.round(np.median(p.mean(0) / v.var(0, ddof=1), axis=0), 3),
    )
    print(
        "  corr(error, estimated std)",
        [
            round(float(np.corrcoef(error[..., c].ravel(), np.sqrt(p[..., c]).ravel())[0, 1]), 3)
            for c in range(3)
        ],
    )
    print("  z mean", np.round(z.mean(axis=(0, 1)), 3), "mean z^2", np.round((z**2).mean(axis=(0, 1)), 3))
