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

__all__ = [
    "disk_fluence_pair",
    "disk_term",
    "expm1_ratio",
    "falloff",
    "fluence_pair",
    "gauss_legendre",
    "safe_sqrt",
    "sqrt0",
]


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


@jax.custom_jvp
def sqrt0(x):
    """sqrt(x) for x >= 0 whose slope at x = 0 is huge but finite (the square root of the
    largest float: 1.8e19 in float32, 1.3e154 in float64) instead of inf.

    Plain ``jnp.sqrt`` makes every derivative NaN there along tangents that do not move x
    (0 x inf: e.g. d/d sigma_s of sqrt(sigma_a) at sigma_a = 0), in forward and reverse mode,
    and inf - inf = NaN where two infinite terms meet.  With a finite slope those tangents give
    0, and the one truly infinite derivative comes out as a huge number (or +-inf).
    """
    return jnp.sqrt(x)


@sqrt0.defjvp
def _sqrt0_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    root = jnp.sqrt(x)
    big = jnp.sqrt(jnp.finfo(root.dtype).max)
    slope = jnp.where(root > 0, 0.5 / jnp.where(root > 0, root, 1.0), big)
    return root, slope * dx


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
    d_dz = (
        -root * ez * (r2 / (d * d) + (z * z / (d * d)) * root * delta * h)
        - ed * (radius / d) * (radius / d) / d
    )
    d_dr = ((z / d) * (radius / d) / d) * ed * (1.0 + root * d)
    return value, d_ds * ds + d_dz * dz + d_dr * dr


@jax.custom_jvp
def fluence_pair(s, a, b):
    """exp(-sqrt(s) a) / a - exp(-sqrt(s) b) / b: a point source's fluence minus its image's.

    Each term's s-derivative ``-exp(-sqrt(s) x) / (2 sqrt(s))`` is infinite at ``s = 0``
    (albedo 1), but their difference ``-exp(-sqrt(s) a) (b - a) h(sqrt(s) (b - a)) / 2`` is not:
    the custom derivative uses that form (finite everywhere, exact).
    """
    root = jnp.sqrt(s)
    return jnp.exp(-root * a) / a - jnp.exp(-root * b) / b


@fluence_pair.defjvp
def _fluence_pair_jvp(primals, tangents):
    s, a, b = primals
    ds, da, db = tangents
    root = jnp.sqrt(s)
    ea, eb = jnp.exp(-root * a), jnp.exp(-root * b)
    value = ea / a - eb / b
    d_ds = -0.5 * ea * (b - a) * expm1_ratio(root * (b - a))
    d_da = -(1.0 + root * a) * ea / (a * a)
    d_db = (1.0 + root * b) * eb / (b * b)
    return value, d_ds * ds + d_da * da + d_db * db


def _exp_ratio_difference(y):
    """k(y) = (h(y) - exp(-y)) / y with h = :func:`expm1_ratio`; k(0) = 1/2 (series below 1e-2)."""
    small = jnp.abs(y) < 1e-2
    ys = jnp.where(small, 1.0, y)
    exact = (expm1_ratio(ys) - jnp.exp(-ys)) / ys
    series = 0.5 - y / 3.0 + y * y / 8.0 - y * y * y / 30.0
    return jnp.where(small, series, exact)


# below this sqrt(s) max(d) the s-derivative of disk_fluence_pair is summed as a series
_PAIR_SERIES_CUTOFF = 0.1
_PAIR_SERIES_TERMS = 9


def _disk_fluence_q(root, z1, z2, radius):
    def part(z):
        d = jnp.sqrt(radius * radius + z * z)
        delta = radius * radius / (d + z)
        return jnp.exp(-root * z) * delta * expm1_ratio(root * delta)

    return part(z1) - part(z2)


