"""Issue 44 item 4: calibration on weakly constrained scenes.  Objects behind eta 1.3-1.5 under a
uniform environment and two-layer spheres whose core is partly hidden (shell 0.5 and 3 mm), each a
per-channel Mitsuba 3 target (128 spp x 8 passes, shot noise 1e5), fitted with fitting.fit from the
brightness guess (layered: the core free, from its sigma_a x 3, sigma_s / 2) with Tables(spp=PATHS).
Prints per case and in all the fraction of 95% intervals (or bounds) holding the truth and the
largest |z| of those reported as intervals (z = 1.96 log(estimate / truth) over the log half-width of
the profile's 95% interval on the truth's side).
python experiments/uniform_sphere/weak_calibration.py SIZE PATHS   (e.g. 24 64)"""

import subprocess
import sys
import time
import warnings

import numpy as np

import bssrdf_jax as bj
import data_synth
import fitting

size, paths = int(sys.argv[1]), int(sys.argv[2])
commit = subprocess.run(
    ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
).stdout.strip()
print(f"commit {commit}, {size} px, Tables(spp={paths})", flush=True)
uniform = [bj.EnvironmentLight(1.0)]


def medium(name, eta):
    m = bj.materials.get(name)
    return bj.Material(m.sigma_a, m.sigma_s, 0.0, eta)


cases = [
    ("marble sphere eta 1.5", data_synth.scenes.relit(data_synth.scenes.sphere(size=size), uniform), medium("marble", 1.5)),
    ("marble sphere eta 1.3", data_synth.scenes.relit(data_synth.scenes.sphere(size=size), uniform), medium("marble", 1.3)),
    ("skin1 sphere eta 1.4", data_synth.scenes.relit(data_synth.scenes.sphere(size=size), uniform), medium("skin1", 1.4)),
    ("skin1 cube eta 1.5", data_synth.scenes.relit(data_synth.scenes.cube(size=size), uniform), medium("skin1", 1.5)),
    ("ketchup cube eta 1.3", data_synth.scenes.relit(data_synth.scenes.cube(size=size), uniform), medium("ketchup", 1.3)),
]  # fmt: skip
for shell in (0.5, 3.0):
    outer, core = medium("skin1", 1.3), medium("marble", 1.3)
    scene = data_synth.scenes.two_layer_sphere(size=size, outer=outer, core=core, thickness_mm=shell)
    cases.append((f"two-layer sphere, {shell} mm skin1 shell over marble, core free", scene, core))
held = total = 0
worst = 0.0
for k, (name, scene, truth) in enumerate(cases):
    layered = isinstance(scene, bj.LayeredScene)
    target = data_synth.make_target(scene, None if layered else truth, backend="mitsuba", spp=128, passes=8,
                                    noise="shot:1e5", seed=11 + k, progress=False)  # fmt: skip
    t0 = time.perf_counter()
    options = dict(tables=fitting.Tables(spp=paths))
    if layered:
        start = bj.Material(np.asarray(truth.sigma_a) * 3, np.asarray(truth.sigma_s) / 2, 0.0, truth.eta)
        options.update(free=("core",), init={"core": start})
    else:
        options.update(model="own-shape", eta=float(np.asarray(truth.eta)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = fitting.fit(target, scene, **options)
    except Exception as error:  # a case that raises counts as a miss, reported
        print(f"{name}: raised {type(error).__name__}: {str(error)[:200]}", flush=True)
        total += 6
        continue
    prefix = "core." if layered else ""
    line = []
    for key in ("sigma_a", "sigma_s"):
        true = np.asarray(getattr(truth, key), np.float64)
        for c, channel in enumerate("RGB"):
            iv = result.intervals[f"{prefix}{key}[{channel}]"]
            ok = iv.contains(float(true[c]))
            held += ok
            total += 1
            z = ""
            if iv.kind == "interval":  # in units of the profile's own 95% half-width on the truth's side
                if true[c] > iv.estimate:
                    zz = -1.96 * np.log(true[c] / iv.estimate) / np.log(iv.high95 / iv.estimate)
                else:
                    zz = 1.96 * np.log(iv.estimate / true[c]) / np.log(iv.estimate / iv.low95)
                worst = max(worst, abs(zz))
                z = f" z {zz:+.1f}"
            line.append(
                f"{key}[{channel}] {iv.estimate / true[c] - 1:+.0%} {iv.kind}{'' if ok else ' MISSES'}{z}"
            )
    print(f"{name}: {time.perf_counter() - t0:.0f} s; " + "; ".join(line), flush=True)
print(f"95% intervals or bounds holding the truth: {held} of {total} ({held / total:.0%}); largest |z| of the "
      f"intervals {worst:.1f}")  # fmt: skip
