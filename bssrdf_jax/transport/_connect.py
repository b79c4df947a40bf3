"""Next-event connections through a smooth dielectric boundary of flat facets.

From a scattering vertex x inside a medium of relative index eta, a light outside reaches x along
paths that refract once at the boundary.  The mesh is flat-faced, so each facet is a plane and the
exit point p on a plane has a closed form or a one-dimensional solve (Walter et al. 2009,
"Single scattering in refractive media with triangle mesh boundaries", sec. 4; Hanika et al.
2015's manifold next-event estimation in its one-interface case):

- toward a point q (a point light, a point sampled on a lamp): Snell's law in the plane of
  incidence, eta sin(theta_t) = sin(theta_o), a monotone equation in the distance r from x's foot
  on the plane toward q's, solved by safeguarded Newton;
- toward a direction o (a directional light, a direction sampled from a map): the inside
  direction is explicit, its tangential part that of o divided by eta.

A connection counts where the ray from x toward p first meets the boundary on that plane at p
(visibility inside: p lies on a facet of the plane and nothing is crossed before it), and the
ray from p on toward the light meets neither the mesh nor another lamp first (outside).

Which planes are tried: every *large* plane (at least :data:`LARGE_PLANE` of the mesh's area, the
faces of a box, the caps of a cylinder), so every facet that connects counts; on a mesh with
small facets as well (a tessellated sphere), a walk from the facet the straight line x -> light
leaves by: solve on its plane, cast toward the solution, and move to the plane of the facet that
ray actually meets, until it meets its own (at most :data:`WALK_STEPS` planes).  The walk finds
the connection nearest the straight line, the one that carries the light near a lit surface;
the multiply refracted rays of a caustic deep inside a curved object are left to the escaping
paths (for an area light or a map) and are missed for a delta light.

Per connection, in the walkers' radiance units (radiance / eta^2, in which a path's weight does
not change at a refraction):

- the Fresnel transmittance T at p (the same from either side);
- a point source of unit intensity: irradiance at x normal to the ray (derived for one plane
  like Walter et al.'s eq. 6; at eta = 1 it is 1 / (d_in + d_out)^2)

      E = 1 / ((d_out + d_in / eta) (d_out cos_t / cos_o + d_in cos_o / (eta cos_t))),

  so that the Jacobian of the inside direction w.r.t. area at the source is
  d omega_t / dA = E cos_source / eta^2;
- a direction of unit irradiance: E = cos_o / cos_t, and d omega_t / d omega_o =
  cos_o / (eta^2 cos_t);

each divided by eta^2 for the walkers' units.  Units: mm.
"""

from __future__ import annotations

import numba
import numpy as np

from ._bvh import closest_hit
from ._emitters import nearest_lamp

__all__ = ["LARGE_PLANE", "ROULETTE", "ROW", "WALK_STEPS", "Facets", "connect", "fresnel"]

LARGE_PLANE = 0.02  # a plane holding at least this fraction of the area is always tried
MAX_LARGE_PLANES = 32
WALK_STEPS = 8
# Russian roulette before any ray is cast: a connection whose transmittance inside is below this
# survives with probability transmittance / ROULETTE, its weight raised to match (unbiased); deep
# vertices, most of a long walk's, then cost one solve instead of two or three ray casts
ROULETTE = 0.05
# the row of one connection in connect()'s output
ROW = 13


