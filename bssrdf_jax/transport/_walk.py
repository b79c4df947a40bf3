"""Camera random walks through a closed mesh, tallied on a grid of albedos.

One walk per (pixel, sample), in optical length ``sigma_t`` (mm^-1) and at the top albedo
``alpha0``: free flights ``-ln(u) / sigma_t``, Henyey-Greenstein scattering, Russian roulette with
survival ``alpha0`` at every scattering.  The boundary is index-matched (eta = 1: crossed
straight) or a smooth dielectric of relative index eta: at every hit the path reflects with the
Fresnel reflectance's probability (total internal reflection included) or refracts (Snell),
weight 1 either way.  How each kind of light is reached is in :mod:`._emitters`: at eta = 1 by
next-event connections at every scattering vertex (the transmittance along the shadow ray counts
every in-mesh segment; lamps and an environment map combined with the path's own hits by MIS);
through a smooth dielectric by the paths that leave and hit a lamp or escape to the environment
(the eta^2 radiance factors of entering and leaving cancel: the walk's weights are in radiance /
eta^2) and by refracted next-event connections through the boundary (:mod:`._connect`; delta
lights by them alone, lamps and maps under MIS with the escapes).  A path of n scatterings that a medium of albedo
alpha would weight alpha^n is drawn with probability alpha0^(n-1) (or alpha0^n for an escape), so
its contribution at alpha is exactly (alpha / alpha0)^n times the tallied one: the walk keeps
w_k = (alpha_k / alpha0)^n for every albedo node k and adds each contribution to all of them at
once.  Weights never exceed 1, so no node's variance blows up.

Per pixel and light slot it returns the sum and the sum of squares over the pixel's samples of
each path's total, per albedo node.  Random numbers are a splitmix64 stream seeded by (seed,
pixel, sample): two calls that differ only in ``sigma_t`` walk the same (scaled) paths, so the
images at neighbouring extinctions share their noise and interpolate smoothly between them.
"""

from __future__ import annotations

import numba
import numpy as np

from ._bvh import closest_hit
from ._connect import ROW, connect
from ._connect import fresnel as _fresnel
from ._emitters import (
    env_eval,
    env_pdf,
    env_sample,
    lamp_area_pdf,
    lamp_cosine,
    nearest_lamp,
    orthonormal_frame,
    power_heuristic,
    rect_pdf,
    sample_lamp,
    sample_lamp_area,
    sphere_cone_pdf,
)

__all__ = ["walk_pixels"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0
# connection kinds as typed scalars, not literals: numba compiles a literal argument's callee once
# per value (three copies of connect() and its helpers, a third of the walk's cold compile)
_POINT, _DIRECTION, _NO_LAMP = np.int64(0), np.int64(1), np.int64(-1)


@numba.njit(cache=True)
def _mix(z):
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@numba.njit(cache=True)
def _uniform(state):
    """A uniform in (0, 1] and the next state."""
    state = state + _GOLDEN
    return ((_mix(state) >> _S11) + np.uint64(1)) * _INV53, state


@numba.njit(cache=True)
def _hg(cos_theta, g):
    """Henyey-Greenstein phase function (1/sr)."""
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * np.pi * denom * np.sqrt(denom))


@numba.njit(cache=True)
def _sample_hg(dx, dy, dz, g, u1, u2):
    """A direction about (dx, dy, dz) with HG-distributed cosine."""
    if abs(g) < 1e-4:
        mu = 1.0 - 2.0 * u1
    else:
        s = (1.0 - g * g) / (1.0 - g + 2.0 * g * u1)
        mu = (1.0 + g * g - s * s) / (2.0 * g)
    mu = min(max(mu, -1.0), 1.0)
    sin_t = np.sqrt(max(0.0, 1.0 - mu * mu))
    phi = 2.0 * np.pi * u2
    # orthonormal frame (Duff et al. 2017)
    tx, ty, tz, bx, by, bz = orthonormal_frame(dx, dy, dz)
    c, s_ = sin_t * np.cos(phi), sin_t * np.sin(phi)
    nx = c * tx + s_ * bx + mu * dx
    ny = c * ty + s_ * by + mu * dy
    nz = c * tz + s_ * bz + mu * dz
    norm = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    return nx * norm, ny * norm, nz * norm


