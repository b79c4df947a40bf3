"""Where prepare's time goes, and its histogram against compiled brute force and the former scatter.

    python -m benchmarks.prepare [--size 256] [--samples 65536,1048576] [--quick]

The `bssrdf render` scene (20 mm cube, top light), eta 1.5.  Per sample count: prepare's stage
breakdown (``prepare(timings=)``); then the distance histogram three ways on the same pixels and
samples: the octree walk that prepare uses, a compiled brute-force loop (numba, every pixel-sample
pair, the same exact binning: the lower bound of any method that looks at every pair), and the
former implementation (jitted JAX chunks: distances, searchsorted, segment_sum; only at the
smaller sample count, it is slow), with pairs per second and the largest difference.
Writes benchmarks/results/prepare.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks._common import machine, write_json


def _scene(size):
    import bssrdf_jax as bj
    import data_synth

    mesh = data_synth.scenes.mesh("cube")
    return bj.Scene(
        mesh, data_synth.scenes.framing_camera(mesh, size), [bj.DirectionalLight((0, -1, 0), (1, 1, 1))]
    )


def _brute_force_numba():
    import numba

    from bssrdf_jax.scene._histogram import _bin

    @numba.njit(parallel=True, cache=False)
    def hist(pixels, samples, power, edges2, log_first, inv_log_ratio, out):
        n_bins = edges2.shape[0] - 1
        for p in numba.prange(pixels.shape[0]):
            px, py, pz = pixels[p, 0], pixels[p, 1], pixels[p, 2]
            for i in range(samples.shape[0]):
                dx, dy, dz = samples[i, 0] - px, samples[i, 1] - py, samples[i, 2] - pz
                k = _bin(dx * dx + dy * dy + dz * dz, edges2, log_first, inv_log_ratio, n_bins)
                out[p, k, 0] += power[i, 0]
                out[p, k, 1] += power[i, 1]
                out[p, k, 2] += power[i, 2]

    return hist


def _former_jax(pixels, samples, power, edges, chunk=256):
    import jax
    import jax.numpy as jnp

    @jax.jit
    def one(positions, sample_position, sample_power, edges):
        n_bins = edges.shape[0] - 1
        d = jnp.sqrt(jnp.sum((positions[:, None, :] - sample_position[None, :, :]) ** 2, axis=-1))
        b = jnp.clip(jnp.searchsorted(edges, d, side="right") - 1, 0, n_bins - 1)
        c = positions.shape[0]
        seg = (jnp.arange(c)[:, None] * n_bins + b).reshape(-1)
        data = jnp.broadcast_to(sample_power[None], (c,) + sample_power.shape).reshape(-1, 3)
        return jax.ops.segment_sum(data, seg, num_segments=c * n_bins).reshape(c, n_bins, 3)

    f32 = jnp.float32
    s, w, e = jnp.asarray(samples, f32), jnp.asarray(power, f32), jnp.asarray(edges, f32)
    pad = -len(pixels) % chunk
    padded = np.pad(pixels, [(0, pad), (0, 0)])
    out = [
        np.asarray(one(jnp.asarray(padded[lo : lo + chunk], f32), s, w, e))
        for lo in range(0, len(padded), chunk)
    ]
    return np.concatenate(out)[: len(pixels)]


def case(size, samples, former):
    import bssrdf_jax as bj
    from bssrdf_jax.scene._histogram import RadialBins, radial_histogram

    timings = {}
    prepared = bj.prepare(_scene(size), eta=1.5, n_samples=samples, progress=False, timings=timings)
    n = prepared.n_pixels
    pixels = np.asarray(prepared.position, np.float64)[:n]
    positions = np.asarray(prepared.sample_position, np.float64)
    power = np.asarray(prepared.sample_power, np.float64)
    edges = np.asarray(prepared.bin_edges, np.float64)
    bins = RadialBins.from_edges(edges)
    pairs = n * samples
    row = {"size": size, "samples": samples, "pixels": n, "pairs": pairs, "prepare_stages_s": timings}

    t0 = time.perf_counter()
    tree = radial_histogram(pixels, positions, power, bins)
    row["tree_s"] = time.perf_counter() - t0
    brute = _brute_force_numba()
    out = np.zeros_like(tree)
    brute(pixels[:4], positions, power, bins.edges**2, bins.log_first, 1 / bins.log_ratio, out[:4])  # compile
    out[:] = 0
    t0 = time.perf_counter()
    brute(pixels, positions, power, bins.edges**2, bins.log_first, 1 / bins.log_ratio, out)
    row["brute_force_s"] = time.perf_counter() - t0
    row["tree_vs_brute_force_max_abs_diff_over_max"] = float(np.abs(tree - out).max() / np.abs(out).max())
    if former:
        t0 = time.perf_counter()
        old = _former_jax(pixels, positions, power, edges)
        row["former_jax_s"] = time.perf_counter() - t0
        row["former_vs_tree_max_abs_diff_over_max"] = float(np.abs(tree - old).max() / np.abs(old).max())
        row["former_vs_tree_bins_differing_fraction"] = float(
            np.mean(np.abs(tree - old) > 1e-6 * np.abs(old).max())
        )
    for key in ("tree_s", "brute_force_s", "former_jax_s"):
        if key in row:
            row[key.replace("_s", "_pairs_per_s")] = pairs / row[key]
    print(row, flush=True)
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--samples", default="65536,1048576")
    parser.add_argument("--quick", action="store_true", help="128 px, 16,384 and 65,536 samples")
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.samples = 128, "16384,65536"
    counts = [int(x) for x in args.samples.split(",")]
    rows = [case(args.size, n, former=(n == counts[0])) for n in counts]
    report = {"machine": machine(), "settings": vars(args), "cases": rows}
    print(f"wrote {write_json('prepare_quick.json' if args.quick else 'prepare.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