class Facets:
    """The planes of a mesh's facets, for :func:`connect` (built once per scene).

    Attributes:
        face_plane: (T,) the plane of each triangle, in the BVH's triangle order.
        normals: (Np, 3) unit plane normals; offsets: (Np,) n . p on the plane (mm).
        large: (Nl,) the planes always tried; is_large: (Np,) bool.
        walk: whether any triangle lies on a small plane (then the walk runs too).
    """

    def __init__(self, v0: np.ndarray, e1: np.ndarray, e2: np.ndarray):
        cross = np.cross(e1, e2)
        area2 = np.linalg.norm(cross, axis=1)
        normals = cross / np.maximum(area2, 1e-300)[:, None]
        # one sign per orientation (the walk orients each plane by the vertex)
        lead = np.argmax(np.abs(normals) > 1e-9, axis=1)
        sign = np.sign(normals[np.arange(len(normals)), lead])
        normals = normals * np.where(sign == 0, 1.0, sign)[:, None]
        offsets = np.einsum("ij,ij->i", normals, v0)
        scale = float(np.abs(v0).max() + np.abs(e1).max() + 1e-300)
        key = np.concatenate([np.round(normals * 1e6), np.round(offsets / scale * 1e6)[:, None]], axis=1)
        _, first, face_plane = np.unique(key, axis=0, return_index=True, return_inverse=True)
        face_plane = face_plane.reshape(-1)
        n_planes = len(first)
        area = np.bincount(face_plane, weights=0.5 * area2, minlength=n_planes)
        self.face_plane = np.ascontiguousarray(face_plane, np.int64)
        # each plane's facets' bounding box, padded: a cheap test before casting toward p
        corners = np.stack([v0, v0 + e1, v0 + e2], axis=1)  # (T, 3, 3)
        pad = 1e-6 * scale
        self.lower = np.full((n_planes, 3), np.inf)
        self.upper = np.full((n_planes, 3), -np.inf)
        np.minimum.at(self.lower, face_plane, corners.min(axis=1) - pad)
        np.maximum.at(self.upper, face_plane, corners.max(axis=1) + pad)
        self.normals = np.ascontiguousarray(normals[first], np.float64)
        self.offsets = np.ascontiguousarray(offsets[first], np.float64)
        order = np.argsort(-area, kind="stable")
        large = order[area[order] >= LARGE_PLANE * area.sum()][:MAX_LARGE_PLANES]
        self.large = np.ascontiguousarray(np.sort(large), np.int64)
        self.is_large = np.zeros(n_planes, np.bool_)
        self.is_large[self.large] = True
        self.walk = bool(not self.is_large.all())

    def arrays(self):
        return (
            self.face_plane,
            self.normals,
            self.offsets,
            self.lower,
            self.upper,
            self.large,
            self.is_large,
            self.walk,
        )


@numba.njit(cache=True)
def fresnel(cos_i, ratio):
    """(unpolarised Fresnel reflectance of a smooth dielectric, cos of the refracted angle) for
    incidence cosine ``cos_i`` >= 0 and ``ratio`` = eta_incident / eta_transmitted; (1, 0) under
    total internal reflection (Born & Wolf; pbrt-v4 FrDielectric)."""
    sin2_t = ratio * ratio * max(0.0, 1.0 - cos_i * cos_i)
    if sin2_t >= 1.0:
        return 1.0, 0.0
    cos_t = np.sqrt(1.0 - sin2_t)
    r_s = (ratio * cos_i - cos_t) / (ratio * cos_i + cos_t)
    r_p = (cos_i - ratio * cos_t) / (cos_i + ratio * cos_t)
    return 0.5 * (r_s * r_s + r_p * r_p), cos_t


@numba.njit(cache=True)
def _exit_radius(h1, h2, distance, eta):
    """The root r in [0, distance] of eta r / sqrt(r^2 + h1^2) = (distance - r) / sqrt((distance
    - r)^2 + h2^2) (Snell's law in the plane of incidence; increasing in r), safeguarded Newton
    from the paraxial root."""
    lo, hi = 0.0, distance
    r = distance * h1 / (h1 + eta * h2)
    tol = 1e-13 * (distance + h1 + h2)
    for _ in range(60):
        a = np.sqrt(r * r + h1 * h1)
        b = np.sqrt((distance - r) * (distance - r) + h2 * h2)
        f = eta * r / a - (distance - r) / b
        if f > 0.0:
            hi = r
        else:
            lo = r
        slope = eta * h1 * h1 / (a * a * a) + h2 * h2 / (b * b * b)
        step = f / slope
        nxt = r - step
        if not (lo < nxt < hi):
            nxt = 0.5 * (lo + hi)
        if abs(nxt - r) <= tol:
            return nxt
        r = nxt
    return r