@numba.njit(cache=True)
def _interface(x, y, z, dx, dy, dz, t_hit, face, ratio, u, eps, e1, e2):
    """The path at the interface hit ``t_hit`` along (dx, dy, dz) on ``face``, ``ratio`` =
    eta_from / eta_to: reflected (with the Fresnel probability, ``u`` uniform) or refracted.
    Returns the point just past the surface on the new side, the new direction and whether the
    path crossed."""
    if ratio == 1.0:
        step = t_hit + eps
        return x + step * dx, y + step * dy, z + step * dz, dx, dy, dz, True
    hx, hy, hz = x + t_hit * dx, y + t_hit * dy, z + t_hit * dz
    nx = e1[face, 1] * e2[face, 2] - e1[face, 2] * e2[face, 1]
    ny = e1[face, 2] * e2[face, 0] - e1[face, 0] * e2[face, 2]
    nz = e1[face, 0] * e2[face, 1] - e1[face, 1] * e2[face, 0]
    norm = 1.0 / np.sqrt(nx * nx + ny * ny + nz * nz)
    nx, ny, nz = nx * norm, ny * norm, nz * norm
    cos_i = -(nx * dx + ny * dy + nz * dz)
    if cos_i < 0.0:  # the normal on the side the path comes from
        nx, ny, nz, cos_i = -nx, -ny, -nz, -cos_i
    reflectance, cos_t = _fresnel(cos_i, ratio)
    if u < reflectance:
        rx, ry, rz = dx + 2.0 * cos_i * nx, dy + 2.0 * cos_i * ny, dz + 2.0 * cos_i * nz
        return hx + eps * rx, hy + eps * ry, hz + eps * rz, rx, ry, rz, False
    c = ratio * cos_i - cos_t
    tx, ty, tz = ratio * dx + c * nx, ratio * dy + c * ny, ratio * dz + c * nz
    norm = 1.0 / np.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx * norm, ty * norm, tz * norm
    return hx + eps * tx, hy + eps * ty, hz + eps * tz, tx, ty, tz, True


@numba.njit(cache=True)
def _boundary(x, y, z, dx, dy, dz, t_hit, face, entering, eta, u, eps, e1, e2):
    """The path at the mesh boundary hit ``t_hit`` along (dx, dy, dz) on ``face``, entering or
    leaving a medium of relative index ``eta``: :func:`_interface` with ratio 1/eta or eta."""
    ratio = 1.0 / eta if entering else eta
    return _interface(x, y, z, dx, dy, dz, t_hit, face, ratio, u, eps, e1, e2)


@numba.njit(cache=True)
def _inside_length(x, y, z, dx, dy, dz, t_stop, sigma_t, eps, lower, upper, first, count, v0, e1, e2):
    """In-mesh length along the ray from an interior point up to distance t_stop (inf: to
    infinity); stops early once the optical depth exceeds 40 (transmittance < 5e-18)."""
    length = 0.0
    travelled = 0.0
    inside = True
    while True:
        t, _ = closest_hit(x, y, z, dx, dy, dz, lower, upper, first, count, v0, e1, e2)
        if t == np.inf:
            return length  # leaves (or a leak inside: counts as open)
        if travelled + t >= t_stop:
            if inside:
                length += t_stop - travelled
            return length
        if inside:
            length += t
            if length * sigma_t > 40.0:
                return length
        travelled += t + eps
        x, y, z = x + (t + eps) * dx, y + (t + eps) * dy, z + (t + eps) * dz
        inside = not inside


@numba.njit(cache=True)
def _shadow(
    x, y, z, dx, dy, dz, t_stop, sigma_t, eps, spheres, rects, lower, upper, first, count, v0, e1, e2
):
    """exp(-sigma_t x the in-mesh length) along the ray up to ``t_stop`` (inf: to infinity), 0 where
    a lamp blocks it first (closer than ``t_stop`` less a relative 1e-7) or the depth exceeds 40."""
    t_lamp, _, _ = nearest_lamp(x, y, z, dx, dy, dz, spheres, rects)
    if t_lamp < t_stop * (1.0 - 1e-7):
        return 0.0
    length = _inside_length(x, y, z, dx, dy, dz, t_stop, sigma_t, eps, lower, upper, first, count, v0, e1, e2)
    if length * sigma_t > 40.0:
        return 0.0
    return np.exp(-sigma_t * length)


