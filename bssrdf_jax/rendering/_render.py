"""The differentiable renderer: a prepared scene and a material to a linear-radiance image.

    L_o = exit_scale F_t(w_o) / pi sum_i R(|x_o - x_i|) E_i dA_i            (seed eqs. 2, 3, 10)
        + (T_o / eta^2) sum_lights int sigma_s p(mu) E_in(s) e^{-sigma_t (s + s_i')} ds   (eqs. 7-9)
        + F_r(w_o) L_env  (smooth dielectric mirror reflection of the environment, eta != 1)

R is the profile model's diffusion term (:class:`bssrdf_jax.models.ProfileModel`); the renderer
knows nothing else of the model.  Pure JAX over the fixed arrays of :class:`Prepared`; jit, grad,
jacfwd and vmap apply with respect to the material.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..models import DEFAULT_MODEL, ProfileModel, resolve_model
from ..physics import single
from ..physics._material import Material, _is_traced
from ..scene._prepare import Prepared
from ..transport import PathTable
from ._diffusion import check_incidence, diffusion_binned, diffusion_exact
from ._single_table import check_table, evaluate_table

__all__ = ["MODES", "TERMS", "check_render", "render", "render_lambertian", "render_pixels", "resolve_terms"]

TERMS = ("diffusion", "single")
MODES = ("binned", "exact")
# the largest |material.eta - prepared.eta| taken as equal
_ETA_TOLERANCE = 1e-6


def _single_scattering(prepared: Prepared, material: Material):
    sigma_t = material.sigma_t  # (3,)
    nodes = prepared.ss_nodes[:, None, :, None]  # (P, 1, K+1, 1)
    phase = single.hg_phase(prepared.ss_cos[..., None], material.g)  # (P, L, K+1, 3)
    f = material.sigma_s * phase * prepared.ss_weight
    tau = sigma_t * prepared.ss_path[..., None]  # (P, L, K+1, 3), >= 0
    e = jnp.exp(-tau)
    seg = single.segment_from_exponentials(
        nodes[:, :, 1:] - nodes[:, :, :-1],
        tau[:, :, 1:] - tau[:, :, :-1],
        e[:, :, :-1],
        e[:, :, 1:],
        f[:, :, :-1],
        f[:, :, 1:],
    )
    return prepared.ss_exit[:, None] * jnp.sum(seg, axis=(1, 2))


def check_eta(material: Material, eta: float, what: str) -> Material:
    """``material`` unchanged, or an error if its eta differs from ``eta``, the one ``what``
    (e.g. "the scene was prepared with"): ValueError when concrete, a runtime error under jit
    (``eqx.error_if``)."""
    if not isinstance(material.eta, jax.core.Tracer):
        if abs(float(material.eta) - eta) > _ETA_TOLERANCE:
            raise ValueError(
                f"material.eta = {float(material.eta):.6g} differs from the eta {what} ({eta:.6g}); "
                f"prepare the scene with eta={float(material.eta):.6g} or use a material of eta {eta:.6g}"
            )
        return material
    bad = jnp.abs(material.eta - eta) > _ETA_TOLERANCE
    # on every field: the check must survive wherever any of them is used
    return eqx.error_if(material, bad, f"material.eta differs from the eta {what} ({eta:.6g})")


def resolve_terms(terms, model) -> tuple:
    """The render terms as a tuple (None: every term of ``model``), validated against the model."""
    model = resolve_model(model)
    if terms is None:
        terms = TERMS if model.separates_single else ("diffusion",)
    terms = (terms,) if isinstance(terms, str) else tuple(terms)
    for term in terms:
        if term not in TERMS:
            raise ValueError(f"terms must be drawn from {TERMS}, got {term!r}")
    if "single" in terms and not model.separates_single:
        raise ValueError(
            f"model {model.name!r} has no separate single-scattering term (its profile includes every "
            "order); use terms=('diffusion',) or a model that separates it ('pbd', 'jensen2001')"
        )
    return terms


def check_render(prepared, material, terms, mode, model, single_table=None):
    """Validate a render's arguments before tracing; returns (terms tuple, ProfileModel)."""
    if not isinstance(prepared, Prepared):
        raise TypeError(f"prepared must come from bssrdf_jax.prepare, got {type(prepared).__name__}")
    if not isinstance(material, Material):
        raise TypeError(f"material must be a bssrdf_jax.Material, got {type(material).__name__}")
    model = resolve_model(model)
    terms = resolve_terms(terms, model)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    check_eta(material, prepared.eta, "the scene was prepared with")
    if single_table is not None:
        check_table(single_table, prepared, material)
    if "diffusion" in terms:  # bound (a table loaded or walked) only where its profile is used
        model = model.for_material(material)
        check_incidence(prepared, model)
    return terms, model


def static_medium(material: Material, model: ProfileModel):
    """(g (3,) tuple or None, eta) of a material whose eta (and, for a model tabulated at one g,
    g) are values, else None: a compiled render takes them as constants (static arguments), so
    that no runtime check of them enters the program (a program with such a host callback is not
    kept by JAX's persistent compilation cache) and a model tabulated per (g, eta) is bound to
    them.  Another model keeps g as data: a sweep over g compiles once."""
    if _is_traced(material.eta) or (model.fixed_g and _is_traced(material.g)):
        return None
    g = tuple(float(v) for v in np.asarray(material.g).reshape(-1)) if model.fixed_g else None
    return g, float(np.asarray(material.eta))


