"""Camera random walks through nested regions, tallied on a grid of one region's albedos.

The walk of :mod:`._walk` generalised to a layered object (:class:`bssrdf_jax.LayeredScene`):
the faces of all the regions' meshes sit in one BVH, each labelled with the region inside it and
the region around it, so a crossing moves the path from one to the other.  Region 0 is the air
around the object.  Per region: extinction ``sigma_t`` (mm^-1; 0 for air and clear regions: the
path flies straight to the next interface), albedo, HG ``g`` and index ``eta``.  At an interface
whose two indices differ the path reflects with the Fresnel reflectance's probability (total
internal reflection included) or refracts with the ratio of the two indices; where they are
equal it crosses straight.

One or two regions are *free*: each is walked at its top albedo ``alpha0`` and each of its
scatterings multiplies its weights w_k by albedo_k / alpha0 (exact at every albedo node, as in
:mod:`._walk`), so a path adds its contribution times w1_k * w2_l to every pair of nodes (k, l);
the other regions absorb by weight (each scattering multiplies the path's weight by their
albedo; Russian roulette once it falls below 0.05: unbiased, and far less noisy than roulette at
every scattering: the table's noise is what limits a layered fit).  Lights are reached as in
:mod:`._walk` (see :mod:`._emitters`): with every interface index-matched by next-event
connections at every scattering vertex, whose shadow rays count the optical depth of every region
they cross (delta lights need them: the caller checks), lamps and a map combined with the path's
own hits by MIS; through any smooth dielectric only by the paths that leave and hit a lamp or
escape.
"""

from __future__ import annotations

import numba
import numpy as np

from ._bvh import closest_hit
from ._emitters import (
    env_eval,
    env_pdf,
    env_sample,
    nearest_lamp,
    power_heuristic,
    rect_pdf,
    sample_lamp,
    sphere_cone_pdf,
)
from ._walk import _GOLDEN, _M1, _hg, _interface, _mix, _sample_hg, _uniform

__all__ = ["walk_layered_pixels"]

_ROULETTE_BELOW = 0.05


@numba.njit(cache=True)
def _other_side(region, face, face_inner, face_outer):
    """The region across ``face`` from ``region`` (-1: the path was not on either side: lost)."""
    if region == face_inner[face]:
        return face_outer[face]
    if region == face_outer[face]:
        return face_inner[face]
    return -1


@numba.njit(cache=True)
def _optical_depth(
    x,
    y,
    z,
    dx,
    dy,
    dz,
    region,
    t_stop,
    sigma_t,
    face_inner,
    face_outer,
    eps,
    lower,
    upper,
    first,
    count,
    v0,
    e1,
    e2,
):
    """Optical depth along the ray from a point in ``region`` up to distance ``t_stop`` (inf: to
    infinity), summing each crossed region's extinction; stops early beyond 40."""
    depth = 0.0
    travelled = 0.0
    while True:
        t, face = closest_hit(x, y, z, dx, dy, dz, lower, upper, first, count, v0, e1, e2)
        if t == np.inf or region < 0:
            return depth  # leaves (or a leak: counts as open)
        if travelled + t >= t_stop:
            return depth + sigma_t[region] * (t_stop - travelled)
        depth += sigma_t[region] * t
        if depth > 40.0:
            return depth
        travelled += t + eps
        x, y, z = x + (t + eps) * dx, y + (t + eps) * dy, z + (t + eps) * dz
        region = _other_side(region, face, face_inner, face_outer)


@numba.njit(cache=True)
def _add(acc, slot, c, w, w2):
    """acc[slot, k, l] += c * w[k] * w2[l]."""
    for k in range(w.shape[0]):
        ck = c * w[k]
        for m in range(w2.shape[0]):
            acc[slot, k, m] += ck * w2[m]


