"""The exact half-space profile, tabulated by Monte Carlo: ``"tabulated"``.

Every scattering order of a semi-infinite medium with the HG phase and a Fresnel boundary
(:mod:`._halfspace_mc`), for one (g, eta): the multiple-scattering (orders >= 2) share of the
entering light that leaves within radius rho, C(u, rho), on a grid of u = sqrt(1 - albedo)
(log-spaced, dense towards albedo 1) and rho = sigma_t r (mean free paths, log-spaced), filled
from one walk at the top albedo by reweighting each photon by (albedo / albedo_top)^n, averaged
node by node with cheaper walks at lower top albedos (the albedo ladder), which cover the
lower albedos with many more photons for the same time.  Evaluated
with C^2 bicubic splines (interpax ``cubic2``) in (log u, log rho); the similarity relation
R(r; sigma_t) = sigma_t^2 R(sigma_t r; sigma_t = 1) gives every extinction.  Disk and bin integrals
are differences of C (exact for the interpolant: no quadrature); the profile is its rho-derivative.

Outside the grid: for albedo above the top albedo (sigma_a -> 0), C is continued by a cubic in u
(value, slope and curvature matched at the top node, flat at albedo 1: C^2) and the total through the
exact value at albedo 1 (a conservative half-space returns all the light); radii beyond the last
node take the better dipole's tail shape, matched at the edge; albedos below the lowest node scale
as albedo^2 (orders >= 2); radii below the first node as rho^2 (those two edges are C^0).

Tables are cached on disk (``$BSSRDF_JAX_CACHE``, else ``~/.cache/bssrdf-jax``), keyed by g, eta
and the table settings; the package ships tables for g = 0 (the common indices) and g = 0.5, 0.9
(eta 1, 1.3, 1.5), each with its ladder walks.  A file that does not read back whole, or whose key
differs, is refused and regenerated, never used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.resources
import json
import os
import warnings
from pathlib import Path
from typing import ClassVar

import equinox as eqx
import interpax
import jax
import jax.numpy as jnp
import numpy as np

from ..physics import optics, single
from ..physics._material import Material
from ..physics._numerics import sqrt0
from ._base import EXIT_NODES, ProfileModel
from ._better_dipole import BetterDipole, better_dipole_terms, point_source_disk, point_source_exitance
from ._halfspace_mc import albedo_weights, trace_half_space
from ._pbd import LogRadiusTable

__all__ = ["TableSettings", "TabulatedHalfSpace", "half_space_table", "table_path"]

TABLE_FORMAT = "bssrdf-halfspace-table/1"
LADDER_FORMAT = "bssrdf-halfspace-ladder/1"
SHIPPED_ETAS = (1.0, 1.3, 1.33, 1.4, 1.5)
# the exit shape's relative error allowed in its reduced basis (TabulatedHalfSpace.exit_tolerance)
EXIT_TOLERANCE = 2e-3


@dataclasses.dataclass(frozen=True)
class TableSettings:
    """What a table is made of (its cache key, with g and eta).

    ``albedo_top``: the albedo walked at (the table covers albedo_min .. albedo_top, the diffusion
    tail beyond); ``n_albedos`` log-spaced nodes in u = sqrt(1 - albedo); ``radius_range`` (mfp)
    and ``n_radius`` log-spaced radius bins; ``max_order``: the longest walk.  ``n_photons`` is
    the deep walk's size (a table with at least as many photons is taken from the cache).
    ``albedo_ladder``: (top albedo, photon factor) of each cheaper walk averaged into the nodes
    it covers (:func:`combine_tables`).  A photon that may scatter 10^4 times costs far more than
    one absorbed within 10^2, so below albedo 0.99 (0.9) the rungs give about 5x (25x) the
    photons for a walk time comparable to the deep walk's; they are not part of the deep walk's
    key, so shipped and cached deep walks stay valid.  ``incidence_cosine``: the beam's outside
    cosine (1: normal incidence, the key of every table before oblique ones existed).
    """

    albedo_top: float = 0.9999
    albedo_min: float = 0.01
    n_albedos: int = 48
    radius_range: tuple = (1e-3, 1e3)
    n_radius: int = 96
    max_order: int = 65536
    n_photons: int | None = None
    albedo_ladder: tuple = ((0.99, 4.0), (0.9, 20.0))
    incidence_cosine: float = 1.0

    def __post_init__(self):
        if not 0.0 < float(self.incidence_cosine) <= 1.0:
            raise ValueError(f"incidence_cosine must lie in (0, 1], got {self.incidence_cosine}")
        for rung in self.albedo_ladder:
            if len(rung) != 2 or not 0.0 < rung[0] < self.albedo_top or not rung[1] > 0:
                raise ValueError(
                    f"albedo_ladder: each rung is (top albedo in (0, {self.albedo_top}), photon factor > 0), "
                    f"got {rung}"
                )

    def photons(self, g: float) -> int:
        """The walk's size: ``n_photons``, or by default 2,000,000 x (1 - |g|) (at least 200,000):
        a forward-scattering medium needs 1 / (1 - g) times the collisions per photon, so the walk
        takes about the same 1-2 minutes on 2 cores (and its error grows as 1 / sqrt(1 - |g|))."""
        if self.n_photons is not None:
            return int(self.n_photons)
        return max(200_000, int(2_000_000 * (1.0 - abs(float(g)))))

    def ladder_photons(self, g: float, factor: float) -> int:
        """A ladder walk's size: ``factor`` times the deep walk's (:meth:`photons`)."""
        return max(1, int(round(factor * self.photons(g))))

    def key(self, g: float, eta: float) -> dict:
        """The deep walk's key (the ladder and the walk's size are not part of it)."""
        fields = dataclasses.asdict(self)
        fields.pop("n_photons")
        fields.pop("albedo_ladder")
        if float(fields["incidence_cosine"]) == 1.0:  # normal incidence: the original key
            fields.pop("incidence_cosine")
        else:
            fields["incidence_cosine"] = round(float(fields["incidence_cosine"]), 6)
        fields["radius_range"] = list(fields["radius_range"])
        return {"format": TABLE_FORMAT, "g": round(float(g), 6), "eta": round(float(eta), 6), **fields}

    def ladder_key(self, g: float, eta: float, top: float) -> dict:
        """A ladder walk's key: the deep key (its grid) with the format and the walk's own top albedo."""
        return {**self.key(g, eta), "format": LADDER_FORMAT, "walk_albedo_top": round(float(top), 9)}


def _cache_root() -> Path:
    if os.environ.get("BSSRDF_JAX_CACHE"):
        return Path(os.environ["BSSRDF_JAX_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "bssrdf-jax"


def table_path(
    g: float, eta: float, settings: TableSettings, shipped: bool = False, ladder_top: float | None = None
) -> Path:
    """Where the table of (g, eta, settings) lives: in the cache, or among the shipped tables;
    with ``ladder_top``, the ladder walk at that top albedo."""
    key = settings.key(g, eta) if ladder_top is None else settings.ladder_key(g, eta, ladder_top)
    digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:10]
    rung = "" if ladder_top is None else f"_ladder{float(ladder_top):g}"
    if settings.incidence_cosine != 1.0:
        rung = f"_mu{float(settings.incidence_cosine):g}{rung}"
    name = f"halfspace_g{float(g):g}_eta{float(eta):g}{rung}_{digest}.npz"
    if shipped:
        return Path(str(importlib.resources.files("bssrdf_jax").joinpath("data", "halfspace", name)))
    return _cache_root() / "tables" / name


def build_table(tallies, settings: TableSettings) -> dict:
    """Table arrays (numpy, float64) from a walk's tallies (module docstring).

    A walk at a top albedo below ``settings.albedo_top`` (a ladder walk) fills only the nodes it
    covers (albedo <= its top); ``valid`` marks them, the other rows are zero."""
    if abs(getattr(tallies, "incidence_cosine", 1.0) - settings.incidence_cosine) > 1e-12:
        raise ValueError(
            f"the walk's incidence cosine {tallies.incidence_cosine} differs from the settings' "
            f"{settings.incidence_cosine}"
        )
    n = tallies.n_photons
    u_nodes = np.geomspace(
        np.sqrt(1.0 - settings.albedo_top), np.sqrt(1.0 - settings.albedo_min), settings.n_albedos
    )
    albedos = 1.0 - u_nodes**2
    valid = albedos <= tallies.albedo_top * (1.0 + 1e-12)
    weights = np.zeros((len(albedos), settings.max_order + 2))
    weights[valid] = albedo_weights(albedos[valid], tallies.albedo_top, settings.max_order)  # (K, orders)
    counts = tallies.radius_counts.astype(np.float64)  # (orders, J + 2)
    multiple = counts.copy()
    multiple[:2] = 0.0  # orders 0 and 1: the renderer's exact single scattering
    # C at the edges: everything that left below edge j (columns 0 .. j)
    cumulative = np.cumsum(multiple, axis=1)[:, :-1]  # (orders, J + 1)
    mean = weights @ cumulative / n
    second = (weights**2) @ cumulative / n
    total = weights @ multiple.sum(1) / n
    total_second = (weights**2) @ multiple.sum(1) / n
    single_total = weights[:, 1] * counts[1].sum() / n  # orders == 1, for validation
    cosine_counts = tallies.cosine_counts.astype(np.float64)
    cosine_counts[:2] = 0.0
    cosines = np.einsum("ko,orm->krm", weights, cosine_counts) / n  # (K, radius class, cosine bin)
    if tallies.albedo_top < settings.albedo_top:
        key = settings.ladder_key(tallies.g, tallies.eta, tallies.albedo_top)
    else:
        key = settings.key(tallies.g, tallies.eta)
    return {
        "key": json.dumps(key, sort_keys=True),
        "n_photons": np.int64(n),
        "seconds": np.float64(tallies.seconds),
        "truncated_fraction": np.float64(tallies.truncated / n),
        "u_nodes": u_nodes,
        "valid": valid,
        "radius_edges": tallies.radius_edges,
        "cumulative": mean,
        "cumulative_stderr": np.sqrt(np.maximum(second - mean**2, 0.0) / n),
        "total": total,
        "total_stderr": np.sqrt(np.maximum(total_second - total**2, 0.0) / n),
        "single_total": single_total,
        "exit_cosines": cosines,
    }


def combine_tables(deep: dict, ladder: list[dict]) -> dict:
    """The deep walk's table with the ladder walks averaged in, node by node.

    Each albedo node takes every walk that covers it, weighted by the inverse variance of its
    total (one weight per node, so a row stays a monotone cumulative profile); a node where a
    walk saw no light gives that walk no weight.  Errors combine as sqrt(sum w_L^2 stderr_L^2).
    All walks are unbiased for the nodes they cover, so the average is too (up to the O(1/N)
    correlation of a weight with its own estimate)."""
    if not ladder:
        return deep
    tables = [deep, *ladder]
    valid = np.stack([t.get("valid", np.ones(len(t["u_nodes"]), bool)) for t in tables])  # (L, K)
    variance = np.stack([t["total_stderr"] ** 2 for t in tables])
    seen = valid & (np.stack([t["total"] for t in tables]) > 0) & (variance > 0)
    inverse = np.where(seen, 1.0 / np.where(seen, variance, 1.0), 0.0)
    # a node no walk saw keeps the deep walk's (zero) values
    inverse[0] = np.where(inverse.sum(0) > 0, inverse[0], 1.0)
    w = inverse / inverse.sum(0, keepdims=True)  # (L, K)

    def along_nodes(weight, array):  # (K,) weights against a (K, ...) array
        return weight.reshape((-1,) + (1,) * (array.ndim - 1)) * array

    def mean(name):
        return sum(along_nodes(wl, t[name]) for wl, t in zip(w, tables, strict=True))

    def error(name):
        return np.sqrt(sum(along_nodes(wl**2, t[name] ** 2) for wl, t in zip(w, tables, strict=True)))

    out = dict(deep)
    for name in ("cumulative", "total", "single_total", "exit_cosines"):
        out[name] = mean(name)
    out["cumulative_stderr"] = error("cumulative_stderr")
    out["total_stderr"] = error("total_stderr")
    out["ladder_tops"] = np.array([json.loads(str(t["key"]))["walk_albedo_top"] for t in ladder])
    out["ladder_photons"] = np.array([int(t["n_photons"]) for t in ladder], np.int64)
    out["ladder_weights"] = w
    return out


_ARRAYS = {
    "u_nodes": 1,
    "radius_edges": 1,
    "cumulative": 2,
    "cumulative_stderr": 2,
    "total": 1,
    "total_stderr": 1,
    "single_total": 1,
    "exit_cosines": 3,
}


def save_table(path: Path, table: dict) -> Path:
    from ..io import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **table)
    return path


def load_table(path: Path, key: dict) -> dict:
    """The table at ``path``; ValueError naming what is wrong if it is unreadable, truncated, of
    another key, or not finite and monotone (then it must not be used)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            table = {name: data[name] for name in data.files}
    except Exception as error:  # zipfile, OSError, EOFError, ValueError ...
        raise ValueError(f"table {path} cannot be read ({type(error).__name__}: {error})") from None
    required = (*_ARRAYS, "key", "n_photons") + (("valid",) if key.get("format") == LADDER_FORMAT else ())
    missing = [name for name in required if name not in table]
    if missing:
        raise ValueError(f"table {path} lacks {missing}")
    stored = json.loads(str(table["key"]))
    if stored != key:
        raise ValueError(f"table {path} was made for {stored}, not {key}")
    for name, ndim in _ARRAYS.items():
        if table[name].ndim != ndim or not np.all(np.isfinite(table[name])):
            raise ValueError(f"table {path}: {name} has the wrong shape or non-finite values")
    if "valid" in table and table["valid"].shape != table["u_nodes"].shape:
        raise ValueError(f"table {path}: valid has the wrong shape")
    slack = 1e-12 * max(float(np.max(table["total"])), 1e-300)  # summation order
    if np.any(np.diff(table["cumulative"], axis=1) < -slack) or np.any(
        table["cumulative"][:, -1] > table["total"] + slack
    ):
        raise ValueError(f"table {path}: the cumulative profile is not monotone")
    return table


