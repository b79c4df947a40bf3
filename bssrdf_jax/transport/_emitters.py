"""The scene's lights as the walkers see them: light slots, area lamps and the environment map.

A path's total is linear in the lights' radiances, so each light is a *slot*: the walk tallies
its contribution per unit of the light's colour and the table multiplies by the colour later.
Slots, in order: the directional lights (unit irradiance), the point lights (unit intensity), the
sphere lamps, the rectangle lamps (unit radiance), then the environment: one slot for a constant
(unit radiance) or three for a map (its R, G and B radiance, the colour rows the unit vectors).

How a path reaches each light (pbrt-v4's volumetric path tracer, in the walkers' terms):

- delta lights (directional, point): next-event connections at every scattering vertex: straight
  shadow rays through an index-matched boundary, refracted connections through a smooth
  dielectric (:mod:`._connect`);
- area lamps: where the path, outside the object, hits one (a lamp is black: it absorbs); also by
  next-event connections at every scattering vertex (index-matched: a sphere by its visible cone,
  a rectangle by area; through a dielectric: a point uniform on the lamp's area, refracted), the
  two combined by multiple importance sampling with the power heuristic (Veach 1997);
- the environment: where the path escapes; a map also by next-event connections
  importance-sampled from the map (piecewise constant over the cells of its bilinear grid, by
  luminance), straight or refracted, again with MIS.  A constant environment is only picked up on
  escape (its next-event estimate would add noise for nothing).

Lamps block the environment and one another.  Units: mm; densities in 1/sr.
"""

from __future__ import annotations

import numba
import numpy as np

from ..scene._lights import DirectionalLight, EnvironmentLight, PointLight, RectLight, SphereLight

__all__ = ["Emitters"]

_LUMINANCE = np.array([0.212671, 0.715160, 0.072169])  # Mitsuba's luminance() of linear sRGB