@numba.njit(cache=True, nogil=True)
def walk_layered_pixels(
    pixel_rows,
    width,
    height,
    origin,
    left,
    up,
    forward,
    tan_half,
    spp,
    first_sample,
    seed,
    sigma_t,
    albedo,
    g,
    eta,
    free,
    ratios,
    free2,
    ratios2,
    light_dirs,
    point_positions,
    spheres,
    rects,
    env_kind,
    env_texture,
    env_cdf_rows,
    env_cdf_cells,
    nee,
    eps,
    max_scatter,
    face_inner,
    face_outer,
    lower,
    upper,
    first,
    count,
    v0,
    e1,
    e2,
    stop,
):
    """Sums and sums of squares (P, slots, K, L) of the paths' totals per light slot and albedo
    node pair of the free regions, over samples ``first_sample .. first_sample + spp - 1`` of
    each pixel.

    ``sigma_t``, ``albedo``, ``g``, ``eta``: (R + 1,) per region, region 0 the air (sigma_t 0,
    eta 1); a free region's albedo is its top albedo alpha0.  ``free``, ``ratios`` (K,): the
    first free region's index and node ratios albedo_k / alpha0; ``free2``, ``ratios2`` (L,):
    the second's (-1 and [1.0] for one free region).
    ``face_inner``, ``face_outer``: (T,) per face in BVH order, the regions on its two sides.
    Lights and slots as in :func:`._walk.walk_pixels`; ``nee``: whether every interface is
    index-matched (next-event connections).  Also returns per pixel the scattering events, the
    paths cut at ``max_scatter`` scatterings or interface hits, and the paths that lost their
    region (leaks).
    """
    n_pixels = pixel_rows.shape[0]
    n_nodes = ratios.shape[0]
    n_nodes2 = ratios2.shape[0]
    n_dir = light_dirs.shape[0]
    n_point = point_positions.shape[0]
    n_lamps = spheres.shape[0] + rects.shape[0]
    lamp_slot = n_dir + n_point
    env_slot = lamp_slot + n_lamps
    n_slots = env_slot + (1 if env_kind == 1 else 3 if env_kind == 2 else 0)
    sums = np.zeros((n_pixels, n_slots, n_nodes, n_nodes2))
    squares = np.zeros((n_pixels, n_slots, n_nodes, n_nodes2))
    events = np.zeros(n_pixels, np.int64)
    truncated = np.zeros(n_pixels, np.int64)
    leaks = np.zeros(n_pixels, np.int64)
    aspect = width / height
    for ip in range(n_pixels):
        row = pixel_rows[ip] // width
        col = pixel_rows[ip] % width
        acc = np.zeros((n_slots, n_nodes, n_nodes2))
        w = np.empty(n_nodes)
        w2 = np.empty(n_nodes2)
        for s in range(spp):
            if stop[0] != 0:  # the caller was interrupted: return at once (the sums are dropped)
                break
            sample = np.uint64(first_sample + s)
            state = _mix(np.uint64(seed) * _GOLDEN ^ _mix(np.uint64(pixel_rows[ip]) + sample * _M1))
            acc[:] = 0.0
            w[:] = 1.0
            w2[:] = 1.0
            fixed_weight = 1.0  # the fixed regions' absorption so far
            u1, state = _uniform(state)
            u2, state = _uniform(state)
            px = (1.0 - 2.0 * (col + u1) / width) * tan_half
            py = (1.0 - 2.0 * (row + u2) / height) * tan_half / aspect
            dx = px * left[0] + py * up[0] + forward[0]
            dy = px * left[1] + py * up[1] + forward[1]
            dz = px * left[2] + py * up[2] + forward[2]
            norm = 1.0 / np.sqrt(dx * dx + dy * dy + dz * dz)
            dx, dy, dz = dx * norm, dy * norm, dz * norm
            x, y, z = origin[0], origin[1], origin[2]
            region = 0
            n = 0
            hits = 0
            vx, vy, vz, p_phase = x, y, z, 0.0  # the last scattering vertex, its phase density
            while True:
                t_hit, face = closest_hit(x, y, z, dx, dy, dz, lower, upper, first, count, v0, e1, e2)
                if region == 0 and n_lamps:
                    t_lamp, lamp, front = nearest_lamp(x, y, z, dx, dy, dz, spheres, rects)
                    if t_lamp < t_hit:  # a lamp first: its light, and the path ends (lamps are black)
                        if front:
                            weight = 1.0
                            if nee and n > 0:
                                if lamp < spheres.shape[0]:
                                    p_lamp = sphere_cone_pdf(vx, vy, vz, spheres[lamp])
                                else:
                                    hx, hy, hz = x + t_lamp * dx, y + t_lamp * dy, z + t_lamp * dz
                                    p_lamp = rect_pdf(vx, vy, vz, hx, hy, hz, rects[lamp - spheres.shape[0]])
                                weight = power_heuristic(p_phase, p_lamp)
                            _add(acc, lamp_slot + lamp, weight * fixed_weight, w, w2)
                        break
                if t_hit == np.inf:
                    if region == 0:  # escapes: the environment
                        if env_kind == 1:
                            _add(acc, env_slot, fixed_weight, w, w2)
                        elif env_kind == 2:
                            radiance = env_eval(env_texture, dx, dy, dz)
                            weight = 1.0
                            if nee and n > 0:
                                weight = power_heuristic(
                                    p_phase, env_pdf(env_cdf_rows, env_cdf_cells, dx, dy, dz)
                                )
                            for c in range(3):
                                _add(acc, env_slot + c, weight * radiance[c] * fixed_weight, w, w2)
                    else:  # lost the mesh from inside (a crack): drop the path
                        leaks[ip] += 1
                    break
                scatters = False
                t = 0.0
                if sigma_t[region] > 0.0:
                    u, state = _uniform(state)
                    t = -np.log(u) / sigma_t[region]
                    scatters = t < t_hit
                if not scatters:
                    beyond = _other_side(region, face, face_inner, face_outer)
                    if beyond < 0:
                        leaks[ip] += 1
                        break
                    ratio = eta[region] / eta[beyond]
                    u = 0.0
                    if ratio != 1.0:
                        u, state = _uniform(state)
                    x, y, z, dx, dy, dz, crossed = _interface(
                        x, y, z, dx, dy, dz, t_hit, face, ratio, u, eps, e1, e2
                    )
                    if crossed:
                        region = beyond
                    hits += 1
                    if hits >= max_scatter:  # trapped by total internal reflection
                        truncated[ip] += 1
                        break
                    continue
                x, y, z = x + t * dx, y + t * dy, z + t * dz
                n += 1
                events[ip] += 1
                if region == free:
                    for k in range(n_nodes):
                        w[k] *= ratios[k]
                elif region == free2:
                    for k in range(n_nodes2):
                        w2[k] *= ratios2[k]
                a = albedo[region]
                a_weight = a * fixed_weight  # the throughput after this scattering, but the free weights
                for j in range(n_dir):
                    lx, ly, lz = light_dirs[j, 0], light_dirs[j, 1], light_dirs[j, 2]
                    depth = _optical_depth(
                        x, y, z, -lx, -ly, -lz, region, np.inf, sigma_t, face_inner, face_outer, eps,
                        lower, upper, first, count, v0, e1, e2,
                    )  # fmt: skip
                    if depth <= 40.0:
                        c = a_weight * _hg(-(lx * dx + ly * dy + lz * dz), g[region]) * np.exp(-depth)
                        _add(acc, j, c, w, w2)
                for j in range(n_point):
                    lx = x - point_positions[j, 0]
                    ly = y - point_positions[j, 1]
                    lz = z - point_positions[j, 2]
                    r = np.sqrt(lx * lx + ly * ly + lz * lz)
                    lx, ly, lz = lx / r, ly / r, lz / r
                    depth = _optical_depth(
                        x, y, z, -lx, -ly, -lz, region, r, sigma_t, face_inner, face_outer, eps,
                        lower, upper, first, count, v0, e1, e2,
                    )  # fmt: skip
                    if depth <= 40.0:
                        c = (
                            a_weight
                            * _hg(-(lx * dx + ly * dy + lz * dz), g[region])
                            * np.exp(-depth)
                            / (r * r)
                        )
                        _add(acc, n_dir + j, c, w, w2)
                if nee:
                    for j in range(n_lamps):  # each lamp: a point on it, MIS against the phase function
                        u1, state = _uniform(state)
                        u2, state = _uniform(state)
                        lx, ly, lz, dist, p_lamp = sample_lamp(x, y, z, spheres, rects, j, u1, u2)
                        if p_lamp <= 0.0:
                            continue
                        t_lamp, lamp, front = nearest_lamp(x, y, z, lx, ly, lz, spheres, rects)
                        if lamp != j or not front:
                            continue
                        depth = _optical_depth(
                            x, y, z, lx, ly, lz, region, t_lamp, sigma_t, face_inner, face_outer, eps,
                            lower, upper, first, count, v0, e1, e2,
                        )  # fmt: skip
                        if depth <= 40.0:
                            f = _hg(lx * dx + ly * dy + lz * dz, g[region])
                            c = a_weight * f * np.exp(-depth) * power_heuristic(p_lamp, f) / p_lamp
                            _add(acc, lamp_slot + j, c, w, w2)
                    if env_kind == 2:
                        u1, state = _uniform(state)
                        u2, state = _uniform(state)
                        u3, state = _uniform(state)
                        u4, state = _uniform(state)
                        lx, ly, lz, p_env = env_sample(env_cdf_rows, env_cdf_cells, u1, u2, u3, u4)
                        t_lamp, _, _ = nearest_lamp(x, y, z, lx, ly, lz, spheres, rects)
                        if p_env > 0.0 and t_lamp == np.inf:
                            depth = _optical_depth(
                                x, y, z, lx, ly, lz, region, np.inf, sigma_t, face_inner, face_outer, eps,
                                lower, upper, first, count, v0, e1, e2,
                            )  # fmt: skip
                            if depth <= 40.0:
                                f = _hg(lx * dx + ly * dy + lz * dz, g[region])
                                c = a_weight * f * np.exp(-depth) * power_heuristic(p_env, f) / p_env
                                radiance = env_eval(env_texture, lx, ly, lz)
                                for ch in range(3):
                                    _add(acc, env_slot + ch, c * radiance[ch], w, w2)
                if region == free or region == free2:  # walked at alpha0: absorption by roulette
                    u, state = _uniform(state)
                    if u > a:
                        break
                else:  # a fixed region absorbs by weight (less variance than roulette at its albedo)
                    fixed_weight = a_weight
                    if fixed_weight < _ROULETTE_BELOW:  # then roulette, unbiased
                        u, state = _uniform(state)
                        if u * _ROULETTE_BELOW > fixed_weight:
                            break
                        fixed_weight = _ROULETTE_BELOW
                if n >= max_scatter:
                    truncated[ip] += 1
                    break
                u1, state = _uniform(state)
                u2, state = _uniform(state)
                ox, oy, oz = dx, dy, dz
                dx, dy, dz = _sample_hg(dx, dy, dz, g[region], u1, u2)
                vx, vy, vz, p_phase = x, y, z, _hg(ox * dx + oy * dy + oz * dz, g[region])
            for j in range(n_slots):
                for k in range(n_nodes):
                    for m in range(n_nodes2):
                        sums[ip, j, k, m] += acc[j, k, m]
                        squares[ip, j, k, m] += acc[j, k, m] * acc[j, k, m]
    return sums, squares, events, truncated, leaks