def walk_table(
    g: float,
    eta: float,
    settings: TableSettings,
    photons: int,
    ladder_top: float | None = None,
    seed: int = 0,
    progress: bool = True,
    shipped: bool = False,
) -> tuple[dict, Path]:
    """Walk one table now (the deep walk, or with ``ladder_top`` that rung), build it and save it
    to the cache (or, ``shipped``, among the package's tables): (table, path)."""
    tallies = trace_half_space(
        g,
        eta,
        photons,
        albedo_top=settings.albedo_top if ladder_top is None else ladder_top,
        seed=seed,
        radius_range=settings.radius_range,
        n_radius=settings.n_radius,
        max_order=settings.max_order,
        progress=progress,
        incidence_cosine=settings.incidence_cosine,
    )
    table = build_table(tallies, settings)
    path = table_path(g, eta, settings, shipped=shipped, ladder_top=ladder_top)
    save_table(path, table)
    return table, path


def _load_or_walk(g, eta, settings, ladder_top, photons, progress, seed) -> dict:
    """One walk's table: shipped, cached (with at least ``photons``), or walked now and cached."""
    key = settings.key(g, eta) if ladder_top is None else settings.ladder_key(g, eta, ladder_top)
    for shipped in (True, False):
        path = table_path(g, eta, settings, shipped=shipped, ladder_top=ladder_top)
        if not path.exists():
            continue
        try:
            table = load_table(path, key)
        except ValueError as error:
            if shipped:
                raise
            warnings.warn(f"{error}; regenerating it", stacklevel=3)
            continue
        if int(table["n_photons"]) >= photons or shipped:
            return table
    return walk_table(g, eta, settings, photons, ladder_top, seed, progress)[0]


