"""The per-pixel radial histogram of sample power, exactly, with far-field aggregation.

    H[p, b] = sum of E_i dA_i over the samples i whose distance |x_p - x_i| falls in radial bin b

over log-spaced bins (bin 0: below the first edge r_0, then [r_0 q^(k-1), r_0 q^k), the last one
open).  The samples are sorted along a Morton (Z-order) curve, so that every octree cell is a
contiguous run of samples with its total power and tight bounding box.  For each pixel the cells
are visited from the top: a cell whose nearest and farthest points fall in one bin adds its total
power to that bin (exact: every sample inside is in that bin); a cell that spans a bin edge opens
into its children, and a small cell that does is summed sample by sample (Jensen & Buhler 2002's
hierarchy, applied to the histogram).  Far cells fall in wide bins, so the work per pixel grows
like log(samples) where samples are dense, and like samples (a brute-force sum) where the bins are
finer than the sample spacing.  A compiled loop (numba: XLA has no fast scatter or tree walk on
a CPU), parallel over pixels, float64 sums, memory O(samples + pixels x bins).

What makes it fast (docs/validation.md: timed against the plain walk): bins found without a logarithm or a
search (``_bin``), and a cell of up to ``_LEAF_TWO_BINS`` samples that spans only one edge is
summed by a branch-free loop that the compiler vectorises (``_beyond``: the power beyond the
edge; the rest is the cell's total), instead of being opened; those loops are bound by memory
traffic, so samples are read as float32 and pixels are walked in Z order (neighbouring pixels
open the same leaves, which stay in cache).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["RadialBins", "radial_histogram"]

_MORTON_BITS = 10  # per axis: cells down to 1/1024 of the bounding box
_LEAF_TWO_BINS = 128  # a cell spanning one edge is summed sample by sample up to this size
_LEAF = 16  # ... and one spanning several edges up to this size (measured: 64-512 and 8-32 alike)
_TOP_LEVEL = 2
_STACK = 8 * (_MORTON_BITS + 1) + 8**_TOP_LEVEL


class RadialBins:
    """Log-spaced radial bins: edges (B + 1,) = [0, r_0, r_0 q, ..., r_0 q^(B-1)] (mm)."""

    def __init__(self, first: float, last: float, n_bins: int):
        if not (0 < first < last) or n_bins < 2:
            raise ValueError(
                f"radial bins need 0 < first < last and n_bins >= 2, got {first}, {last}, {n_bins}"
            )
        self.first, self.last, self.n_bins = float(first), float(last), int(n_bins)
        self.edges = np.concatenate([[0.0], np.geomspace(self.first, self.last, self.n_bins)])

    @classmethod
    def from_edges(cls, edges) -> RadialBins:
        """Bins of given edges [0, r_0, r_1, ...] (mm), any increasing layout (bins are looked up
        against the edges themselves)."""
        edges = np.asarray(edges, np.float64)
        if edges.ndim != 1 or len(edges) < 3 or edges[0] != 0 or np.any(np.diff(edges) <= 0):
            raise ValueError("radial bin edges must be [0, r_0, r_1, ...], increasing, at least 3")
        bins = cls(float(edges[1]), float(edges[-1]), len(edges) - 1)
        bins.edges = edges
        return bins

    @classmethod
    def anchored(cls, near_radius: float, last: float, reference_first: float, n_bins: int) -> RadialBins:
        """Bin 0 = [0, near_radius], then a log grid fixed by the geometry alone: ratio
        q = (last / reference_first)^(1 / (n_bins - 1)), anchored at ``last`` and continued
        down to ``near_radius`` (a smaller near radius adds bins, a larger one merges them into
        the near field).  So the binning approximation does not change with the sample count."""
        if not (0 < near_radius < last and 0 < reference_first < last) or n_bins < 2:
            raise ValueError(
                "anchored radial bins need 0 < near_radius, reference_first < last and n_bins >= 2, "
                f"got {near_radius}, {reference_first}, {last}, {n_bins}"
            )
        log_ratio = np.log(last / reference_first) / (n_bins - 1)
        count = int(np.floor(np.log(last / near_radius) / log_ratio - 0.5))  # nodes above the near radius
        grid = last * np.exp(-log_ratio * np.arange(max(count, 0) + 1))[::-1]
        # a sliver between the near radius and the first node (< half a step) joins the next bin
        return cls.from_edges(np.concatenate([[0.0, near_radius], grid]))


# Bin lookup without a logarithm: the top bits of a squared distance's float64 pattern (exponent
# and enough mantissa bits that a slot is narrower than half the narrowest bin) index a table of
# the bin of each slot's low end, so one comparison against the squared edges makes it exact
# (more only for bins narrower than 2^-_LUT_BITS_MAX in squared radius).
_LUT_BITS_MAX = 16


def _lookup_table(edges2: np.ndarray):
    """(table (T,) int64, base, shift, steps): the bin of the low end of each float64 bit-pattern
    slot, and how many edges at most one slot holds (so how many comparisons make a bin exact)."""
    ratio2 = float(np.min(edges2[2:] / edges2[1:-1]))  # narrowest bin, as a ratio of squared edges
    bits = int(np.clip(np.ceil(-np.log2(ratio2 - 1.0)) + 1, 1, _LUT_BITS_MAX))
    shift = 52 - bits
    base = int(np.array([edges2[1]]).view(np.int64)[0] >> shift)
    top = int(np.array([edges2[-1]]).view(np.int64)[0] >> shift)
    keys = ((np.arange(top - base + 2, dtype=np.int64) + base) << shift).view(np.float64)
    table = np.clip(np.searchsorted(edges2, keys, side="right") - 1, 0, len(edges2) - 2)
    steps = max(int(np.max(np.diff(table), initial=0)), 1)
    return table.astype(np.int64), base, shift, steps


@numba.njit(cache=True, inline="always")
def _bin(d2, bits_of, as_float, table, base, shift, steps, edges2):
    """Bin of a squared distance (module docstring), branch-free: the slot's bin, then ``steps``
    comparisons (one, unless bins are narrower than 2^-_LUT_BITS_MAX).  ``as_float``/``bits_of``:
    a one-element float64 buffer and its int64 view (numba has no scalar bit cast); ``edges2``
    ends with +inf so the open last bin never steps."""
    as_float[0] = d2
    j = min(max((bits_of[0] >> shift) - base, 0), table.shape[0] - 1)
    k = table[j]
    for _ in range(steps):
        k += d2 >= edges2[k + 1]
    return k


@numba.njit(cache=True, inline="always")
def _box_distances(pixels, p, box, c):
    """Squared distances from pixel ``p`` to the nearest and farthest points of cell ``c``'s
    box (lo xyz, hi xyz)."""
    near2 = 0.0
    far2 = 0.0
    for axis in range(3):
        q = pixels[p, axis]
        a, b = box[c, axis], box[c, axis + 3]
        gap = max(a - q, q - b, 0.0)
        near2 += gap * gap
        reach = max(q - a, b - q)
        far2 += reach * reach
    return near2, far2


@numba.njit(cache=True, fastmath={"reassoc"})
def _beyond(soa, first, last, px, py, pz, edge2):
    """Power (3) and count of the samples first..last - 1 of ``soa`` (6, N) at squared distance
    >= ``edge2`` from (px, py, pz); reassociation lets the sums vectorise (only the order of
    additions, and so float64 rounding, changes)."""
    beyond0 = beyond1 = beyond2 = n_beyond = 0.0
    for i in range(first, last):
        dx, dy, dz = soa[0, i] - px, soa[1, i] - py, soa[2, i] - pz
        w = 1.0 if dx * dx + dy * dy + dz * dz >= edge2 else 0.0
        beyond0 += w * soa[3, i]
        beyond1 += w * soa[4, i]
        beyond2 += w * soa[5, i]
        n_beyond += w
    return beyond0, beyond1, beyond2, int(n_beyond)


@numba.njit(parallel=True, cache=True)
def _walk(pixels, soa, box, cell_power, link, roots, edges2, table, base, shift, steps, out, disk_count):
    """Per pixel, the tree walk of the module docstring.  ``soa`` (6, N): sample x, y, z, power;
    per cell: ``box`` (C, 6) lo xyz, hi xyz, ``cell_power`` (C, 3), ``link`` (C, 4) start, end,
    first child, child count; ``edges2`` (B + 1,) squared edges, the last (the open bin's nominal
    end) replaced by +inf; ``out`` (P, B, 3) and ``disk_count`` (P,) accumulate."""
    for p in numba.prange(pixels.shape[0]):
        as_float = np.empty(1, np.float64)
        bits_of = as_float.view(np.int64)
        px, py, pz = pixels[p, 0], pixels[p, 1], pixels[p, 2]
        stack = np.empty(_STACK, np.int64)
        top = 0
        for r in range(roots.shape[0]):
            stack[top] = roots[r]
            top += 1
        while top > 0:
            top -= 1
            c = stack[top]
            near2, far2 = _box_distances(pixels, p, box, c)
            b_near = _bin(near2, bits_of, as_float, table, base, shift, steps, edges2)
            b_far = _bin(far2, bits_of, as_float, table, base, shift, steps, edges2)
            first, last = link[c, 0], link[c, 1]
            if b_near == b_far:
                out[p, b_near, 0] += cell_power[c, 0]
                out[p, b_near, 1] += cell_power[c, 1]
                out[p, b_near, 2] += cell_power[c, 2]
                disk_count[p] += (last - first) * (b_near == 0)
            elif link[c, 3] == 0 or last - first <= (_LEAF_TWO_BINS if b_far == b_near + 1 else _LEAF):
                if b_far == b_near + 1:
                    # the common case: one edge between two bins; sums in registers, no branches
                    beyond0, beyond1, beyond2, n_beyond = _beyond(soa, first, last, px, py, pz, edges2[b_far])
                    out[p, b_far, 0] += beyond0
                    out[p, b_far, 1] += beyond1
                    out[p, b_far, 2] += beyond2
                    out[p, b_near, 0] += cell_power[c, 0] - beyond0
                    out[p, b_near, 1] += cell_power[c, 1] - beyond1
                    out[p, b_near, 2] += cell_power[c, 2] - beyond2
                    disk_count[p] += (last - first - n_beyond) * (b_near == 0)
                else:
                    # every sample lies in [b_near, b_far]: count the edges it passes
                    for i in range(first, last):
                        dx, dy, dz = soa[0, i] - px, soa[1, i] - py, soa[2, i] - pz
                        d2 = dx * dx + dy * dy + dz * dz
                        k = b_near
                        for _ in range(b_far - b_near):
                            k += d2 >= edges2[k + 1]
                        out[p, k, 0] += soa[3, i]
                        out[p, k, 1] += soa[4, i]
                        out[p, k, 2] += soa[5, i]
                        disk_count[p] += k == 0
            else:
                for j in range(link[c, 3]):
                    stack[top] = link[c, 2] + j
                    top += 1


def _morton(points, lo, hi):
    """30-bit Z-order codes of points in the box [lo, hi]."""
    scale = (2**_MORTON_BITS - 1) / np.maximum(hi - lo, 1e-300)
    cells = np.clip(((points - lo) * scale).astype(np.int64), 0, 2**_MORTON_BITS - 1)
    code = np.zeros(len(points), np.int64)
    for bit in range(_MORTON_BITS):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def _tree(positions, power):
    """Octree cells of the Morton-sorted samples, all levels in one table (ids are global)."""
    lo, hi = positions.min(0), positions.max(0)
    code = _morton(positions, lo, hi)
    order = np.argsort(code, kind="stable")
    positions, power, code = positions[order], power[order], code[order]
    levels = []
    for level in range(_MORTON_BITS + 1):
        prefix = code >> (3 * (_MORTON_BITS - level))
        starts = np.flatnonzero(np.r_[True, prefix[1:] != prefix[:-1]])
        levels.append((prefix[starts], starts, np.r_[starts[1:], len(prefix)]))
    offsets = np.cumsum([0] + [len(p) for p, _, _ in levels])
    child_first, child_count = [], []
    for level, (prefix, _, _) in enumerate(levels):
        if level == _MORTON_BITS:
            child_first.append(np.zeros(len(prefix), np.int64))
            child_count.append(np.zeros(len(prefix), np.int64))
            continue
        parent = levels[level + 1][0] >> 3
        first = np.searchsorted(parent, prefix, side="left")
        child_first.append(first + offsets[level + 1])
        child_count.append(np.searchsorted(parent, prefix, side="right") - first)
    cells = {
        "box": np.concatenate(
            [
                np.hstack([np.minimum.reduceat(positions, s, 0), np.maximum.reduceat(positions, s, 0)])
                for _, s, _ in levels
            ]
        ),
        "power": np.concatenate([np.add.reduceat(power, s, axis=0) for _, s, _ in levels]),
        "link": np.stack(
            [
                np.concatenate([s for _, s, _ in levels]),
                np.concatenate([e for _, _, e in levels]),
                np.concatenate(child_first),
                np.concatenate(child_count),
            ],
            1,
        ),
        "roots": np.arange(offsets[_TOP_LEVEL], offsets[_TOP_LEVEL + 1]),
    }
    return positions, power, cells


def radial_histogram(
    pixels, samples, power, bins: RadialBins, chunk: int = 4096, progress=None, return_disk_count=False
):
    """(P, B, 3) histogram of sample ``power`` (N, 3) by distance from each of ``pixels`` (P, 3)
    (mm) over ``bins``, exact (module docstring) for the samples and powers rounded to float32.
    ``progress``: a callable taking the number of pixels done after each chunk of ``chunk``
    pixels, or None.  With ``return_disk_count``,
    also (P,) the number of samples in bin 0 (for the near-field control variate)."""
    pixels = np.ascontiguousarray(pixels, np.float64)
    # samples stored in float32 (as Prepared keeps them; 1e-6 mm against a spacing of ~0.05 mm):
    # the leaves' loops are bound by memory traffic, which this halves; the cells are built from
    # the same rounded values, so the histogram stays exact for the samples it was given
    as32 = lambda a: np.asarray(a, np.float32).astype(np.float64)  # noqa: E731
    samples, power, cells = _tree(as32(samples), as32(power))
    edges2 = bins.edges**2
    table, base, shift, steps = _lookup_table(edges2)
    edges2 = np.append(edges2[:-1], np.inf)  # the last bin is open
    soa = np.ascontiguousarray(np.concatenate([samples, power], 1).T.astype(np.float32))
    # pixels walked in Z order: neighbours touch the same leaves, which then stay in cache
    order = (
        np.argsort(_morton(pixels, pixels.min(0), pixels.max(0)), kind="stable")
        if len(pixels)
        else np.arange(0)
    )
    pixels = pixels[order]
    out = np.zeros((len(pixels), bins.n_bins, 3))
    disk_count = np.zeros(len(pixels), np.int64)
    for lo in range(0, len(pixels), chunk):
        _walk(
            pixels[lo : lo + chunk],
            soa,
            cells["box"],
            cells["power"],
            cells["link"],
            cells["roots"],
            edges2,
            table,
            base,
            shift,
            steps,
            out[lo : lo + chunk],
            disk_count[lo : lo + chunk],
        )
        if progress is not None:
            progress(min(chunk, len(pixels) - lo))
    unsorted = np.empty_like(out), np.empty_like(disk_count)
    unsorted[0][order], unsorted[1][order] = out, disk_count
    out, disk_count = unsorted
    return (out, disk_count) if return_disk_count else out
