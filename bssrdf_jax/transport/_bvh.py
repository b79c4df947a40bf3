"""A bounding-volume hierarchy over a triangle mesh, and the closest-hit ray cast through it.

Built once in numpy (median split of the triangle centroids along the widest axis, leaves of at
most ``_LEAF`` triangles), traversed in numba (a stack, nearer child first, Moller-Trumbore
triangle tests in float64).  Units are those of the mesh (mm).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["Bvh", "build_bvh", "closest_hit"]

_LEAF = 4
_STACK = 64


class Bvh:
    """Flat arrays of the hierarchy.

    Attributes:
        lower, upper: (N, 3) node bounding boxes.
        first, count: (N,) a leaf's triangle range (``count > 0``); an inner node's children are
            ``first`` and ``first + 1`` (``count == 0``).
        v0, e1, e2: (T, 3) triangles (a vertex and two edges), in leaf order.
    """

    def __init__(self, lower, upper, first, count, v0, e1, e2):
        self.lower, self.upper, self.first, self.count = lower, upper, first, count
        self.v0, self.e1, self.e2 = v0, e1, e2

    def arrays(self):
        return self.lower, self.upper, self.first, self.count, self.v0, self.e1, self.e2


def build_bvh(vertices: np.ndarray, faces: np.ndarray, return_order: bool = False):
    """The hierarchy of a triangle mesh (vertices (V, 3) mm, faces (T, 3) int); with
    ``return_order`` also the input face index of each triangle in BVH order."""
    triangles = np.asarray(vertices, np.float64)[np.asarray(faces)]  # (T, 3, 3)
    centroids = triangles.mean(axis=1)
    lo, hi = triangles.min(axis=1), triangles.max(axis=1)
    order = np.arange(len(triangles))
    nodes = []  # [lower, upper, first, count]
    pending = [(0, len(order), 0)]  # (start, stop, node index)
    nodes.append(None)
    while pending:
        start, stop, index = pending.pop()
        idx = order[start:stop]
        lower, upper = lo[idx].min(axis=0), hi[idx].max(axis=0)
        if stop - start <= _LEAF:
            nodes[index] = [lower, upper, start, stop - start]
            continue
        c = centroids[idx]
        axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
        half = (stop - start) // 2
        part = np.argpartition(c[:, axis], half)
        order[start:stop] = idx[part]
        children = len(nodes)
        nodes.extend([None, None])
        nodes[index] = [lower, upper, children, 0]
        pending.append((start, start + half, children))
        pending.append((start + half, stop, children + 1))
    lower = np.array([n[0] for n in nodes])
    upper = np.array([n[1] for n in nodes])
    first = np.array([n[2] for n in nodes], np.int64)
    count = np.array([n[3] for n in nodes], np.int64)
    tri = triangles[order]
    bvh = Bvh(
        lower,
        upper,
        first,
        count,
        np.ascontiguousarray(tri[:, 0]),
        np.ascontiguousarray(tri[:, 1] - tri[:, 0]),
        np.ascontiguousarray(tri[:, 2] - tri[:, 0]),
    )
    return (bvh, order.copy()) if return_order else bvh


@numba.njit(cache=True)
def _box_entry(ox, oy, oz, ix, iy, iz, lower, upper, k, t_max):
    """Entry distance of the ray into node k's box (inf if it misses before t_max)."""
    t0 = (lower[k, 0] - ox) * ix
    t1 = (upper[k, 0] - ox) * ix
    tmin, tmax = min(t0, t1), max(t0, t1)
    t0 = (lower[k, 1] - oy) * iy
    t1 = (upper[k, 1] - oy) * iy
    tmin, tmax = max(tmin, min(t0, t1)), min(tmax, max(t0, t1))
    t0 = (lower[k, 2] - oz) * iz
    t1 = (upper[k, 2] - oz) * iz
    tmin, tmax = max(tmin, min(t0, t1)), min(tmax, max(t0, t1))
    if tmax >= max(tmin, 0.0) and tmin < t_max:
        return max(tmin, 0.0)
    return np.inf


@numba.njit(cache=True)
def closest_hit(ox, oy, oz, dx, dy, dz, lower, upper, first, count, v0, e1, e2):
    """(distance to the nearest triangle along the ray (inf: no hit), its index in the BVH's
    triangle order (-1: none)); hits at t <= 0 are ignored."""
    ix = 1.0 / dx if dx != 0.0 else np.inf
    iy = 1.0 / dy if dy != 0.0 else np.inf
    iz = 1.0 / dz if dz != 0.0 else np.inf
    best = np.inf
    best_face = -1
    stack = np.empty(_STACK, np.int64)
    top = 0
    if _box_entry(ox, oy, oz, ix, iy, iz, lower, upper, 0, best) < np.inf:
        stack[0] = 0
        top = 1
    while top > 0:
        top -= 1
        k = stack[top]
        if count[k] > 0:
            for j in range(first[k], first[k] + count[k]):
                # Moller-Trumbore
                px = dy * e2[j, 2] - dz * e2[j, 1]
                py = dz * e2[j, 0] - dx * e2[j, 2]
                pz = dx * e2[j, 1] - dy * e2[j, 0]
                det = e1[j, 0] * px + e1[j, 1] * py + e1[j, 2] * pz
                if det == 0.0:
                    continue
                inv = 1.0 / det
                sx, sy, sz = ox - v0[j, 0], oy - v0[j, 1], oz - v0[j, 2]
                u = (sx * px + sy * py + sz * pz) * inv
                if u < 0.0 or u > 1.0:
                    continue
                qx = sy * e1[j, 2] - sz * e1[j, 1]
                qy = sz * e1[j, 0] - sx * e1[j, 2]
                qz = sx * e1[j, 1] - sy * e1[j, 0]
                v = (dx * qx + dy * qy + dz * qz) * inv
                if v < 0.0 or u + v > 1.0:
                    continue
                t = (e2[j, 0] * qx + e2[j, 1] * qy + e2[j, 2] * qz) * inv
                if 0.0 < t < best:
                    best = t
                    best_face = j
        else:
            a, b = first[k], first[k] + 1
            ta = _box_entry(ox, oy, oz, ix, iy, iz, lower, upper, a, best)
            tb = _box_entry(ox, oy, oz, ix, iy, iz, lower, upper, b, best)
            if ta > tb:  # push the farther first: the nearer is popped first
                a, b, ta, tb = b, a, tb, ta
            if tb < np.inf:
                stack[top] = b
                top += 1
            if ta < np.inf:
                stack[top] = a
                top += 1
    return best, best_face