@numba.njit(cache=True)
def _sample_map(cdf_rows, cdf_cells, state):
    """A direction from the map's distribution (four uniforms): (dx, dy, dz, density 1/sr, state)."""
    u1, state = _uniform(state)
    u2, state = _uniform(state)
    u3, state = _uniform(state)
    u4, state = _uniform(state)
    dx, dy, dz, pdf = env_sample(cdf_rows, cdf_cells, u1, u2, u3, u4)
    return dx, dy, dz, pdf, state


@numba.njit(cache=True)
def _point_irradiance(row, eta):
    """Irradiance at the vertex, normal to the ray, of a unit-intensity point through the row's
    connection (:mod:`._connect`): 1 / ((d_out + d_in / eta) (d_out cos_t / cos_o + d_in cos_o /
    (eta cos_t)))."""
    d_in, d_out, cos_t, cos_o = row[3], row[4], row[5], row[6]
    return 1.0 / ((d_out + d_in / eta) * (d_out * cos_t / cos_o + d_in * cos_o / (eta * cos_t)))


@numba.njit(cache=True)
def _jacobian(row, kind, eta, cos_source):
    """d omega_inside / dA at the source (kind 0; ``cos_source`` its cosine there) or d
    omega_inside / d omega_outside (kind 1) of the row's connection."""
    if kind == 0:
        return _point_irradiance(row, eta) * cos_source / (eta * eta)
    return row[6] / (eta * eta * row[5])


@numba.njit(cache=True)
def _matching_connection(
    vx, vy, vz, kind, qx, qy, qz, eta, target_lamp, exit_plane, cos_source, face_plane, plane_normals,
    plane_offsets, plane_lower, plane_upper, large_planes, is_large, walk_planes, spheres, rects, eps, lower, upper, first, count,
    v0, e1, e2, rows,
):  # fmt: skip
    """(Jacobian, Fresnel transmittance) of the refracted connection from the vertex v through
    ``exit_plane`` toward q, the one an escaping path took; (0, 0) where the connections do not
    generate it (then the escape is its only strategy)."""
    m = connect(
        vx, vy, vz, kind, qx, qy, qz, eta, target_lamp, 0.0, 0.0, face_plane, plane_normals, plane_offsets, plane_lower, plane_upper,
        large_planes, is_large, walk_planes, spheres, rects, eps, lower, upper, first, count, v0, e1, e2,
        rows,
    )  # fmt: skip
    for i in range(m):
        if int(rows[i, 8]) == exit_plane:
            return _jacobian(rows[i], kind, eta, cos_source), rows[i, 7]
    return 0.0, 0.0


@numba.njit(cache=True)
def _connected(
    x, y, z, dx, dy, dz, kind, qx, qy, qz, target_lamp, nx, ny, nz, p_source, sigma_t, g, eta, u, face_plane,
    plane_normals, plane_offsets, plane_lower, plane_upper, large_planes, is_large, walk_planes, spheres,
    rects, eps, lower, upper, first, count, v0, e1, e2, rows,
):  # fmt: skip
    """The sum over the refracted connections from the vertex (x, y, z), reached along (dx, dy,
    dz), toward q of phase x Fresnel transmittance x inside transmittance x the connection's
    factor, per unit of the light, in the walk's radiance units (radiance / eta^2):

    - ``p_source`` 0: a delta light, a point (kind 0: its irradiance / eta^2) or a direction
      (kind 1: cos_o / (eta^2 cos_t));
    - ``p_source`` > 0: a point sampled on ``target_lamp`` (kind 0, emitting normal n, area
      density) or a direction sampled from the map (kind 1, solid-angle density): the Jacobian of
      the inside direction over the source's measure / p_source, weighted by the power heuristic
      against the escaping path's density (phase x transmittance x Jacobian)."""
    m = connect(
        x, y, z, kind, qx, qy, qz, eta, target_lamp, sigma_t, u, face_plane, plane_normals, plane_offsets,
        plane_lower, plane_upper, large_planes, is_large, walk_planes, spheres, rects, eps, lower, upper,
        first, count, v0, e1, e2, rows,
    )  # fmt: skip
    total = 0.0
    for i in range(m):
        depth = sigma_t * rows[i, 3]
        if depth > 40.0:
            continue
        if kind == 0 and p_source > 0.0:
            ox, oy, oz = qx - rows[i, 9], qy - rows[i, 10], qz - rows[i, 11]
            cos_lamp = -(ox * nx + oy * ny + oz * nz) / np.sqrt(ox * ox + oy * oy + oz * oz)
            if cos_lamp <= 0.0:
                continue
            jacobian = _jacobian(rows[i], kind, eta, cos_lamp)
        elif kind == 0:
            jacobian = _point_irradiance(rows[i], eta) / (eta * eta)
        else:
            jacobian = _jacobian(rows[i], kind, eta, 1.0)
        f = _hg(dx * rows[i, 0] + dy * rows[i, 1] + dz * rows[i, 2], g)
        transmit = rows[i, 7]
        value = f * transmit * np.exp(-depth) * jacobian * rows[i, 12]
        if p_source > 0.0:
            value *= power_heuristic(p_source, f * transmit * jacobian) / p_source
        total += value
    return total


