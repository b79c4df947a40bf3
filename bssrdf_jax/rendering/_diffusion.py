"""The diffusion term of the renderer: the model's profile summed over the surface samples.

    L_d(x_o) = exit_scale F_t(cos_o) / pi sum_i R(|x_o - x_i|) E_i dA_i        (seed eqs. 2, 3, 10)

Binned: the per-pixel radial histogram of sample power (``Prepared.histogram``, whose bin 0 is
the near-field disk's control-variate estimate) times the bin-averaged profile; linear in
:func:`diffusion_weights`, which :mod:`._linear` reuses.
Exact: the full pixels x samples sum beyond the near-field disk, chunked over pixels and
rematerialised under autodiff; the disk as in the binned mode.
A model tabulated over the light's entry angle (``model.incidence_nodes``) sums each node's share
of the sample power (``Prepared.incidence_histogram``, ``incidence_sample_power``) with that node's
profile (``model.at_incidence(k)``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..models import ProfileModel
from ..models._base import exit_interpolate
from ..physics._material import Material
from ..scene._prepare import Prepared, pixel_mesh

__all__ = [
    "by_incidence",
    "check_incidence",
    "diffusion_binned",
    "diffusion_exact",
    "diffusion_weights",
    "exit_factor",
]


def check_incidence(prepared: Prepared, model: ProfileModel) -> None:
    """ValueError unless ``prepared`` was split at the model's incidence nodes (when it has any)."""
    nodes = model.incidence_nodes
    if nodes is None:
        return
    if (
        prepared.incidence_nodes is None
        or len(prepared.incidence_nodes) != len(nodes)
        or any(abs(a - b) > 1e-9 for a, b in zip(prepared.incidence_nodes, nodes, strict=True))
    ):
        raise ValueError(
            f"model {model.name!r} has a profile per incidence cosine {tuple(nodes)}: prepare the scene "
            f"with incidence_nodes={tuple(nodes)} (it was prepared with {prepared.incidence_nodes})"
        )


def by_incidence(prepared: Prepared, model: ProfileModel):
    """[(histogram (3, P, B), sample power (N, 3), model)] per incidence node of ``model`` (one
    entry, the whole histogram, for a model without nodes)."""
    if model.incidence_nodes is None:
        return [(prepared.histogram, prepared.sample_power, model)]
    return [
        (prepared.incidence_histogram[k], prepared.incidence_sample_power[k], model.at_incidence(k))
        for k in range(len(model.incidence_nodes))
    ]


def exit_factor(prepared: Prepared, model: ProfileModel, material: Material):
    """(3, P) per-pixel factor of the model's exit shape at the pixel's exit cosine (channel
    first, as the histogram product), or 1."""
    shape = model.exit_shape(material)
    if shape is None:
        return 1.0
    return exit_interpolate(prepared.exit_cosine, shape)


def diffusion_weights(model: ProfileModel, material: Material, bin_edges, near_radius):
    """(3, B): per channel, the profile averaged over each radial bin (mm^-2; column 0 over the
    near-field disk, whose integral is exact), times the exit scale."""
    radius = jnp.asarray(near_radius, bin_edges.dtype)
    edges = bin_edges[1:]
    areas = jnp.concatenate([(jnp.pi * radius**2)[None], jnp.pi * (edges[1:] ** 2 - edges[:-1] ** 2)])
    averages = model.disk_and_bins(radius, edges, material) / areas[:, None]  # (B, 3)
    return model.exit_scale(material) * averages.T


def diffusion_binned(prepared: Prepared, model: ProfileModel, material: Material):
    """(P, 3) diffusion radiance from the radial histograms."""
    summed = 0.0
    for histogram, _, node_model in by_incidence(prepared, model):
        weights = diffusion_weights(node_model, material, prepared.bin_edges, prepared.near_radius)
        summed = summed + jnp.einsum("cpb,cb->cp", histogram, weights)
    # channel first until the end: a (P, 3) product with the exit factor cost 0.1 ms more per
    # 6,400-pixel render (the transposes around it), more than the factor itself
    return (prepared.diffuse_exit[None, :] * exit_factor(prepared, model, material) * summed).T


def diffusion_exact(prepared: Prepared, model: ProfileModel, material: Material, chunk: int):
    """(P, 3) diffusion radiance from the full pixels x samples sum (the reference)."""
    radius = prepared.near_radius
    nodes = by_incidence(prepared, model)
    evaluators = tuple(m.pointwise(material, radius, prepared.bin_edges[-1]) for _, _, m in nodes)
    powers = tuple(power for _, power, _ in nodes)

    def local_sum(positions, sample_position, sample_powers, evaluators):
        @jax.checkpoint
        def one_chunk(chunk_positions):
            d2 = jnp.sum((chunk_positions[:, None, :] - sample_position[None, :, :]) ** 2, axis=-1)
            d = jnp.sqrt(d2)
            in_disk = (d < radius)[..., None]  # the disk's samples: integrated exactly below
            out = 0.0
            for sample_power, evaluator in zip(sample_powers, evaluators, strict=True):
                rd = jnp.where(in_disk, 0.0, evaluator(d))  # (C, N, 3)
                out = out + jnp.einsum("pnc,nc->pc", rd, sample_power)
            return out

        n = positions.shape[0]
        return jax.lax.map(one_chunk, positions.reshape(n // chunk, chunk, 3)).reshape(n, 3)

    args = (prepared.position, prepared.sample_position, powers, evaluators)
    mesh = pixel_mesh()
    if mesh is None:
        summed = local_sum(*args)
    else:  # each device sums its own pixels; samples and the evaluator are replicated
        spec, rep = jax.sharding.PartitionSpec("pixels"), jax.sharding.PartitionSpec()
        summed = jax.shard_map(
            local_sum, mesh=mesh, in_specs=(spec, rep, rep, rep), out_specs=spec, check_vma=False
        )(*args)
    # the near-field disk: its control-variate power (histogram bin 0) times the disk average
    near = 0.0
    for histogram, _, node_model in nodes:
        disk = node_model.disk(jnp.asarray(radius, prepared.position.dtype), material) / (jnp.pi * radius**2)
        near = near + histogram[:, :, 0].T * disk
    exit_ = prepared.diffuse_exit[None, :] * exit_factor(prepared, model, material)  # (3, P)
    return model.exit_scale(material) * exit_.T * (summed + near)