def half_space_table(
    g: float, eta: float, settings: TableSettings | None = None, progress: bool = True, seed: int = 0
) -> dict:
    """The table for (g, eta): the deep walk at ``settings.albedo_top`` and the cheaper ladder
    walks at lower top albedos (``settings.albedo_ladder``), each shipped, cached, or walked now
    (and cached), averaged node by node (:func:`combine_tables`).

    A cached file that fails to load (truncated, another key, corrupt) is reported, replaced and
    never used.  Generating takes about 1-2 minutes on 2 cores (:meth:`TableSettings.photons`).
    """
    settings = settings or TableSettings()
    deep = _load_or_walk(g, eta, settings, None, settings.photons(g), progress, seed)
    ladder = [
        _load_or_walk(g, eta, settings, top, settings.ladder_photons(g, factor), progress, seed + 1 + i)
        for i, (top, factor) in enumerate(settings.albedo_ladder)
    ]
    return combine_tables(deep, ladder)


def exit_shape_nodes(table: dict, eta: float) -> np.ndarray:
    """(K, M): per albedo node, the walk's exit radiance over the diffuse Fresnel-weighted one at
    the exit nodes (:data:`EXIT_NODES`), from its 16 exit-cosine bins (every radius): a least-squares
    fit of the hat functions, normalised so that the exitance is unchanged."""
    counts = table["exit_cosines"].sum(axis=1)  # (K, 16): every radius class
    bins = counts.shape[-1]
    mu = (np.arange(bins) + 0.5) / bins
    assumed = (1.0 - np.asarray(optics.fresnel_reflectance(mu, eta), np.float64)) * mu
    assumed = assumed / assumed.sum()
    ratio = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1e-300) / assumed
    hats = np.maximum(0.0, 1.0 - np.abs(mu[:, None] - EXIT_NODES[None, :]) / (EXIT_NODES[1] - EXIT_NODES[0]))
    shape, *_ = np.linalg.lstsq(hats, ratio.T, rcond=None)  # (M, K)
    shape = shape.T
    return shape / ((shape @ hats.T) @ assumed)[:, None]