@numba.njit(cache=True)
def _solve(x, y, z, kind, qx, qy, qz, eta, normals, offsets, plane, row):
    """The refracted connection on ``plane`` from (x, y, z) toward the point (kind 0) or
    direction (kind 1) q, into ``row``: (w (3), d_in, d_out, cos_t, cos_o, T, plane, p (3)) with
    w the unit inside direction x -> p.  False where none exists (q or x on the wrong side)."""
    nx, ny, nz = normals[plane, 0], normals[plane, 1], normals[plane, 2]
    off = offsets[plane]
    s = nx * x + ny * y + nz * z - off
    if s > 0.0:  # orient the normal outward, as seen from x
        nx, ny, nz, off, s = -nx, -ny, -nz, -off, -s
    h1 = -s
    if h1 <= 0.0:
        return False
    if kind == 0:
        h2 = nx * qx + ny * qy + nz * qz - off
        if h2 <= 0.0:
            return False
        fx, fy, fz = x + h1 * nx, y + h1 * ny, z + h1 * nz
        gx, gy, gz = qx - h2 * nx, qy - h2 * ny, qz - h2 * nz
        ux, uy, uz = gx - fx, gy - fy, gz - fz
        distance = np.sqrt(ux * ux + uy * uy + uz * uz)
        r = 0.0
        if distance > 1e-12 * (h1 + h2):
            r = _exit_radius(h1, h2, distance, eta)
            ux, uy, uz = ux / distance, uy / distance, uz / distance
        else:
            distance = 0.0
        px, py, pz = fx + r * ux, fy + r * uy, fz + r * uz
        d_in = np.sqrt(r * r + h1 * h1)
        d_out = np.sqrt((distance - r) * (distance - r) + h2 * h2)
        cos_t, cos_o = h1 / d_in, h2 / d_out
        wx, wy, wz = (px - x) / d_in, (py - y) / d_in, (pz - z) / d_in
    else:
        cos_o = nx * qx + ny * qy + nz * qz
        if cos_o <= 0.0:
            return False
        sin2_t = max(0.0, 1.0 - cos_o * cos_o) / (eta * eta)
        cos_t = np.sqrt(1.0 - sin2_t)
        wx = (qx - cos_o * nx) / eta + cos_t * nx
        wy = (qy - cos_o * ny) / eta + cos_t * ny
        wz = (qz - cos_o * nz) / eta + cos_t * nz
        norm = 1.0 / np.sqrt(wx * wx + wy * wy + wz * wz)
        wx, wy, wz = wx * norm, wy * norm, wz * norm
        d_in = h1 / cos_t
        d_out = np.inf
        px, py, pz = x + d_in * wx, y + d_in * wy, z + d_in * wz
    reflectance, _ = fresnel(cos_t, eta)
    row[0], row[1], row[2] = wx, wy, wz
    row[3], row[4], row[5], row[6] = d_in, d_out, cos_t, cos_o
    row[7] = 1.0 - reflectance
    row[8] = plane
    row[9], row[10], row[11] = px, py, pz
    row[12] = 1.0
    return True


@numba.njit(cache=True)
def _survives(row, sigma_t, u):
    """Russian roulette on the row's inside transmittance (:data:`ROULETTE`), with the uniform
    ``u``; a survivor's weight (row[12]) is raised to keep the estimate unbiased."""
    transmittance = np.exp(-sigma_t * row[3])
    if transmittance >= ROULETTE:
        return True
    if u * ROULETTE > transmittance:
        return False
    row[12] = ROULETTE / transmittance
    return True


@numba.njit(cache=True)
def _toward(x, y, z, kind, qx, qy, qz):
    """The unit direction from (x, y, z) toward the point q (kind 0), or q itself (kind 1: a
    direction)."""
    if kind == 1:
        return qx, qy, qz
    dx, dy, dz = qx - x, qy - y, qz - z
    norm = 1.0 / np.sqrt(dx * dx + dy * dy + dz * dz)
    return dx * norm, dy * norm, dz * norm


@numba.njit(cache=True)
def _outside_clear(
    row, kind, qx, qy, qz, target_lamp, spheres, rects, eps, lower, upper, first, count, v0, e1, e2
):
    """Whether the ray from the exit point on toward the light meets neither the mesh nor a lamp
    other than ``target_lamp`` (-1: none) before it."""
    px, py, pz, d_out = row[9], row[10], row[11], row[4]
    ox, oy, oz = _toward(px, py, pz, kind, qx, qy, qz)
    sx, sy, sz = px + eps * ox, py + eps * oy, pz + eps * oz
    t_mesh, _ = closest_hit(sx, sy, sz, ox, oy, oz, lower, upper, first, count, v0, e1, e2)
    if t_mesh < d_out * (1.0 - 1e-7):
        return False
    t_lamp, lamp, front = nearest_lamp(sx, sy, sz, ox, oy, oz, spheres, rects)
    if target_lamp < 0:
        return t_lamp >= d_out * (1.0 - 1e-7)
    return lamp == target_lamp and front and t_lamp >= d_out * (1.0 - 1e-6)


