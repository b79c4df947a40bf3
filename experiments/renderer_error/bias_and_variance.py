"""The binned renderer's error over its surface samples: variance (what re-preparations measure)
against bias (what they cannot), docs/validation.md.

A 20 mm cube at 20 px (eta 1.3, the tabulated model), rendered by 8 preparations of N samples
(seeds 10..17) against the mean of 4 preparations of 262,144 (seeds 500..503), in units of shot
noise at 1e5 photons per unit radiance: the mean of |error|^2 over the 8, the variance part (the
spread about their mean) and |their mean error|^2 (the bias^2 plus the variance / 8 plus the
reference's own).  Run: python experiments/renderer_error/bias_and_variance.py (about a minute).
"""

import json
import subprocess
from pathlib import Path

import numpy as np

import bssrdf_jax as bj
import data_synth

TRUTH = bj.Material(sigma_a=(0.02, 0.08, 0.3), sigma_s=(1.2, 1.5, 2.0), g=0.0, eta=1.3)
scene = data_synth.scenes.cube(size=20)


def render(n, seed):
    prepared = bj.prepare(scene, eta=1.3, n_samples=n, seed=seed, progress=False)
    return np.asarray(bj.render_pixels(prepared, TRUTH, model="tabulated"), np.float64)[: prepared.n_pixels]


reference = np.mean([render(262144, 500 + k) for k in range(4)], axis=0)
std = np.sqrt(np.maximum(reference, 1e-5) / 1e5)
rows = []
for n in (1024, 8192, 65536):
    draws = np.array([render(n, 10 + k) for k in range(8)])
    error = (draws - reference) / std
    variance = float(np.sum((error - error.mean(0)) ** 2) / (len(draws) - 1))
    rows.append(
        {
            "n_samples": n,
            "mean_squared_error": float(np.mean(np.sum(error**2, axis=(1, 2)))),
            "variance": variance,
            "squared_mean_error": float(np.sum(error.mean(0) ** 2)),
            "variance_over_8": variance / 8,
        }
    )
    print(rows[-1], flush=True)
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
Path(__file__).with_suffix(".json").write_text(json.dumps({"commit": commit, "rows": rows}, indent=1))
