"""The binned renderer as a linear map: pixels = operator . weights(material) + constant.

With the geometry fixed, ``render_pixels(mode="binned")`` is linear, per channel, in a short
vector of material-dependent weights (K = B + 2 J per channel):

- column 0: the near-field disk integral of the profile; operator ``diffuse_exit x pixel
  irradiance`` (the radial histogram's bin 0, whose samples the disk replaces);
- columns 1 .. B-1: the bin-averaged profile; operator ``diffuse_exit x histogram``;
  (both times the model's exit scale, a function of eta only)
- columns B .. B+2J-1: single scattering through a :class:`SingleScatteringTable` (g fixed).

A fit's likelihood can then be reduced once to K x K numbers per channel (QR of the weighted
operator): what lets MCMC walkers cost a few microseconds of linear algebra each.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from . import profiles
from ._material import Material
from ._prepare import Prepared
from ._render import _bin_profile, _check, _exit_scale
from ._single_table import check_table, table_weights

__all__ = ["LinearForm", "linear_form", "linear_weights"]


class LinearForm(eqx.Module):
    """``render_pixels(prepared, material, mode="binned", ...)`` as ``operator . weights + constant``.

    ``operator`` (3, P, K) (radiance per unit weight), ``constant`` (P, 3) (the environment's
    mirror reflection); the weights come from :func:`linear_weights` (3, K).
    """

    operator: jax.Array
    constant: jax.Array
    bin_edges: jax.Array | None
    path_nodes: jax.Array | None
    near_radius: float = eqx.field(static=True)
    model: str = eqx.field(static=True)
    n_depth: int = eqx.field(static=True)

    @property
    def n_weights(self) -> int:
        return int(self.operator.shape[-1])


def linear_form(
    prepared: Prepared,
    model: str = profiles.DEFAULT_MODEL,
    terms=None,
    n_depth: int = 32,
    single_table=None,
) -> LinearForm:
    """The linear form of the binned render of ``prepared`` (arguments as for ``render``).

    Single scattering (when among ``terms`` and present in the scene) needs ``single_table``:
    it is linear in the material only at a fixed g.
    """
    probe = Material(1.0, 1.0, 0.0 if single_table is None else single_table.g, prepared.eta)
    terms = _check(prepared, probe, terms, "binned", model, n_depth)
    columns = []
    bin_edges = path_nodes = None
    if "diffusion" in terms:
        exit_factor = prepared.diffuse_exit[None, :, None]
        near = (prepared.diffuse_exit[:, None] * prepared.pixel_irradiance).T[..., None]  # (3, P, 1)
        columns += [near, exit_factor * prepared.histogram[..., 1:]]
        bin_edges = prepared.bin_edges
    if "single" in terms and prepared.has_single:
        if single_table is None:
            raise ValueError(
                "single scattering is linear in the material only at a fixed g: pass single_table="
                "tabulate_single_scattering(prepared, g), or terms=('diffusion',)"
            )
        check_table(single_table, prepared, probe)
        columns.append(single_table.coefficients)
        path_nodes = single_table.path_nodes
    if not columns:
        raise ValueError("nothing to render: no term of the model is present in the scene")
    return LinearForm(
        jnp.concatenate(columns, axis=-1),
        prepared.constant,
        bin_edges,
        path_nodes,
        float(prepared.near_radius),
        model,
        int(n_depth),
    )


def linear_weights(form: LinearForm, material: Material):
    """(3, K): the material-dependent weights of ``form`` (traceable: jit, grad, vmap)."""
    parts = []
    if form.bin_edges is not None:
        radius = jnp.asarray(form.near_radius, form.bin_edges.dtype)
        disk = profiles.model_disk_reflectance(radius, material, form.model, n_depth=form.n_depth)
        bins = _bin_profile(material, form.bin_edges[1:], form.model, form.n_depth)  # (B-1, 3)
        scale = _exit_scale(material, form.model)
        parts.append(scale * jnp.concatenate([disk[None, :], bins]).T)
    if form.path_nodes is not None:
        parts.append(table_weights(form.path_nodes, material))
    return jnp.concatenate(parts, axis=-1)


def evaluate_linear(form: LinearForm, material: Material):
    """(P, 3): ``operator . weights + constant``, equal to the binned render."""
    return jnp.einsum("cpk,ck->pc", form.operator, linear_weights(form, material)) + form.constant
