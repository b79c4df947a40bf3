"""Times the distance histogram of a 256 px cube at 1,048,576 samples inside bj.prepare (saves its
arguments to /tmp/p/hist_args.npz for the variants): python experiments/histogram/prepare_1m.py"""

import numpy as np, time
import bssrdf_jax as bj, data_synth
import bssrdf_jax.scene._prepare as P

orig = P.radial_histogram


def spy(pixels, samples, power, bins, **kw):
    np.savez("/tmp/p/hist_args.npz", pixels=pixels, samples=samples, power=power, edges=bins.edges)
    t = time.perf_counter()
    r = orig(pixels, samples, power, bins, **kw)
    print("hist", time.perf_counter() - t)
    return r


P.radial_histogram = spy
big = data_synth.scenes.cube(size=256)
t = time.perf_counter()
bj.prepare(big, eta=1.0, n_samples=1048576, progress=False)
print("prepare", time.perf_counter() - t)