class Emitters:
    """A scene's lights as arrays for the walkers (module docstring).

    Attributes:
        directions: (D, 3) directional lights' directions of travel; positions: (Q, 3) point
            lights'; spheres: (Ns, 4) centre and radius (mm); rects: (Nr, 12) centre, u, v, unit
            normal (mm).
        env_kind: 0 none, 1 constant, 2 map; env_texture: (H, W + 1, 3) (Mitsuba's layout,
            :attr:`EnvironmentLight.texture`); env_cdf_rows: (H - 1,) and env_cdf_cells: (H - 1, W)
            the sampling distribution's cumulative sums (map only; else (1,) and (1, 1)).
        colors: (S, 3) each slot's RGB.
        environment: the :class:`EnvironmentLight`, or None.
    """

    def __init__(self, lights):
        directional = [x for x in lights if isinstance(x, DirectionalLight)]
        point = [x for x in lights if isinstance(x, PointLight)]
        spheres = [x for x in lights if isinstance(x, SphereLight)]
        rects = [x for x in lights if isinstance(x, RectLight)]
        env = [x for x in lights if isinstance(x, EnvironmentLight)]
        if len(env) > 1:
            raise ValueError("a scene may have at most one EnvironmentLight")
        if len(directional) + len(point) + len(spheres) + len(rects) + len(env) != len(lights):
            raise TypeError("scene lights must be bssrdf_jax lights (see bssrdf_jax.scene._lights)")
        self.directions = np.asarray([x.direction for x in directional], np.float64).reshape(-1, 3)
        self.positions = np.asarray([x.position for x in point], np.float64).reshape(-1, 3)
        self.spheres = np.asarray([[*x.center, x.radius] for x in spheres], np.float64).reshape(-1, 4)
        self.rects = np.asarray([[*x.center, *x.u, *x.v, *x.normal] for x in rects], np.float64).reshape(
            -1, 12
        )
        colors = (
            [x.irradiance for x in directional]
            + [x.intensity for x in point]
            + [x.radiance for x in spheres]
            + [x.radiance for x in rects]
        )
        self.environment = env[0] if env else None
        self.env_kind = 0
        self.env_texture = np.zeros((1, 2, 3))
        self.env_cdf_rows = np.ones(1)
        self.env_cdf_cells = np.ones((1, 1))
        if env and env[0].is_constant:
            self.env_kind = 1
            colors.append(env[0].radiance * env[0].scale)
        elif env:
            self.env_kind = 2
            self.env_texture = np.ascontiguousarray(env[0].texture, np.float64)
            self.env_cdf_rows, self.env_cdf_cells = _env_distribution(self.env_texture)
            colors.extend(np.eye(3))
        self.colors = np.asarray(colors, np.float64).reshape(-1, 3)

    @property
    def has_delta(self) -> bool:
        return len(self.directions) + len(self.positions) > 0

    @property
    def n_slots(self) -> int:
        return len(self.colors)

    @property
    def env_slot(self) -> int:
        return len(self.directions) + len(self.positions) + len(self.spheres) + len(self.rects)

    def arrays(self):
        """The walkers' arguments, in their order."""
        return (
            self.directions, self.positions, self.spheres, self.rects, self.env_kind, self.env_texture,
            self.env_cdf_rows, self.env_cdf_cells,
        )  # fmt: skip

    def background(self, camera, rng: np.random.Generator, n_rays: int = 16) -> np.ndarray:
        """(H * W, 3) the radiance of each pixel where it misses the object: the environment and
        any lamp in view, over ``n_rays`` jittered rays per pixel (exact for a constant)."""
        height, width = camera.height, camera.width
        out = np.zeros((height * width, 3))
        if self.env_kind == 1 and not (len(self.spheres) or len(self.rects)):
            out[:] = self.colors[self.env_slot]
            return out
        if self.env_kind == 0 and not (len(self.spheres) or len(self.rects)):
            return out
        left, up, forward = camera.frame()
        tan_half = np.tan(np.radians(camera.fov_deg) / 2)
        rows, cols = np.divmod(np.repeat(np.arange(height * width), n_rays), width)
        x = (1 - 2 * (cols + rng.random(len(cols))) / width) * tan_half
        y = (1 - 2 * (rows + rng.random(len(rows))) / height) * tan_half * height / width
        d = x[:, None] * left + y[:, None] * up + forward
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        origins = np.broadcast_to(camera.origin, d.shape)
        radiance = np.zeros((len(d), 3))
        if self.environment is not None:
            radiance += self.environment.eval(d)
        nearest = np.full(len(d), np.inf)
        base = len(self.directions) + len(self.positions)
        for j, sphere in enumerate(self.spheres):
            t = SphereLight(sphere[:3], sphere[3], 1.0).distance(origins, d)
            closer = t < nearest
            nearest[closer] = t[closer]
            radiance[closer] = self.colors[base + j]
        for j, rect in enumerate(self.rects):
            t = RectLight(rect[:3], rect[3:6], rect[6:9], 1.0).distance(origins, d)
            closer = t < nearest
            nearest[closer] = t[closer]
            front = (d[closer] @ rect[9:12]) < 0
            radiance[closer] = np.where(front[:, None], self.colors[base + len(self.spheres) + j], 0.0)
        return radiance.reshape(height * width, n_rays, 3).mean(axis=1)


def _env_distribution(texture):
    """Cumulative sums (rows (H - 1,), cells within each row (H - 1, W)) of the sampling weights of
    the map's bilinear cells: the largest corner luminance times the cell's solid angle."""
    lum = texture @ _LUMINANCE  # (H, W + 1)
    height = texture.shape[0]
    corners = np.maximum(np.maximum(lum[:-1, :-1], lum[:-1, 1:]), np.maximum(lum[1:, :-1], lum[1:, 1:]))
    edges = np.linspace(0.0, np.pi, height)
    solid = np.cos(edges[:-1]) - np.cos(edges[1:])  # per unit of phi, (H - 1,)
    weights = corners * solid[:, None]
    if not np.any(weights > 0):  # a black map: uniform (never sampled with a zero weight)
        weights = np.broadcast_to(solid[:, None], weights.shape).copy()
    row_sums = weights.sum(axis=1)
    cdf_rows = np.cumsum(row_sums) / row_sums.sum()
    cdf_cells = np.cumsum(weights, axis=1) / np.maximum(row_sums[:, None], 1e-300)
    return np.ascontiguousarray(cdf_rows), np.ascontiguousarray(cdf_cells)


# ---------------------------------------------------------------- numba helpers of the walkers


@numba.njit(cache=True)
def power_heuristic(a, b):
    """a^2 / (a^2 + b^2) (0 where both are 0)."""
    a2, b2 = a * a, b * b
    return a2 / (a2 + b2) if a2 + b2 > 0.0 else 0.0


