"""The homogeneous scattering material: coefficients in mm^-1 and derived diffusion quantities."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import optics
from ._numerics import sqrt0

__all__ = ["Material"]


# the largest relative index accepted: every real translucent medium lies below it, and the seed's
# polynomial F_dr (jensen2001) stays below 1 up to ~3.8
ETA_MAX = 3.0


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _as_rgb(name: str, value, allow_scalar_only: bool = False) -> jax.Array:
    target = () if allow_scalar_only else (3,)
    if _is_traced(value):
        return jnp.broadcast_to(value, target)
    array = np.asarray(value, dtype=np.float64)
    if allow_scalar_only:
        if array.shape != ():
            raise ValueError(f"Material.{name} must be a scalar, got shape {array.shape}")
    elif array.shape not in ((), (1,), (3,)):
        raise ValueError(
            f"Material.{name} must be a scalar or an RGB triple of shape (3,), got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"Material.{name} must be finite, got {array.tolist()}")
    dtype = jnp.result_type(float)
    with np.errstate(over="ignore"):
        cast = array.astype(dtype)
    if not np.all(np.isfinite(cast)):
        raise ValueError(
            f"Material.{name} = {array.tolist()} does not fit the working precision ({jnp.dtype(dtype).name}, "
            f"largest {float(jnp.finfo(dtype).max):.3g}); enable float64 or rescale the units"
        )
    # a constant stays a constant even while jit traces the caller (no tracer for a value)
    with jax.ensure_compile_time_eval():
        return jnp.broadcast_to(jnp.asarray(cast), target)


_TRACED_CHECKS = (
    "Material.sigma_a must be >= 0 mm^-1 (allowed [0, inf)); got a negative or NaN value under jit",
    "Material.sigma_s must be >= 0 mm^-1 (allowed [0, inf)); got a negative or NaN value under jit",
    "Material.sigma_a + Material.sigma_s must be > 0 mm^-1 in every channel; got 0 under jit",
    "Material.g must lie in (-1, 1); got a value outside it (or NaN) under jit",
    f"Material.eta must lie in [1, {ETA_MAX:g}]; got a value outside it (or NaN) under jit",
)


def _check_traced(sigma_a, sigma_s, g, eta):
    """The checks of the traced fields as one runtime error under jit (``eqx.branched_error_if``);
    the concrete ones are checked at once (``ValueError``) and stay concrete, so that a material
    built under ``jit`` from constants (``Material(traced, traced, 0.0, 1.5)``) keeps g and eta
    as values: models tabulated per (g, eta) bind to them, and no check of them enters the program."""
    fields = {"sigma_a": sigma_a, "sigma_s": sigma_s, "g": g, "eta": eta}
    concrete = {k: np.asarray(v) for k, v in fields.items() if not _is_traced(v)}
    if "g" in concrete and np.any(np.abs(concrete["g"]) >= 1.0):
        raise ValueError(f"Material.g must lie in (-1, 1), got {concrete['g'].tolist()}")
    if "eta" in concrete and not 1.0 <= float(concrete["eta"]) <= ETA_MAX:
        raise ValueError(
            f"Material.eta must lie in [1, {ETA_MAX:g}] (n_inside / n_outside), got {float(concrete['eta'])}"
        )
    for name in ("sigma_a", "sigma_s"):
        if name in concrete and np.any(concrete[name] < 0):
            raise ValueError(
                f"Material.{name} must be >= 0 mm^-1 (allowed [0, inf)), got {concrete[name].tolist()}"
            )
    failed = jnp.stack(
        [
            ~jnp.all(sigma_a >= 0),
            ~jnp.all(sigma_s >= 0),
            ~jnp.all(sigma_a + sigma_s > 0),
            ~jnp.all(jnp.abs(g) < 1),
            ~((eta >= 1) & (eta <= ETA_MAX)),
        ]
    )
    # on every traced field: the check must survive wherever any of them is used
    traced = tuple(k for k in fields if k not in concrete)
    checked = eqx.branched_error_if(
        tuple(fields[k] for k in traced), jnp.any(failed), jnp.argmax(failed), _TRACED_CHECKS
    )
    fields.update(zip(traced, checked, strict=True))
    return fields["sigma_a"], fields["sigma_s"], fields["g"], fields["eta"]


class Material(eqx.Module):
    """A homogeneous translucent material (a JAX pytree: passes through jit, grad, vmap).

    Args:
        sigma_a: absorption coefficient, mm^-1, >= 0; scalar or RGB (3,).
        sigma_s: scattering coefficient, mm^-1, >= 0; scalar or RGB (3,).  ``sigma_a + sigma_s``
            must be > 0 in every channel (a vacuum is not a material).
        g: Henyey-Greenstein mean cosine, in (-1, 1); scalar or RGB.
        eta: relative index of refraction ``n_inside / n_outside``, in [1, 3] (scalar).

    Concrete bad input raises ``ValueError`` naming the field and its allowed range (also a
    value that does not fit the working precision, e.g. 1e39 in float32); under ``jit`` the same
    checks raise a runtime error (``equinox.branched_error_if``) instead of producing NaN.  All
    RGB fields are stored with shape (3,).

    At ``sigma_a = 0`` exactly (albedo 1) ``sigma_tr`` and the total diffuse reflectance behave
    like ``sqrt(sigma_a)``: their derivative with respect to ``sigma_a`` is infinite there and is
    returned as a huge number (``physics._numerics.sqrt0``) or +-inf, never NaN.  Pointwise
    profile values keep finite derivatives.
    """

    sigma_a: jax.Array
    sigma_s: jax.Array
    g: jax.Array
    eta: jax.Array

    def __init__(self, sigma_a, sigma_s, g=0.0, eta=1.0):
        sigma_a = _as_rgb("sigma_a", sigma_a)
        sigma_s = _as_rgb("sigma_s", sigma_s)
        g = _as_rgb("g", g)
        eta = _as_rgb("eta", eta, allow_scalar_only=True)
        if any(_is_traced(v) for v in (sigma_a, sigma_s, g, eta)):
            sigma_a, sigma_s, g, eta = _check_traced(sigma_a, sigma_s, g, eta)
        else:
            _validate(np.asarray(sigma_a), np.asarray(sigma_s), np.asarray(g), np.asarray(eta))
        self.sigma_a = sigma_a
        self.sigma_s = sigma_s
        self.g = g
        self.eta = eta

    @classmethod
    def unchecked(cls, sigma_a, sigma_s, g, eta) -> Material:
        """A material from (3,), (3,), (3,), () arrays without validation: for parameterisations
        that keep the domain by construction (a fit's exp and tanh), where a trial step that
        rounds to the edge must give a rejected step, not an error."""
        material = object.__new__(cls)
        for name, value in (("sigma_a", sigma_a), ("sigma_s", sigma_s), ("g", g), ("eta", eta)):
            object.__setattr__(material, name, value)
        return material

    @classmethod
    def from_reduced(cls, sigma_s_reduced, sigma_a, g=0.0, eta=1.0) -> Material:
        """Build from the reduced scattering coefficient ``sigma_s' = sigma_s (1 - g)`` (mm^-1)."""
        if not _is_traced(g) and np.any(np.abs(np.asarray(g, dtype=float)) >= 1.0):
            raise ValueError(f"Material.g must lie in (-1, 1), got {np.asarray(g).tolist()}")
        sigma_s = jnp.asarray(sigma_s_reduced) / (1.0 - jnp.asarray(g))
        if not _is_traced(sigma_s):
            sigma_s = np.asarray(sigma_s)
        return cls(sigma_a=sigma_a, sigma_s=sigma_s, g=g, eta=eta)

    # --- derived quantities (all mm or mm^-1, shape (3,)) ---
    @property
    def sigma_t(self) -> jax.Array:
        """Extinction coefficient sigma_a + sigma_s, mm^-1."""
        return self.sigma_a + self.sigma_s

    @property
    def albedo(self) -> jax.Array:
        """Single-scattering albedo sigma_s / sigma_t."""
        return self.sigma_s / self.sigma_t

    @property
    def sigma_s_reduced(self) -> jax.Array:
        """Reduced scattering coefficient sigma_s' = sigma_s (1 - g), mm^-1."""
        return self.sigma_s * (1.0 - self.g)

    @property
    def sigma_t_reduced(self) -> jax.Array:
        """Reduced extinction coefficient sigma_t' = sigma_a + sigma_s', mm^-1."""
        return self.sigma_a + self.sigma_s_reduced

    @property
    def albedo_reduced(self) -> jax.Array:
        """Reduced albedo alpha' = sigma_s' / sigma_t'."""
        return self.sigma_s_reduced / self.sigma_t_reduced

    @property
    def sigma_tr_squared(self) -> jax.Array:
        """sigma_tr^2 = 3 sigma_a sigma_t', mm^-2 (smooth in sigma_a, unlike sigma_tr)."""
        return 3.0 * self.sigma_a * self.sigma_t_reduced

    @property
    def sigma_tr(self) -> jax.Array:
        """Effective transport coefficient sqrt(3 sigma_a sigma_t'), mm^-1."""
        return sqrt0(3.0 * self.sigma_a) * jnp.sqrt(self.sigma_t_reduced)

    @property
    def diffuse_mean_free_path(self) -> jax.Array:
        """Diffuse mean free path l_d = 1 / sigma_tr, mm (inf at sigma_a = 0)."""
        return 1.0 / self.sigma_tr

    @property
    def boundary_factor(self) -> jax.Array:
        """A(eta) with Jensen et al.'s polynomial F_dr (see :func:`optics.boundary_factor`)."""
        return optics.boundary_factor(self.eta, "polynomial")

    @property
    def z_r(self) -> jax.Array:
        """Depth of the dipole's real source, 1 / sigma_t', mm."""
        return 1.0 / self.sigma_t_reduced

    @property
    def z_v(self) -> jax.Array:
        """Height of the dipole's virtual source above the surface, z_r (1 + 4A/3), mm."""
        return self.z_r * (1.0 + 4.0 * self.boundary_factor / 3.0)


def _validate(sigma_a, sigma_s, g, eta) -> None:
    if np.any(sigma_a < 0):
        raise ValueError(f"Material.sigma_a must be >= 0 mm^-1 (allowed [0, inf)), got {sigma_a.tolist()}")
    if np.any(sigma_s < 0):
        raise ValueError(f"Material.sigma_s must be >= 0 mm^-1 (allowed [0, inf)), got {sigma_s.tolist()}")
    if np.any(sigma_a + sigma_s <= 0):
        raise ValueError(
            "Material.sigma_a + Material.sigma_s must be > 0 mm^-1 in every channel "
            f"(a vacuum is not a material), got sigma_a={sigma_a.tolist()}, sigma_s={sigma_s.tolist()}"
        )
    if np.any(np.abs(g) >= 1.0):
        raise ValueError(f"Material.g must lie in (-1, 1), got {g.tolist()}")
    if not 1.0 <= eta <= ETA_MAX:
        raise ValueError(
            f"Material.eta must lie in [1, {ETA_MAX:g}] (n_inside / n_outside), got {float(eta)}"
        )
