"""The fit's parameters: log coefficients per free region, atanh g, and an optional image scale.

theta = per region (log sigma_a[R, G, B], log sigma_s[R, G, B], atanh g) for the coefficients in
``free``, then log scale (one, or one per channel) when the image's scale is free.  Logs keep
every coefficient positive and make the problem well conditioned (relative changes over many
decades); d sigma / d theta = sigma, so the standard error of sigma is sigma times that of its log.
eta (and g unless free) are constants: a fit's compiled programs take them as values.

Names: ``log_sigma_a[R]`` ... for one medium; ``<region>.log_sigma_a[R]`` for a layered object's
regions; ``log_scale`` or ``log_scale[R]``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj

__all__ = ["CHANNELS", "COEFFICIENTS", "SCALES", "Parameters"]

CHANNELS = ("R", "G", "B")
COEFFICIENTS = ("sigma_a", "sigma_s", "g")
SCALES = (None, "overall", "channel")


class Parameters(eqx.Module):
    """The map between theta and the free regions' materials (module docstring).

    Attributes:
        regions: the free regions' names (``("medium",)`` for one medium).
        free: the free coefficients, drawn from ``"sigma_a"``, ``"sigma_s"``, ``"g"`` (the same
            for every region).
        scale: None (the image's absolute radiance is known), ``"overall"`` (one unknown positive
            factor) or ``"channel"`` (one per channel).
        sigma_a, sigma_s: per region the (3,) values a coefficient keeps when not free (mm^-1).
        g, eta: per region the constants ((3,) tuple, float).
    """

    sigma_a: tuple
    sigma_s: tuple
    regions: tuple = eqx.field(static=True)
    free: tuple = eqx.field(static=True)
    scale: str | None = eqx.field(static=True)
    g: tuple = eqx.field(static=True)
    eta: tuple = eqx.field(static=True)

    @classmethod
    def of(cls, regions, materials, free=("sigma_a", "sigma_s"), scale=None) -> Parameters:
        """Parameters of ``regions`` starting from (or fixed at) ``materials`` (one per region)."""
        free = tuple(free)
        for name in free:
            if name not in COEFFICIENTS:
                raise ValueError(f"free coefficients must be drawn from {COEFFICIENTS}, got {name!r}")
        if not free:
            raise ValueError("free must name at least one coefficient")
        if scale not in SCALES:
            raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
        dtype = jnp.result_type(float)
        return cls(
            tuple(jnp.asarray(np.asarray(m.sigma_a, np.float64), dtype) for m in materials),
            tuple(jnp.asarray(np.asarray(m.sigma_s, np.float64), dtype) for m in materials),
            tuple(regions),
            free,
            scale,
            tuple(tuple(float(v) for v in np.asarray(m.g, np.float64).reshape(-1)) for m in materials),
            tuple(float(np.asarray(m.eta)) for m in materials),
        )

    @property
    def prefixes(self) -> list[str]:
        return [""] if self.regions == ("medium",) else [f"{r}." for r in self.regions]

    @property
    def names(self) -> list[str]:
        names = []
        for prefix in self.prefixes:
            for key in ("sigma_a", "sigma_s"):
                if key in self.free:
                    names += [f"{prefix}log_{key}[{c}]" for c in CHANNELS]
            if "g" in self.free:
                names.append(f"{prefix}atanh_g")
        if self.scale == "overall":
            names.append("log_scale")
        elif self.scale == "channel":
            names += [f"log_scale[{c}]" for c in CHANNELS]
        return names

    @property
    def per_region(self) -> int:
        return 3 * (("sigma_a" in self.free) + ("sigma_s" in self.free)) + ("g" in self.free)

    def materials(self, theta) -> tuple:
        """The free regions' materials at ``theta`` (traceable; exp and tanh keep the domain, so
        no runtime checks: a trial step at the float edge is rejected by the solver, not an error)."""
        out = []
        for k in range(len(self.regions)):
            i = k * self.per_region
            sigma_a, sigma_s = self.sigma_a[k], self.sigma_s[k]
            if "sigma_a" in self.free:
                sigma_a = jnp.exp(theta[i : i + 3])
                i += 3
            if "sigma_s" in self.free:
                sigma_s = jnp.exp(theta[i : i + 3])
                i += 3
            g = np.asarray(self.g[k])  # a constant: no check of it in the program
            if "g" in self.free:
                g = jnp.broadcast_to(jnp.tanh(theta[i]), (3,))
            out.append(bj.Material.unchecked(sigma_a, sigma_s, g, np.asarray(self.eta[k])))
        return tuple(out)

    def scales(self, theta):
        """(3,) the image scale at ``theta`` (ones when it is known)."""
        start = len(self.regions) * self.per_region
        if self.scale == "overall":
            return jnp.broadcast_to(jnp.exp(theta[start]), (3,))
        if self.scale == "channel":
            return jnp.exp(theta[start : start + 3])
        return jnp.ones(3, jnp.result_type(float))

    def theta_of(self, materials, scale=None) -> np.ndarray:
        """The parameter vector of ``materials`` (one per region) and ``scale`` ((3,) or a number;
        default 1); -inf where a free coefficient is 0."""
        parts = []
        with np.errstate(divide="ignore"):
            for m in materials:
                if "sigma_a" in self.free:
                    parts.append(np.log(np.asarray(m.sigma_a, np.float64)))
                if "sigma_s" in self.free:
                    parts.append(np.log(np.asarray(m.sigma_s, np.float64)))
                if "g" in self.free:
                    parts.append([np.arctanh(float(np.mean(np.asarray(m.g))))])
            scale = np.ones(3) if scale is None else np.broadcast_to(np.asarray(scale, np.float64), (3,))
            if self.scale == "overall":
                parts.append([np.log(float(np.mean(scale)))])
            elif self.scale == "channel":
                parts.append(np.log(scale))
        return np.concatenate(parts) if parts else np.zeros(0)

    def concrete_materials(self, theta) -> list:
        """Checked :class:`bssrdf_jax.Material` s at a concrete ``theta``."""
        return [
            bj.Material(
                np.asarray(m.sigma_a), np.asarray(m.sigma_s), np.asarray(m.g), float(np.asarray(m.eta))
            )
            for m in self.materials(jnp.asarray(theta, jnp.result_type(float)))
        ]

    def coefficient_index(self) -> list[tuple[int, str, str, int]]:
        """Per parameter: (index, region, coefficient ("sigma_a", "sigma_s", "g", "scale"), channel)."""
        out, i = [], 0
        for region in self.regions:
            for key in ("sigma_a", "sigma_s"):
                if key in self.free:
                    out += [(i + c, region, key, c) for c in range(3)]
                    i += 3
            if "g" in self.free:
                out.append((i, region, "g", 0))
                i += 1
        if self.scale == "overall":
            out.append((i, "image", "scale", 0))
        elif self.scale == "channel":
            out += [(i + c, "image", "scale", c) for c in range(3)]
        return out