@jax.custom_jvp
def disk_fluence_pair(s, z1, z2, radius):
    """``int_0^R [exp(-sqrt(s) d1)/d1 - exp(-sqrt(s) d2)/d2] r dr`` with ``d_i = sqrt(r^2 + z_i^2)``.

    Each source gives ``(exp(-sqrt(s) z) - exp(-sqrt(s) d(R))) / sqrt(s)``, written with
    ``delta = d(R) - z = R^2 / (d(R) + z)`` for precision when R << z.  The s-derivative of each
    is infinite at ``s = 0``, that of the pair is not (their O(sqrt(s)) terms, -R^2/2 each,
    cancel): the custom derivative sums its series below ``sqrt(s) d < 0.1`` and the closed
    form above.
    """
    return _disk_fluence_q(jnp.sqrt(s), z1, z2, radius)


@disk_fluence_pair.defjvp
def _disk_fluence_pair_jvp(primals, tangents):
    s, z1, z2, radius = primals
    ds, dz1, dz2, dr = tangents
    root = jnp.sqrt(s)
    # z and R derivatives: plain autodiff at fixed sqrt(s) (no singularity there)
    value, d_rest = jax.jvp(lambda a, b, c: _disk_fluence_q(root, a, b, c), (z1, z2, radius), (dz1, dz2, dr))
    d1 = jnp.sqrt(radius * radius + z1 * z1)
    d2 = jnp.sqrt(radius * radius + z2 * z2)
    scale = root * jnp.maximum(d1, d2)
    small = scale < _PAIR_SERIES_CUTOFF
    q = jnp.where(small, 1.0, root)  # the closed form only where it is well conditioned
    # d F/ds = -[psi(z1, d1) - psi(z2, d2)] / (2 q), psi(a, b) = int_a^b t e^{-q t} dt
    #        = -[psi(z1, z2) - psi(d1, d2)] / (2 q)   (the same, other intervals).
    # psi(a, a + L) = e^{-q a} L (a h(q L) + L k(q L)) keeps full precision for short L; the first
    # form cancels only to q (z2 - z1) when R < z2, the second only to q R when R > z2
    delta1 = radius * radius / (d1 + z1)
    delta2 = radius * radius / (d2 + z2)

    def psi(a, length):
        y = q * length
        return jnp.exp(-q * a) * length * (a * expm1_ratio(y) + length * _exp_ratio_difference(y))

    near = psi(z1, delta1) - psi(z2, delta2)
    far = psi(z1, z2 - z1) - psi(d1, (z2 - z1) * (z2 + z1) / (d1 + d2))
    closed = -jnp.where(radius < z2, near, far) / (2.0 * q)
    # phi = sum_n c_n q^(n-1), c_n = (-1)^(n+1) (d^n - z^n) / n!; d phi/ds = sum_n c_n (n-1) q^(n-3) / 2
    # (the n = 2 terms, -R^2/2 per source, cancel in the pair)
    # a^n - b^n = (a - b)(a^(n-1) + ... + b^(n-1)) from a precise a - b, grouped as in the
    # closed forms: (d1^n - z1^n) - (d2^n - z2^n) for R < z2, (z2^n - z1^n) - (d2^n - d1^n) else;
    # lengths scaled by M = max(d) so that no power overflows (float32)
    big = jnp.maximum(d1, d2)

    def power_difference(a, b, a_minus_b, n):
        return a_minus_b * sum((a / big) ** k * (b / big) ** (n - 1 - k) for k in range(n))

    dd = (z2 - z1) * (z2 + z1) / (d1 + d2)
    series = jnp.zeros_like(value)
    power = jnp.ones_like(root)  # (q M)^(n - 3)
    factorial = 2.0
    for n in range(3, 3 + _PAIR_SERIES_TERMS):
        factorial *= n
        c_near = power_difference(d1, z1, delta1, n) - power_difference(d2, z2, delta2, n)
        c_far = power_difference(z2, z1, z2 - z1, n) - power_difference(d2, d1, dd, n)
        c = jnp.where(radius < z2, c_near, c_far)
        series = series + (-1.0) ** (n + 1) * c / factorial * (n - 1) * power / 2.0
        power = power * scale
    series = series * big * big
    d_ds = jnp.where(small, series, closed)
    return value, d_ds * ds + d_rest
