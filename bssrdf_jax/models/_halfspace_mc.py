"""Exact half-space transport by Monte Carlo: the photon random walk that fills the tabulated model.

A semi-infinite medium z > 0 with sigma_t = 1 (lengths in mean free paths), the Henyey-Greenstein
phase of mean cosine g and a smooth boundary of relative index eta (Fresnel reflection and total
internal reflection at z = 0).  A pencil beam enters at the origin (per unit flux that entered),
along +z at normal incidence, or for an oblique beam of outside cosine mu_i along its refracted
direction (sin_t, 0, cos_t), sin_t = sqrt(1 - mu_i^2) / eta; exit radii are measured from the entry
point (the azimuthal average the renderer's radial profile uses).  Photons walk at a top albedo alpha_0 (analog absorption: each
collision survives with probability alpha_0); every photon that leaves is tallied by its exit
radius and its scattering order n, and by its exit cosine.  For any albedo alpha <= alpha_0 the
exact tallies are then the same photons weighted by (alpha / alpha_0)^n (weights <= 1: no
variance blow-up), so one walk serves every albedo (:func:`albedo_weights`).

Pure JAX: a fixed batch of lanes steps in a jitted ``while_loop``; a lane whose photon leaves or
is absorbed takes the next photon of the budget, so lanes stay busy while walks have very
different lengths; when few lanes are left the batch is compacted.  Memory is bounded by the
batch and the tallies (orders up to ``max_order``, which ends the rare longer walks: their share
of the light is reported as ``truncated``).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..physics import optics

__all__ = ["HalfSpaceTallies", "albedo_weights", "trace_half_space"]

# exit cosine bins (outside the medium) and the radius classes they are split by (mfp)
EXIT_COSINE_BINS = 16
EXIT_RADIUS_CLASSES = (0.3, 3.0)


@dataclasses.dataclass(frozen=True)
class HalfSpaceTallies:
    """Exit counts of one walk.

    ``radius_edges`` (J + 1,) mfp, log-spaced; ``radius_counts`` (max_order + 2, J + 2): photons by
    order n (row n; the last row holds orders > max_order) and exit radius (column 0: below the
    first edge, column J + 1: beyond the last); ``cosine_counts`` (max_order + 2, 3, 16): by
    order, radius class (< 0.3, 0.3-3, > 3 mfp) and the outside exit cosine (16 equal bins);
    ``n_photons`` walked, ``truncated``: photons still inside at ``max_order`` collisions;
    ``incidence_cosine``: the beam's outside cosine.
    """

    g: float
    eta: float
    albedo_top: float
    n_photons: int
    max_order: int
    radius_edges: np.ndarray
    radius_counts: np.ndarray
    cosine_counts: np.ndarray
    truncated: int
    seconds: float
    incidence_cosine: float = 1.0


def albedo_weights(albedos, albedo_top: float, max_order: int) -> np.ndarray:
    """(K, max_order + 2): the weight (alpha / alpha_0)^n of order n at each albedo (float64)."""
    albedos = np.asarray(albedos, np.float64)
    if np.any(albedos > albedo_top * (1 + 1e-12)) or np.any(albedos <= 0):
        raise ValueError(f"albedos must lie in (0, {albedo_top}] (the walk's top albedo)")
    orders = np.arange(max_order + 2, dtype=np.float64)
    return np.exp(orders[None, :] * np.log(albedos[:, None] / albedo_top))


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _uniforms(counter, n: int):
    """(lanes, n) uniforms in [0, 1) (float32) and the advanced counters: SplitMix64 per lane
    (Steele, Lea & Flood 2014), far cheaper on a CPU than a cryptographic counter-based generator."""
    out = []
    for _ in range(n):
        counter = counter + _GOLDEN
        z = counter
        z = (z ^ (z >> np.uint64(30))) * _MIX1
        z = (z ^ (z >> np.uint64(27))) * _MIX2
        z = z ^ (z >> np.uint64(31))
        out.append((z >> np.uint64(40)).astype(jnp.float32) * np.float32(2.0**-24))
    return jnp.stack(out, axis=1), counter


def _hg_cosine(u, g):
    """Henyey-Greenstein scattering cosine from a uniform u (inverse CDF; isotropic when |g| ~ 0)."""
    isotropic = 2.0 * u - 1.0
    gs = jnp.where(jnp.abs(g) < 1e-4, 0.5, g)
    frac = (1.0 - gs * gs) / (1.0 - gs + 2.0 * gs * u)
    skewed = (1.0 + gs * gs - frac * frac) / (2.0 * gs)
    return jnp.clip(jnp.where(jnp.abs(g) < 1e-4, isotropic, skewed), -1.0, 1.0)


def _rotate(d, cos_t, phi):
    """Directions at angle acos(cos_t) and azimuth phi about the unit vectors d (B, 3).

    The frame about d: the cross product with whichever of z or x is less aligned with d,
    normalised (independent of the test tracer's branchless frame, on purpose)."""
    sin_t = jnp.sqrt(jnp.maximum(0.0, 1.0 - cos_t * cos_t))
    helper = jnp.where(
        jnp.abs(d[:, 2:3]) < 0.9, jnp.array([0.0, 0.0, 1.0], d.dtype), jnp.array([1.0, 0.0, 0.0], d.dtype)
    )
    a = jnp.cross(d, helper)
    a = a * jax.lax.rsqrt(jnp.sum(a * a, axis=1, keepdims=True))
    b = jnp.cross(d, a)
    return cos_t[:, None] * d + (sin_t * jnp.cos(phi))[:, None] * a + (sin_t * jnp.sin(phi))[:, None] * b


@functools.partial(jax.jit, static_argnames=("n_iterations", "max_order", "n_radius"))
def _advance(
    state, key, budget, albedo_top, g, eta, log_edge0, log_step, entry, n_iterations, max_order, n_radius
):
    """Step every lane ``n_iterations`` times (or until the budget is spent and all lanes idle)."""

    def cond(carry):
        i, state, _ = carry
        return (i < n_iterations) & ((state["started"] < budget) | jnp.any(state["alive"]))

    def body(carry):
        i, s, key = carry
        u, rng = _uniforms(s["rng"], 5)
        pos, d, alive, order = s["pos"], s["dir"], s["alive"], s["order"]
        flight = -jnp.log1p(-u[:, 0])
        z_new = pos[:, 2] + d[:, 2] * flight
        at_boundary = alive & (z_new < 0.0)
        t_b = jnp.where(at_boundary, -pos[:, 2] / jnp.where(d[:, 2] < 0, d[:, 2], -1.0), 0.0)
        exit_xy = pos[:, :2] + t_b[:, None] * d[:, :2]
        cos_inside = jnp.clip(-d[:, 2], 0.0, 1.0)
        reflect = at_boundary & (u[:, 1] < optics.fresnel_reflectance(cos_inside, 1.0 / eta))
        escape = at_boundary & ~reflect
        # tallies: exit radius bin (log-spaced, arithmetic) and outside cosine
        rho = jnp.sqrt(jnp.sum(exit_xy * exit_xy, axis=1))
        column = jnp.floor((jnp.log(jnp.maximum(rho, 1e-30)) - log_edge0) / log_step).astype(jnp.int32) + 1
        column = jnp.clip(column, 0, n_radius + 1)
        row = jnp.minimum(order, max_order + 1)
        radius_counts = s["radius_counts"].at[row, column].add(escape.astype(jnp.int32))
        cos_outside = optics.refracted_cosine(cos_inside, 1.0 / eta)
        mu_bin = jnp.clip(
            jnp.floor(cos_outside * EXIT_COSINE_BINS).astype(jnp.int32), 0, EXIT_COSINE_BINS - 1
        )
        radius_class = (rho >= EXIT_RADIUS_CLASSES[0]).astype(jnp.int32) + (rho >= EXIT_RADIUS_CLASSES[1])
        cosine_counts = s["cosine_counts"].at[row, radius_class, mu_bin].add(escape.astype(jnp.int32))
        # reflected photons restart their flight at the boundary (memoryless), mirrored
        reflected_pos = jnp.concatenate([exit_xy, jnp.zeros_like(t_b)[:, None]], axis=1)
        reflected_dir = d * jnp.array([1.0, 1.0, -1.0], d.dtype)
        # collisions inside: absorbed with probability 1 - alpha_0, else scattered (HG)
        collide = alive & ~at_boundary
        survive = collide & (u[:, 2] < albedo_top)
        new_dir = _rotate(d, _hg_cosine(u[:, 3], g), 2.0 * jnp.pi * u[:, 4])
        moved = pos + flight[:, None] * d
        pos = jnp.where(reflect[:, None], reflected_pos, jnp.where(survive[:, None], moved, pos))
        d = jnp.where(reflect[:, None], reflected_dir, jnp.where(survive[:, None], new_dir, d))
        order = jnp.where(survive, order + 1, order)
        truncate = survive & (order > max_order)
        alive = reflect | (survive & ~truncate)
        # idle lanes take the next photons of the budget
        idle = ~alive
        rank = jnp.cumsum(idle, dtype=jnp.int32) - 1
        spawn = idle & (s["started"] + rank < budget)
        n_spawned = jnp.sum(spawn, dtype=jnp.int32)
        pos = jnp.where(spawn[:, None], 0.0, pos)
        d = jnp.where(spawn[:, None], entry.astype(d.dtype), d)
        order = jnp.where(spawn, 0, order)
        new = {
            "pos": pos,
            "dir": d,
            "order": order,
            "alive": alive | spawn,
            "started": s["started"] + n_spawned,
            "truncated": s["truncated"] + jnp.sum(truncate, dtype=jnp.int32),
            "radius_counts": radius_counts,
            "cosine_counts": cosine_counts,
            "rng": rng,
        }
        return i + 1, new, key

    _, state, key = jax.lax.while_loop(cond, body, (0, state, key))
    return state, key


def _empty_state(lanes: int, max_order: int, n_radius: int, seed: int) -> dict:
    # distinct SplitMix64 streams per lane: counters spaced 2^40 apart from a seeded origin
    origin = np.uint64(np.random.default_rng(seed).integers(2**63))
    counters = origin + np.arange(lanes, dtype=np.uint64) * np.uint64(2**40)
    return {
        "rng": jnp.asarray(counters, jnp.uint64),
        "pos": jnp.zeros((lanes, 3), jnp.float32),
        "dir": jnp.tile(jnp.array([0.0, 0.0, 1.0], jnp.float32), (lanes, 1)),
        "order": jnp.zeros(lanes, jnp.int32),
        "alive": jnp.zeros(lanes, bool),
        "started": jnp.zeros((), jnp.int32),
        "truncated": jnp.zeros((), jnp.int32),
        "radius_counts": jnp.zeros((max_order + 2, n_radius + 2), jnp.int32),
        "cosine_counts": jnp.zeros((max_order + 2, 3, EXIT_COSINE_BINS), jnp.int32),
    }


def _compact(state: dict, lanes: int) -> dict:
    """The live lanes of ``state`` in a batch of ``lanes`` (idle lanes padded)."""
    alive = np.asarray(state["alive"])
    keep = np.flatnonzero(alive)
    assert len(keep) <= lanes
    out = dict(state)
    for name in ("pos", "dir", "order", "alive", "rng"):
        value = np.asarray(state[name])
        padded = np.zeros((lanes,) + value.shape[1:], value.dtype)
        padded[: len(keep)] = value[keep]
        if name == "dir":
            padded[len(keep) :] = (0.0, 0.0, 1.0)
        out[name] = jnp.asarray(padded)
    return out


def trace_half_space(
    g: float,
    eta: float,
    n_photons: int,
    albedo_top: float = 0.9999,
    seed: int = 0,
    radius_range=(1e-3, 1e3),
    n_radius: int = 96,
    max_order: int = 65536,
    lanes: int = 32768,
    progress: bool = True,
    incidence_cosine: float = 1.0,
) -> HalfSpaceTallies:
    """Walk ``n_photons`` photons through the half-space (module docstring); float64 throughout.

    Args:
        g: HG mean cosine in (-1, 1); eta: relative index in [1, 3].
        n_photons: photons launched (each leaves, is absorbed, or is truncated).
        albedo_top: the albedo walked at; tallies serve every albedo up to it.
        radius_range, n_radius: the log-spaced exit-radius bins (mfp).
        max_order: collisions after which a walk is ended (counted as truncated).
        lanes: photons stepped at once (memory ~ lanes x 100 bytes plus the tallies,
            (max_order + 2) x (n_radius + 50) x 4 bytes).
        incidence_cosine: the beam's cosine outside the medium, in (0, 1] (1: normal incidence).
    """
    import time

    if not -1.0 < g < 1.0:
        raise ValueError(f"g must lie in (-1, 1), got {g}")
    if not 1.0 <= eta <= 3.0:
        raise ValueError(f"eta must lie in [1, 3], got {eta}")
    if not 0.0 < albedo_top < 1.0:
        raise ValueError(f"albedo_top must lie in (0, 1), got {albedo_top}")
    if not 0.0 < incidence_cosine <= 1.0:
        raise ValueError(f"incidence_cosine must lie in (0, 1], got {incidence_cosine}")
    if int(n_photons) != n_photons or n_photons < 1:
        raise ValueError(f"n_photons must be a positive integer, got {n_photons}")
    start = time.perf_counter()
    edges = np.geomspace(radius_range[0], radius_range[1], n_radius + 1)
    log_step = math.log(edges[1] / edges[0])
    with jax.enable_x64(True):
        key = jax.random.PRNGKey(seed)
        state = _empty_state(lanes, max_order, n_radius, seed)
        f32 = np.float32
        sin_t = math.sqrt(1.0 - float(incidence_cosine) ** 2) / float(eta)
        entry = jnp.asarray([sin_t, 0.0, math.sqrt(1.0 - sin_t * sin_t)], jnp.float32)
        args = (f32(albedo_top), f32(g), f32(eta), f32(math.log(edges[0])), f32(log_step), entry)
        bar = tqdm(
            total=int(n_photons),
            desc=f"half-space walk g={g:g} eta={eta:g}"
            + ("" if incidence_cosine == 1.0 else f" mu_i={incidence_cosine:g}"),
            disable=not progress,
            leave=False,
        )
        done = 0
        while True:
            state, key = _advance(
                state, key, int(n_photons), *args, n_iterations=256, max_order=max_order, n_radius=n_radius
            )
            alive = int(np.sum(np.asarray(state["alive"])))
            started = int(state["started"])
            finished = started - alive
            bar.update(finished - done)
            done = finished
            if started >= n_photons and alive == 0:
                break
            if started >= n_photons and alive < lanes // 8 and lanes > 256:
                lanes = max(256, lanes // 8)
                state = _compact(state, lanes)
        bar.close()
        radius_counts = np.asarray(state["radius_counts"], np.int64)
        cosine_counts = np.asarray(state["cosine_counts"], np.int64)
        truncated = int(state["truncated"])
    return HalfSpaceTallies(
        g=float(g),
        eta=float(eta),
        albedo_top=float(albedo_top),
        n_photons=int(n_photons),
        max_order=int(max_order),
        radius_edges=edges,
        radius_counts=radius_counts,
        cosine_counts=cosine_counts,
        truncated=truncated,
        seconds=time.perf_counter() - start,
        incidence_cosine=float(incidence_cosine),
    )
