"""Where prepare's time goes, and its histogram against compiled brute force and the former scatter.

    python -m benchmarks.prepare [--size 256] [--samples 65536,1048576] [--quick]

The `bssrdf render` scene (20 mm cube, top light), eta 1.5.  Per sample count: prepare's stage
breakdown (``prepare(timings=)``) in steady state (a second call); for the first sample count also
the first call in the process (compiles included) and a call after a change of camera (new array
shapes).  Then the distance histogram four ways on the same pixels and samples: the octree walk
that prepare uses (histogram and near-field disk count in one walk), the walk as it was at 57c6418
(log + search bins, no leaf fast path, a second pass for the disk count), a compiled brute-force
loop (numba, every pixel-sample pair, the same exact binning: the lower bound of any method that
looks at every pair), and the first implementation (jitted JAX chunks: distances, searchsorted,
segment_sum; only at the smaller sample count, it is slow), with pairs per second and the largest
differences.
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
    def hist(pixels, samples, power, edges2, table, base, shift, steps, out):
        for p in numba.prange(pixels.shape[0]):
            as_float = np.empty(1, np.float64)
            bits_of = as_float.view(np.int64)
            px, py, pz = pixels[p, 0], pixels[p, 1], pixels[p, 2]
            for i in range(samples.shape[0]):
                dx, dy, dz = samples[i, 0] - px, samples[i, 1] - py, samples[i, 2] - pz
                k = _bin(dx * dx + dy * dy + dz * dz, bits_of, as_float, table, base, shift, steps, edges2)
                out[p, k, 0] += power[i, 0]
                out[p, k, 1] += power[i, 1]
                out[p, k, 2] += power[i, 2]

    return hist


def _former_tree_numba():
    """The octree walk as it was at 57c6418 (bins by log + search, every spanning cell of more
    than 16 samples opened), and its second pass counting the samples in the near-field disk."""
    import numba

    from bssrdf_jax.scene._histogram import _box_distances

    @numba.njit(inline="always")
    def log_bin(d2, edges2, log_first, inv_log_ratio, n_bins):
        if d2 < edges2[1]:
            return 0
        b = int((0.5 * np.log(d2) - log_first) * inv_log_ratio) + 1
        b = min(max(b, 1), n_bins - 1)
        while b > 1 and d2 < edges2[b]:
            b -= 1
        while b < n_bins - 1 and d2 >= edges2[b + 1]:
            b += 1
        return b

    @numba.njit(parallel=True)
    def walk(pixels, samples, power, box, cell_power, link, roots, edges2, log_first, inv_log_ratio, out):
        n_bins = edges2.shape[0] - 1
        for p in numba.prange(pixels.shape[0]):
            px, py, pz = pixels[p, 0], pixels[p, 1], pixels[p, 2]
            stack = np.empty(8 * 11 + 64, np.int64)
            top = 0
            for r in range(roots.shape[0]):
                stack[top] = roots[r]
                top += 1
            while top > 0:
                top -= 1
                c = stack[top]
                near2, far2 = _box_distances(pixels, p, box, c)  # the same bounds as then
                b_near = log_bin(near2, edges2, log_first, inv_log_ratio, n_bins)
                b_far = log_bin(far2, edges2, log_first, inv_log_ratio, n_bins)
                if b_near == b_far:
                    for ch in range(3):
                        out[p, b_near, ch] += cell_power[c, ch]
                elif link[c, 3] == 0 or link[c, 1] - link[c, 0] <= 16:
                    for i in range(link[c, 0], link[c, 1]):
                        dx, dy, dz = samples[i, 0] - px, samples[i, 1] - py, samples[i, 2] - pz
                        k = log_bin(dx * dx + dy * dy + dz * dz, edges2, log_first, inv_log_ratio, n_bins)
                        for ch in range(3):
                            out[p, k, ch] += power[i, ch]
                else:
                    for j in range(link[c, 3]):
                        stack[top] = link[c, 2] + j
                        top += 1

    def histogram(pixels, samples, power, bins):
        from bssrdf_jax.scene._histogram import RadialBins, _tree

        out = []
        near = RadialBins(bins.edges[1], 2 * bins.edges[1], 2)
        for weights, b in ((power, bins), (np.ones_like(power), near)):  # the histogram, the disk count
            s, w, cells = _tree(samples, weights)
            h = np.zeros((len(pixels), b.n_bins, 3))
            args = (cells["box"], cells["power"], cells["link"], cells["roots"], b.edges**2)
            log_first = np.log(b.edges[1])
            log_ratio = (np.log(b.edges[-1]) - log_first) / (b.n_bins - 1)
            walk(pixels, s, w, *args, log_first, 1 / log_ratio, h)
            out.append(h)
        return out[0], out[1][:, 0, 0]

    return histogram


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


def case(size, samples, former, first):
    import bssrdf_jax as bj
    from bssrdf_jax.scene._histogram import RadialBins, _lookup_table, radial_histogram

    row = {"size": size, "samples": samples}
    if first:  # the first prepare in this process: compiles (JAX, numba cache loads) included
        timings = {}
        bj.prepare(_scene(size), eta=1.5, n_samples=samples, progress=False, timings=timings)
        row["prepare_first_call_stages_s"] = timings
    timings = {}
    prepared = bj.prepare(_scene(size), eta=1.5, n_samples=samples, progress=False, timings=timings)
    row["prepare_stages_s"] = timings  # steady state: nothing left to compile
    if first:  # a change of camera: new array shapes (nothing in prepare may compile per shape)
        timings = {}
        bj.prepare(_scene(size - 1), eta=1.5, n_samples=samples, progress=False, timings=timings)
        row["prepare_new_camera_stages_s"] = timings
    n = prepared.n_pixels
    pixels = np.asarray(prepared.position, np.float64)[:n]
    positions = np.asarray(prepared.sample_position, np.float64)
    power = np.asarray(prepared.sample_power, np.float64)
    edges = np.asarray(prepared.bin_edges, np.float64)
    bins = RadialBins.from_edges(edges)
    pairs = n * samples
    row.update(pixels=n, pairs=pairs)

    t0 = time.perf_counter()
    tree, disk = radial_histogram(pixels, positions, power, bins, return_disk_count=True)
    row["tree_s"] = time.perf_counter() - t0  # the histogram and the disk count, in one walk

    former_tree = _former_tree_numba()
    former_tree(pixels[:4], positions, power, bins)  # compile
    t0 = time.perf_counter()
    old, old_disk = former_tree(pixels, positions, power, bins)
    row["former_tree_s"] = time.perf_counter() - t0
    row["tree_vs_former_tree_max_abs_diff_over_max"] = float(np.abs(tree - old).max() / np.abs(old).max())
    row["tree_vs_former_tree_disk_count_max_diff"] = float(np.abs(disk - old_disk).max())

    brute = _brute_force_numba()
    edges2 = bins.edges**2
    table, base, shift, steps = _lookup_table(edges2)
    lookup = (np.append(edges2[:-1], np.inf), table, base, shift, steps)
    out = np.zeros_like(tree)
    brute(pixels[:4], positions, power, *lookup, out[:4])  # compile
    out[:] = 0
    t0 = time.perf_counter()
    brute(pixels, positions, power, *lookup, out)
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
    for key in ("tree_s", "former_tree_s", "brute_force_s", "former_jax_s"):
        if key in row:
            row[key[: -len("_s")] + "_pairs_per_s"] = pairs / row[key]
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
    rows = [case(args.size, n, former=(n == counts[0]), first=(i == 0)) for i, n in enumerate(counts)]
    report = {"machine": machine(), "settings": vars(args), "cases": rows}
    print(f"wrote {write_json('prepare_quick.json' if args.quick else 'prepare.json', report)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
