"""Path tables of a layered object with two free regions: both regions' coefficients at once.

:func:`trace_joint_paths` walks the camera paths of a :class:`LayeredScene` (:mod:`._layered_walk`)
once per pair of extinction nodes (sigma_t1^(i), sigma_t2^(j)) of two log-spaced ladders, and
tallies each pixel on a grid of albedo pairs by reweighting each path by (albedo1 / alpha01)^n1
(albedo2 / alpha02)^n2 (n_r: the path's scatterings in region r): exact at every node.
:class:`JointPathTable` evaluates that (sigma_t1, sigma_t2, s1, s2) grid between nodes by a
tensor product of C^2 cubic splines (interpax ``cubic2`` weights along each axis): pure JAX,
differentiable in both regions' sigma_a and sigma_s.  The albedo grids span a window in
s = -ln(1 - albedo) around the guess (not 0 .. alpha0 as one region's table), so a dozen nodes
per region suffice.  Units: mm, mm^-1.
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
from ._dispatch import pixel_chunks, run_tasks
from ._path_table import (
    DEFAULT_SIGMA_T_RATIO,
    DEFAULT_VARIANCE_WINDOW,
    _check_material,
    _LayeredWalker,
    ladder_nodes,
    pooled_stats,
)
from ._pixel_variance import neighbourhood_variance

__all__ = ["JointPathTable", "pool_joint_tables", "trace_joint_paths"]

DEFAULT_JOINT_ALBEDOS = 12
DEFAULT_S_MARGIN = 2.0  # the albedo window reaches this far in s beyond the guess's channels


def _spline_weights(value, nodes, method="cubic2"):
    """The weights (N,) of a spline through ``nodes`` at ``value``: f(value) = sum_i w_i f_i."""
    identity = jnp.eye(len(nodes), dtype=value.dtype)
    return interpax.interp1d(value, jnp.asarray(nodes, value.dtype), identity, method=method, extrap=True)


class JointPathTable(eqx.Module):
    """Per-pixel images of a layered scene on a (sigma_t1, sigma_t2, s1, s2) grid of its two free
    regions (a pytree; P pixels, S light slots, C channel tables).

    Attributes:
        table: (J1, J2, K1, K2, C * P * S) Monte Carlo means; variance: the same shape, their
            variances.
        light_color: (S, 3); pixel_index: (P,) rows of the flattened image; background: (3,) or (H * W, 3).
        regions: the two free regions' names; log_sigma_t, s_nodes: per region, the nodes.
        alpha0: per region the top albedo walked; g, eta: per region, fixed.
        stats: settings and cost of the trace.
    """

    table: jax.Array
    variance: jax.Array
    light_color: jax.Array
    pixel_index: jax.Array
    background: jax.Array
    regions: tuple = eqx.field(static=True)
    log_sigma_t: tuple = eqx.field(static=True)
    s_nodes: tuple = eqx.field(static=True)
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    n_pixels: int = eqx.field(static=True)
    n_channels: int = eqx.field(static=True)
    alpha0: tuple = eqx.field(static=True)
    g: tuple = eqx.field(static=True)
    eta: tuple = eqx.field(static=True)
    stats: tuple = eqx.field(static=True)

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: the pixels the table holds."""
        return pixel_mask(self.pixel_index, self.height, self.width)

    def stats_dict(self) -> dict:
        return dict(self.stats)

    def sigma_t_range(self, i: int) -> tuple[float, float]:
        """(lowest, highest) extinction node of free region ``i``, mm^-1."""
        return float(np.exp(self.log_sigma_t[i][0])), float(np.exp(self.log_sigma_t[i][-1]))

    def _materials(self, materials):
        if isinstance(materials, dict):
            missing = [name for name in self.regions if name not in materials]
            if missing:
                raise ValueError(f"materials must give regions {list(self.regions)}; missing {missing}")
            materials = [materials[name] for name in self.regions]
        materials = list(materials)
        if len(materials) != 2 or not all(isinstance(m, Material) for m in materials):
            raise TypeError(f"materials must be two bssrdf_jax.Materials (regions {list(self.regions)})")
        return materials

    def check_materials(self, materials) -> None:
        """Raise ``ValueError`` naming the region if a material lies outside the table (sigma_t
        outside its ladder, albedo outside its window) or has another g or eta."""
        for i, material in enumerate(self._materials(materials)):
            name = self.regions[i]
            sigma_t = np.asarray(material.sigma_t, np.float64)
            lo, hi = self.sigma_t_range(i)
            if np.any(sigma_t < lo * (1 - 1e-6)) or np.any(sigma_t > hi * (1 + 1e-6)):
                raise ValueError(
                    f"region {name!r}: sigma_t {sigma_t.tolist()} mm^-1 is outside the table's ladder "
                    f"[{lo:.4g}, {hi:.4g}] mm^-1: trace around it"
                )
            with np.errstate(divide="ignore"):
                s = np.log(sigma_t) - np.log(np.asarray(material.sigma_a, np.float64))
            nodes = self.s_nodes[i]
            if np.any(s < nodes[0] - 1e-6) or np.any(s > nodes[-1] + 1e-6):
                albedo = np.asarray(material.albedo, np.float64)
                window = (-np.expm1(-nodes[0]), -np.expm1(-nodes[-1]))
                raise ValueError(
                    f"region {name!r}: albedo {albedo.tolist()} is outside the table's window "
                    f"[{window[0]:.6g}, {window[1]:.6g}]: trace around it"
                )
            if np.any(np.abs(np.asarray(material.g, np.float64) - self.g[i]) > 1e-6):
                raise ValueError(
                    f"region {name!r}: g {np.asarray(material.g).tolist()} differs from the table's {self.g[i]}"
                )
            if abs(float(np.asarray(material.eta)) - self.eta[i]) > 1e-6:
                raise ValueError(
                    f"region {name!r}: eta {float(np.asarray(material.eta))} differs from its index {self.eta[i]}"
                )

    def _coordinates(self, materials):
        out = []
        for m in materials:
            log_sigma_t = jnp.log(m.sigma_t)
            out.append((log_sigma_t, log_sigma_t - jnp.log(m.sigma_a)))
        return out

    def _inside(self, coordinates):
        tol = 1e-6
        ok = jnp.asarray(True)
        for i, (log_sigma_t, s) in enumerate(coordinates):
            ok &= jnp.all(log_sigma_t >= self.log_sigma_t[i][0] - tol) & jnp.all(
                log_sigma_t <= self.log_sigma_t[i][-1] + tol
            )
            ok &= jnp.all(s >= self.s_nodes[i][0] - tol) & jnp.all(s <= self.s_nodes[i][-1] + tol)
        return ok

    def _channel(self, flat, c):
        block = flat.reshape(self.n_channels, self.n_pixels, -1)
        return block[c if self.n_channels == 3 else 0]

    def render_pixels(self, materials, check: bool = True):
        """Radiance of the table's pixels, (P, 3).

        Args:
            materials: the two free regions' :class:`Material` s (mm^-1), in ``regions`` order or
                as a dict by name; g and eta must be the table's.
            check: refuse a material outside the table (``ValueError``, or a runtime error under
                ``jit``); ``False`` extrapolates (a solver's trial steps).
        """
        materials = self._materials(materials)
        if check and not any(_is_traced(m.sigma_a) for m in materials):
            self.check_materials(materials)
        coordinates = self._coordinates(materials)
        if check and any(_is_traced(m.sigma_a) for m in materials):  # (checked above when concrete)
            first = eqx.error_if(
                coordinates[0][0],
                ~self._inside(coordinates),
                "material outside the joint path table (a sigma_t outside its ladder or an albedo outside its window)",
            )
            coordinates[0] = (first, coordinates[0][1])
        (t1, s1), (t2, s2) = coordinates
        table = self.table.astype(t1.dtype)
        channels = []
        for c in range(3):
            values = jnp.tensordot(_spline_weights(t1[c], self.log_sigma_t[0]), table, axes=1)
            values = jnp.tensordot(_spline_weights(t2[c], self.log_sigma_t[1]), values, axes=1)
            values = jnp.tensordot(_spline_weights(s1[c], self.s_nodes[0]), values, axes=1)
            values = jnp.tensordot(_spline_weights(s2[c], self.s_nodes[1]), values, axes=1)
            channels.append(self._channel(values, c) @ self.light_color[:, c])
        return jnp.stack(channels, axis=-1)

    def pixel_variance(self, materials):
        """Monte Carlo variance of :meth:`render_pixels` (P, 3): the splines in ln sigma_t are
        linear combinations of nodes with different paths (variances add with squared
        weights); along the albedo axes the nodes reweight the same paths (linear in s)."""
        materials = self._materials(materials)
        (t1, s1), (t2, s2) = self._coordinates(materials)
        variance = self.variance.astype(t1.dtype)
        channels = []
        for c in range(3):
            values = jnp.tensordot(_spline_weights(t1[c], self.log_sigma_t[0]) ** 2, variance, axes=1)
            values = jnp.tensordot(_spline_weights(t2[c], self.log_sigma_t[1]) ** 2, values, axes=1)
            values = jnp.tensordot(_spline_weights(s1[c], self.s_nodes[0], "linear"), values, axes=1)
            values = jnp.tensordot(_spline_weights(s2[c], self.s_nodes[1], "linear"), values, axes=1)
            channels.append(self._channel(jnp.maximum(values, 0.0), c) @ (self.light_color[:, c] ** 2))
        return jnp.stack(channels, axis=-1)

    def render(self, materials, check: bool = True):
        """The image (H, W, 3): the table's pixels, the background elsewhere."""
        values = self.render_pixels(materials, check)
        flat = jnp.broadcast_to(self.background.astype(values.dtype), (self.height * self.width, 3))
        flat = flat.at[self.pixel_index].set(values)
        return flat.reshape(self.height, self.width, 3)