def with_medium(material: Material, medium) -> Material:
    """``material`` with eta (and g, where given) the constants ``medium`` (:func:`static_medium`)."""
    if medium is None:
        return material
    g, eta = medium
    return Material.unchecked(
        material.sigma_a, material.sigma_s, material.g if g is None else np.asarray(g), np.asarray(eta)
    )


@eqx.filter_jit
def _pixels(prepared, material, terms, mode, chunk, model: ProfileModel, single_table=None, medium=None):
    material = with_medium(material, medium)
    material = check_eta(material, prepared.eta, "the scene was prepared with")
    out = prepared.constant
    if "diffusion" in terms:
        if mode == "binned":
            out = out + diffusion_binned(prepared, model, material)
        else:
            out = out + diffusion_exact(prepared, model, material, chunk)
    if "single" in terms and prepared.has_single:
        if single_table is None:
            out = out + _single_scattering(prepared, material)
        else:
            out = out + evaluate_table(single_table, material)
    return out


def render_pixels(
    prepared: Prepared,
    material: Material,
    terms=None,
    mode: str = "binned",
    chunk: int = 64,
    model=DEFAULT_MODEL,
    single_table=None,
):
    """Radiance of the covered pixels only, (P, 3) (padded rows are zero): what fits compare.

    Arguments as for :func:`render`.
    """
    if isinstance(prepared, PathTable):
        return _path_table(prepared, material, terms, mode, model, single_table).render_pixels(material)
    terms, model = check_render(prepared, material, terms, mode, model, single_table)
    if mode == "exact" and (int(chunk) != chunk or chunk < 1 or prepared.position.shape[0] % chunk):
        raise ValueError(
            f"chunk must be a positive integer dividing the padded pixel count {prepared.position.shape[0]}, "
            f"got {chunk}"
        )
    medium = static_medium(material, model)
    return _pixels(prepared, material, terms, mode, int(chunk), model, single_table, medium)


def render(
    prepared: Prepared,
    material: Material,
    terms=None,
    mode: str = "binned",
    chunk: int = 64,
    model=DEFAULT_MODEL,
    single_table=None,
):
    """Render the prepared scene with ``material``: linear radiance, (H, W, 3).

    Args:
        prepared: from :func:`prepare` (fixed geometry, samples, irradiance), or a
            :class:`bssrdf_jax.transport.PathTable` (exact transport in the object's own shape,
            from :func:`bssrdf_jax.transport.trace_paths`; the options below do not apply).
        material: the medium (mm^-1); its eta must equal the prepared eta.
        terms: any of ``"diffusion"`` (the model's diffusion term: multiple scattering, or the
            whole profile for a model that does not separate single scattering) and ``"single"``
            (exact single scattering along the refracted view rays, for models that keep it
            separate); None: every term of the model.  A term the scene cannot produce is
            skipped.  The environment's mirror reflection (eta != 1) is always included.
        mode: ``"binned"`` (accelerated: image = histogram x bin-averaged profile, linear in the
            profile) or ``"exact"`` (the full pixels x samples sum, the reference).
        chunk: pixels per chunk of the exact sum (memory bound under autodiff).
        model: the profile model: a name from :data:`bssrdf_jax.models.MODELS` (default
            ``"tabulated"``, exact half-space transport; ``"pbd"``, photon beam diffusion;
            ``"jensen2001"`` is the seed's model) or a
            :class:`bssrdf_jax.models.ProfileModel` object (e.g.
            ``PhotonBeamDiffusion(n_depth=64)``, or a model of your own).
        single_table: a :class:`SingleScatteringTable` of this scene for the material's g
            (:func:`tabulate_single_scattering`): single scattering as one matrix product per
            channel instead of the per-node segment integrals (what fits with g fixed use).
    Returns:
        (H, W, 3) image in the lights' radiance units; zero where the object is not seen.
    """
    if isinstance(prepared, PathTable):
        return _path_table(prepared, material, terms, mode, model, single_table).render(material)
    values = render_pixels(prepared, material, terms, mode, chunk, model, single_table)
    return _to_image(prepared, values)


def _path_table(table, material, terms, mode, model, single_table):
    """A path table is its own model (every order, the object's shape): refuse the options it ignores."""
    if terms is not None or mode != "binned" or single_table is not None or model != DEFAULT_MODEL:
        raise ValueError(
            "a PathTable renders exact transport in the object's own shape: terms, mode, model and "
            "single_table do not apply (leave them at their defaults)"
        )
    if not isinstance(material, Material):
        raise TypeError(f"material must be a bssrdf_jax.Material, got {type(material).__name__}")
    return table


def _to_image(prepared: Prepared, values):
    flat = jnp.zeros((prepared.height * prepared.width + 1, 3), values.dtype)
    flat = flat.at[prepared.pixel_index].set(values)
    return flat[:-1].reshape(prepared.height, prepared.width, 3)


def render_lambertian(prepared: Prepared, albedo):
    """An opaque Lambertian surface of ``albedo`` (RGB) in the same scene: albedo E / pi, (H, W, 3).

    The BRDF comparison of the seed's figures (same geometry, lights and shadows; no light
    transport below the surface).
    """
    return _to_image(prepared, jnp.asarray(albedo) / jnp.pi * prepared.pixel_irradiance_direct)