@numba.njit(cache=True)
def _in_box(row, box_lower, box_upper):
    """Whether the row's exit point lies in its plane's (padded) bounding box."""
    plane = int(row[8])
    for a in range(3):
        if not (box_lower[plane, a] <= row[9 + a] <= box_upper[plane, a]):
            return False
    return True


@numba.njit(cache=True)
def _reaches(x, y, z, row, eps, face_plane, lower, upper, first, count, v0, e1, e2):
    """(whether the ray x -> p first meets the boundary at p on the row's plane, the plane the
    ray first meets (-1: none))."""
    t, face = closest_hit(x, y, z, row[0], row[1], row[2], lower, upper, first, count, v0, e1, e2)
    if face < 0:
        return False, -1
    hit_plane = face_plane[face]
    tol = 1e-6 * row[3] + 16.0 * eps
    return hit_plane == int(row[8]) and abs(t - row[3]) <= tol, hit_plane


@numba.njit(cache=True)
def connect(
    x, y, z, kind, qx, qy, qz, eta, target_lamp, sigma_t, u, face_plane, normals, offsets, box_lower,
    box_upper, large, is_large, walk, spheres, rects, eps, lower, upper, first, count, v0, e1, e2, out,
):  # fmt: skip
    """Every refracted connection from the inside point (x, y, z) toward the point (kind 0) or
    unit direction (kind 1, toward the light) q: rows of ``out`` (see :func:`_solve`; row[12]
    the Russian-roulette weight, by the inside transmittance at ``sigma_t`` mm^-1 and the uniform
    ``u``; ``sigma_t`` 0: no roulette), and their number.  ``target_lamp``: the lamp a sampled
    point q lies on (-1: none)."""
    m = 0
    for b in range(large.shape[0]):
        if m >= out.shape[0]:
            return m
        if not _solve(x, y, z, kind, qx, qy, qz, eta, normals, offsets, large[b], out[m]):
            continue
        if not _in_box(out[m], box_lower, box_upper) or not _survives(out[m], sigma_t, u):
            continue
        ok, _ = _reaches(x, y, z, out[m], eps, face_plane, lower, upper, first, count, v0, e1, e2)
        if ok and _outside_clear(
            out[m], kind, qx, qy, qz, target_lamp, spheres, rects, eps, lower, upper, first, count, v0, e1, e2
        ):
            m += 1
    if not walk or m >= out.shape[0]:
        return m
    sx, sy, sz = _toward(x, y, z, kind, qx, qy, qz)
    _, face = closest_hit(x, y, z, sx, sy, sz, lower, upper, first, count, v0, e1, e2)
    if face < 0:
        return m
    plane = face_plane[face]
    for step in range(WALK_STEPS):
        if is_large[plane]:  # already tried
            return m
        if not _solve(x, y, z, kind, qx, qy, qz, eta, normals, offsets, plane, out[m]):
            return m
        if step == 0:
            if not _survives(out[m], sigma_t, u):
                return m
            weight = out[m, 12]
        out[m, 12] = weight
        ok, hit_plane = _reaches(x, y, z, out[m], eps, face_plane, lower, upper, first, count, v0, e1, e2)
        if ok:
            if _outside_clear(
                out[m],
                kind,
                qx,
                qy,
                qz,
                target_lamp,
                spheres,
                rects,
                eps,
                lower,
                upper,
                first,
                count,
                v0,
                e1,
                e2,
            ):
                m += 1
            return m
        if hit_plane < 0 or hit_plane == plane:
            return m
        plane = hit_plane
    return m


def max_connections(facets: Facets) -> int:
    """Rows :func:`connect` may fill."""
    return len(facets.large) + (1 if facets.walk else 0)
