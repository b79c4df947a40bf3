"""The differentiable renderer: a prepared scene and a material to a linear-radiance image.

    L_o = (1/pi) F_t(w_o) sum_i R_d(|x_o - x_i|) E_i dA_i          (seed eqs. 2, 3, 10)
        + (T_o / eta^2) sum_lights int sigma_s p(mu) E_in(s) e^{-sigma_t (s + s_i')} ds   (eqs. 7-9)
        + F_r(w_o) L_env  (smooth dielectric mirror reflection of the environment, eta != 1)

Pure JAX over the fixed arrays of :class:`Prepared`; jit, grad, jacfwd and vmap apply with
respect to the material.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import optics, profiles, single
from ._material import Material
from ._prepare import Prepared, pixel_mesh
from ._single_table import check_table, evaluate_table

__all__ = ["MODES", "TERMS", "covered", "render", "render_lambertian", "render_pixels"]

TERMS = ("diffusion", "single")
MODES = ("binned", "exact")


def _exit_scale(material: Material, model: str):
    """Radiance per unit exitance relative to ``prepared.diffuse_exit = F_t(cos_o) / pi``.

    ``"jensen2001"`` uses the seed's ``F_t / pi`` as is.  The better dipole and photon beam
    diffusion give the exitance that actually leaves (boundary transmission already in their
    Fresnel moments); it is spread over directions as ``F_t(cos_o) / (pi (1 - F_dr,out))``, which
    integrates to one over the hemisphere (pbrt-v3's normalised ``S_w``), with
    ``1 - F_dr,out = eta^2 (1 - F_dr,in)``.
    """
    if model == "jensen2001":
        return 1.0
    f_dr_inside = 2.0 * optics.fresnel_moment(material.eta, 1)
    return 1.0 / (material.eta**2 * (1.0 - f_dr_inside))


def _near_field(prepared: Prepared, material: Material, model: str, n_depth: int):
    """(P, 3): the profile integrated over the near-field disk times the pixel's irradiance."""
    radius = jnp.asarray(prepared.near_radius, prepared.position.dtype)
    disk = profiles.model_disk_reflectance(radius, material, model, n_depth=n_depth)
    return prepared.pixel_irradiance * disk


def _bin_profile(material: Material, edges, model: str, n_depth: int):
    """Annulus averages of the profile over the radial bins (B, 3), mm^-2: exact integrals."""
    integrals = profiles.bin_reflectance(edges, material, model, n_depth=n_depth)
    areas = jnp.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    return integrals / areas[:, None]


def _diffusion_binned(prepared: Prepared, material: Material, model: str, n_depth: int):
    # bin 0 holds the samples inside the near-field disk: weighted 0, replaced by the exact
    # integral (a zero weight rather than a slice, which would copy the histogram)
    profile = _bin_profile(material, prepared.bin_edges[1:], model, n_depth)
    profile = jnp.concatenate([jnp.zeros((1, 3), profile.dtype), profile]).T  # (3, B)
    far = jnp.einsum("cpb,cb->pc", prepared.histogram, profile)
    return prepared.diffuse_exit[:, None] * (far + _near_field(prepared, material, model, n_depth))


# nodes of the log-radius table through which the exact mode evaluates photon beam diffusion
_TABLE_NODES = 2048


def _profile_table(prepared: Prepared, material: Material, model: str, n_depth: int):
    """Arrays the pointwise profile needs: (log radii (T,), values (T, 3)) for ``"pbd"``, else ().

    pbd costs n_depth dipoles per point, so it is tabulated once per material on a fine log grid
    spanning the distances the scene can produce and interpolated linearly in log r (relative
    error ~1e-5 at 2048 nodes).
    """
    if model != "pbd":
        return ()
    lo = jnp.asarray(prepared.near_radius, prepared.position.dtype)
    log_nodes = jnp.linspace(jnp.log(lo), jnp.log(prepared.bin_edges[-1]), _TABLE_NODES)
    return log_nodes, profiles.photon_beam_diffusion(jnp.exp(log_nodes), material, n_depth)


def _pointwise(d, material: Material, model: str, table):
    """The multiple-scattering profile (..., 3) at distances d (mm) for the exact sum."""
    if model == "jensen2001":
        return profiles.dipole(d, material)
    if model == "better_dipole":
        return profiles.better_dipole(d, material)
    log_nodes, values = table
    x = jnp.log(jnp.clip(d, jnp.exp(log_nodes[0]), jnp.exp(log_nodes[-1])))
    return jnp.stack([jnp.interp(x, log_nodes, values[:, c]) for c in range(3)], axis=-1)


def _diffusion_exact(prepared: Prepared, material: Material, chunk: int, model: str, n_depth: int):
    """The O(pixels x samples) sum, chunked over pixels and rematerialised under autodiff."""
    radius = prepared.near_radius
    table = _profile_table(prepared, material, model, n_depth)

    def local_sum(positions, sample_position, sample_power, material, table):
        @jax.checkpoint
        def one_chunk(chunk_positions):
            d2 = jnp.sum((chunk_positions[:, None, :] - sample_position[None, :, :]) ** 2, axis=-1)
            d = jnp.sqrt(d2)
            rd = _pointwise(d, material, model, table)  # (C, N, 3)
            rd = jnp.where((d < radius)[..., None], 0.0, rd)
            return jnp.einsum("pnc,nc->pc", rd, sample_power)

        n = positions.shape[0]
        return jax.lax.map(one_chunk, positions.reshape(n // chunk, chunk, 3)).reshape(n, 3)

    args = (prepared.position, prepared.sample_position, prepared.sample_power, material, table)
    mesh = pixel_mesh()
    if mesh is None:
        summed = local_sum(*args)
    else:  # each device sums its own pixels; samples, material and table are replicated
        spec, rep = jax.sharding.PartitionSpec("pixels"), jax.sharding.PartitionSpec()
        summed = jax.shard_map(
            local_sum, mesh=mesh, in_specs=(spec, rep, rep, rep, rep), out_specs=spec, check_vma=False
        )(*args)
    return prepared.diffuse_exit[:, None] * (summed + _near_field(prepared, material, model, n_depth))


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


def _check(prepared, material, terms, mode, model, n_depth, single_table=None):
    if not isinstance(prepared, Prepared):
        raise TypeError(f"prepared must come from bssrdf_jax.prepare, got {type(prepared).__name__}")
    if not isinstance(material, Material):
        raise TypeError(f"material must be a bssrdf_jax.Material, got {type(material).__name__}")
    if model not in profiles.MODELS:
        raise ValueError(f"model must be one of {profiles.MODELS}, got {model!r}")
    if int(n_depth) != n_depth or n_depth < 1:
        raise ValueError(f"n_depth must be an integer >= 1, got {n_depth}")
    if terms is None:
        terms = TERMS if profiles.separates_single(model) else ("diffusion",)
    terms = (terms,) if isinstance(terms, str) else tuple(terms)
    for term in terms:
        if term not in TERMS:
            raise ValueError(f"terms must be drawn from {TERMS}, got {term!r}")
    if "single" in terms and not profiles.separates_single(model):
        raise ValueError(
            f"model {model!r} has no separate single-scattering term (its profile includes every "
            "order); use terms=('diffusion',) or a model that separates it ('pbd', 'jensen2001')"
        )
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if not isinstance(material.eta, jax.core.Tracer) and abs(float(material.eta) - prepared.eta) > 1e-6:
        raise ValueError(
            f"material.eta = {float(material.eta)} differs from the eta the scene was prepared with "
            f"({prepared.eta}); call prepare(scene, eta={float(material.eta)})"
        )
    if single_table is not None:
        check_table(single_table, prepared, material)
    return terms


@functools.partial(eqx.filter_jit)
def _pixels(prepared, material, terms, mode, chunk, model, n_depth, single_table=None):
    out = prepared.constant
    if "diffusion" in terms:
        if mode == "binned":
            diffusion = _diffusion_binned(prepared, material, model, n_depth)
        else:
            diffusion = _diffusion_exact(prepared, material, chunk, model, n_depth)
        out = out + _exit_scale(material, model) * diffusion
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
    model: str = profiles.DEFAULT_MODEL,
    n_depth: int = 32,
    single_table=None,
):
    """Radiance of the covered pixels only, (P, 3) (padded rows are zero): what fits compare.

    Arguments as for :func:`render`.
    """
    terms = _check(prepared, material, terms, mode, model, n_depth, single_table)
    if mode == "exact" and prepared.position.shape[0] % chunk:
        raise ValueError(f"chunk must divide the padded pixel count {prepared.position.shape[0]}")
    return _pixels(prepared, material, terms, mode, chunk, model, int(n_depth), single_table)


def render(
    prepared: Prepared,
    material: Material,
    terms=None,
    mode: str = "binned",
    chunk: int = 64,
    model: str = profiles.DEFAULT_MODEL,
    n_depth: int = 32,
    single_table=None,
):
    """Render the prepared scene with ``material``: linear radiance, (H, W, 3).

    Args:
        prepared: from :func:`prepare` (fixed geometry, samples, irradiance).
        material: the medium (mm^-1); its eta must equal the prepared eta.
        terms: any of ``"diffusion"`` (the model's multiple scattering, or its whole profile for
            ``"better_dipole"``) and ``"single"`` (exact single scattering along the refracted
            view rays, for models that keep it separate); None: every term of the model.  A term
            the scene cannot produce is skipped.  The environment's mirror reflection (eta != 1)
            is always included.
        mode: ``"binned"`` (accelerated: image = histogram x bin-averaged profile, linear in the
            profile) or ``"exact"`` (the full pixels x samples sum, the reference).
        chunk: pixels per chunk of the exact sum (memory bound under autodiff).
        model: the profile model, one of :data:`bssrdf_jax.profiles.MODELS` (default
            ``"pbd"``, photon beam diffusion; ``"jensen2001"`` is the seed's model).
        n_depth: depth quadrature of ``"pbd"`` (accuracy/speed knob; 32 keeps the profile within
            0.5% of a 1,024-node quadrature, see docs/benchmarks.md).
        single_table: a :class:`SingleScatteringTable` of this scene for the material's g
            (:func:`tabulate_single_scattering`): single scattering as one matrix product per
            channel instead of the per-node segment integrals (what fits with g fixed use).
    Returns:
        (H, W, 3) image in the lights' radiance units; zero where the object is not seen.
    """
    values = render_pixels(prepared, material, terms, mode, chunk, model, n_depth, single_table)
    flat = jnp.zeros((prepared.height * prepared.width + 1, 3), values.dtype)
    flat = flat.at[prepared.pixel_index].set(values)
    return flat[:-1].reshape(prepared.height, prepared.width, 3)


def render_lambertian(prepared: Prepared, albedo):
    """An opaque Lambertian surface of ``albedo`` (RGB) in the same scene: albedo E / pi, (H, W, 3).

    The BRDF comparison of the seed's figures (same geometry, lights and shadows; no light
    transport below the surface).
    """
    values = jnp.asarray(albedo) / jnp.pi * prepared.pixel_irradiance_direct
    flat = jnp.zeros((prepared.height * prepared.width + 1, 3), values.dtype)
    return flat.at[prepared.pixel_index].set(values)[:-1].reshape(prepared.height, prepared.width, 3)


def covered(prepared: Prepared, image) -> np.ndarray:
    """The covered-pixel values (n, 3) of an (H, W, 3) image, in ``prepared``'s pixel order."""
    idx = np.asarray(prepared.pixel_index)[: prepared.n_pixels]
    return np.asarray(image).reshape(-1, 3)[idx]