@numba.njit(cache=True)
def _refracted_next_events(
    x, y, z, dx, dy, dz, state, acc, w, sigma_t, alpha0, g, eta, light_dirs, point_positions, spheres, rects,
    env_kind, env_texture, env_cdf_rows, env_cdf_cells, face_plane, plane_normals, plane_offsets, plane_lower,
    plane_upper, large_planes, is_large, walk_planes, eps, lower, upper, first, count, v0, e1, e2, rows,
):  # fmt: skip
    """Add to ``acc`` the refracted next-event connections (:mod:`._connect`) of the scattering
    vertex (x, y, z), reached along (dx, dy, dz), to every light: delta lights by the
    connections alone, area lamps (a point uniform on the lamp's area) and a map (a direction from
    its distribution) weighted by MIS against the escaping paths.  Returns the random state."""
    n_nodes = w.shape[0]
    n_dir = light_dirs.shape[0]
    n_point = point_positions.shape[0]
    n_lamps = spheres.shape[0] + rects.shape[0]
    geometry = (
        face_plane, plane_normals, plane_offsets, plane_lower, plane_upper, large_planes, is_large, walk_planes,
        spheres, rects, eps, lower, upper, first, count, v0, e1, e2, rows,
    )  # fmt: skip
    for j in range(n_dir + n_point + n_lamps):
        u, state = _uniform(state)  # the roulette's
        if j < n_dir:
            kind, target, p_source, nx, ny, nz = 1, -1, 0.0, 0.0, 0.0, 0.0
            qx, qy, qz = -light_dirs[j, 0], -light_dirs[j, 1], -light_dirs[j, 2]
        elif j < n_dir + n_point:
            kind, target, p_source, nx, ny, nz = 0, -1, 0.0, 0.0, 0.0, 0.0
            qx, qy, qz = (
                point_positions[j - n_dir, 0],
                point_positions[j - n_dir, 1],
                point_positions[j - n_dir, 2],
            )
        else:
            kind, target = 0, j - n_dir - n_point
            u1, state = _uniform(state)
            u2, state = _uniform(state)
            qx, qy, qz, nx, ny, nz, p_source = sample_lamp_area(spheres, rects, target, u1, u2)
        c = alpha0 * _connected(
            x, y, z, dx, dy, dz, kind, qx, qy, qz, target, nx, ny, nz, p_source, sigma_t, g, eta, u, *geometry
        )
        if c > 0.0:
            for k in range(n_nodes):
                acc[j, k] += c * w[k]
    if env_kind == 2:
        u, state = _uniform(state)
        lx, ly, lz, p_env, state = _sample_map(env_cdf_rows, env_cdf_cells, state)
        if p_env > 0.0:
            c = alpha0 * _connected(
                x, y, z, dx, dy, dz, 1, lx, ly, lz, -1, 0.0, 0.0, 0.0, p_env, sigma_t, g, eta, u, *geometry
            )
            if c > 0.0:
                radiance = env_eval(env_texture, lx, ly, lz)
                env_slot = n_dir + n_point + n_lamps
                for ch in range(3):
                    for k in range(n_nodes):
                        acc[env_slot + ch, k] += c * radiance[ch] * w[k]
    return state


