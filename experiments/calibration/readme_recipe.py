"""Issue 58 item 3: are the README's bands calibrated, run as written?

Eight own-model targets of a 40 px cube (marble x exp(N(0, 0.2^2)) per coefficient, eta 1.5,
shot noise 2e4), made and fitted as the README shows (``data_synth.make_target(scene, truth,
noise=..., seed=...)``, ``fitting.fit(target, scene, eta=1.5, model="tabulated")``,
``fitting.mcmc(result)``), with the target at ``make_target``'s default samples and at a given
count: the fraction of the 48 coefficients whose chain's 68% (16-84%) and 95% bands, and whose
profile intervals (68%, 95%), hold the truth.

Run: python experiments/calibration/readme_recipe.py [TARGET_SAMPLES ...] (default: make_target's
default, then 1048576); about 20 s per target; writes readme_recipe.json.
"""

import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

counts = [int(a) for a in sys.argv[1:]] or [None, 1048576]
marble = bj.materials.get("marble")
scene = data_synth.scenes.cube(size=40)
out = {"rows": []}
for count in counts:
    held = {"chain68": 0, "chain95": 0, "interval68": 0, "interval95": 0}
    total, t0 = 0, time.perf_counter()
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        truth = bj.Material(
            np.asarray(marble.sigma_a) * np.exp(0.2 * rng.standard_normal(3)),
            np.asarray(marble.sigma_s) * np.exp(0.2 * rng.standard_normal(3)),
            0.0,
            1.5,
        )
        kwargs = {} if count is None else {"n_samples": count}
        target = data_synth.make_target(scene, truth, noise="shot:2e4", seed=seed, progress=False, **kwargs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fitting.fit(target, scene, eta=1.5, model="tabulated")
            chain = fitting.mcmc(result, seed=seed, progress=False)
        for key in ("sigma_a", "sigma_s"):
            values = np.asarray(chain.samples[key])
            for c, channel in enumerate("RGB"):
                true = float(np.asarray(getattr(truth, key))[c])
                q = np.quantile(values[:, c], [0.025, 0.16, 0.84, 0.975])
                interval = result.intervals[f"{key}[{channel}]"]
                held["chain68"] += bool(q[1] <= true <= q[2])
                held["chain95"] += bool(q[0] <= true <= q[3])
                held["interval68"] += interval.contains(true, 68)
                held["interval95"] += interval.contains(true, 95)
                total += 1
        print(count, seed, dict(held), flush=True)
    row = {"target_samples": count or "default", "coefficients": total, "seconds": time.perf_counter() - t0}
    row.update({k: v / total for k, v in held.items()})
    out["rows"].append(row)
    print(row, flush=True)
out["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
Path(__file__).with_suffix(".json").write_text(json.dumps(out, indent=1))
