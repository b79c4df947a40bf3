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
a CPU), parallel over pixels, float64, memory O(samples + pixels x bins).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["RadialBins", "radial_histogram"]

_MORTON_BITS = 10  # per axis: cells down to 1/1024 of the bounding box
_LEAF = 16  # a spanning cell with at most this many samples is summed sample by sample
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
        self.log_first = float(np.log(self.first))
        self.log_ratio = float((np.log(self.last) - self.log_first) / (self.n_bins - 1))
        self.edges = np.concatenate([[0.0], np.exp(self.log_first + self.log_ratio * np.arange(self.n_bins))])

    @classmethod
    def from_edges(cls, edges) -> RadialBins:
        """Bins of given edges [0, r_0, r_1, ...] (mm), nearly log-spaced from r_0 (the bin search
        starts from the mean log ratio and corrects against the edges themselves)."""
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


@numba.njit(cache=True, fastmath=False, inline="always")
def _bin(d2, edges2, log_first, inv_log_ratio, n_bins):
    """Bin of a squared distance: log estimate, then corrected against the squared edges."""
    if d2 < edges2[1]:
        return 0
    b = int((0.5 * np.log(d2) - log_first) * inv_log_ratio) + 1
    b = min(max(b, 1), n_bins - 1)
    while b > 1 and d2 < edges2[b]:
        b -= 1
    while b < n_bins - 1 and d2 >= edges2[b + 1]:
        b += 1
    return b


@numba.njit(parallel=True, cache=True)
def _walk(
    pixels,
    samples,
    power,
    lo,
    hi,
    cell_power,
    start,
    end,
    child_first,
    child_count,
    roots,
    edges2,
    log_first,
    inv_log_ratio,
    out,
):
    n_bins = edges2.shape[0] - 1
    for p in numba.prange(pixels.shape[0]):
        px, py, pz = pixels[p, 0], pixels[p, 1], pixels[p, 2]
        stack = np.empty(_STACK, np.int64)
        top = 0
        for r in range(roots.shape[0]):
            stack[top] = roots[r]
            top += 1
        while top > 0:
            top -= 1
            c = stack[top]
            # nearest and farthest points of the cell's box
            near2 = 0.0
            far2 = 0.0
            for axis in range(3):
                q = px if axis == 0 else (py if axis == 1 else pz)
                a, b = lo[c, axis], hi[c, axis]
                gap = a - q if q < a else (q - b if q > b else 0.0)
                near2 += gap * gap
                reach = max(abs(q - a), abs(q - b))
                far2 += reach * reach
            b_near = _bin(near2, edges2, log_first, inv_log_ratio, n_bins)
            b_far = _bin(far2, edges2, log_first, inv_log_ratio, n_bins)
            if b_near == b_far:
                out[p, b_near, 0] += cell_power[c, 0]
                out[p, b_near, 1] += cell_power[c, 1]
                out[p, b_near, 2] += cell_power[c, 2]
            elif child_count[c] == 0 or end[c] - start[c] <= _LEAF:
                for i in range(start[c], end[c]):
                    dx, dy, dz = samples[i, 0] - px, samples[i, 1] - py, samples[i, 2] - pz
                    k = _bin(dx * dx + dy * dy + dz * dz, edges2, log_first, inv_log_ratio, n_bins)
                    out[p, k, 0] += power[i, 0]
                    out[p, k, 1] += power[i, 1]
                    out[p, k, 2] += power[i, 2]
            else:
                for j in range(child_count[c]):
                    stack[top] = child_first[c] + j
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
    starts = np.concatenate([s for _, s, _ in levels])
    ends = np.concatenate([e for _, _, e in levels])
    cells = {
        "lo": np.concatenate([np.minimum.reduceat(positions, s, axis=0) for _, s, _ in levels]),
        "hi": np.concatenate([np.maximum.reduceat(positions, s, axis=0) for _, s, _ in levels]),
        "power": np.concatenate([np.add.reduceat(power, s, axis=0) for _, s, _ in levels]),
        "start": starts,
        "end": ends,
        "child_first": np.concatenate(child_first),
        "child_count": np.concatenate(child_count),
        "roots": np.arange(offsets[_TOP_LEVEL], offsets[_TOP_LEVEL + 1]),
    }
    return positions, power, cells


def radial_histogram(
    pixels, samples, power, bins: RadialBins, chunk: int = 4096, progress=None
) -> np.ndarray:
    """(P, B, 3) histogram of sample ``power`` (N, 3) by distance from each of ``pixels`` (P, 3)
    (mm) over ``bins``, exactly (module docstring).  ``progress``: a callable taking the number
    of pixels done after each chunk of ``chunk`` pixels, or None."""
    pixels = np.ascontiguousarray(pixels, np.float64)
    samples, power, cells = _tree(np.asarray(samples, np.float64), np.asarray(power, np.float64))
    edges2 = bins.edges**2
    out = np.zeros((len(pixels), bins.n_bins, 3))
    for lo in range(0, len(pixels), chunk):
        _walk(
            pixels[lo : lo + chunk],
            samples,
            power,
            cells["lo"],
            cells["hi"],
            cells["power"],
            cells["start"],
            cells["end"],
            cells["child_first"],
            cells["child_count"],
            cells["roots"],
            edges2,
            bins.log_first,
            1.0 / bins.log_ratio,
            out[lo : lo + chunk],
        )
        if progress is not None:
            progress(min(chunk, len(pixels) - lo))
    return out