@numba.njit(cache=True, nogil=True)
def walk_pixels(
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
    alpha0,
    g,
    eta,
    ratios,
    light_dirs,
    point_positions,
    spheres,
    rects,
    env_kind,
    env_texture,
    env_cdf_rows,
    env_cdf_cells,
    eps,
    max_scatter,
    lower,
    upper,
    first,
    count,
    v0,
    e1,
    e2,
    face_plane,
    plane_normals,
    plane_offsets,
    plane_lower,
    plane_upper,
    large_planes,
    is_large,
    walk_planes,
    connections,
    stop,
):
    """Sums and sums of squares (P, slots, K) of the paths' totals per light slot and albedo node,
    over samples ``first_sample .. first_sample + spp - 1`` of each pixel.

    Lights and slots as :class:`._emitters.Emitters` describes them (``light_dirs`` ...
    ``env_cdf_cells``: its :meth:`~._emitters.Emitters.arrays`).  Also returns per pixel the
    number of scattering events, of paths cut at ``max_scatter`` scatterings or boundary hits,
    and of paths that lost the mesh (leaks).  ``eta``: the boundary's relative index (1:
    index-matched, with next-event connections along straight shadow rays).  Behind a smooth
    dielectric, with ``connections``, every light is also reached by refracted next-event
    connections (:func:`._connect.connect`, over the planes ``face_plane`` ... ``walk_planes``
    of :class:`._connect.Facets`), area lamps and maps combined with the escaping paths by MIS;
    without, only by escaping paths (then the caller passes no delta light).
    """
    n_pixels = pixel_rows.shape[0]
    n_nodes = ratios.shape[0]
    n_dir = light_dirs.shape[0]
    n_point = point_positions.shape[0]
    n_lamps = spheres.shape[0] + rects.shape[0]
    lamp_slot = n_dir + n_point
    env_slot = lamp_slot + n_lamps
    n_slots = env_slot + (1 if env_kind == 1 else 3 if env_kind == 2 else 0)
    nee = eta == 1.0  # straight next-event connections: only through a matched boundary
    # refracted connections through a smooth dielectric, where there is a light to connect to
    refract = connections and not nee and (n_dir + n_point + n_lamps > 0 or env_kind == 2)
    rows = np.empty((max(1, large_planes.shape[0] + 1), ROW))
    match = np.empty((max(1, large_planes.shape[0] + 1), ROW))
    sums = np.zeros((n_pixels, n_slots, n_nodes))
    squares = np.zeros((n_pixels, n_slots, n_nodes))
    events = np.zeros(n_pixels, np.int64)
    truncated = np.zeros(n_pixels, np.int64)
    leaks = np.zeros(n_pixels, np.int64)
    aspect = width / height
    for ip in range(n_pixels):
        row = pixel_rows[ip] // width
        col = pixel_rows[ip] % width
        acc = np.zeros((n_slots, n_nodes))
        w = np.empty(n_nodes)
        for s in range(spp):
            if stop[0] != 0:  # the caller was interrupted: return at once (the sums are dropped)
                break
            sample = np.uint64(first_sample + s)  # a later call continues the pixel's samples
            state = _mix(np.uint64(seed) * _GOLDEN ^ _mix(np.uint64(pixel_rows[ip]) + sample * _M1))
            acc[:] = 0.0
            w[:] = 1.0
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
            inside = False
            n = 0
            hits = 0
            # the last scattering vertex and its phase density of the direction taken (for MIS)
            vx, vy, vz, p_phase = x, y, z, 0.0
            bounces = 0  # boundary events since the last scattering vertex
            exit_face = -1  # where the path last left the medium
            while True:
                t_hit, face = closest_hit(x, y, z, dx, dy, dz, lower, upper, first, count, v0, e1, e2)
                if not inside:
                    if n_lamps:
                        t_lamp, lamp, front = nearest_lamp(x, y, z, dx, dy, dz, spheres, rects)
                        if t_lamp < t_hit:  # a lamp first: its light, and the path ends (lamps are black)
                            if front:
                                weight = 1.0
                                if nee and n > 0:
                                    if lamp < spheres.shape[0]:
                                        p_lamp = sphere_cone_pdf(vx, vy, vz, spheres[lamp])
                                    else:
                                        hx, hy, hz = x + t_lamp * dx, y + t_lamp * dy, z + t_lamp * dz
                                        p_lamp = rect_pdf(
                                            vx, vy, vz, hx, hy, hz, rects[lamp - spheres.shape[0]]
                                        )
                                    weight = power_heuristic(p_phase, p_lamp)
                                elif refract and n > 0 and bounces == 1:
                                    hx, hy, hz = x + t_lamp * dx, y + t_lamp * dy, z + t_lamp * dz
                                    p_area = lamp_area_pdf(spheres, rects, lamp)
                                    jacobian, transmit = _matching_connection(
                                        vx, vy, vz, _POINT, hx, hy, hz, eta, lamp, face_plane[exit_face],
                                        lamp_cosine(spheres, rects, lamp, hx, hy, hz, dx, dy, dz),
                                        face_plane, plane_normals, plane_offsets, plane_lower, plane_upper, large_planes, is_large,
                                        walk_planes, spheres, rects, eps, lower, upper, first, count, v0, e1,
                                        e2, match,
                                    )  # fmt: skip
                                    if jacobian > 0.0:
                                        weight = power_heuristic(p_phase * transmit * jacobian, p_area)
                                for k in range(n_nodes):
                                    acc[lamp_slot + lamp, k] += weight * w[k]
                            break
                    if t_hit == np.inf:  # escapes: the environment, weighted (alpha/alpha0)^n
                        if env_kind == 1:
                            for k in range(n_nodes):
                                acc[env_slot, k] += w[k]
                        elif env_kind == 2:
                            radiance = env_eval(env_texture, dx, dy, dz)
                            weight = 1.0
                            if nee and n > 0:
                                weight = power_heuristic(
                                    p_phase, env_pdf(env_cdf_rows, env_cdf_cells, dx, dy, dz)
                                )
                            elif refract and n > 0 and bounces == 1:
                                jacobian, transmit = _matching_connection(
                                    vx, vy, vz, _DIRECTION, dx, dy, dz, eta, _NO_LAMP, face_plane[exit_face], 1.0,
                                    face_plane, plane_normals, plane_offsets, plane_lower, plane_upper, large_planes, is_large,
                                    walk_planes, spheres, rects, eps, lower, upper, first, count, v0, e1,
                                    e2, match,
                                )  # fmt: skip
                                if jacobian > 0.0:
                                    weight = power_heuristic(
                                        p_phase * transmit * jacobian,
                                        env_pdf(env_cdf_rows, env_cdf_cells, dx, dy, dz),
                                    )
                            for c in range(3):
                                for k in range(n_nodes):
                                    acc[env_slot + c, k] += weight * radiance[c] * w[k]
                        break
                    u = 0.0
                    if eta != 1.0:  # (no draw at eta = 1: its random streams stay as they were)
                        u, state = _uniform(state)
                    x, y, z, dx, dy, dz, crossed = _boundary(
                        x, y, z, dx, dy, dz, t_hit, face, True, eta, u, eps, e1, e2
                    )
                    inside = crossed
                    hits += 1
                    bounces += 1
                    if hits >= max_scatter:  # trapped by total internal reflection
                        truncated[ip] += 1
                        break
                    continue
                if t_hit == np.inf:  # lost the mesh from inside (a crack): drop the path
                    leaks[ip] += 1
                    break
                u, state = _uniform(state)
                t = -np.log(u) / sigma_t
                if t >= t_hit:
                    u = 0.0
                    if eta != 1.0:
                        u, state = _uniform(state)
                    x, y, z, dx, dy, dz, crossed = _boundary(
                        x, y, z, dx, dy, dz, t_hit, face, False, eta, u, eps, e1, e2
                    )
                    inside = not crossed
                    hits += 1
                    bounces += 1
                    exit_face = face
                    if hits >= max_scatter:
                        truncated[ip] += 1
                        break
                    continue
                x, y, z = x + t * dx, y + t * dy, z + t * dz
                n += 1
                bounces = 0
                for k in range(n_nodes):
                    w[k] *= ratios[k]
                events[ip] += 1
                if refract:
                    state = _refracted_next_events(
                        x, y, z, dx, dy, dz, state, acc, w, sigma_t, alpha0, g, eta, light_dirs, point_positions,
                        spheres, rects, env_kind, env_texture, env_cdf_rows, env_cdf_cells, face_plane,
                        plane_normals, plane_offsets, plane_lower, plane_upper, large_planes, is_large,
                        walk_planes, eps, lower, upper, first, count, v0, e1, e2, rows,
                    )  # fmt: skip
                for j in range(n_dir if nee else 0):
                    lx, ly, lz = light_dirs[j, 0], light_dirs[j, 1], light_dirs[j, 2]
                    length = _inside_length(
                        x, y, z, -lx, -ly, -lz, np.inf, sigma_t, eps, lower, upper, first, count, v0, e1, e2
                    )
                    if length * sigma_t <= 40.0:
                        c = alpha0 * _hg(-(lx * dx + ly * dy + lz * dz), g) * np.exp(-sigma_t * length)
                        for k in range(n_nodes):
                            acc[j, k] += c * w[k]
                for j in range(n_point if nee else 0):
                    lx = x - point_positions[j, 0]
                    ly = y - point_positions[j, 1]
                    lz = z - point_positions[j, 2]
                    r = np.sqrt(lx * lx + ly * ly + lz * lz)
                    lx, ly, lz = lx / r, ly / r, lz / r
                    length = _inside_length(
                        x, y, z, -lx, -ly, -lz, r, sigma_t, eps, lower, upper, first, count, v0, e1, e2
                    )
                    if length * sigma_t <= 40.0:
                        c = (
                            alpha0
                            * _hg(-(lx * dx + ly * dy + lz * dz), g)
                            * np.exp(-sigma_t * length)
                            / (r * r)
                        )
                        for k in range(n_nodes):
                            acc[n_dir + j, k] += c * w[k]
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
                        transmit = _shadow(
                            x, y, z, lx, ly, lz, t_lamp, sigma_t, eps, spheres[:0], rects[:0],
                            lower, upper, first, count, v0, e1, e2,
                        )  # fmt: skip
                        if transmit > 0.0:
                            f = _hg(lx * dx + ly * dy + lz * dz, g)
                            c = alpha0 * f * transmit * power_heuristic(p_lamp, f) / p_lamp
                            for k in range(n_nodes):
                                acc[lamp_slot + j, k] += c * w[k]
                    if env_kind == 2:
                        lx, ly, lz, p_env, state = _sample_map(env_cdf_rows, env_cdf_cells, state)
                        if p_env > 0.0:
                            transmit = _shadow(
                                x, y, z, lx, ly, lz, np.inf, sigma_t, eps, spheres, rects,
                                lower, upper, first, count, v0, e1, e2,
                            )  # fmt: skip
                            if transmit > 0.0:
                                f = _hg(lx * dx + ly * dy + lz * dz, g)
                                c = alpha0 * f * transmit * power_heuristic(p_env, f) / p_env
                                radiance = env_eval(env_texture, lx, ly, lz)
                                for ch in range(3):
                                    for k in range(n_nodes):
                                        acc[env_slot + ch, k] += c * radiance[ch] * w[k]
                u, state = _uniform(state)
                if u > alpha0:
                    break
                if n >= max_scatter:
                    truncated[ip] += 1
                    break
                u1, state = _uniform(state)
                u2, state = _uniform(state)
                ox, oy, oz = dx, dy, dz
                dx, dy, dz = _sample_hg(dx, dy, dz, g, u1, u2)
                vx, vy, vz, p_phase = x, y, z, _hg(ox * dx + oy * dy + oz * dz, g)
            for j in range(n_slots):
                for k in range(n_nodes):
                    sums[ip, j, k] += acc[j, k]
                    squares[ip, j, k] += acc[j, k] * acc[j, k]
    return sums, squares, events, truncated, leaks