@numba.njit(cache=True)
def nearest_lamp(x, y, z, dx, dy, dz, spheres, rects):
    """(distance, lamp index, front) of the first lamp along the unit ray (inf, -1 if none);
    lamps are numbered spheres first, then rectangles; ``front``: the ray meets a rectangle's
    emitting side (always True for a sphere)."""
    best = np.inf
    index = -1
    front = False
    for j in range(spheres.shape[0]):
        ox, oy, oz = x - spheres[j, 0], y - spheres[j, 1], z - spheres[j, 2]
        b = ox * dx + oy * dy + oz * dz
        c = ox * ox + oy * oy + oz * oz - spheres[j, 3] * spheres[j, 3]
        disc = b * b - c
        if disc >= 0.0 and c > 0.0:
            t = -b - np.sqrt(disc)
            if 0.0 < t < best:
                best, index, front = t, j, True
    for j in range(rects.shape[0]):
        nx, ny, nz = rects[j, 9], rects[j, 10], rects[j, 11]
        denom = dx * nx + dy * ny + dz * nz
        if denom == 0.0:
            continue
        t = ((rects[j, 0] - x) * nx + (rects[j, 1] - y) * ny + (rects[j, 2] - z) * nz) / denom
        if not (0.0 < t < best):
            continue
        hx, hy, hz = x + t * dx - rects[j, 0], y + t * dy - rects[j, 1], z + t * dz - rects[j, 2]
        uu = rects[j, 3] ** 2 + rects[j, 4] ** 2 + rects[j, 5] ** 2
        vv = rects[j, 6] ** 2 + rects[j, 7] ** 2 + rects[j, 8] ** 2
        s = (hx * rects[j, 3] + hy * rects[j, 4] + hz * rects[j, 5]) / uu
        q = (hx * rects[j, 6] + hy * rects[j, 7] + hz * rects[j, 8]) / vv
        if abs(s) <= 1.0 and abs(q) <= 1.0:
            best, index, front = t, spheres.shape[0] + j, denom < 0.0
    return best, index, front


@numba.njit(cache=True)
def sphere_cone_pdf(x, y, z, sphere):
    """The solid-angle density of :func:`sample_sphere` from (x, y, z): uniform over the cone the
    sphere subtends, 1 / (2 pi (1 - cos theta_max))."""
    ox, oy, oz = sphere[0] - x, sphere[1] - y, sphere[2] - z
    d2 = ox * ox + oy * oy + oz * oz
    sin2 = min(sphere[3] * sphere[3] / d2, 1.0)
    one_minus_cos = sin2 / (1.0 + np.sqrt(1.0 - sin2))  # 1 - cos, without cancellation
    return 1.0 / (2.0 * np.pi * one_minus_cos)


@numba.njit(cache=True)
def orthonormal_frame(x, y, z):
    """Two unit vectors completing the unit vector (x, y, z) to an orthonormal frame (Duff et al. 2017)."""
    sign = 1.0 if z >= 0.0 else -1.0
    a = -1.0 / (sign + z)
    b = x * y * a
    return 1.0 + sign * x * x * a, sign * b, -sign * x, b, sign + y * y * a, -y


@numba.njit(cache=True)
def sample_lamp(x, y, z, spheres, rects, j, u1, u2):
    """A direction from (x, y, z) towards lamp ``j`` (the spheres first, then the rectangles):
    (dx, dy, dz, distance, solid-angle pdf)."""
    if j < spheres.shape[0]:
        return sample_sphere(x, y, z, spheres[j], u1, u2)
    return sample_rect(x, y, z, rects[j - spheres.shape[0]], u1, u2)


