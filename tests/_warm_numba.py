"""Compile the package's numba kernels into their on-disk cache (``__pycache__``), the groups named
on the command line: ``python tests/_warm_numba.py GROUP...`` (walk, layered, prepare).

The test session's controller runs them in two processes side by side before the workers start, so that a
cold run compiles each kernel once (about 20 s for the walk, 10 s for the layered walk) instead
of once in every worker that walks, both at once on the same cores.  Each group renders a tiny
scene; nothing is checked here."""

import sys


def _walk():
    import bssrdf_jax as bj
    import data_synth

    material = bj.Material(0.03, 0.8, 0.0, 1.4)
    scene = data_synth.scenes.cube(size=3)
    bj.transport.render_direct(scene, spp=2, progress=False, material=material)
    bj.trace_paths(scene, material, spp=2, progress=False)


def _layered():
    import bssrdf_jax as bj
    import data_synth

    scene = data_synth.scenes.two_layer_sphere(size=3)
    bj.transport.render_direct(scene, spp=2, progress=False)
    bj.trace_joint_paths(scene, ["outer", "core"], spp=2, progress=False)


def _prepare():
    import bssrdf_jax as bj
    import data_synth

    bj.prepare(data_synth.scenes.cube(size=3), eta=1.3, n_samples=64, progress=False)


GROUPS = {"walk": _walk, "layered": _layered, "prepare": _prepare}

if __name__ == "__main__":
    for group in sys.argv[1:]:
        GROUPS[group]()
