"""The profile-model interface: everything the renderer, the linear form and the fits ask of a model.

Like pbrt-v4's ``TabulatedBSSRDF::Sr(r)``, the renderer sees only this interface, never a model's
internals.  A new model is one subclass in one file: implement :meth:`ProfileModel.profile`, set
``name`` and ``separates_single``, and override the integrals where closed forms exist.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..physics import optics
from ..physics._material import Material
from ..physics._numerics import gauss_legendre

__all__ = ["EXIT_NODES", "ProfileModel", "diffusion_length", "exit_hats", "exit_interpolate"]

# outside exit cosines at which a model may give its exit radiance's angular shape
EXIT_NODES = np.linspace(0.0, 1.0, 9)


def exit_hats(cosine):
    """(..., M): the hat functions of :data:`EXIT_NODES` at outside cosines (...): the linear
    interpolation weights of a shape given at the nodes."""
    cosine = jnp.asarray(cosine)
    nodes = jnp.asarray(EXIT_NODES, cosine.dtype)
    step = float(EXIT_NODES[1] - EXIT_NODES[0])
    return jnp.maximum(0.0, 1.0 - jnp.abs(cosine[..., None] - nodes) / step)


def exit_interpolate(cosine, shape):
    """(3, ...): a shape given at :data:`EXIT_NODES` ((3, M)), linear between them, at outside
    cosines (...) in [0, 1], channel first; equal to ``(exit_hats(cosine) @ shape.T)`` moved to
    channel first, but a gather of the two neighbouring nodes instead of M hats per point."""
    cosine = jnp.asarray(cosine)
    scaled = cosine * (len(EXIT_NODES) - 1)
    lower = jnp.clip(jnp.floor(scaled).astype(jnp.int32), 0, len(EXIT_NODES) - 2)
    frac = scaled - lower
    return shape[:, lower] * (1.0 - frac) + shape[:, lower + 1] * frac


# nodes of the default annulus quadrature (in r = inner + (outer - inner) u^2)
_DISK_NODES = 16
# panels of the default total: log-spaced out to this many diffusion lengths
_TOTAL_PANELS = 64
_TOTAL_RANGE = 60.0


def diffusion_length(material: Material):
    """1 / sigma_tr with Grosjean's diffusion coefficient, mm, (3,): the profile's decay length.

    ``D = (2 sigma_a + sigma_s') / (3 sigma_t'^2)`` (d'Eon 2012), ``sigma_tr = sqrt(sigma_a / D)``;
    inf at sigma_a = 0.  Used to choose integration ranges, never differentiated through.
    """
    diffusion = (2.0 * material.sigma_a + material.sigma_s_reduced) / (3.0 * material.sigma_t_reduced**2)
    return jnp.sqrt(diffusion / jnp.maximum(material.sigma_a, 1e-30))


def annulus_quadrature(profile, inner, outer, dtype):
    """``int_inner^outer profile(r) 2 pi r dr`` (inner, outer: broadcastable (...)) -> (..., 3).

    16-point Gauss-Legendre in ``r = inner + (outer - inner) u^2``, which smooths the near-origin
    behaviour of ``r R(r)`` for a disk (inner = 0).  ``profile``: (..., n) mm -> (..., n, 3).
    """
    x, w = gauss_legendre(_DISK_NODES)
    u = jnp.asarray(x, dtype)
    inner = jnp.asarray(inner, dtype)[..., None]
    span = jnp.asarray(outer, dtype)[..., None] - inner
    r = inner + span * u * u  # (..., n)
    jac = 2.0 * span * u * jnp.asarray(w, dtype) * 2.0 * jnp.pi * r
    return jnp.sum(profile(r) * jac[..., None], axis=-2)


class _DirectProfile(eqx.Module):
    """The default pointwise evaluator: the model's own profile."""

    model: ProfileModel
    material: Material

    def __call__(self, r):
        return self.model.profile(r, self.material)


class ProfileModel(eqx.Module):
    """A radial profile model R(r) of a semi-infinite medium under a normally incident pencil beam.

    Every method works per unit flux entering the medium, with ``r`` in mm, profiles in mm^-2 and
    integrals dimensionless; channels are the last axis (3).  Methods are pure JAX in the material
    (jit, grad, vmap).  A model is an immutable pytree (an equinox module): quadrature orders and
    other settings that fix array shapes are static fields, arrays (tables) are leaves.

    The *diffusion term* is what the renderer sums over surface samples: every scattering order
    when ``separates_single`` is False; orders >= 2 when it is True, and the renderer then adds
    exact single scattering along the refracted view rays (``bssrdf_jax.single``).

    Class variables a subclass sets:
        name: a short identifier (reports, file metadata).
        separates_single: see above.
        fixed_g: True for a model whose data fix g (default False): fits refuse ``free`` with g.
    """

    name: eqx.AbstractClassVar[str]
    separates_single: eqx.AbstractClassVar[bool]
    # True where g is fixed by the model's data (a table walked at one g): g cannot be fitted
    fixed_g: ClassVar[bool] = False

    @abc.abstractmethod
    def profile(self, r, material: Material) -> jax.Array:
        """The diffusion term's R(r), mm^-2: r (...) mm, >= 0 -> (..., 3)."""

    def disk(self, radius, material: Material, inner=0.0) -> jax.Array:
        """``int_inner^radius R(r) 2 pi r dr`` -> (..., 3) for ``radius`` (...) mm, finite, and
        ``inner`` (broadcastable, <= radius).  Default: 16-point Gauss-Legendre in
        ``r = inner + (radius - inner) u^2``."""
        radius = jnp.asarray(radius, material.sigma_a.dtype)
        inner = jnp.broadcast_to(jnp.asarray(inner, radius.dtype), radius.shape)
        return annulus_quadrature(lambda r: self.profile(r, material), inner, radius, radius.dtype)

    def bins(self, edges, material: Material) -> jax.Array:
        """(B, 3): the integrals over the consecutive annuli of ``edges`` (B + 1,) mm (the
        renderer's radial bins).  Default: :meth:`disk` of each annulus."""
        edges = jnp.asarray(edges)
        return self.disk(edges[1:], material, inner=edges[:-1])

    def disk_and_bins(self, near_radius, edges, material: Material) -> jax.Array:
        """(B, 3): the renderer's radial bins: the disk ``[0, near_radius]`` (mm, a scalar), then
        the annuli of ``edges`` (B,) mm, ``edges[0] = near_radius``.  Default: :meth:`disk` and
        :meth:`bins` (a model whose bins are differences of one cumulative evaluates it once)."""
        disk = self.disk(jnp.asarray(near_radius, edges.dtype), material)
        return jnp.concatenate([disk[None, :], self.bins(edges, material)])

    def total(self, material: Material) -> jax.Array:
        """(3,): ``int_0^inf R(r) 2 pi r dr``.  Default: a disk of 0.01 reduced mean free paths,
        then 63 log-spaced panels (16-point Gauss-Legendre each) out to 60 diffusion lengths (or
        1e7 reduced mean free paths)."""
        dtype = material.sigma_a.dtype
        # the range is a numerical choice (the profile is negligible beyond it): no derivative
        far = jax.lax.stop_gradient(
            jnp.minimum(_TOTAL_RANGE * diffusion_length(material), 1e7 / material.sigma_t_reduced)
        )
        # log-spaced panels from 0.01 reduced mean free paths (the profile's core) to the range
        near = jax.lax.stop_gradient(jnp.minimum(0.01 / material.sigma_t_reduced, 1e-3 * far))
        frac = jnp.asarray(np.linspace(0.0, 1.0, _TOTAL_PANELS), dtype)
        edges = near[:, None] * (far / near)[:, None] ** frac[None, :]  # (3, panels): per channel
        edges = jnp.concatenate([jnp.zeros_like(edges[:, :1]), edges], axis=1)
        part = annulus_quadrature(lambda r: self.profile(r, material), edges[:, :-1], edges[:, 1:], dtype)
        return jnp.sum(jnp.diagonal(part, axis1=0, axis2=2), axis=0)  # (ranges, panels, channels)

    def exit_scale(self, material: Material) -> jax.Array:
        """Radiance per unit exitance, relative to the renderer's ``F_t(cos_o) / pi``.

        Default, for models whose exitance is what actually leaves the medium (boundary
        transmission in their Fresnel moments): spread over directions as
        ``F_t(cos_o) / (pi (1 - F_dr,out))``, which integrates to one over the hemisphere
        (pbrt-v3's normalised ``S_w``), with ``1 - F_dr,out = eta^2 (1 - F_dr,in)``."""
        f_dr_inside = 2.0 * optics.fresnel_moment(material.eta, 1)
        return 1.0 / (material.eta**2 * (1.0 - f_dr_inside))

    def exit_shape(self, material: Material):
        """The exit radiance's dependence on the outside exit cosine, relative to the diffuse
        ``F_t(cos_o) / pi`` that :meth:`exit_scale` normalises: (3, M) values at
        :data:`EXIT_NODES` (linear between them), or None for a diffuse exit (the default)."""
        del material
        return None

    def exit_shape_basis(self):
        """(R, M) with orthonormal rows spanning every :meth:`exit_shape` of the model (so a shape
        is ``(shape @ basis.T) @ basis``), or None: the M hat functions themselves (the default).
        The linear form then has R blocks of columns per incidence node instead of M."""
        return None

    def for_material(self, material: Material) -> ProfileModel:
        """This model ready for ``material`` (called with concrete values, before tracing).

        Default: itself.  A model whose data depend on the medium (a table per g and eta) loads
        them here and returns a bound copy."""
        del material
        return self

    @property
    def incidence_nodes(self) -> tuple | None:
        """Outside cosines of the light's entry at which the model has its own profile (a model
        tabulated over the entry angle), or None: one profile for light from every direction (the
        default).  A scene rendered with such a model is prepared with the same
        ``incidence_nodes``, which splits each sample's power among them (linear hats in cos)."""
        return None

    def at_incidence(self, node: int) -> ProfileModel:
        """The model for light entering at ``incidence_nodes[node]`` (default: itself)."""
        del node
        return self

    def pointwise(self, material: Material, r_min, r_max) -> eqx.Module:
        """A callable pytree ``d (...) mm -> R(d) (..., 3)`` for the exact pixels x samples sum,
        needed on ``[r_min, r_max]`` (mm, scalars, possibly traced).  Default: :meth:`profile` itself; a model
        whose profile is costly per point returns an interpolating table instead."""
        del r_min, r_max
        return _DirectProfile(self, material)
