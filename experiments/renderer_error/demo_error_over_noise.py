"""The demo's renderer error against its noise (docs/validation.md, "The verdict, the chain and the
default tier"): the 64 px marble cube rendered by 3 preparations of N samples each against one of
4,194,304 samples, as (error / shot-noise std at 2e4 photons)^2 per fitted value.
Run: python experiments/renderer_error/demo_error_over_noise.py (about a minute); prints, and
writes demo_error_over_noise.json."""

import json
import subprocess
from pathlib import Path

import numpy as np

import bssrdf_jax as bj
import data_synth

truth = bj.materials.get("marble")
scene = data_synth.scenes.cube(size=64)


def render(n, seed):
    prepared = bj.prepare(scene, eta=float(truth.eta), n_samples=n, seed=seed, progress=False)
    return np.asarray(bj.render(prepared, truth, model="tabulated"), np.float64), prepared.mask


reference, mask = render(4194304, 99)
std = np.sqrt(np.maximum(reference, 0) / 2e4)[mask]
rows = []
for n in (65536, 262144, 1048576):
    per_seed = [float(np.mean(((render(n, 1000 + s)[0][mask] - reference[mask]) / std) ** 2)) for s in (1, 2, 3)]
    rows.append({"n_samples": n, "mean_squared_error_over_noise": float(np.mean(per_seed)), "per_seed": per_seed})
    print(rows[-1], flush=True)
commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
Path(__file__).with_suffix(".json").write_text(json.dumps({"commit": commit, "rows": rows}, indent=1))
