"""Three 64-path tables of the 24 px uniform-light sphere over the wide ladder 0.0204-17.5 mm^-1 (seeds 3,
17, 29), each with variance_window 1 and 3: chi^2 against the target at the old fit and at the truth
(each table's variance in the denominator), and z against a 16,384-path walk at the truth (which
variance_correlation.py-style code saves to /tmp/q/walk_truth.npz).
python experiments/uniform_sphere/wide_tables_variance.py"""

import numpy as np
import bssrdf_jax as bj, data_synth

marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
fitted = bj.Material([0.00199, 0.00366, 0.00585], [0.325, 0.82, 1.09], 0.0, 1.5)
scene = data_synth.scenes.relit(data_synth.scenes.sphere(size=24), [bj.EnvironmentLight(1.0)])
target = data_synth.load_target("/tmp/p/sphere_target")
rows = np.flatnonzero(np.asarray(target.mask).reshape(-1))
d = np.load("/tmp/q/walk_truth.npz")
w, wv = d["v"], d["var"]
img = np.asarray(target.image).reshape(-1, 3)[rows]
s2 = np.asarray(target.noise_std).reshape(-1, 3)[rows] ** 2
for seed in (3, 17, 29):
    for win in (1, 3):
        table = bj.trace_paths(
            scene,
            around=fitted,
            sigma_t_range=(0.0204, 17.5),
            spp=64,
            seed=seed,
            progress=False,
            variance_window=win,
        )
        pi = np.asarray(table.pixel_index)
        pos = {p: k for k, p in enumerate(pi)}
        idx = np.array([pos[r] for r in rows])
        out = []
        for m in (fitted, truth):
            v = np.asarray(table.render_pixels(m), np.float64)[idx]
            pv = np.asarray(table.pixel_variance(m), np.float64)[idx]
            out.append(((v - img) ** 2 / (s2 + pv)).sum().round(1))
        z = (np.asarray(table.render_pixels(truth), np.float64)[idx] - w) / np.sqrt(
            np.asarray(table.pixel_variance(truth), np.float64)[idx] + wv
        )
        print(
            seed,
            win,
            "chi2 vs target fit/truth",
            out,
            "z vs walk at truth mean",
            z.mean(0).round(3),
            "z2",
            (z**2).mean().round(3),
            flush=True,
        )
