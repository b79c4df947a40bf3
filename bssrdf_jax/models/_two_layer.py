"""A planar layer over a half-space: the two-layer diffusion solution, in frequency space.

The fast approximation for layered objects (the exact one is ``bssrdf_jax.transport``'s walk of
nested regions).  The diffusion equation of a layer (thickness d) over a semi-infinite base, with
the seed's boundary condition on top (the fluence vanishes at the extrapolated boundary
``z_b = 2 A D``, Jensen 2001), fluence over n^2 and flux continuous at the interface, has a closed
form in 2-D Fourier space (Kienle et al. 1998, Appl. Opt. 37, 779, steady state); with
``alpha_i = sqrt(sigma_tr,i^2 + k^2)``, ``m = (n_base / n_layer)^2``, ``gamma = D1 alpha1 / (D2 alpha2)``
and ``beta = m / gamma``, a unit source at depth z0 gives the exitance ``D1 dphi/dz`` at z = 0:

    in the layer: (e^{-a1 z0} + e^{-a1 (z0 + 2 z_b)}) / 2
                  x [(1 + beta) + (1 - beta) e^{-2 a1 (d - z0)}] / [(1 + beta) + (1 - beta) e^{-2 a1 (d + z_b)}]
    in the base:  gamma (e^{-a1 d} + e^{-a1 (d + 2 z_b)}) e^{-a2 (z0 - d)}
                  / [(m + gamma) + (gamma - m) e^{-2 a1 (d + z_b)}]

Both reduce to the classical dipole's transform when the two media are one (``beta = gamma = m = 1``).
The source is the classical dipole's: one reduced mean free path deep (strength alpha1'), or, under
a layer of optical depth tau = sigma_t1' d < 1, the rest of that depth into the base, with strength
``alpha2' + (alpha1' - alpha2') tau`` (continuous where it crosses; a kink there).  A
thick layer gives the layer's classical dipole (seed eq. 10), a vanishing one the base's under the
layer's boundary, and one medium split in two its own dipole at any thickness.

Tried first and measured worse (skin1 over skin2, eta 1.3, against the exact walk, 1 mm layer):
Donner & Jensen 2005 (multipole slabs added by Kubelka-Munk in frequency space), which changes
one medium split in two by -6 to +24% in total reflectance; and a source spread like the beam
(first interactions in the layer at their mean depth, the rest in the base): blue +25%, against
+3% for this.

R(r) comes back from frequency space with a fast Hankel transform (FFTLog, Hamilton 2000: the
coefficients from ``scipy.fft.fht``, the FFTs in JAX).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.fft

from ..physics import optics
from ..physics._material import Material
from ..physics._numerics import sqrt0
from ._base import ProfileModel
from ._pbd import LogRadiusTable

__all__ = ["TwoLayerDiffusion", "two_layer_hat"]

# FFTLog grid: points per decade and decades either side of k = 1 mm^-1
_PER_DECADE = 256
_DECADES = 8
_N = 2 * _DECADES * _PER_DECADE
_DLN = float(np.log(10.0) / _PER_DECADE)
_OFFSET = float(scipy.fft.fhtoffset(_DLN, mu=0.0, initial=0.0))
# radii below this many shortest mean free paths (of any channel) take the profile's value there
_FLOOR = 1e-4
_LOG_NODES = (np.arange(_N) - (_N - 1) / 2) * _DLN  # ln(k mm) on input; ln(r / mm) - offset on output


def _fht_coefficients() -> np.ndarray:
    """The order-0 FFTLog coefficients u_m (rfft layout), read off scipy's transform of an impulse:
    ``fht(a) = flip(irfft(rfft(a) u))``, and ``rfft`` of the unit impulse is all ones."""
    impulse = np.zeros(_N)
    impulse[0] = 1.0
    return np.fft.rfft(np.flip(scipy.fft.fht(impulse, _DLN, mu=0.0, offset=_OFFSET)))


_U = _fht_coefficients()


def _extrapolation(material: Material, eta):
    """z_b = 2 A D, ``D = 1 / (3 sigma_t')`` (Jensen 2001), mm (3,): the extrapolated boundary's
    distance for relative index ``eta`` (inside over outside)."""
    return 2.0 * optics.boundary_factor(eta) / (3.0 * material.sigma_t_reduced)


def _in_layer(a1, z0, thickness, z_b, beta):
    """Exitance (3, K) of a unit source at depth z0 inside the layer."""
    dipole = 0.5 * (jnp.exp(-a1 * z0) + jnp.exp(-a1 * (z0 + 2.0 * z_b)))
    top = (1.0 + beta) + (1.0 - beta) * jnp.exp(-2.0 * a1 * (thickness - z0))
    bottom = (1.0 + beta) + (1.0 - beta) * jnp.exp(-2.0 * a1 * (thickness + z_b))
    return dipole * top / bottom


def _in_base(a1, a2, below, thickness, z_b, beta):
    """Exitance (3, K) of a unit source ``below`` mm under the interface, in the base."""
    through = jnp.exp(-a1 * thickness) + jnp.exp(-a1 * (thickness + 2.0 * z_b))
    bottom = (1.0 + beta) + (1.0 - beta) * jnp.exp(-2.0 * a1 * (thickness + z_b))
    return through * jnp.exp(-a2 * below) / bottom


def _wavenumber(material: Material, k):
    """``s = sqrt(sigma_tr^2 + k^2)`` (3, K) for k (3, K) mm^-1 (finite slope at 0)."""
    return sqrt0(material.sigma_tr_squared[:, None] + k * k)


def two_layer_hat(k, layer: Material, base: Material, thickness):
    """The layered medium's diffuse reflectance (3, K) in frequency space for k (3, K) mm^-1, k > 0
    (this module's docstring); as k -> 0 the total diffuse reflectance."""
    a1, a2 = _wavenumber(layer, k), _wavenumber(base, k)
    d1 = 1.0 / (3.0 * layer.sigma_t_reduced[:, None])
    d2 = 1.0 / (3.0 * base.sigma_t_reduced[:, None])
    beta = (base.eta / layer.eta) ** 2 * d2 * a2 / (d1 * a1)
    z_b = _extrapolation(layer, layer.eta)[:, None]
    sigma1 = layer.sigma_t_reduced[:, None]
    sigma2 = base.sigma_t_reduced[:, None]
    tau = sigma1 * thickness
    # one source one reduced mean free path deep (Jensen 2001), in whichever medium that is; under a
    # thinner layer its strength goes from the base's albedo to the layer's with the optical depth
    # spent in the layer, so that nothing jumps where the source crosses the interface
    inside = tau > 1.0
    depth = jnp.where(inside, 1.0 / sigma1, thickness)
    below = jnp.where(inside, 1.0 / sigma2, (1.0 - tau) / sigma2)
    albedo1, albedo2 = layer.albedo_reduced[:, None], base.albedo_reduced[:, None]
    upper = albedo1 * _in_layer(a1, depth, thickness, z_b, beta)
    lower = (albedo2 + (albedo1 - albedo2) * tau) * _in_base(a1, a2, below, thickness, z_b, beta)
    return jnp.where(inside, upper, lower)


class _Floored(eqx.Module):
    """A log-radius table read at ``max(r, floor)``: below 1e-4 shortest mean free paths the
    profile is flat, and the transform's division by r would amplify its rounding there."""

    table: LogRadiusTable
    floor: jax.Array  # mm, scalar

    def __call__(self, r):
        return self.table(jnp.maximum(jnp.asarray(r), self.floor))


class TwoLayerDiffusion(ProfileModel):
    """A planar layer of given thickness over a semi-infinite base: the two-layer diffusion
    solution with the seed's boundary condition (this module's docstring).

    Every order of scattering, approximately (no separate single scattering); the renderer's
    radiance is the seed's ``F_t(cos_o) R / pi`` (exit scale 1, as ``"jensen2001"``).  Thick layers
    give the layer's classical dipole, vanishing ones the base's; one medium split in two gives
    its own classical dipole at any thickness.

    Exactly one of ``layer`` and ``base`` is given; the material passed to the renderer and the
    fits is the other one, so a fit frees that one.  The top boundary's relative index is the
    layer's ``eta`` (the scene's); at the inner interface the fluence jumps by
    ``(base.eta / layer.eta)^2`` (no Fresnel reflection there).

    Args:
        thickness: the layer's thickness, mm, > 0 (a leaf: differentiable).
        layer: the top layer's material, or None when it is the free one.
        base: the base's material, or None when it is the free one.
    """

    thickness: jax.Array
    layer: Material | None = None
    base: Material | None = None
    name: ClassVar[str] = "two_layer_diffusion"
    separates_single: ClassVar[bool] = False

    def __check_init__(self):
        if (self.layer is None) == (self.base is None):
            raise ValueError(
                "TwoLayerDiffusion needs exactly one of layer= and base= (the other is the material "
                "the renderer and the fits pass in)"
            )
        for field in ("layer", "base"):
            value = getattr(self, field)
            if value is not None and not isinstance(value, Material):
                raise ValueError(
                    f"TwoLayerDiffusion.{field} must be a bssrdf_jax.Material or None, got {value!r}"
                )
        if not isinstance(self.thickness, jax.core.Tracer):
            value = np.asarray(self.thickness, dtype=float)
            if value.shape != () or not np.isfinite(value) or value <= 0.0:
                raise ValueError(
                    f"TwoLayerDiffusion.thickness must be one finite number > 0 mm, got {self.thickness!r}"
                )

    def for_material(self, material: Material) -> TwoLayerDiffusion:
        """Itself, after checking that a fixed layer's index is the scene's: the renderer refracts
        and weighs Fresnel at the free material's eta, which with the base free is the base's, so
        the two must agree (with the layer free, an index step to the base is allowed)."""
        traced = isinstance(material.eta, jax.core.Tracer) or (
            self.layer is not None and isinstance(self.layer.eta, jax.core.Tracer)
        )
        if self.layer is not None and not traced:
            if abs(float(self.layer.eta) - float(material.eta)) > 1e-6:
                raise ValueError(
                    f"TwoLayerDiffusion.layer.eta = {float(self.layer.eta):.6g} differs from the free base's eta "
                    f"{float(material.eta):.6g}: with the base free the two must be equal (the scene's eta); "
                    "fit the layer (base=...) for an index step between them"
                )
        return self

    def pair(self, material: Material) -> tuple[Material, Material]:
        """(layer, base), with ``material`` in the free place."""
        if self.layer is None:
            return material, self.base
        return self.layer, material

    def pointwise(self, material: Material, r_min=None, r_max=None):
        del r_min, r_max  # the grid spans 1e-8 to 1e8 mm
        layer, base = self.pair(material)
        dtype = material.sigma_a.dtype
        thickness = jnp.asarray(self.thickness, dtype)
        # one fixed grid, 1e-8 to 1e8 mm^-1 (any medium's range): nothing moves with the material,
        # so derivatives are those of exactly what is evaluated
        nodes = jnp.asarray(_LOG_NODES, dtype)
        k = jnp.broadcast_to(jnp.exp(nodes), (3, _N))  # mm^-1, > 0
        # int R(k) J0(k r) k dk / (2 pi) = fht(k R)(r) / (2 pi r)
        complex_dtype = jnp.result_type(dtype, jnp.complex64)
        spectrum = jnp.fft.rfft(k * two_layer_hat(k, layer, base, thickness), axis=-1)
        transformed = jnp.flip(jnp.fft.irfft(spectrum * jnp.asarray(_U, complex_dtype), _N, axis=-1), axis=-1)
        log_r = nodes + _OFFSET  # ln r, mm
        values = transformed / (2.0 * jnp.pi * jnp.exp(log_r))
        # the floor is a numerical choice, not differentiated
        shortest = jnp.min(jnp.minimum(1.0 / layer.sigma_t_reduced, 1.0 / base.sigma_t_reduced))
        floor = jax.lax.stop_gradient(_FLOOR * shortest)
        return _Floored(LogRadiusTable(log_r, values.T.astype(dtype)), floor)

    def profile(self, r, material: Material):
        return self.pointwise(material)(r)

    def total(self, material: Material):
        layer, base = self.pair(material)
        # k -> 0: a wavenumber far below any medium's (finite where sigma_a = 0)
        scale = jnp.minimum(1.0 / layer.sigma_t_reduced, 1.0 / base.sigma_t_reduced)
        k = jax.lax.stop_gradient(1e-12 / scale)[:, None]
        thickness = jnp.asarray(self.thickness, k.dtype)
        return two_layer_hat(k, layer, base, thickness)[:, 0]

    def exit_scale(self, material: Material):
        return jnp.ones((), material.sigma_a.dtype)