def exit_shape_basis(shapes: np.ndarray, tolerance: float):
    """(basis (R, M) with orthonormal rows, coefficients (K, R), error): the fewest right singular
    vectors of the exit shapes (K, M) (:func:`exit_shape_nodes`) that reproduce every albedo
    node's shape within ``tolerance`` (relative, at every exit node); ``error`` is the largest
    relative difference left.  The shapes of a table have numerical rank 3-5, so the linear form
    needs R blocks of columns per incidence node instead of M = 9."""
    _, values, vt = np.linalg.svd(shapes, full_matrices=False)
    for rank in range(1, len(values) + 1):
        coefficients = shapes @ vt[:rank].T
        error = float(np.max(np.abs(coefficients @ vt[:rank] / shapes - 1.0)))
        if error <= tolerance:
            break
    return vt[:rank], coefficients, error


@functools.partial(jax.jit, static_argnums=(0, 1))
def _multiple_at_albedo_one_program(g: float, eta: float):
    # one compiled program (eagerly, its ~100 small operations each compiled once: seconds)
    white = Material.unchecked(jnp.zeros(3), jnp.ones(3), jnp.full(3, g), eta)
    entering = optics.fresnel_transmittance(jnp.ones(()), eta)
    return 1.0 - single.total_reflectance(white, 1.0)[0] / entering


