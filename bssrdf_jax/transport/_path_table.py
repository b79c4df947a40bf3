"""Exact transport in the object's own shape: per-pixel path tables, evaluated in JAX.

While a material is fitted the mesh, camera and lights are fixed; only sigma_a, sigma_s move
(g and eta are fixed per table).  :func:`trace_paths` walks camera paths through the mesh
(:mod:`._walk`: every scattering order, HG phase, next-event connections) once per extinction
node sigma_t^(j) of a log-spaced ladder, and tallies each pixel on a grid of albedos
(uniform in s = -ln(1 - albedo) from 0 to the walk's top albedo alpha0) by reweighting each path
by (albedo / alpha0)^n: exact at every grid point.  :class:`PathTable` is that (sigma_t, s) grid
of images, with the Monte Carlo variance of every entry, evaluated between nodes by C^2 bicubic
splines (interpax ``cubic2``) in (ln sigma_t, s): pure JAX, differentiable in sigma_a and
sigma_s, deterministic.  The ladder's nodes share their random numbers, so most of the noise is
smooth in sigma_t; the rest (a flight that leaves the object at one extinction scatters at the
next) would put wiggles in the spline with local minima in a fit's likelihood, so by default each
entry's node values are first replaced by their least-squares cubic spline in ln sigma_t with few
pieces (:func:`sigma_t_smoothing`).  The three channels read the same table (the lights' colours
multiply).

Supported: any closed mesh with directional, point, area (sphere, rectangle) and environment
lights (constant or a map).  At eta = 1 (index-matched) they are connected by next-event
estimation with MIS; at eta != 1 (a smooth dielectric boundary: Fresnel reflection and
refraction, total internal reflection) by refracted next-event connections through the boundary's
flat facets (:mod:`._connect`), area lamps and maps combined by MIS with the paths that refract
out and hit them.  A layered object's walk reaches delta lights only through index-matched
interfaces.  Units: mm, mm^-1.
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import interpax
import jax
import jax.numpy as jnp
import numpy as np

from ..physics._material import Material, _is_traced
from ..scene._layered import LayeredScene
from ..scene._prepare import pixel_mask
from ..scene._scene import Scene
from ._bvh import build_bvh
from ._connect import Facets
from ._dispatch import pixel_chunks, run_tasks
from ._emitters import Emitters
from ._layered_walk import walk_layered_pixels
from ._pixel_variance import neighbourhood_variance
from ._walk import walk_pixels

__all__ = [
    "PathTable",
    "ladder_nodes",
    "pool_tables",
    "render_direct",
    "retrace_paths",
    "sigma_t_smoothing",
    "trace_paths",
    "walk_direct",
]

DEFAULT_SIGMA_T_RATIO = 1.25  # neighbouring extinction nodes (measured: docs/validation.md)
DEFAULT_ALBEDO_NODES = 48
DEFAULT_SPP = 256
DEFAULT_RELATIVE_STD = 0.05  # what max_spp refines a pixel's estimate towards
DEFAULT_VARIANCE_WINDOW = (
    1  # pixels per side whose relative variance an entry's shares (opt-in: docs/validation.md)
)
# the longest piece of the smoothing spline in sigma_t: a single cubic over a factor 5.5 left a
# squared bias below 0.016 of a 1,024-path node's variance (32 px marble cube behind eta = 1.5,
# two seeds' residuals multiplied; an experiment of stop 29, not a committed script)
SMOOTHING_PIECE_RATIO = 6.0


class PathTable(eqx.Module):
    """Per-pixel images of one scene on a (sigma_t, albedo) grid (a pytree; P pixels, S light slots).

    Attributes:
        image: interpax ``Interpolator2D`` over (ln sigma_t, s) of the (J, K, C * P * S) table.
        variance: (J, K, C * P * S) the variance of each entry's Monte Carlo mean.
        light_color: (S, 3) RGB of each light slot (irradiance, intensity or radiance).
        pixel_index: (P,) rows of the flattened (height * width) image.
        background: (3,) or (H * W, 3) radiance of pixels that miss the object (the
            environment's, and any lamp in view).
        log_sigma_t: (J,) ln of the extinction nodes (mm^-1); s_nodes: (K,) albedo nodes in s.
        alpha0: the top albedo walked; g, eta: the fixed phase asymmetry and index.
        stats: settings and cost of the trace (spp, events, seconds, leaks, cut paths).
        n_channels: C, 1 (every channel reads the same table) or 3 (one per channel: a layered
            scene whose fixed regions are coloured).
        region: for a :class:`bssrdf_jax.LayeredScene`, the region whose material the table
            varies (the others are the scene's); None for a single mesh.
    """

    image: interpax.Interpolator2D
    variance: jax.Array
    light_color: jax.Array
    pixel_index: jax.Array
    background: jax.Array
    log_sigma_t: tuple = eqx.field(static=True)
    s_nodes: tuple = eqx.field(static=True)
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    n_pixels: int = eqx.field(static=True)
    alpha0: float = eqx.field(static=True)
    g: float = eqx.field(static=True)
    eta: float = eqx.field(static=True)
    stats: tuple = eqx.field(static=True)
    # 1: the channels share the table (their own coefficients only move along it); 3: one table
    # per channel (a layered object whose fixed regions differ between channels)
    n_channels: int = eqx.field(static=True, default=1)
    region: str | None = eqx.field(static=True, default=None)  # a layered scene's free region

    @property
    def sigma_t_range(self) -> tuple[float, float]:
        """(lowest, highest) extinction node, mm^-1."""
        return float(np.exp(self.log_sigma_t[0])), float(np.exp(self.log_sigma_t[-1]))

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: the pixels the table holds."""
        return pixel_mask(self.pixel_index, self.height, self.width)

    def stats_dict(self) -> dict:
        return dict(self.stats)

    def check_material(self, material: Material) -> None:
        """Raise ``ValueError`` (before any tracing of the evaluation) if ``material`` is outside
        the table: its sigma_t outside the ladder, its albedo above alpha0, another g or eta."""
        sigma_t = np.asarray(material.sigma_t, np.float64)
        albedo = np.asarray(material.albedo, np.float64)
        lo, hi = self.sigma_t_range
        if np.any(sigma_t < lo * (1 - 1e-6)) or np.any(sigma_t > hi * (1 + 1e-6)):
            raise ValueError(
                f"material sigma_t {sigma_t.tolist()} mm^-1 is outside this path table's ladder "
                f"[{lo:.4g}, {hi:.4g}] mm^-1: trace a ladder that covers it (trace_paths(..., "
                "sigma_t_range=...))"
            )
        if np.any(albedo > self.alpha0 * (1 + 1e-7)):
            raise ValueError(
                f"material albedo {albedo.tolist()} exceeds the table's top albedo alpha0 = "
                f"{self.alpha0} (sigma_a too small for it): trace with a higher alpha0"
            )
        if np.ptp(np.asarray(material.g)) > 0 or abs(float(np.asarray(material.g)[0]) - self.g) > 1e-6:
            raise ValueError(
                f"material g {np.asarray(material.g).tolist()} differs from the table's g = {self.g}"
            )
        if np.any(np.abs(np.asarray(material.eta) - self.eta) > 1e-6):
            raise ValueError(
                f"material eta {np.asarray(material.eta).tolist()} differs from the table's eta = {self.eta}"
            )

    def _coordinates(self, material: Material):
        # s = -ln(1 - albedo) = ln(sigma_t / sigma_a): exact for tiny sigma_a
        log_sigma_t = jnp.log(material.sigma_t)
        s = log_sigma_t - jnp.log(material.sigma_a)
        return log_sigma_t, s

    def _inside(self, log_sigma_t, s):
        tol = 1e-6
        return (
            (log_sigma_t >= self.log_sigma_t[0] - tol)
            & (log_sigma_t <= self.log_sigma_t[-1] + tol)
            & (s <= self.s_nodes[-1] + tol)
        )

    def render_pixels(self, material: Material, check: bool = True):
        """Radiance of the table's pixels, (P, 3).

        Args:
            material: sigma_a, sigma_s (mm^-1); its g and eta must be the table's.
            check: refuse a material outside the table (a ``ValueError`` when its values are
                concrete, a runtime error under ``jit``).  ``False`` extrapolates the splines
                (what a solver's trial steps may need; check the optimum afterwards).
        """
        if check and not _is_traced(material.sigma_a):
            self.check_material(material)
        log_sigma_t, s = self._coordinates(material)
        if check and _is_traced(material.sigma_a):  # (checked above when concrete)
            log_sigma_t = eqx.error_if(
                log_sigma_t,
                ~jnp.all(self._inside(log_sigma_t, s)),
                "material outside the path table (sigma_t outside the ladder or albedo above alpha0)",
            )
        channels = []
        for c in range(3):
            values = self._channel(self.image(log_sigma_t[c], s[c]), c)  # (P, S)
            channels.append(values @ self.light_color[:, c])
        return jnp.stack(channels, axis=-1)

    def _channel(self, flat, c):
        """Channel ``c``'s (P, S) block of a flat (C * P * S,) table row."""
        block = flat.reshape(self.n_channels, self.n_pixels, -1)
        return block[c if self.n_channels == 3 else 0]

    def pixel_variance(self, material: Material):
        """Monte Carlo variance of :meth:`render_pixels` (P, 3).

        The entries' errors are taken as fully correlated along the ladder (neighbouring nodes
        reweight mostly the same paths: measured correlation 0.78-0.93 on the 64 px marble cube
        behind eta = 1.5, 0.93-0.97 on skin1,
        and the smoothing in sigma_t keeps only the smooth part), so the spline's std is the
        spline of the nodes' stds; along s (the albedo nodes reweight the same paths) the std
        is interpolated linearly.  Independent nodes would halve the variance halfway
        between two nodes, a dip that is not there.  The channels' errors are correlated (they
        share paths) and so are the light slots'; both are treated as independent here.
        """
        log_sigma_t, s = self._coordinates(material)
        x = jnp.asarray(self.log_sigma_t, log_sigma_t.dtype)
        y = jnp.asarray(self.s_nodes, log_sigma_t.dtype)
        identity = jnp.eye(len(self.log_sigma_t), dtype=log_sigma_t.dtype)
        channels = []
        for c in range(3):
            weights = interpax.interp1d(log_sigma_t[c], x, identity, method="cubic2", extrap=True)  # (J,)
            per_node = interpax.interp1d(  # (J, C * P * S) stds at s
                s[c], y, jnp.moveaxis(jnp.sqrt(self.variance), 1, 0), method="linear", extrap=True
            )
            std = jnp.tensordot(weights, per_node, axes=1)
            channels.append(self._channel(std**2, c) @ (self.light_color[:, c] ** 2))
        return jnp.stack(channels, axis=-1)

    def render(self, material: Material, check: bool = True):
        """The image (H, W, 3): the table's pixels, the background elsewhere."""
        values = self.render_pixels(material, check)
        flat = jnp.broadcast_to(self.background.astype(values.dtype), (self.height * self.width, 3))
        flat = flat.at[self.pixel_index].set(values)
        return flat.reshape(self.height, self.width, 3)


def ladder_nodes(low: float, high: float, ratio: float) -> np.ndarray:
    """Log-spaced extinction nodes (mm^-1) covering [low, high], neighbours at most ``ratio`` apart
    (at least 4 nodes: the C^2 spline needs them)."""
    if not (0 < low < high) or not ratio > 1:
        raise ValueError(f"a sigma_t ladder needs 0 < low < high and ratio > 1, got {low}, {high}, {ratio}")
    count = max(4, int(np.ceil(np.log(high / low) / np.log(ratio) - 1e-9)) + 1)
    return np.geomspace(low, high, count)


def sigma_t_smoothing(log_sigma_t) -> np.ndarray:
    """(J, J) H: a ladder's node values f (along its first axis) smoothed to H f, their
    least-squares cubic spline in ln sigma_t with pieces at most ``SMOOTHING_PIECE_RATIO`` long in
    sigma_t (one cubic for the default ladder of a factor 4-6); the identity when the spline would
    have as many coefficients as there are nodes.

    Why: the nodes' noise is mostly shared (the same random numbers), and the part that is not
    puts wiggles into an interpolating spline, which a weakly constrained fit falls into: on the
    64 px marble cube behind eta = 1.5, Levenberg-Marquardt from the truth and from a biased
    start ended 13-33% apart in sigma_s on the raw table and at the same optimum on the smoothed
    one.  The smoothing's own bias there was below 0.13 of a 1,024-path node's std.
    """
    from scipy.interpolate import BSpline

    x = np.asarray(log_sigma_t, np.float64)
    pieces = max(1, int(np.ceil((x[-1] - x[0]) / np.log(SMOOTHING_PIECE_RATIO) - 1e-9)))
    if pieces + 3 >= len(x):
        return np.eye(len(x))
    knots = np.concatenate([[x[0]] * 4, np.linspace(x[0], x[-1], pieces + 1)[1:-1], [x[-1]] * 4])
    basis = BSpline.design_matrix(np.clip(x, x[0], x[-1]), knots, 3).toarray()  # (J, pieces + 3)
    return basis @ np.linalg.pinv(basis)


def pooled_stats(tables, counts) -> tuple:
    """The first table's stats with ``counts`` (and the trace seconds) summed over ``tables``
    and their seeds listed (``pooled_seeds``): the stats of a pooled table."""
    everyone = [t.stats_dict() for t in tables]
    stats = dict(everyone[0])
    for name in counts:
        stats[name] = sum(int(d[name]) for d in everyone)
    stats["trace_seconds"] = sum(float(d["trace_seconds"]) for d in everyone)
    stats["pooled_seeds"] = tuple(int(d["seed"]) for d in everyone)
    return tuple(stats.items())


def pool_tables(tables) -> PathTable:
    """Independent path tables of one scene and ladder (e.g. :func:`retrace_paths` draws) pooled
    into one: the mean of their entries, whose variance is the mean variance over N.

    N tables pooled hold N times the paths: besides the noise (1 / sqrt(N)), this divides by N the
    bias that a table's noise puts into a fit (see :func:`fitting.fit_own_shape`).
    Raises ``ValueError`` unless every table has the same pixels, ladder, albedo grid, top albedo,
    g, eta, lights and region.
    """
    tables = list(tables)
    if not tables or not all(isinstance(t, PathTable) for t in tables):
        raise TypeError("pool_tables needs a non-empty list of bssrdf_jax.PathTable")
    first = tables[0]
    for k, t in enumerate(tables[1:], start=1):
        same = (
            t.log_sigma_t == first.log_sigma_t
            and t.s_nodes == first.s_nodes
            and (t.height, t.width, t.n_pixels, t.n_channels)
            == (first.height, first.width, first.n_pixels, first.n_channels)
            and (t.alpha0, t.g, t.eta, t.region) == (first.alpha0, first.g, first.eta, first.region)
            and np.array_equal(np.asarray(t.pixel_index), np.asarray(first.pixel_index))
            and np.array_equal(np.asarray(t.light_color), np.asarray(first.light_color))
        )
        if not same:
            raise ValueError(
                f"pool_tables: table {k} differs from table 0 in its pixels, ladder, albedo grid, "
                "alpha0, g, eta, lights or region (pool only re-traces of one table)"
            )
    n = len(tables)
    mean = sum(t.image.f for t in tables) / n
    variance = sum(t.variance for t in tables) / n**2
    adaptive = first.stats_dict().get("max_spp") is not None
    stats = pooled_stats(tables, ("spp", "paths") + (("max_spp",) if adaptive else ()))
    image = interpax.Interpolator2D(first.image.x, first.image.y, mean, method="cubic2", extrap=True)
    return dataclasses.replace(first, image=image, variance=variance, stats=stats)


def _pixels_of_object(mesh, camera) -> np.ndarray:
    """Rows of the pixels whose footprint may see the object: centre-ray hits and their neighbours."""
    origins, directions = camera.rays()
    hit = mesh.ray.intersects_any(origins, directions).reshape(camera.height, camera.width)
    grown = hit.copy()
    grown[1:] |= hit[:-1]
    grown[:-1] |= hit[1:]
    grown[:, 1:] |= grown[:, :-1].copy()
    grown[:, :-1] |= grown[:, 1:].copy()
    return np.flatnonzero(grown.reshape(-1))


def _emitters(scene, delta_reachable: bool, why: str = "") -> Emitters:
    """The scene's lights for the walk, refusing delta lights where no path can reach them."""
    emitters = Emitters(scene.lights)
    if not delta_reachable and emitters.has_delta:
        raise ValueError(
            "a directional or point light cannot be reached through a smooth dielectric boundary "
            f"{why}: light the scene with an EnvironmentLight, a SphereLight or a RectLight, or make "
            "the boundary index-matched (eta = 1)"
        )
    return emitters


def _background(emitters: Emitters, camera, seed: int) -> np.ndarray:
    """(3,) for a scene whose background is uniform, else (H * W, 3) (see Emitters.background)."""
    image = emitters.background(camera, np.random.default_rng([int(seed), 7]))
    return image[0] if np.all(image == image[:1]) else image


class _WalkerBase:
    emitters: Emitters

    def background(self, camera, seed: int) -> np.ndarray:
        return _background(self.emitters, camera, seed)


class _Walker(_WalkerBase):
    """The material-independent set-up of a scene's walks: BVH, pixels, camera frame, lights."""

    def __init__(self, scene: Scene, eta: float = 1.0, connections: bool = True):
        self.emitters = _emitters(
            scene, eta == 1.0 or connections, "without refracted connections (connections=False)"
        )
        self.colors = self.emitters.colors
        self.eta = float(eta)
        self.connections = bool(connections)
        self.bvh = build_bvh(scene.mesh.vertices, scene.mesh.faces)
        self.facets = Facets(self.bvh.v0, self.bvh.e1, self.bvh.e2)
        self.rows = _pixels_of_object(scene.mesh, scene.camera).astype(np.int64)
        self.camera = _camera_arguments(scene.camera)
        # the step past a crossed surface, far below any feature of the mesh
        self.eps = 1e-7 * float(np.linalg.norm(scene.mesh.bounds[1] - scene.mesh.bounds[0]))
        self.stop = np.zeros(1, np.int64)  # set by run_tasks when its caller is interrupted

    def walk(self, rows, spp, seed, sigma_t, alpha0, g, ratios, max_scatter, first_sample=0, channel=0):
        return walk_pixels(
            rows, *self.camera, int(spp), int(first_sample), int(seed), float(sigma_t), float(alpha0),
            float(g), self.eta, ratios, *self.emitters.arrays(), self.eps, int(max_scatter), *self.bvh.arrays(),
            *self.facets.arrays(), self.connections, self.stop,
        )  # fmt: skip


def _camera_arguments(cam):
    return (cam.width, cam.height, cam.origin, *cam.frame(), float(np.tan(np.radians(cam.fov_deg) / 2)))


class _LayeredWalker(_WalkerBase):
    """The same for a :class:`LayeredScene` with one or two free regions: every region's faces in
    one BVH, labelled with the regions on their two sides; the fixed regions' coefficients per
    channel (``n_channels`` 1 when they are grey)."""

    def __init__(self, scene: LayeredScene, region):
        matched = all(
            r.eta == (1.0 if r.inside is None else scene.region(r.inside).eta) for r in scene.regions
        )
        self.emitters = _emitters(
            scene, matched, "of a layered object (its walk has no refracted connections yet)"
        )
        self.colors = self.emitters.colors
        self.nee = bool(matched)
        names = scene.names
        free = (region,) if isinstance(region, str) else tuple(region)
        for name in free:
            if name not in names:
                raise ValueError(f"region must name one of the scene's regions {names}, got {name!r}")
        index = {name: i + 1 for i, name in enumerate(names)}  # 0: the air around the object
        self.free_regions = tuple(index[name] for name in free)
        vertices, faces, inner, outer = [], [], [], []
        offset = 0
        for r in scene.regions:
            vertices.append(np.asarray(r.mesh.vertices, np.float64))
            faces.append(np.asarray(r.mesh.faces) + offset)
            offset += len(r.mesh.vertices)
            inner.append(np.full(len(r.mesh.faces), index[r.name], np.int64))
            outer.append(np.full(len(r.mesh.faces), 0 if r.inside is None else index[r.inside], np.int64))
        vertices, faces = np.concatenate(vertices), np.concatenate(faces)
        self.bvh, order = build_bvh(vertices, faces, return_order=True)
        self.face_inner = np.ascontiguousarray(np.concatenate(inner)[order])
        self.face_outer = np.ascontiguousarray(np.concatenate(outer)[order])
        outer_mesh = scene.outer_mesh
        self.rows = _pixels_of_object(outer_mesh, scene.camera).astype(np.int64)
        self.camera = _camera_arguments(scene.camera)
        self.eps = 1e-7 * float(np.linalg.norm(outer_mesh.bounds[1] - outer_mesh.bounds[0]))
        self.stop = np.zeros(1, np.int64)
        n = len(names) + 1
        self.eta = np.ones(n)
        self.g = np.zeros(n)
        sigma_t = np.zeros((3, n))
        albedo = np.zeros((3, n))
        for r in scene.regions:
            i = index[r.name]
            self.eta[i] = r.eta
            if r.medium is not None:
                self.g[i] = float(np.asarray(r.medium.g, np.float64)[0])
                sigma_t[:, i] = np.asarray(r.medium.sigma_t, np.float64)
                albedo[:, i] = np.asarray(r.medium.albedo, np.float64)
        fixed = ~np.isin(np.arange(n), self.free_regions)
        grey = np.all(np.ptp(sigma_t[:, fixed], axis=0) == 0) and np.all(
            np.ptp(albedo[:, fixed], axis=0) == 0
        )
        self.n_channels = 1 if grey else 3
        self.sigma_t, self.albedo = sigma_t[: self.n_channels], albedo[: self.n_channels]

    def walk(self, rows, spp, seed, sigma_t, alpha0, g, ratios, max_scatter, first_sample=0, channel=0):
        sums, squares, *rest = self.walk_joint(
            rows, spp, seed, (sigma_t,), (alpha0,), (g,), (ratios,), max_scatter, first_sample, channel
        )
        return (sums[..., 0], squares[..., 0], *rest)

    def walk_joint(self, rows, spp, seed, sigma_t, alpha0, g, ratios, max_scatter, first_sample=0, channel=0):
        """The walk with each free region's (sigma_t, alpha0, g, ratios) given per region in
        ``self.free_regions`` order: sums (P, S, K1, K2)."""
        sigma_t_regions = self.sigma_t[channel].copy()
        albedo_regions = self.albedo[channel].copy()
        g_regions = self.g.copy()
        for i, index in enumerate(self.free_regions):
            sigma_t_regions[index], albedo_regions[index], g_regions[index] = sigma_t[i], alpha0[i], g[i]
        first = self.free_regions[0] if self.free_regions else -1
        ratios1 = ratios[0] if self.free_regions else np.ones(1)
        second = self.free_regions[1] if len(self.free_regions) == 2 else -1
        ratios2 = ratios[1] if len(self.free_regions) == 2 else np.ones(1)
        return walk_layered_pixels(
            rows, *self.camera, int(spp), int(first_sample), int(seed), sigma_t_regions, albedo_regions,
            g_regions, self.eta, int(first), np.asarray(ratios1, np.float64), int(second),
            np.asarray(ratios2, np.float64),
            *self.emitters.arrays(), self.nee, self.eps, int(max_scatter), self.face_inner, self.face_outer,
            *self.bvh.arrays(), self.stop,
        )  # fmt: skip


def _check_material(around):
    """(g per channel, eta) of a table's material, checked."""
    if not isinstance(around, Material):
        raise TypeError(f"around must be a bssrdf_jax.Material, got {type(around).__name__}")
    eta = np.asarray(around.eta, np.float64)
    if eta.size != 1:
        raise ValueError(f"a path table has one eta, got eta = {eta.tolist()}")
    g = np.asarray(around.g, np.float64)
    if np.ptp(g) > 0:
        raise ValueError(f"a path table has one g for all channels, got g = {g.tolist()}")
    return g, float(eta)


def _walker_for(scene, material, region, connections: bool = True):
    """(walker, g, free material) for a Scene or a LayeredScene (``material`` None: the region's
    own medium); ``connections``: :class:`_Walker`'s refracted connections."""
    if isinstance(scene, LayeredScene):
        if region not in scene.names:
            raise ValueError(
                f"a LayeredScene needs region= (the region to vary), one of {scene.names}; got {region!r}"
            )
        own = scene.region(region)
        if own.medium is None:
            raise ValueError(f"region {region!r} is clear (no medium): choose a region with a medium")
        material = own.medium if material is None else material
        g, eta = _check_material(material)
        if abs(eta - own.eta) > 1e-9:
            raise ValueError(
                f"the material's eta {eta} must be region {region!r}'s index {own.eta} (relative to air)"
            )
        return _LayeredWalker(scene, region), g, material
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a bssrdf_jax.Scene or LayeredScene, got {type(scene).__name__}")
    if region is not None:
        raise ValueError("region= is for a LayeredScene; a Scene has one medium")
    if material is None:
        raise ValueError("a Scene's walk needs its material")
    g, eta = _check_material(material)
    return _Walker(scene, eta, connections), g, material


def walk_direct(
    scene,
    material: Material | None = None,
    spp: int = DEFAULT_SPP,
    seed: int = 0,
    alpha0: float | None = None,
    max_scatter: int = 10**6,
    region: str | None = None,
    progress: bool = False,
    pixels=None,
    executor=None,
    connections: bool = True,
):
    """The walk at ``material``'s exact per-channel extinction and albedo, no table: (values (P,
    3), variance of their means (P, 3)) for the pixels a table of ``scene`` holds (same order),
    or for ``pixels`` ((P,) rows of the flattened H * W image) alone.

    What a :class:`PathTable` interpolates, for checking it; with a :class:`LayeredScene`, its
    exact render: with ``region`` (and ``material``, default the region's own medium) that
    region walked as a table walks it; without, every region's own medium, each absorbing by
    weight (the least noisy estimate: what renders and targets use).  ``alpha0``: the top albedo
    walked (default: each channel's albedo itself, no reweighting); with a table's ``alpha0``,
    ``seed`` and ``spp`` the walks are the table's own, so the two differ only by the
    interpolation in sigma_t.  ``executor``: where the walks run (:func:`trace_paths`).
    ``connections``: behind a smooth dielectric, reach the lights by refracted next-event
    connections as well as by escaping paths (the default, as tables do); False: by escaping
    paths alone, the estimator the connections are checked against (no delta light then).
    """
    if isinstance(scene, LayeredScene) and region is None:
        if material is not None:
            raise ValueError(
                "walk_direct: a material for a LayeredScene needs region= (the region it replaces)"
            )
        if not any(r.medium is not None for r in scene.regions):
            raise ValueError("the LayeredScene has no region with a medium")
        return _walk_layered_media(scene, spp, seed, max_scatter, progress, executor)
    walker, g, material = _walker_for(scene, material, region, connections)
    if pixels is not None:
        walker.rows = np.asarray(pixels, np.int64).reshape(-1)
        size = scene.camera.height * scene.camera.width
        if np.any((walker.rows < 0) | (walker.rows >= size)):
            raise ValueError(f"pixels must be rows of the {size}-pixel image")
    values = np.zeros((len(walker.rows), 3))
    variance = np.zeros_like(values)
    from tqdm.auto import tqdm

    tops = []
    for c in range(3):
        albedo = float(material.albedo[c])
        top = albedo if alpha0 is None else float(alpha0)
        if albedo > top:
            raise ValueError(f"alpha0 = {top} is below the material's albedo {albedo} (channel {c})")
        tops.append((albedo, top))
    chunks = pixel_chunks(len(walker.rows), 3, executor)
    n_channels = getattr(walker, "n_channels", 1)
    tasks = [
        (walker.rows[chunk], spp, seed, material.sigma_t[c], tops[c][1], g[0], np.array([tops[c][0] / tops[c][1]]),
         max_scatter, 0, min(c, n_channels - 1))
        for c in range(3) for chunk in chunks
    ]  # fmt: skip
    with tqdm(total=len(tasks), desc="walking paths", disable=not progress, leave=False) as bar:
        for i, (sums, squares, *_) in run_tasks(walker.walk, tasks, executor, stop=walker.stop):
            c, chunk = divmod(i, len(chunks))
            chunk = chunks[chunk]
            m = sums[:, :, 0] / spp
            values[chunk, c] = m @ walker.colors[:, c]
            spread = np.maximum(squares[:, :, 0] / spp - m * m, 0) / (spp - 1)
            variance[chunk, c] = spread @ walker.colors[:, c] ** 2
            bar.update()
    return values, variance


def _walk_layered_media(scene, spp, seed, max_scatter, progress, executor):
    """walk_direct of a LayeredScene with every region fixed (no free region)."""
    from tqdm.auto import tqdm

    walker = _LayeredWalker(scene, ())
    values = np.zeros((len(walker.rows), 3))
    variance = np.zeros_like(values)
    chunks = pixel_chunks(len(walker.rows), walker.n_channels, executor)
    tasks = [
        (walker.rows[chunk], spp, seed, (), (), (), (), max_scatter, 0, c)
        for c in range(walker.n_channels) for chunk in chunks
    ]  # fmt: skip
    with tqdm(total=len(tasks), desc="walking paths", disable=not progress, leave=False) as bar:
        for i, (sums, squares, *_) in run_tasks(walker.walk_joint, tasks, executor, stop=walker.stop):
            c, chunk = divmod(i, len(chunks))
            chunk = chunks[chunk]
            m = sums[:, :, 0, 0] / spp  # (pixels, slots)
            spread = np.maximum(squares[:, :, 0, 0] / spp - m * m, 0) / (spp - 1)
            channels = range(3) if walker.n_channels == 1 else (c,)
            for k in channels:
                values[chunk, k] = m @ walker.colors[:, k]
                variance[chunk, k] = spread @ walker.colors[:, k] ** 2
            bar.update()
    return values, variance


def render_direct(scene, spp: int = DEFAULT_SPP, seed: int = 0, progress: bool = True, material=None):
    """The exact image of a :class:`LayeredScene` (every region's own medium), or of a
    :class:`Scene` of ``material`` (mm^-1; behind a smooth dielectric any light, delta lights
    included, by refracted connections): (image (H, W, 3), its Monte Carlo std (H, W, 3));
    pixels that miss the object see the environment (or 0).  Units: radiance of the lights'
    units."""
    if not isinstance(scene, LayeredScene | Scene):
        raise TypeError(
            f"render_direct renders a bssrdf_jax.Scene or LayeredScene, got {type(scene).__name__}"
        )
    if isinstance(scene, Scene) and material is None:
        raise ValueError("render_direct of a Scene needs its material=")
    if int(spp) != spp or spp < 2:
        raise ValueError(f"spp must be an integer >= 2, got {spp}")
    values, variance = walk_direct(scene, material, spp=int(spp), seed=seed, progress=progress)
    outer = scene.outer_mesh if isinstance(scene, LayeredScene) else scene.mesh
    rows = _pixels_of_object(outer, scene.camera)
    cam = scene.camera
    image = np.zeros((cam.height * cam.width, 3))
    image[:] = _background(Emitters(scene.lights), cam, seed)
    std = np.zeros_like(image)
    image[rows] = values
    std[rows] = np.sqrt(variance)
    return image.reshape(cam.height, cam.width, 3), std.reshape(cam.height, cam.width, 3)


def trace_paths(
    scene,
    around: Material | None = None,
    sigma_t_range: tuple[float, float] | None = None,
    sigma_t_ratio: float = DEFAULT_SIGMA_T_RATIO,
    alpha0: float | None = None,
    n_albedos: int = DEFAULT_ALBEDO_NODES,
    spp: int = DEFAULT_SPP,
    seed: int = 0,
    max_scatter: int = 10**6,
    progress: bool = True,
    max_spp: int | None = None,
    relative_std: float = DEFAULT_RELATIVE_STD,
    region: str | None = None,
    smooth_sigma_t: bool = True,
    executor=None,
    variance_window: int = DEFAULT_VARIANCE_WINDOW,
    splits: int = 1,
) -> PathTable | tuple[PathTable, ...]:
    """Trace the path table of ``scene`` for materials near ``around``.

    Args:
        scene: a :class:`Scene` (closed mesh in mm, camera, lights: directional, point, sphere,
            rectangle, at most one environment), or a :class:`LayeredScene` with ``region``: the table varies that
            region's material, the other regions keep the scene's.
        around: a material guess (mm^-1): its g and eta are the table's (eta != 1: the boundary
            a smooth dielectric, every light reached by refracted connections; for a layered
            region, eta must be the region's index, and delta lights need index-matched interfaces); its extinctions set the default ladder and its albedos the default
            alpha0.  For a layered scene, None: the region's own medium.
        sigma_t_range: (low, high) extinction covered, mm^-1 (default: the guess's lowest sigma_t
            / 2 to its highest x 2).
        sigma_t_ratio: largest ratio of neighbouring extinction nodes (> 1).
        alpha0: the top albedo (default: 1 - (1 - highest albedo) / 1000, within [0.999, 0.999999]);
            the table covers albedos 0 .. alpha0.
        n_albedos: albedo nodes (>= 4), uniform in s = -ln(1 - albedo).
        spp: camera paths per pixel and extinction node.
        max_scatter: a path is cut after this many scatterings (counted in ``stats``).
        max_spp: with it, a pixel whose estimate after ``spp`` paths has a relative Monte Carlo
            std above ``relative_std`` (at ``around``'s albedos, median over the extinction
            nodes, worst channel) gets more paths, up to ``max_spp``, at every node (the same
            paths at every node, so the interpolation stays smooth).  Dim pixels far from the
            light need them: there a camera path rarely reaches the lit region and the estimate
            is heavy-tailed (docs/validation.md).
        region: with a :class:`LayeredScene`, the name of the region whose material varies.
            When the other regions' coefficients differ between channels, each channel is
            walked (and tabulated) separately: three times the cost.
        smooth_sigma_t: replace each entry's node values by their least-squares cubic spline in
            ln sigma_t (:func:`sigma_t_smoothing`); False: the spline interpolates the nodes'
            Monte Carlo estimates exactly.  A smoothed entry's variance is the larger of its
            node's own and the independent-node propagation (sum_l H_jl^2 var_l).
        variance_window: each entry's variance takes its relative size per path from the
            ``variance_window`` x ``variance_window`` pixels around it (odd; the default 1: the
            pixel's own samples alone, whose variance is anti-correlated with their mean under
            smooth light; 3 removes that there but fails beside rarely lit pixels:
            :mod:`._pixel_variance`, docs/validation.md).
        executor: a :class:`concurrent.futures.Executor` that runs the walk's tasks (pixel
            chunks x extinction nodes); None: a thread pool over this machine's cores.  A
            ``dask.distributed`` client's ``get_executor()`` spreads them over a cluster.  The
            table does not depend on it: the same seed gives the same table bit for bit.
        splits: N >= 2 returns N tables (a tuple) instead of one: table k holds samples
            k spp / N .. (k + 1) spp / N - 1 of every pixel (and of its extra paths), so the N are
            independent draws of one table's Monte Carlo error, traced at the cost of one, and
            :func:`pool_tables` of them has exactly the mean of the table ``splits=1`` traces
            (their spread measures the table's correlated error: :func:`fitting.fit`).  ``spp``
            (and with ``max_spp`` its levels) must be a multiple of N, with >= 2 paths per split.
    Raises:
        ValueError: naming the argument, for delta lights behind a layered object's dielectric, a non-uniform g, or
            values out of range.
    """
    walker, g, around = _walker_for(scene, around, region)
    eta = float(np.asarray(around.eta))
    for name, value, low in (("n_albedos", n_albedos, 4), ("spp", spp, 2), ("max_scatter", max_scatter, 1)):
        if int(value) != value or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value}")
    if not sigma_t_ratio > 1:
        raise ValueError(f"sigma_t_ratio must be > 1, got {sigma_t_ratio}")
    if max_spp is not None and (int(max_spp) != max_spp or max_spp < spp):
        raise ValueError(f"max_spp must be an integer >= spp ({spp}) or None, got {max_spp}")
    if not relative_std > 0:
        raise ValueError(f"relative_std must be > 0, got {relative_std}")
    if int(variance_window) != variance_window or variance_window < 1 or variance_window % 2 == 0:
        raise ValueError(f"variance_window must be an odd integer >= 1, got {variance_window}")
    if int(splits) != splits or splits < 1 or spp % splits or spp // splits < 2:
        raise ValueError(
            f"splits must be an integer >= 1 that divides spp ({spp}) into >= 2 paths each, got {splits}"
        )
    splits = int(splits)
    sigma_t = np.asarray(around.sigma_t, np.float64)
    albedo = np.asarray(around.albedo, np.float64)
    if sigma_t_range is None:
        sigma_t_range = (float(sigma_t.min()) / 2, float(sigma_t.max()) * 2)
    low, high = (float(v) for v in sigma_t_range)
    if not (0 < low < high and np.isfinite(high)):
        raise ValueError(
            f"sigma_t_range must be (low, high) with 0 < low < high (mm^-1), got {sigma_t_range}"
        )
    if alpha0 is None:
        # far above the guess (a fast model's sigma_a can be 30x off): in a finite object paths
        # end by escaping, so a high alpha0 costs little
        alpha0 = float(np.clip(1 - (1 - albedo.max()) / 1000, 0.999, 0.999999))
    if not 0 < alpha0 < 1:
        raise ValueError(f"alpha0 must lie in (0, 1), got {alpha0}")
    nodes = ladder_nodes(low, high, sigma_t_ratio)
    s_nodes = np.linspace(0.0, -np.log1p(-alpha0), int(n_albedos))
    ratios = -np.expm1(-s_nodes) / alpha0
    ratios[-1] = 1.0

    rows, colors = walker.rows, walker.colors
    n_channels = getattr(walker, "n_channels", 1)
    from tqdm.auto import tqdm

    n_slots = len(colors)
    sums = np.zeros((splits, len(nodes), len(s_nodes), n_channels, len(rows), n_slots))
    squares = np.zeros_like(sums)
    counts = np.full(len(rows), int(spp))
    tally = {"events": 0, "cut": 0, "lost": 0}

    def walk(select, n, first, bar):
        """Samples ``first .. first + n - 1`` of the pixels ``select``, split k taking the k-th
        n / splits of them."""
        chunks = pixel_chunks(len(select), len(nodes) * n_channels * splits, executor)
        per = n // splits
        tasks, where = [], []
        for k in range(splits):
            for j, sigma_t_node in enumerate(nodes):
                for c in range(n_channels):
                    for chunk in chunks:
                        tasks.append(
                            (rows[select[chunk]], per, seed, sigma_t_node, alpha0, g[0], ratios, max_scatter,
                             first + k * per, c)
                        )  # fmt: skip
                        where.append((k, j, c, select[chunk]))
        bar.total += len(tasks)
        bar.refresh()
        for i, (part, part_sq, ev, cut, lost) in run_tasks(walker.walk, tasks, executor, stop=walker.stop):
            k, j, c, chunk = where[i]
            sums[k, j, :, c, chunk] += part.transpose(0, 2, 1)  # (pixels, nodes, slots)
            squares[k, j, :, c, chunk] += part_sq.transpose(0, 2, 1)
            tally["events"] += int(ev.sum())
            tally["cut"] += int(cut.sum())
            tally["lost"] += int(lost.sum())
            bar.update()

    start = time.perf_counter()
    with tqdm(total=0, desc="tracing paths", disable=not progress, leave=False) as bar:
        walk(np.arange(len(rows)), int(spp), 0, bar)
    refined = {}
    if max_spp is not None and max_spp > spp:
        # each pixel's relative std at the guess's albedos (median over nodes, worst channel)
        m = sums.sum(0) / spp
        v = np.maximum(squares.sum(0) / spp - m * m, 0.0) / (spp - 1)
        k = np.clip(np.searchsorted(s_nodes, -np.log1p(-np.minimum(albedo, alpha0))), 0, len(s_nodes) - 1)
        table_of = np.arange(3) if n_channels == 3 else np.zeros(3, int)
        value = np.abs(m[:, k, table_of].sum(-1))  # (nodes, channels, pixels)
        spread = np.sqrt(v[:, k, table_of].sum(-1))
        # a pixel no path lit (off the object, or beyond any light) has nothing to refine
        rel = np.median(np.where(value > 0, spread / np.maximum(value, 1e-300), 0.0), axis=0).max(0)
        wanted = np.minimum(spp * (rel / relative_std) ** 2, max_spp)
        level = np.where(wanted > spp, 2 ** np.ceil(np.log2(np.maximum(wanted, spp) / spp)), 1)
        level = np.minimum(level * spp, max_spp).astype(np.int64)
        level -= level % splits  # a max_spp that is no multiple of the splits
        groups = [(int(n), np.flatnonzero(level == n)) for n in np.unique(level) if n > spp]
        with tqdm(total=0, desc="more paths", disable=not progress, leave=False) as bar:
            for n, select in groups:
                walk(select, n - int(spp), int(spp), bar)
                counts[select] = n
                refined[n] = len(select)
    seconds = time.perf_counter() - start
    events, truncated, leaks = tally["events"], tally["cut"], tally["lost"]
    dtype = jnp.result_type(float)
    x = jnp.asarray(np.log(nodes), dtype)
    y = jnp.asarray(s_nodes, dtype)
    smoothing = sigma_t_smoothing(np.log(nodes)) if smooth_sigma_t else None
    background = jnp.asarray(walker.background(scene.camera, seed), dtype)

    def table(k: int) -> PathTable:
        split_counts = counts // splits
        n = split_counts[None, None, None, :, None]
        mean = sums[k] / n
        var = np.maximum(squares[k] / n - mean * mean, 0.0) / (n - 1)
        var = neighbourhood_variance(
            mean, var, rows, scene.camera.height, scene.camera.width, variance_window, split_counts
        )
        flat = mean.reshape(len(nodes), len(s_nodes), -1)
        flat_var = var.reshape(flat.shape)
        if smoothing is not None:
            flat = np.tensordot(smoothing, flat, axes=1)
            # a smoothed entry's variance: at least its node's own (the nodes' errors are mostly
            # shared), and at least what independent nodes would give (an outlier path at one node
            # spreads to its neighbours)
            flat_var = np.maximum(flat_var, np.tensordot(smoothing**2, flat_var, axes=1))
        stats = (
            ("spp", int(spp) // splits),
            ("seed", int(seed)),
            ("sigma_t_nodes", [float(v) for v in nodes]),
            ("n_albedos", int(n_albedos)),
            ("alpha0", float(alpha0)),
            ("paths", int(split_counts.sum()) * len(nodes) * n_channels),
            ("max_spp", None if max_spp is None else int(max_spp) // splits),
            ("relative_std", float(relative_std)),
            ("pixels_with_more_paths", tuple((int(m) // splits, int(v)) for m, v in sorted(refined.items()))),
            # a split's share of the walk's tallies and time: a pool of the splits holds the walk's
            ("scattering_events", events // splits),
            ("cut_paths", truncated // splits),
            ("leaked_paths", leaks // splits),
            ("trace_seconds", seconds / splits),
            # what retrace_paths needs to walk the same table with other random numbers
            (
                "around",
                (
                    tuple(map(float, np.asarray(around.sigma_a))),
                    tuple(map(float, np.asarray(around.sigma_s))),
                ),
            ),
            ("sigma_t_ratio", float(sigma_t_ratio)),
            ("max_scatter", int(max_scatter)),
            ("smooth_sigma_t", bool(smooth_sigma_t)),
            ("variance_window", int(variance_window)),
        ) + ((("split", (k, splits)),) if splits > 1 else ())
        return PathTable(
            interpax.Interpolator2D(x, y, jnp.asarray(flat, dtype), method="cubic2", extrap=True),
            jnp.asarray(flat_var, dtype),
            jnp.asarray(colors, dtype),
            jnp.asarray(rows, jnp.int32),
            background,
            tuple(float(v) for v in np.log(nodes)),
            tuple(float(v) for v in s_nodes),
            int(scene.camera.height),
            int(scene.camera.width),
            len(rows),
            float(alpha0),
            float(g[0]),
            eta,
            stats,
            n_channels,
            region,
        )

    if splits == 1:
        return table(0)
    return tuple(table(k) for k in range(splits))


def retrace_paths(table: PathTable, scene, seed: int, progress: bool = True, executor=None) -> PathTable:
    """The path table ``table`` traced again with other random numbers: the same scene, guess,
    extinction ladder, albedo grid, paths per pixel and refinement, walked from ``seed``.

    Tables of different seeds are independent draws of the table's Monte Carlo error, which is
    correlated across pixels and extinction nodes (the same paths serve every node), so its
    effect on a fit is measured from such draws (:func:`fitting.renderer_error`).

    Args:
        table: a :class:`PathTable` from :func:`trace_paths`.
        scene: the :class:`Scene` or :class:`bssrdf_jax.LayeredScene` it was traced from.
        seed: the new seed (another than the table's own gives an independent table).
        executor: where the walks run (:func:`trace_paths`).
    """
    if not isinstance(table, PathTable):
        raise TypeError(f"table must be a bssrdf_jax.PathTable, got {type(table).__name__}")
    stats = table.stats_dict()
    if "around" not in stats:
        raise ValueError("this path table does not record its trace settings (traced by an older version)")
    sigma_a, sigma_s = stats["around"]
    around = Material(np.asarray(sigma_a), np.asarray(sigma_s), table.g, table.eta)
    if isinstance(scene, LayeredScene) != (table.region is not None):
        raise ValueError("scene must be the Scene or LayeredScene the table was traced from")
    shape = (int(scene.camera.height), int(scene.camera.width))
    if shape != (table.height, table.width):
        raise ValueError(f"scene renders {shape} pixels but the table holds {(table.height, table.width)}")
    return trace_paths(
        scene,
        around,
        sigma_t_range=table.sigma_t_range,
        sigma_t_ratio=stats["sigma_t_ratio"],
        alpha0=table.alpha0,
        n_albedos=len(table.s_nodes),
        spp=stats["spp"],
        seed=int(seed),
        max_scatter=stats["max_scatter"],
        progress=progress,
        max_spp=stats["max_spp"],
        relative_std=stats["relative_std"],
        region=table.region,
        smooth_sigma_t=stats.get("smooth_sigma_t", False),
        variance_window=stats.get("variance_window", 1),
        executor=executor,
    )