@numba.njit(cache=True)
def sample_sphere(x, y, z, sphere, u1, u2):
    """A direction toward the sphere, uniform over the cone it subtends from (x, y, z) (outside
    it; pbrt-v4 Sphere::Sample): (dx, dy, dz, distance to its surface, density 1/sr)."""
    ox, oy, oz = sphere[0] - x, sphere[1] - y, sphere[2] - z
    d2 = ox * ox + oy * oy + oz * oz
    dc = np.sqrt(d2)
    ax, ay, az = ox / dc, oy / dc, oz / dc
    sin2 = min(sphere[3] * sphere[3] / d2, 1.0)
    one_minus_cos_max = sin2 / (1.0 + np.sqrt(1.0 - sin2))
    one_minus_cos = u1 * one_minus_cos_max
    cos_t = 1.0 - one_minus_cos
    sin_t = np.sqrt(max(0.0, one_minus_cos * (2.0 - one_minus_cos)))
    phi = 2.0 * np.pi * u2
    tx, ty, tz, bx, by, bz = orthonormal_frame(ax, ay, az)
    c, s = sin_t * np.cos(phi), sin_t * np.sin(phi)
    dx = c * tx + s * bx + cos_t * ax
    dy = c * ty + s * by + cos_t * ay
    dz = c * tz + s * bz + cos_t * az
    # distance to the near intersection (clamped to the tangent point at the cone's edge)
    proj = dx * ox + dy * oy + dz * oz
    disc = max(0.0, proj * proj - (d2 - sphere[3] * sphere[3]))
    distance = proj - np.sqrt(disc)
    return dx, dy, dz, distance, 1.0 / (2.0 * np.pi * one_minus_cos_max)


@numba.njit(cache=True)
def rect_pdf(x, y, z, hx, hy, hz, rect):
    """The solid-angle density of :func:`sample_rect` for the direction from (x, y, z) to the
    rectangle's point (hx, hy, hz): distance^2 / (area |cos|) (0 behind the rectangle)."""
    lx, ly, lz = hx - x, hy - y, hz - z
    d2 = lx * lx + ly * ly + lz * lz
    dist = np.sqrt(d2)
    cos_l = -(lx * rect[9] + ly * rect[10] + lz * rect[11]) / dist
    if cos_l <= 0.0:
        return 0.0
    area = 4.0 * np.sqrt(
        (rect[3] ** 2 + rect[4] ** 2 + rect[5] ** 2) * (rect[6] ** 2 + rect[7] ** 2 + rect[8] ** 2)
    )
    return d2 / (area * cos_l)


@numba.njit(cache=True)
def sample_rect(x, y, z, rect, u1, u2):
    """A point uniform over the rectangle as a direction from (x, y, z): (dx, dy, dz, distance,
    density 1/sr; 0 when (x, y, z) is behind its emitting side)."""
    s, q = 2.0 * u1 - 1.0, 2.0 * u2 - 1.0
    hx = rect[0] + s * rect[3] + q * rect[6]
    hy = rect[1] + s * rect[4] + q * rect[7]
    hz = rect[2] + s * rect[5] + q * rect[8]
    lx, ly, lz = hx - x, hy - y, hz - z
    dist = np.sqrt(lx * lx + ly * ly + lz * lz)
    return lx / dist, ly / dist, lz / dist, dist, rect_pdf(x, y, z, hx, hy, hz, rect)


@numba.njit(cache=True)
def env_eval(texture, dx, dy, dz):
    """The map's RGB radiance from direction (dx, dy, dz): Mitsuba 3's bilinear lookup (see
    :meth:`bssrdf_jax.EnvironmentLight.eval`)."""
    height, width = texture.shape[0], texture.shape[1] - 1
    u = np.arctan2(dx, -dz) / (2.0 * np.pi)
    v = np.arccos(min(1.0, max(-1.0, dy))) / np.pi
    x = u - 0.5 / width
    x = (x - np.floor(x)) * width
    yy = v * (height - 1)
    col = min(int(np.floor(x)), width - 1)
    row = min(int(np.floor(yy)), height - 2)
    fx, fy = x - col, yy - row
    r = np.empty(3)
    for c in range(3):
        top = texture[row, col, c] * (1.0 - fx) + texture[row, col + 1, c] * fx
        bottom = texture[row + 1, col, c] * (1.0 - fx) + texture[row + 1, col + 1, c] * fx
        r[c] = top * (1.0 - fy) + bottom * fy
    return r


