"""Single scattering tabulated over path length for one phase function (a fit with g fixed).

Along each refracted view ray the single-scattered radiance is ``int f(t) exp(-sigma_t l(t)) dt``
(seed eqs. 7-9; ``l`` = view depth + refracted light path s_i', ``f`` = sigma_s p(mu) x beam flux
density).  With g fixed, everything but ``sigma_s`` and the exponential is geometry, so the
image is linear in ``exp(-sigma_t l_j)`` at fixed path lengths ``l_j``:

    L_ss[p, c] = sigma_s[c] sum_j k_j(sigma_t[c]) (left[c, p, j] E_j + right[c, p, j] E_{j+1}),
    E_j = exp(-sigma_t l_j),  k_j = tanh(h_j / 2) / (h_j / 2),  h_j = sigma_t (l_{j+1} - l_j),

where ``left``/``right`` are the exact integrals of ``f dt`` against the two hat functions of
interval j (the exponential interpolated linearly in l), and ``k_j`` corrects the chord of the
exponential so that a constant density is integrated exactly (the error left is third order in
``h_j``).  Evaluating it is one matrix product per channel instead of an exponential, a phase
function and a segment integral per pixel, light and node: what makes MCMC affordable.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..physics._material import Material
from ..scene._prepare import Prepared, pixel_mesh

__all__ = ["SingleScatteringTable", "tabulate_single_scattering"]

# the smallest positive path node, relative to the longest path in the scene
_SPAN = 1e-6
# the largest |material.g - table g| taken as equal
_G_TOLERANCE = 1e-6


class SingleScatteringTable(eqx.Module):
    """Single scattering of one prepared scene for one HG g, linear in exp(-sigma_t l).

    ``path_nodes`` (J + 1,) mm: 0, then J geometrically spaced path lengths up to the longest
    path of the scene.  ``coefficients`` (3, P, 2 J): per channel and pixel, the left-node then
    the right-node integrals of each interval (mm x radiance per unit sigma_s, exit factor
    included).  ``g`` (3 floats): the phase function it was tabulated for.
    """

    path_nodes: jax.Array
    coefficients: jax.Array
    g: tuple = eqx.field(static=True)

    @property
    def n_intervals(self) -> int:
        return int(self.path_nodes.shape[0]) - 1


def _hg(cos_theta, g):
    # single.hg_phase in numpy: the table is built in float64 whatever JAX's working precision
    denom = 1.0 + g * g - 2.0 * g * cos_theta
    return (1.0 - g * g) / (4.0 * np.pi * denom * np.sqrt(denom))


def _segment_pieces(grid, t0, t1, l0, l1, eps):
    """Split each view-ray segment at the path nodes it crosses.

    Returns (segment index, interval index, A, B, C, D) per piece, where with v the fraction
    along the segment and u the fraction along the interval, ``A = int (1-v)(1-u) dt``,
    ``B = int v (1-u) dt``, ``C = int (1-v) u dt``, ``D = int v u dt`` (Simpson: exact for the
    products of two linear functions).
    """
    n_intervals = len(grid) - 1
    dl = l1 - l0
    dl = np.where(np.abs(dl) < eps, eps, dl)  # a segment at constant path length: a thin sliver
    l1 = l0 + dl
    lo, hi = np.minimum(l0, l1), np.maximum(l0, l1)
    first = np.clip(np.searchsorted(grid, lo, "right") - 1, 0, n_intervals - 1)
    last = np.clip(np.searchsorted(grid, hi, "left") - 1, 0, n_intervals - 1)
    count = np.maximum(last, first) - first + 1
    seg = np.repeat(np.arange(len(t0)), count)
    offset = np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count)
    interval = first[seg] + offset
    a, b = grid[interval], grid[interval + 1]
    x0, x1 = np.maximum(lo[seg], a), np.minimum(hi[seg], b)
    dt_dl = (t1 - t0)[seg] / np.abs(dl)[seg]
    x = np.stack([x0, 0.5 * (x0 + x1), x1])  # (3, n)
    v = (x - l0[seg]) / dl[seg]
    u = (x - a) / (b - a)
    w = np.array([1.0, 4.0, 1.0])[:, None] * ((x1 - x0) * dt_dl / 6.0)
    return (
        seg,
        interval,
        np.sum(w * (1 - v) * (1 - u), 0),
        np.sum(w * v * (1 - u), 0),
        np.sum(w * (1 - v) * u, 0),
        np.sum(w * v * u, 0),
    )


def tabulate_single_scattering(prepared: Prepared, g, n_intervals: int = 128) -> SingleScatteringTable:
    """Tabulate the single scattering of ``prepared`` for the HG mean cosine ``g`` (numpy, once).

    Args:
        prepared: a prepared scene with its single-scattering term.
        g: scalar or (3,), in (-1, 1); the material's g must equal it when rendering.
        n_intervals: path-length intervals (accuracy/speed knob: the evaluation is a (P x 2J)
            matrix product per channel; its error: docs/validation.md).
    Returns:
        a :class:`SingleScatteringTable` to pass as ``single_table=`` to ``render``/``render_pixels``.
    """
    if not isinstance(prepared, Prepared):
        raise TypeError(f"prepared must come from bssrdf_jax.prepare, got {type(prepared).__name__}")
    if not prepared.has_single:
        raise ValueError(
            "the prepared scene has no single-scattering term (prepared with single=False, or unlit)"
        )
    if int(n_intervals) != n_intervals or n_intervals < 2:
        raise ValueError(f"n_intervals must be an integer >= 2, got {n_intervals}")
    g = np.broadcast_to(np.asarray(g, np.float64), (3,))
    if not np.all(np.isfinite(g)) or np.any(np.abs(g) >= 1):
        raise ValueError(f"g must lie in (-1, 1), got {g.tolist()}")
    n_intervals = int(n_intervals)
    nodes = np.asarray(prepared.ss_nodes, np.float64)  # (P, K+1)
    path = np.asarray(prepared.ss_path, np.float64)  # (P, L, K+1)
    n_pix, n_lights, n_nodes = path.shape
    # f at the nodes, exit factor folded in: (P, L, K+1, 3)
    f = _hg(np.asarray(prepared.ss_cos, np.float64)[..., None], g) * np.asarray(
        prepared.ss_weight, np.float64
    )
    f = f * np.asarray(prepared.ss_exit, np.float64)[:, None, None, None]
    top = max(float(path.max()), 1e-300) * (1.0 + 1e-9)
    grid = np.concatenate([[0.0], np.geomspace(top * _SPAN, top, n_intervals)])
    out = np.zeros((2, 3, n_pix * n_intervals))
    for light in range(n_lights):
        for k in range(n_nodes - 1):
            f0, f1 = f[:, light, k], f[:, light, k + 1]
            t0, t1 = nodes[:, k], nodes[:, k + 1]
            live = np.flatnonzero(np.any((f0 != 0) | (f1 != 0), axis=1) & (t1 > t0))
            if live.size == 0:
                continue
            seg, interval, a, b, c, d = _segment_pieces(
                grid, t0[live], t1[live], path[live, light, k], path[live, light, k + 1], 1e-9 * top
            )
            index = live[seg] * n_intervals + interval
            f0, f1 = f0[live][seg], f1[live][seg]
            for ch in range(3):
                out[0, ch] += np.bincount(index, a * f0[:, ch] + b * f1[:, ch], minlength=out.shape[-1])
                out[1, ch] += np.bincount(index, c * f0[:, ch] + d * f1[:, ch], minlength=out.shape[-1])
    out = out.reshape(2, 3, n_pix, n_intervals)
    dtype = prepared.position.dtype
    coefficients = jnp.asarray(np.concatenate([out[0], out[1]], axis=-1), dtype)
    mesh = pixel_mesh()
    if mesh is not None:  # pixels sharded like the prepared scene's
        spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(None, "pixels"))
        coefficients = jax.device_put(coefficients, spec)
    return SingleScatteringTable(jnp.asarray(grid, dtype), coefficients, tuple(float(x) for x in g))


def table_weights(path_nodes, material: Material):
    """(3, 2 J): what multiplies the table's coefficients, sigma_s k_j E_j and sigma_s k_j E_{j+1}."""
    sigma_t = material.sigma_t[:, None]  # (3, 1)
    e = jnp.exp(-sigma_t * path_nodes[None, :])  # (3, J+1)
    half = 0.5 * sigma_t * (path_nodes[1:] - path_nodes[:-1])[None, :]
    small = half < 1e-2
    safe = jnp.where(small, 1.0, half)
    # tanh(x)/x, with its series where the quotient loses precision
    chord = jnp.where(small, 1.0 - half**2 / 3.0 + 2.0 * half**4 / 15.0, jnp.tanh(safe) / safe)
    return material.sigma_s[:, None] * jnp.concatenate([chord * e[:, :-1], chord * e[:, 1:]], axis=1)


