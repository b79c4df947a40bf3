"""The walk's cold numba compile (docs/validation.md, "The default tier, cold"): delete the
package's numba cache, then time a first render_direct (python experiments/test_tier/numba_walk_compile.py;
measured 26.0 s with literal connection kinds at f42ec73, 19.9 s with typed scalars)."""
import pathlib
import time

import bssrdf_jax as bj
import data_synth

for index in pathlib.Path(bj.__file__).parent.glob("transport/__pycache__/*.nb[ic]"):
    index.unlink()
scene = data_synth.scenes.cube(size=4)
m = bj.materials.get("skin1")
for eta in (1.0, 1.4):
    t=time.perf_counter()
    bj.transport.render_direct(scene, spp=2, seed=0, progress=False, material=bj.Material(m.sigma_a, m.sigma_s, m.g, eta))
    print(f"render_direct eta {eta}: {time.perf_counter()-t:.1f}s", flush=True)