def _multiple_at_albedo_one(g: float, eta: float) -> float:
    """Orders >= 2 per unit entering flux of a conservative half-space: 1 - single (exact: a
    conservative half-space returns all the light that entered)."""
    with jax.enable_x64(True):
        return float(_multiple_at_albedo_one_program(float(g), float(eta)))


@eqx.filter_jit
def _interpolants(log_u, log_rho, cumulative, total, coefficients):
    # the splines' derivative set-up as one program, not one compile per eager operation
    def line(values):
        return interpax.Interpolator1D(log_u, values, method="cubic2", extrap=True, even_spacing=True)

    # both axes are log-spaced: the cell by arithmetic, no search (even_spacing)
    surface = interpax.Interpolator2D(
        log_u, log_rho, cumulative, method="cubic2", extrap=True, even_spacing=True
    )
    return surface, line(total), line(coefficients)


def _safe_ratio(num, den):
    """num / den with den = 0 mapped to a ratio of 1 (the double-where guard for derivatives)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 1.0)


class TabulatedHalfSpace(ProfileModel):
    """Exact half-space transport from a Monte Carlo table (module docstring).

    ``TabulatedHalfSpace()`` (the registry's ``"tabulated"``) is unbound: the renderer and the
    fits bind it to the material's g and eta (:meth:`for_material`) before tracing, loading or
    generating the table.  ``TabulatedHalfSpace.for_medium(g, eta)`` binds it directly.
    Differentiable in sigma_a and sigma_s; g and eta are those of the table (a material with
    others is refused).

    Args:
        settings: the table's settings (:class:`TableSettings`).
        exit_tolerance: the exit shape is kept in the fewest singular vectors of the table's
            shapes that reproduce each albedo node's within this relative error
            (:func:`exit_shape_basis`; 0 keeps them all): fewer columns in the linear form, so
            cheaper MCMC.  The error left is ``exit_shape_error``.
    """

    settings: TableSettings = eqx.field(static=True, default=TableSettings())
    exit_tolerance: float = eqx.field(static=True, default=EXIT_TOLERANCE)
    g: float | None = eqx.field(static=True, default=None)
    eta: float | None = eqx.field(static=True, default=None)
    interpolant: interpax.Interpolator2D | None = None
    totals: interpax.Interpolator1D | None = None
    exit_shapes: interpax.Interpolator1D | None = None  # the shape's coefficients in the basis
    shape_basis: jax.Array | None = None  # (R, M), orthonormal rows
    log_u_range: tuple | None = eqx.field(static=True, default=None)
    log_rho_range: tuple | None = eqx.field(static=True, default=None)
    # orders >= 2 of a conservative half-space: all the entering light but the single-scattered
    # (depends on g and eta only: computed once at binding, a 64 x 64 quadrature)
    multiple_at_albedo_one: float | None = eqx.field(static=True, default=None)
    exit_shape_error: float | None = eqx.field(static=True, default=None)
    name: ClassVar[str] = "tabulated"
    separates_single: ClassVar[bool] = True
    fixed_g: ClassVar[bool] = True

    @classmethod
    def for_medium(
        cls,
        g: float,
        eta: float,
        settings: TableSettings | None = None,
        progress: bool = True,
        exit_tolerance: float = EXIT_TOLERANCE,
    ):
        # eagerly even when called while jax traces a function (a render under jit that binds
        # the default model): the table's arrays are constants, never tracers.  Outside a trace
        # no such context: within it every jitted helper runs operation by operation (seconds).
        tracing = isinstance(jnp.zeros(()), jax.core.Tracer)
        with jax.ensure_compile_time_eval() if tracing else contextlib.nullcontext():
            if not 0.0 <= float(exit_tolerance) < 1.0:
                raise ValueError(f"exit_tolerance must lie in [0, 1), got {exit_tolerance}")
            settings = settings or TableSettings()
            table = half_space_table(g, eta, settings, progress=progress)
            log_u = np.log(table["u_nodes"])
            log_rho = np.log(table["radius_edges"])
            dtype = jnp.result_type(float)
            basis, coefficients, shape_error = exit_shape_basis(
                exit_shape_nodes(table, eta), float(exit_tolerance)
            )
            surface, totals, shapes = _interpolants(
                jnp.asarray(log_u, dtype),
                jnp.asarray(log_rho, dtype),
                jnp.asarray(table["cumulative"], dtype),
                jnp.asarray(table["total"], dtype),
                jnp.asarray(coefficients, dtype),
            )
            return cls(
                settings=settings,
                exit_tolerance=float(exit_tolerance),
                g=float(g),
                eta=float(eta),
                interpolant=surface,
                totals=totals,
                exit_shapes=shapes,
                shape_basis=jnp.asarray(basis, dtype),
                log_u_range=(float(log_u[0]), float(log_u[-1])),
                log_rho_range=(float(log_rho[0]), float(log_rho[-1])),
                multiple_at_albedo_one=_multiple_at_albedo_one(g, eta),
                exit_shape_error=shape_error,
            )

    def for_material(self, material: Material) -> TabulatedHalfSpace:
        if isinstance(material.g, jax.core.Tracer) or isinstance(material.eta, jax.core.Tracer):
            if self.interpolant is None:
                raise ValueError(
                    "the tabulated model loads a table for the material's g and eta, which are traced "
                    "here: bind it before tracing, model = bssrdf_jax.models.resolve_model('tabulated')"
                    ".for_material(material) (or TabulatedHalfSpace.for_medium(g, eta)), or use model='pbd'"
                )
            return self
        g = np.asarray(material.g, np.float64)
        eta = float(material.eta)
        if np.ptp(g) > 1e-9:
            raise ValueError(
                f"the tabulated model needs one g for all channels, got {g.tolist()}: use model='pbd' "
                "for a g per channel"
            )
        if self.interpolant is not None:
            if abs(g[0] - self.g) > 1e-6 or abs(eta - self.eta) > 1e-6:
                raise ValueError(
                    f"this table is for g = {self.g}, eta = {self.eta}; the material has g = {g[0]}, eta = {eta}"
                )
            return self
        return TabulatedHalfSpace.for_medium(
            float(g[0]), eta, self.settings, exit_tolerance=self.exit_tolerance
        )

    # --- evaluation -----------------------------------------------------------------------

    def _check(self, material: Material) -> Material:
        if self.interpolant is None:
            raise ValueError(
                "TabulatedHalfSpace is unbound: use .for_material(material) or .for_medium(g, eta)"
            )
        if not isinstance(material.g, jax.core.Tracer) and not isinstance(material.eta, jax.core.Tracer):
            # values (numpy, not jnp: jnp would stage the comparison into a traced caller's program)
            g, eta = np.asarray(material.g, np.float64), float(np.asarray(material.eta))
            if np.max(np.abs(g - self.g)) > 1e-6 or abs(eta - self.eta) > 1e-6:
                raise ValueError(f"this table is for g = {self.g}, eta = {self.eta}; the material differs")
            return material
        bad = (jnp.max(jnp.abs(material.g - self.g)) > 1e-6) | (jnp.abs(material.eta - self.eta) > 1e-6)
        return eqx.error_if(
            material, bad, f"the tabulated model's table is for g = {self.g}, eta = {self.eta}"
        )

    def _ranges(self):
        u_lo, u_hi = np.exp(self.log_u_range[0]), np.exp(self.log_u_range[1])
        rho_lo, rho_hi = np.exp(self.log_rho_range[0]), np.exp(self.log_rho_range[1])
        return u_lo, u_hi, rho_lo, rho_hi

    @staticmethod
    def _optical(material: Material, absorption):
        """The medium in optical units (sigma_t = 1) with this 1 - albedo, (3,)."""
        return Material.unchecked(absorption, 1.0 - absorption, material.g, material.eta)

    @staticmethod
    def _proxy_disk(medium, rho):
        """The better dipole's disk integral at per-channel radii rho (..., 3), each channel with
        its own coefficients (one evaluation: the closed form broadcasts over channels)."""
        terms = better_dipole_terms(medium)
        return medium.albedo_reduced * point_source_disk(rho, medium.z_r, *terms)

    def _cumulative_optical(self, material: Material, rho, with_slope: bool = False):
        """C(u, rho) (..., 3) at per-channel optical radii rho (..., 3), every region (docstring);
        with ``with_slope`` also dC/d ln rho, each piece's derivative in closed form (the spline's
        own, the continuations' analytic ones), not by autodiff: a profile is then a first-order
        function of the material, and its gradient compiles in seconds (autodiff of C in ln rho
        made value_and_grad of the profile a second-order program that XLA took 90 s to compile)."""
        u_lo, u_hi, rho_lo, rho_hi = self._ranges()
        absorption = material.sigma_a / material.sigma_t  # 1 - albedo, (3,)
        u = sqrt0(absorption)
        # clamped with where, so that at a grid edge itself the in-range branch keeps its full
        # derivative (jnp.clip would halve it there); clamped before the log: no log(0)
        u_in = jnp.where(u < u_lo, u_lo, jnp.where(u > u_hi, u_hi, u))
        rho_in = jnp.where(rho < rho_lo, rho_lo, jnp.where(rho > rho_hi, rho_hi, rho))
        x = jnp.broadcast_to(jnp.log(u_in), rho.shape).reshape(-1)
        y = jnp.log(rho_in).reshape(-1)
        values = self.interpolant(x, y).reshape(rho.shape)
        slopes = self.interpolant(x, y, dy=1).reshape(rho.shape) if with_slope else jnp.zeros_like(values)

        # the two continuations below are branches (lax.cond), evaluated only when some point
        # needs them: most renders need neither, and they cost two spline and two dipole
        # evaluations per point (under vmap they become selects, as the wheres inside them are)
        def above_top(both):
            # albedo above the top node (sigma_a -> 0): a cubic in u matching value, slope and
            # curvature at the node (C^2) and flat at u = 0 (C is smooth in the albedo at every
            # radius); linear in the node's value and u-derivatives, so its ln rho slope is the
            # same cubic of their ln rho derivatives
            values, slopes = both
            edge = jnp.full_like(x, self.log_u_range[0])
            du = jnp.minimum(u, u_lo) - u_lo

            def continued(value, dy):
                c_x = self.interpolant(edge, y, dx=1, dy=dy).reshape(rho.shape)  # d/d log u
                c_xx = self.interpolant(edge, y, dx=2, dy=dy).reshape(rho.shape)
                slope, curvature = c_x / u_lo, (c_xx - c_x) / u_lo**2
                cubic = (curvature * u_lo - slope) / (3.0 * u_lo**2)
                return value + du * (slope + du * (0.5 * curvature + du * cubic))

            values_above = jnp.where(u < u_lo, continued(values, 0), values)
            slopes_above = jnp.where(u < u_lo, continued(slopes, 1), slopes) if with_slope else slopes
            return values_above, slopes_above

        values, slopes = jax.lax.cond(jnp.any(u < u_lo), above_top, lambda both: both, (values, slopes))

        def beyond_last(both):
            # radii beyond the last node: what is left to leave falls off like the better dipole's,
            # C = T - (T - C_last) left(rho) / left(rho_last), left = total - disk(rho); so
            # dC / d ln rho = (T - C_last) / left(rho_last) 2 pi rho^2 R_proxy(rho)
            values, slopes = both
            total_edge = jnp.where(
                u < u_lo, self._total_above_top(material, jnp.minimum(u, u_lo)), self.totals(jnp.log(u_in))
            )
            inside = self._optical(material, u_in * u_in)
            proxy_total = BetterDipole().total(inside)
            far = jnp.maximum(rho, rho_hi)
            left = proxy_total - self._proxy_disk(inside, far)
            left_edge = proxy_total - self._proxy_disk(inside, jnp.full_like(rho, rho_hi))
            values_beyond = jnp.where(
                rho > rho_hi, total_edge - (total_edge - values) * _safe_ratio(left, left_edge), values
            )
            if not with_slope:
                return values_beyond, slopes
            terms = better_dipole_terms(inside)
            exitance, _ = point_source_exitance(far, inside.z_r, *terms)
            falloff = 2.0 * jnp.pi * far**2 * inside.albedo_reduced * exitance
            slopes_beyond = jnp.where(
                rho > rho_hi, (total_edge - values) * _safe_ratio(falloff, left_edge), slopes
            )
            return values_beyond, slopes_beyond

        values, slopes = jax.lax.cond(jnp.any(rho > rho_hi), beyond_last, lambda both: both, (values, slopes))
        # radii below the first node: C ~ rho^2 (so dC / d ln rho = 2 C)
        values = jnp.where(rho < rho_lo, values * (jnp.minimum(rho, rho_lo) / rho_lo) ** 2, values)
        slopes = jnp.where(rho < rho_lo, 2.0 * values, slopes)
        # albedo below the lowest node: orders >= 2 scale as albedo^2
        albedo, albedo_lo = 1.0 - absorption, 1.0 - u_hi**2
        scale = jnp.where(u > u_hi, (jnp.minimum(albedo, albedo_lo) / albedo_lo) ** 2, 1.0)
        if with_slope:
            return values * scale, slopes * scale
        return values * scale

    def _total_above_top(self, material: Material, u):
        """The total for albedo above the top node: the quadratic in u through the table's value
        and slope at the top node and the exact value at albedo 1 (a conservative half-space
        returns all the light that entered: multiple = 1 - single)."""
        u_lo = np.exp(self.log_u_range[0])
        x_lo = jnp.full_like(u, self.log_u_range[0])
        value, slope = self.totals(x_lo), self.totals(x_lo, dx=1) / u_lo  # d/du = (d/d log u) / u
        at_one = self.multiple_at_albedo_one
        curvature = (at_one + slope * u_lo - value) / u_lo**2
        return at_one + (slope - 2.0 * curvature * u_lo) * u + curvature * u * u

    def _total_optical(self, material: Material):
        u_lo, u_hi, _, _ = self._ranges()
        absorption = material.sigma_a / material.sigma_t
        u = sqrt0(absorption)
        u_in = jnp.where(u < u_lo, u_lo, jnp.where(u > u_hi, u_hi, u))
        total = self.totals(jnp.log(u_in))
        total = jnp.where(u < u_lo, self._total_above_top(material, jnp.minimum(u, u_lo)), total)
        albedo, albedo_lo = 1.0 - absorption, 1.0 - u_hi**2
        return jnp.where(u > u_hi, total * (jnp.minimum(albedo, albedo_lo) / albedo_lo) ** 2, total)

    def exit_shape(self, material: Material):
        """(3, M): the walk's exit radiance shape (every radius) at the material's albedo."""
        material = self._check(material)
        u_lo, u_hi, _, _ = self._ranges()
        u = sqrt0(material.sigma_a / material.sigma_t)
        coefficients = self.exit_shapes(jnp.log(jnp.where(u < u_lo, u_lo, jnp.where(u > u_hi, u_hi, u))))
        return coefficients @ self.shape_basis

    def exit_shape_basis(self):
        return self.shape_basis

    def disk(self, radius, material: Material, inner=0.0):
        material = self._check(material)
        radius = jnp.asarray(radius, material.sigma_a.dtype)
        inner = jnp.broadcast_to(jnp.asarray(inner, radius.dtype), radius.shape)
        both = jnp.stack([radius, inner])[..., None] * material.sigma_t  # (2, ..., 3): one evaluation
        cumulative = self._cumulative_optical(material, both)
        return cumulative[0] - cumulative[1]

    def bins(self, edges, material: Material):
        material = self._check(material)
        edges = jnp.asarray(edges, material.sigma_a.dtype)
        cumulative = self._cumulative_optical(material, edges[:, None] * material.sigma_t)  # (B + 1, 3)
        return cumulative[1:] - cumulative[:-1]

    def disk_and_bins(self, near_radius, edges, material: Material):
        # one evaluation of C at 0 (exactly 0) and every edge, not one for the disk and one for the bins
        edges = jnp.asarray(edges, material.sigma_a.dtype)
        return self.bins(jnp.concatenate([jnp.zeros_like(edges[:1]), edges]), material)

    def total(self, material: Material):
        return self._total_optical(self._check(material))

    def profile(self, r, material: Material):
        """R(r) = sigma_t^2 (dC/d log rho) / (2 pi rho^2), rho = sigma_t r (the slope of C in
        closed form, :meth:`_cumulative_optical`).

        Far beyond the walk's last photons (e.g. rho > 30 at albedo 0.9) the C^2 spline of the
        flat cumulative may ring below zero by ~1e-11 of the profile's peak; bins and disks,
        differences of C, are unaffected at that level."""
        material = self._check(material)
        r = jnp.asarray(r, material.sigma_a.dtype)
        sigma_t = material.sigma_t
        rho = jnp.maximum(r, 1e-30)[..., None] * sigma_t
        _, slope = self._cumulative_optical(material, rho, with_slope=True)
        return sigma_t**2 * slope / (2.0 * jnp.pi * rho**2)

    def pointwise(self, material: Material, r_min, r_max):
        dtype = material.sigma_a.dtype
        log_nodes = jnp.linspace(jnp.log(jnp.asarray(r_min, dtype)), jnp.log(jnp.asarray(r_max, dtype)), 2048)
        return LogRadiusTable(log_nodes, self.profile(jnp.exp(log_nodes), material))