def evaluate_table(table: SingleScatteringTable, material: Material):
    """(P, 3): the single-scattered radiance of ``material`` from its table (traceable)."""
    material = check_g(material, np.asarray(table.g), "single_table")
    weights = table_weights(table.path_nodes, material)
    return jnp.einsum("cpj,cj->cp", table.coefficients, weights).T


def check_g(material: Material, g: np.ndarray, what: str) -> Material:
    """``material`` unchanged, or an error if its g differs from the (3,) ``g`` that ``what`` was
    tabulated for: ValueError when concrete, a runtime error under jit (``eqx.error_if``)."""
    if not isinstance(material.g, jax.core.Tracer):
        mine = np.broadcast_to(np.asarray(material.g, np.float64), (3,))
        if np.max(np.abs(mine - g)) > _G_TOLERANCE:
            raise ValueError(
                f"{what} was tabulated for g = {g.tolist()} but material.g = {mine.tolist()}; "
                "tabulate it again for this g (or render without it)"
            )
        return material
    bad = jnp.max(jnp.abs(material.g - jnp.asarray(g, material.g.dtype))) > _G_TOLERANCE
    # on every field: the check must survive wherever any of them is used
    return eqx.error_if(
        material, bad, f"material.g differs from the g {what} was tabulated for ({g.tolist()})"
    )


def check_table(table, prepared: Prepared, material: Material):
    """Raise if ``table`` does not belong to ``prepared`` or to ``material``'s g (when concrete)."""
    if not isinstance(table, SingleScatteringTable):
        raise TypeError(f"single_table must come from tabulate_single_scattering, got {type(table).__name__}")
    if table.coefficients.shape[1] != prepared.position.shape[0]:
        raise ValueError(
            f"single_table has {table.coefficients.shape[1]} pixel rows but the prepared scene has "
            f"{prepared.position.shape[0]}: tabulate it from this prepared scene"
        )
    check_g(material, np.asarray(table.g), "single_table")
