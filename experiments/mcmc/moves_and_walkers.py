"""emcee's moves and walker count on the demo's posterior (docs/guide.md's MCMC rows).

The demo's target and fit (a 64 px marble cube, shot noise 2e4, 262,144 target samples, the
tabulated model at 65,536 samples), then ``fitting.mcmc`` with emcee's stretch move and with the
differential-evolution mix (the default), at 16 and 32 walkers: the autocorrelation times, the
chain's length (until 50 of them), its time and the 16/84% quantiles of sigma_a; and the cost of
one batch of the log-posterior per walker count.  Run: python experiments/mcmc/moves_and_walkers.py
(about 2 minutes on 2 cores); it prints its results and writes them to moves_and_walkers.json.
"""

import json
import subprocess
import time
import warnings
from pathlib import Path

import emcee
import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

truth = bj.materials.get("marble")
scene = data_synth.scenes.cube(size=64)
target = data_synth.make_target(scene, truth, noise="shot:2e4", seed=7, n_samples=262144, progress=False)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    result = fitting.fit(target, scene, model="tabulated", render=fitting.Render(n_samples=65536))
posterior = fitting.log_posterior(result)
rows = {"batch_ms": {}, "chains": []}
for n in (16, 32):
    x = result.params + 1e-3 * np.random.default_rng(0).standard_normal((n, len(result.params)))
    posterior(x)
    t0 = time.perf_counter()
    for _ in range(50):
        posterior(x)
    rows["batch_ms"][n] = (time.perf_counter() - t0) / 50 * 1e3
for name, moves in (("stretch", emcee.moves.StretchMove()), ("de_snooker (default)", None)):
    for walkers in (16, 32):
        t0 = time.perf_counter()
        chain = fitting.mcmc(result, n_walkers=walkers, n_steps=500, seed=1, progress=False, moves=moves)
        rows["chains"].append(
            {
                "moves": name,
                "walkers": walkers,
                "steps": int(chain.chain.shape[0]),
                "autocorr_time": np.round(chain.autocorr_time, 1).tolist(),
                "seconds": time.perf_counter() - t0,
                "acceptance": chain.acceptance_fraction,
                "sigma_a_q16": chain.summary["sigma_a"]["q16"],
                "sigma_a_q84": chain.summary["sigma_a"]["q84"],
            }
        )
        print(rows["chains"][-1], flush=True)
rows["commit"] = subprocess.run(
    ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
).stdout.strip()
print(rows["batch_ms"])
Path(__file__).with_suffix(".json").write_text(json.dumps(rows, indent=1))
