"""Issue 45's forward cases at more paths than the quick tier: the exact walk against per-channel
Mitsuba 3.  python experiments/area_light/forward.py SIZE WALK_SPP MITSUBA_SPP PASSES [OBJECT LIGHT]
(e.g. 32 32768 1024 32 cube softbox); OBJECT: cube (skin1, 20 mm, eta 1.4) or sphere (marble,
radius 10 mm, eta 1.5); LIGHT: softbox or window (data_synth.scenes.window_environment)."""

import sys
import time

import numpy as np

import bssrdf_jax as bj
import data_synth

size, spp, mitsuba_spp, passes = (int(a) for a in sys.argv[1:5])
which, light = (sys.argv[5:7] + ["cube", "softbox"][len(sys.argv[5:7]) :])[:2]
name, eta = ("skin1", 1.4) if which == "cube" else ("marble", 1.5)
m = bj.materials.get(name)
material = bj.Material(m.sigma_a, m.sigma_s, 0.0, eta)
base = data_synth.scenes.cube(size=size) if which == "cube" else data_synth.scenes.sphere(size=size)
lamp = data_synth.scenes.softbox(base.mesh) if light == "softbox" else data_synth.scenes.window_environment()
scene = data_synth.scenes.relit(base, [lamp])
print(which, name, "eta", eta, light)
origins, directions = scene.camera.rays()
rows = np.flatnonzero(scene.mesh.ray.intersects_any(origins, directions))
t0 = time.perf_counter()
reference, stderr = data_synth.render_mitsuba(scene, material, spp=mitsuba_spp, passes=passes, seed=3)
print("mitsuba", round(time.perf_counter() - t0, 1), "s", flush=True)
t0 = time.perf_counter()
values, variance = bj.transport.walk_direct(scene, material, spp=spp, seed=5, pixels=rows)
print("walk", round(time.perf_counter() - t0, 1), "s", flush=True)
ref = reference.reshape(-1, 3)[rows].astype(np.float64)
ref_var = stderr.reshape(-1, 3)[rows].astype(np.float64) ** 2
combined = np.sqrt(variance + ref_var)
noisy = np.all(combined > 0, axis=1)
z = (values - ref)[noisy] / combined[noisy]
ratio = values.sum(0) / ref.sum(0)
ratio_std = ratio * np.sqrt(variance.sum(0) / values.sum(0) ** 2 + ref_var.sum(0) / ref.sum(0) ** 2)
print("mean ratio", np.round(ratio, 4), "+-", np.round(ratio_std, 4))
print("z mean", np.round(z.mean(0), 3), "z std", np.round(z.std(0), 3), "pixels", int(noisy.sum()))
# the heavy tail: the share of each render's sum in its 1% brightest pixels
for name, img in (("walk", values), ("mitsuba", ref)):
    top = np.sort(img, axis=0)[-max(1, len(img) // 100) :]
    print(name, "share of the 1% brightest pixels", np.round(top.sum(0) / img.sum(0), 3))
