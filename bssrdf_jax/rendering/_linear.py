"""The binned renderer as a linear map: pixels = operator . weights(material) + constant.

With the geometry fixed, ``render_pixels(mode="binned")`` is linear, per channel, in a short
vector of material-dependent weights (K = B + 2 J per channel):

- columns 0 .. B-1: :func:`._diffusion.diffusion_weights` (the profile averaged over the
  near-field disk, then over each radial bin, times the model's exit scale); operator
  ``diffuse_exit x`` the radial histogram (bin 0: the near field's control-variate power); for
  a model with an exit shape, M such blocks, each times one hat function of the pixels' exit
  cosines (R blocks, one per vector of the model's ``exit_shape_basis`` where it has one);
  for a model tabulated over the light's entry angle, such blocks per incidence node
  (each node's share of the histogram, each with its own profile);
- columns B .. B+2J-1: single scattering through a :class:`SingleScatteringTable` (g fixed).

A fit's likelihood can then be reduced once to K x K numbers per channel (QR of the weighted
operator): what lets MCMC walkers cost a few microseconds of linear algebra each.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..models import DEFAULT_MODEL, ProfileModel
from ..models._base import exit_hats
from ..physics._material import Material
from ..scene._prepare import Prepared
from ._diffusion import by_incidence, diffusion_weights
from ._render import check_eta, check_render
from ._single_table import check_g, check_table, table_weights

__all__ = ["LinearForm", "evaluate_linear", "linear_form", "linear_weights"]


class LinearForm(eqx.Module):
    """``render_pixels(prepared, material, mode="binned", ...)`` as ``operator . weights + constant``.

    ``operator`` (3, P, K) (radiance per unit weight), ``constant`` (P, 3) (the environment's
    mirror reflection); the weights come from :func:`linear_weights` (3, K).  ``eta`` and ``g``
    (None without single scattering) are what the form was made for: a material with others is
    refused.
    """

    operator: jax.Array
    constant: jax.Array
    bin_edges: jax.Array | None
    path_nodes: jax.Array | None
    model: ProfileModel
    near_radius: float = eqx.field(static=True)
    eta: float = eqx.field(static=True)
    g: tuple | None = eqx.field(static=True)

    @property
    def n_weights(self) -> int:
        return int(self.operator.shape[-1])


def linear_form(prepared: Prepared, model=DEFAULT_MODEL, terms=None, single_table=None) -> LinearForm:
    """The linear form of the binned render of ``prepared`` (arguments as for ``render``).

    Single scattering (when among ``terms`` and present in the scene) needs ``single_table``:
    it is linear in the material only at a fixed g.
    """
    probe = Material(1.0, 1.0, 0.0 if single_table is None else single_table.g, prepared.eta)
    terms, model = check_render(prepared, probe, terms, "binned", model)
    columns = []
    bin_edges = path_nodes = g = None
    if "diffusion" in terms:
        # the shape's basis at each pixel's exit cosine (once, for every incidence node): the hat
        # functions, or the model's reduced basis of its shapes
        hats = None
        if model.exit_shape(probe) is not None:
            hats = exit_hats(prepared.exit_cosine)  # (P, M)
            basis = model.exit_shape_basis()
            if basis is not None:
                hats = hats @ basis.T  # (P, R)
        for histogram, _, _ in by_incidence(prepared, model):
            block = prepared.diffuse_exit[None, :, None] * histogram  # (3, P, B)
            if hats is None:
                columns.append(block)
            else:  # one block per exit node (or basis vector)
                columns += [block * hats[None, :, m, None] for m in range(hats.shape[-1])]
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
        g = single_table.g
    if not columns:
        raise ValueError("nothing to render: no term of the model is present in the scene")
    return LinearForm(
        jnp.concatenate(columns, axis=-1),
        prepared.constant,
        bin_edges,
        path_nodes,
        model,
        float(prepared.near_radius),
        float(prepared.eta),
        g,
    )


def linear_weights(form: LinearForm, material: Material):
    """(3, K): the material-dependent weights of ``form`` (traceable: jit, grad, vmap).

    A material whose eta (or, with single scattering, g) differs from the form's raises: a
    ValueError when concrete, a runtime error under jit."""
    material = check_eta(material, form.eta, "the linear form was made for")
    if form.path_nodes is not None:  # before the profile's own checks: the form's g first
        material = check_g(material, np.asarray(form.g), "the linear form")
    parts = []
    if form.bin_edges is not None:
        nodes = form.model.incidence_nodes
        shape = form.model.exit_shape(material)  # (3, M)
        basis = form.model.exit_shape_basis()
        if shape is not None and basis is not None:
            shape = shape @ basis.T  # (3, R): the shape's coefficients
        for k in range(1 if nodes is None else len(nodes)):
            node_model = form.model.at_incidence(k)
            weights = diffusion_weights(node_model, material, form.bin_edges, form.near_radius)  # (3, B)
            if shape is None:
                parts.append(weights)
            else:  # (3, M x B) or (3, R x B): the blocks of linear_form, node by node
                parts.append((shape[:, :, None] * weights[:, None, :]).reshape(3, -1))
    if form.path_nodes is not None:
        parts.append(table_weights(form.path_nodes, material))
    return jnp.concatenate(parts, axis=-1)


def evaluate_linear(form: LinearForm, material: Material):
    """(P, 3): ``operator . weights + constant``, equal to the binned render."""
    return jnp.einsum("cpk,ck->pc", form.operator, linear_weights(form, material)) + form.constant