def _s_window(albedo: np.ndarray, margin: float, n: int) -> np.ndarray:
    """Albedo nodes in s = -ln(1 - albedo) reaching ``margin`` beyond the guess's channels."""
    s = -np.log1p(-np.asarray(albedo, np.float64))
    low, high = max(0.0, float(s.min()) - margin), float(s.max()) + margin
    return np.linspace(low, high, int(n))


def trace_joint_paths(
    scene: LayeredScene,
    regions,
    around=None,
    sigma_t_ranges=None,
    sigma_t_ratio: float = DEFAULT_SIGMA_T_RATIO,
    n_albedos: int = DEFAULT_JOINT_ALBEDOS,
    s_margin: float = DEFAULT_S_MARGIN,
    spp: int = 128,
    seed: int = 0,
    max_scatter: int = 10**6,
    progress: bool = True,
    executor=None,
    variance_window: int = DEFAULT_VARIANCE_WINDOW,
    splits: int = 1,
) -> JointPathTable | tuple[JointPathTable, ...]:
    """Trace the joint path table of two free regions of ``scene`` around a guess.

    Args:
        scene: a :class:`LayeredScene` (the other regions keep its media).
        regions: the two free regions' names.
        around: their guessed :class:`Material` s (a dict by name or a pair; None: the scene's own
            media), each with the region's g and index.
        sigma_t_ranges: per region (low, high) mm^-1 (default: the guess's lowest sigma_t / 2 to
            its highest x 2).
        sigma_t_ratio: largest ratio of neighbouring extinction nodes (> 1).
        n_albedos: albedo nodes per region (>= 4), uniform in s over the guess's channels
            widened by ``s_margin`` on each side (a factor e^s_margin in sigma_a near albedo 1).
        spp: camera paths per pixel and node pair.
        executor: where the walks run (:func:`bssrdf_jax.trace_paths`).
        variance_window: the pixels per side an entry's variance shares (:func:`bssrdf_jax.trace_paths`).
        splits: N >= 2 returns N tables, each of spp / N of every pixel's samples: independent
            draws traced at the cost of one, whose pool has this table's mean
            (:func:`bssrdf_jax.trace_paths`).
    The walks number J1 x J2 (x 3 when the fixed regions are coloured).
    """
    if not isinstance(scene, LayeredScene):
        raise TypeError(f"scene must be a bssrdf_jax.LayeredScene, got {type(scene).__name__}")
    if int(variance_window) != variance_window or variance_window < 1 or variance_window % 2 == 0:
        raise ValueError(f"variance_window must be an odd integer >= 1, got {variance_window}")
    regions = tuple(regions)
    if len(regions) != 2 or regions[0] == regions[1]:
        raise ValueError(f"regions must name two different regions, got {regions}")
    for name in regions:
        if name not in scene.names:
            raise ValueError(f"regions: no region {name!r}; the scene has {scene.names}")
        if scene.region(name).medium is None:
            raise ValueError(f"region {name!r} is clear (no medium): it has no coefficients to vary")
    if around is None:
        around = [scene.region(name).medium for name in regions]
    elif isinstance(around, dict):
        around = [around[name] for name in regions]
    around = list(around)
    g, eta = [], []
    for name, material in zip(regions, around, strict=True):
        gi, etai = _check_material(material)
        if abs(etai - scene.region(name).eta) > 1e-9:
            raise ValueError(
                f"region {name!r}: the guess's eta {etai} must be the region's index {scene.region(name).eta}"
            )
        g.append(float(gi[0]))
        eta.append(etai)
    for name, value, low in (("n_albedos", n_albedos, 4), ("spp", spp, 2), ("max_scatter", max_scatter, 1)):
        if int(value) != value or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value}")
    if not sigma_t_ratio > 1:
        raise ValueError(f"sigma_t_ratio must be > 1, got {sigma_t_ratio}")
    if int(splits) != splits or splits < 1 or spp % splits or spp // splits < 2:
        raise ValueError(
            f"splits must be an integer >= 1 that divides spp ({spp}) into >= 2 paths each, got {splits}"
        )
    splits = int(splits)
    per = int(spp) // splits
    if not s_margin > 0:
        raise ValueError(f"s_margin must be > 0, got {s_margin}")
    if sigma_t_ranges is None:
        sigma_t_ranges = [None, None]
    ladders, s_grids, alpha0, ratios = [], [], [], []
    for material, span in zip(around, sigma_t_ranges, strict=True):
        sigma_t = np.asarray(material.sigma_t, np.float64)
        low, high = (float(sigma_t.min()) / 2, float(sigma_t.max()) * 2) if span is None else map(float, span)
        if not (0 < low < high and np.isfinite(high)):
            raise ValueError(f"sigma_t_ranges must be (low, high) with 0 < low < high (mm^-1), got {span}")
        ladders.append(ladder_nodes(low, high, sigma_t_ratio))
        nodes = _s_window(material.albedo, s_margin, n_albedos)
        top = float(-np.expm1(-nodes[-1]))
        s_grids.append(nodes)
        alpha0.append(top)
        r = -np.expm1(-nodes) / top
        r[-1] = 1.0
        ratios.append(r)

    walker = _LayeredWalker(scene, regions)
    rows, colors = walker.rows, walker.colors
    n_channels = walker.n_channels
    n_slots = len(colors)
    shape = (
        len(ladders[0]),
        len(ladders[1]),
        len(s_grids[0]),
        len(s_grids[1]),
        n_channels,
        len(rows),
        n_slots,
    )
    sums = np.zeros((splits, *shape))
    squares = np.zeros((splits, *shape))
    tally = {"events": 0, "cut": 0, "lost": 0}
    chunks = pixel_chunks(len(rows), len(ladders[0]) * len(ladders[1]) * n_channels * splits, executor)
    from tqdm.auto import tqdm

    tasks, where = [], []
    for k in range(splits):  # split k: samples k per .. (k + 1) per - 1 of every pixel
        for i, sigma_t1 in enumerate(ladders[0]):
            for j, sigma_t2 in enumerate(ladders[1]):
                for c in range(n_channels):
                    for chunk in chunks:
                        tasks.append(
                            (rows[chunk], per, seed, (sigma_t1, sigma_t2), alpha0, g, ratios, max_scatter,
                             k * per, c)
                        )  # fmt: skip
                        where.append((k, i, j, c, chunk))
    start = time.perf_counter()
    with tqdm(total=len(tasks), desc="tracing joint paths", disable=not progress, leave=False) as bar:
        for k, (part, part_sq, ev, cut, lost) in run_tasks(
            walker.walk_joint, tasks, executor, stop=walker.stop
        ):
            split, i, j, c, chunk = where[k]
            # (pixels, slots, K1, K2) -> (K1, K2, pixels, slots)
            sums[split, i, j, :, :, c, chunk] = part.transpose(0, 2, 3, 1)
            squares[split, i, j, :, :, c, chunk] = part_sq.transpose(0, 2, 3, 1)
            tally["events"] += int(ev.sum())
            tally["cut"] += int(cut.sum())
            tally["lost"] += int(lost.sum())
            bar.update()
    seconds = time.perf_counter() - start
    dtype = jnp.result_type(float)
    flat_shape = shape[:4] + (-1,)
    background = jnp.asarray(walker.background(scene.camera, seed), dtype)

    def table(k: int) -> JointPathTable:
        mean = sums[k] / per
        var = np.maximum(squares[k] / per - mean * mean, 0.0) / (per - 1)
        var = neighbourhood_variance(
            mean, var, rows, scene.camera.height, scene.camera.width, variance_window
        )
        stats = (
            ("spp", per),
            ("seed", int(seed)),
            ("sigma_t_nodes", tuple(tuple(float(v) for v in ladder) for ladder in ladders)),
            ("s_nodes", tuple(tuple(float(v) for v in nodes) for nodes in s_grids)),
            ("paths", per * len(rows) * len(ladders[0]) * len(ladders[1]) * n_channels),
            # a split's share of the walk's tallies and time: a pool of the splits holds the walk's
            ("scattering_events", tally["events"] // splits),
            ("cut_paths", tally["cut"] // splits),
            ("leaked_paths", tally["lost"] // splits),
            ("trace_seconds", seconds / splits),
            ("variance_window", int(variance_window)),
        ) + ((("split", (k, splits)),) if splits > 1 else ())
        return JointPathTable(
            jnp.asarray(mean.reshape(flat_shape), dtype),
            jnp.asarray(var.reshape(flat_shape), dtype),
            jnp.asarray(colors, dtype),
            jnp.asarray(rows, jnp.int32),
            background,
            regions,
            tuple(tuple(float(v) for v in np.log(ladder)) for ladder in ladders),
            tuple(tuple(float(v) for v in nodes) for nodes in s_grids),
            int(scene.camera.height),
            int(scene.camera.width),
            len(rows),
            n_channels,
            tuple(alpha0),
            tuple(g),
            tuple(eta),
            stats,
        )

    if splits == 1:
        return table(0)
    return tuple(table(k) for k in range(splits))


def pool_joint_tables(tables) -> JointPathTable:
    """Independent joint tables of one scene and grid (re-traces with other seeds) pooled into
    one: the mean of their entries, whose variance is the mean variance over N (as
    :func:`bssrdf_jax.transport.pool_tables` for one region's tables).

    Raises ``ValueError`` unless every table has the same pixels, regions, ladders, albedo
    windows, top albedos, g, eta and lights.
    """
    tables = list(tables)
    if not tables or not all(isinstance(t, JointPathTable) for t in tables):
        raise TypeError("pool_joint_tables needs a non-empty list of bssrdf_jax.JointPathTable")
    first = tables[0]
    for k, t in enumerate(tables[1:], start=1):
        same = (
            (t.regions, t.log_sigma_t, t.s_nodes, t.alpha0, t.g, t.eta)
            == (first.regions, first.log_sigma_t, first.s_nodes, first.alpha0, first.g, first.eta)
            and (t.height, t.width, t.n_pixels, t.n_channels)
            == (first.height, first.width, first.n_pixels, first.n_channels)
            and np.array_equal(np.asarray(t.pixel_index), np.asarray(first.pixel_index))
            and np.array_equal(np.asarray(t.light_color), np.asarray(first.light_color))
        )
        if not same:
            raise ValueError(
                f"pool_joint_tables: table {k} differs from table 0 in its pixels, regions, ladders, "
                "albedo windows, alpha0, g, eta or lights (pool only re-traces of one table)"
            )
    n = len(tables)
    return dataclasses.replace(
        first,
        table=sum(t.table for t in tables) / n,
        variance=sum(t.variance for t in tables) / n**2,
        stats=pooled_stats(tables, ("spp", "paths", "scattering_events", "cut_paths", "leaked_paths")),
    )