@numba.njit(cache=True)
def env_pdf(cdf_rows, cdf_cells, dx, dy, dz):
    """The solid-angle density of :func:`env_sample` in direction (dx, dy, dz)."""
    rows = cdf_rows.shape[0]
    width = cdf_cells.shape[1]
    u = np.arctan2(dx, -dz) / (2.0 * np.pi)
    v = np.arccos(min(1.0, max(-1.0, dy))) / np.pi
    x = u - 0.5 / width
    x = (x - np.floor(x)) * width
    col = min(int(np.floor(x)), width - 1)
    row = min(int(np.floor(v * rows)), rows - 1)
    p_row = cdf_rows[row] - (cdf_rows[row - 1] if row > 0 else 0.0)
    p_cell = cdf_cells[row, col] - (cdf_cells[row, col - 1] if col > 0 else 0.0)
    sin_t = np.sqrt(max(0.0, 1.0 - dy * dy))
    if sin_t <= 0.0:
        return 0.0
    # uniform within the cell in (u, v), whose extent is (1 / W, 1 / (H - 1)): d omega = 2 pi^2 sin
    return p_row * p_cell * width * rows / (2.0 * np.pi * np.pi * sin_t)


@numba.njit(cache=True)
def env_sample(cdf_rows, cdf_cells, u1, u2, u3, u4):
    """A direction from the map's piecewise-constant distribution: (dx, dy, dz, density 1/sr)."""
    rows = cdf_rows.shape[0]
    width = cdf_cells.shape[1]
    row = min(np.searchsorted(cdf_rows, u1, side="right"), rows - 1)
    col = min(np.searchsorted(cdf_cells[row], u2, side="right"), width - 1)
    u = (col + u3 + 0.5) / width
    v = (row + u4) / rows
    theta, phi = v * np.pi, u * 2.0 * np.pi
    st = np.sin(theta)
    dx, dy, dz = np.sin(phi) * st, np.cos(theta), -np.cos(phi) * st
    return dx, dy, dz, env_pdf(cdf_rows, cdf_cells, dx, dy, dz)


@numba.njit(cache=True)
def lamp_area_pdf(spheres, rects, j):
    """The area density (1/mm^2) of :func:`sample_lamp_area` on lamp ``j``: one over its area."""
    if j < spheres.shape[0]:
        r = spheres[j, 3]
        return 1.0 / (4.0 * np.pi * r * r)
    rect = rects[j - spheres.shape[0]]
    return 1.0 / (
        4.0
        * np.sqrt((rect[3] ** 2 + rect[4] ** 2 + rect[5] ** 2) * (rect[6] ** 2 + rect[7] ** 2 + rect[8] ** 2))
    )


@numba.njit(cache=True)
def sample_lamp_area(spheres, rects, j, u1, u2):
    """A point uniform over lamp ``j``'s area (a sphere's whole surface, a rectangle's emitting
    face): (point (3), its unit normal on the emitting side (3), area density 1/mm^2), for
    connections that cannot aim at the lamp from the vertex (through a refracting boundary)."""
    if j < spheres.shape[0]:
        cz = 1.0 - 2.0 * u1
        sz = np.sqrt(max(0.0, 1.0 - cz * cz))
        phi = 2.0 * np.pi * u2
        nx, ny, nz = sz * np.cos(phi), sz * np.sin(phi), cz
        r = spheres[j, 3]
        return (
            spheres[j, 0] + r * nx, spheres[j, 1] + r * ny, spheres[j, 2] + r * nz, nx, ny, nz,
            lamp_area_pdf(spheres, rects, j),
        )  # fmt: skip
    rect = rects[j - spheres.shape[0]]
    s, q = 2.0 * u1 - 1.0, 2.0 * u2 - 1.0
    return (
        rect[0] + s * rect[3] + q * rect[6], rect[1] + s * rect[4] + q * rect[7],
        rect[2] + s * rect[5] + q * rect[8], rect[9], rect[10], rect[11], lamp_area_pdf(spheres, rects, j),
    )  # fmt: skip


@numba.njit(cache=True)
def lamp_cosine(spheres, rects, j, hx, hy, hz, dx, dy, dz):
    """The cosine at lamp ``j``'s point (hx, hy, hz) between its emitting normal and the reversed
    unit ray (dx, dy, dz) that met it."""
    if j < spheres.shape[0]:
        r = spheres[j, 3]
        nx, ny, nz = (hx - spheres[j, 0]) / r, (hy - spheres[j, 1]) / r, (hz - spheres[j, 2]) / r
    else:
        rect = rects[j - spheres.shape[0]]
        nx, ny, nz = rect[9], rect[10], rect[11]
    return -(dx * nx + dy * ny + dz * nz)
