"""Numerically safe building blocks shared by the profile and single-scattering code, and the
Gauss-Legendre rule they integrate with.

Every function here is written in terms of ``s = sigma_tr**2`` (never ``sigma_tr``), so that
derivatives stay finite at ``sigma_a = 0`` where ``sigma_tr = sqrt(3 sigma_a sigma_t')`` has an
infinite derivative but the quantities built from it do not.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["disk_term", "expm1_ratio", "falloff", "gauss_legendre", "safe_sqrt"]


@functools.cache
def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The n-point Gauss-Legendre rule on [0, 1]: (nodes (n,), weights (n,)), float64 numpy."""
    x, w = np.polynomial.legendre.leggauss(n)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    x.flags.writeable = w.flags.writeable = False  # cached: shared by every caller
    return x, w


# Below this |x| the series of (1 - exp(-x))/x is used; the error of 3 terms is ~x^3/24.
_SERIES_CUTOFF = 1e-3


def safe_sqrt(x):
    """sqrt(x) whose derivative at x <= 0 is 0 instead of inf (double-where trick)."""
    positive = x > 0
    x_safe = jnp.where(positive, x, 1.0)
    return jnp.where(positive, jnp.sqrt(x_safe), 0.0)


def expm1_ratio(x):
    """h(x) = (1 - exp(-x)) / x, h(0) = 1; smooth, stable for all finite x."""
    small = jnp.abs(x) < _SERIES_CUTOFF
    x_safe = jnp.where(small, 1.0, x)
    exact = -jnp.expm1(-x_safe) / x_safe
    series = 1.0 - x / 2.0 + x * x / 6.0
    return jnp.where(small, series, exact)


@jax.custom_jvp
def falloff(s, d):
    """(1 + sqrt(s) d) exp(-sqrt(s) d): the dipole's radial factor (seed eq. 10).

    ``d(falloff)/ds = -d^2 exp(-sqrt(s) d) / 2`` is finite at ``s = 0``, unlike the chain rule
    through ``sqrt(s)``.
    """
    u = jnp.sqrt(s) * d
    return (1.0 + u) * jnp.exp(-u)


@falloff.defjvp
def _falloff_jvp(primals, tangents):
    s, d = primals
    ds, dd = tangents
    root = jnp.sqrt(s)
    e = jnp.exp(-root * d)
    value = (1.0 + root * d) * e
    return value, (-0.5 * d * d * e) * ds + (-s * d * e) * dd


@jax.custom_jvp
def disk_term(s, z, radius):
    """exp(-sqrt(s) z) - (z / d) exp(-sqrt(s) d) with d = sqrt(radius^2 + z^2).

    Up to the factor alpha'/2, the integral of one dipole term (seed eq. 10) over a disk of the
    given radius: ``int_0^R z (1 + sqrt(s) d) e^{-sqrt(s) d} / d^3 r dr / 2``.  Written with
    ``delta = d - z = R^2 / (d + z)`` so that it keeps full relative precision when R << z
    (float32 included), and with a custom derivative that is finite at ``s = 0`` (albedo 1).
    """
    return _disk_parts(s, z, radius)[0]


def _disk_parts(s, z, radius):
    root = jnp.sqrt(s)
    d = jnp.sqrt(radius * radius + z * z)
    delta = radius * radius / (d + z)
    ez = jnp.exp(-root * z)
    h = expm1_ratio(root * delta)
    value = ez * (delta / d) * (1.0 + z * root * h)
    return value, root, d, delta, ez, h


@disk_term.defjvp
def _disk_term_jvp(primals, tangents):
    s, z, radius = primals
    ds, dz, dr = tangents
    value, root, d, delta, ez, h = _disk_parts(s, z, radius)
    ed = ez * jnp.exp(-root * delta)
    r2 = radius * radius
    d_ds = -0.5 * z * delta * ez * h
    d_dz = -root * ez * (r2 / (d * d) + (z * z / (d * d)) * root * delta * h) - ed * r2 / d**3
    d_dr = (z * radius / d**3) * ed * (1.0 + root * d)
    return value, d_ds * ds + d_dz * dz + d_dr * dr
