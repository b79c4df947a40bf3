"""64-spp tables traced around the old fit over 0.02-17.5 mm^-1 (two seeds), chi^2 against the 24 px
target at the fit and at the truth (screened as the fit screens). Reads /tmp/p/sphere_target, which
make_target_and_fit.py-style code writes: data_synth.save_target(target, "/tmp/p/sphere_target")."""

import numpy as np
import bssrdf_jax as bj, data_synth

marble = bj.materials.get("marble")
truth = bj.Material(marble.sigma_a, marble.sigma_s, 0.0, 1.5)
fitted = bj.Material([0.00199, 0.00366, 0.00585], [0.325, 0.82, 1.09], 0.0, 1.5)
scene = data_synth.scenes.relit(data_synth.scenes.sphere(size=24), [bj.EnvironmentLight(1.0)])
target = data_synth.load_target("/tmp/p/sphere_target")
img = np.asarray(target.image).reshape(-1, 3)
std = np.asarray(target.noise_std).reshape(-1, 3)
for seed in (3, 17):
    table = bj.trace_paths(
        scene, around=fitted, sigma_t_range=(0.0204, 17.5), spp=64, seed=seed, progress=False
    )
    pi = np.asarray(table.pixel_index)[: table.n_pixels]
    for name, m in (("fit", fitted), ("truth", truth)):
        v = np.asarray(table.render_pixels(m), np.float64)[: len(pi)]
        pv = np.asarray(table.pixel_variance(m), np.float64)[: len(pi)]
        y, s2 = img[pi], std[pi] ** 2
        rel = np.sqrt(pv) / np.abs(v)
        ok = np.all(rel <= 0.05, axis=1) & np.asarray(target.mask).reshape(-1)[pi]
        chi = ((v - y) ** 2 / (s2 + pv))[ok]
        print(
            seed,
            name,
            "pixels",
            ok.sum(),
            "chi2",
            chi.sum().round(1),
            "per ch",
            chi.sum(0).round(1),
            "var share",
            np.median(pv[ok] / s2[ok]).round(2),
            "ratio",
            (v[ok].sum(0) / y[ok].sum(0)).round(4),
        )
