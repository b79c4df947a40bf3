"""The MCMC likelihood reduced to K x K numbers per channel (QR of the weighted linear form).

In binned mode with g fixed each scene renders as ``pixels = s (A w(theta) + c)`` per channel
(:func:`bssrdf_jax.linear_form`; s the image scale, 1 unless it is free), so with the constant as
one more column, A' = [A, c] and w' = s [w, 1], noise weights ``W`` and data ``d``

    chi^2(theta) = |W (A' w' - d)|^2 = |R w' - y|^2 + (|b|^2 - |y|^2),
    W A' = Q R (reduced QR),  b = W d,  y = Q^T b,

exactly (Q's columns are orthonormal; the second term is the part of the data no weights can
reach).  With the renderer's error in the likelihood (Problem.whiten: covariance I + V V^T of the
weighted residuals r, V = P S Q^T) chi^2 = |r|^2 - sum_i gamma_i (p_i^T r)^2, gamma_i = S_i^2 /
(1 + S_i^2), and p_i^T r = sum_c (W A)_c^T p_ic . w_c - p_ic^T b_c is linear in the weights too:
k more rows (k = the number of parameters).  R is K x K (K ~ 190) instead of n x K (n ~ pixels), and its numerically null directions
(singular values below 1e-12 of the largest) are dropped: the per-walker cost no longer grows
with the image.  The reduction and the final products run in float64 numpy; only the weights
w(theta) come from JAX (in the working precision, as in the direct evaluation).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import bssrdf_jax as bj

from ._problem import Problem
from ._renderable import ProfileRenderable

_RANK_TOLERANCE = 1e-12


def compressible(problem: Problem) -> bool:
    """Whether ``problem``'s renders are linear in fixed-size weights (binned, g fixed, single
    scattering tabulated): profile models on prepared scenes only (tables are not linear)."""
    if "g" in problem.parameters.free:
        return False
    for r in problem.renderables:
        if not isinstance(r, ProfileRenderable) or r.mode != "binned":
            return False
        wants_single = "single" in (r.terms or ("single",)) and r.model.separates_single
        if wants_single and r.prepared.has_single and r.single_table is None:
            return False
    return True


class CompressedChiSquare:
    """``chi2(thetas)``: (n_walkers,) float64 chi^2 of ``problem`` for (n_walkers, p) parameters."""

    def __init__(self, problem: Problem):
        if not compressible(problem):
            raise ValueError(
                "the likelihood compresses only in binned mode with g fixed (and single scattering tabulated)"
            )
        self.problem = problem
        self.forms = []
        self.r_factors, self.projected = [], []
        self.unreachable = 0.0
        self.low_rank = []  # per pair: the (3, K, k) operator rows; their offsets sum in self.offset
        basis, row = None, 0
        if problem.whiten is not None:
            basis = np.asarray(problem.whiten[0], np.float64)
            shrink = np.asarray(problem.whiten[1], np.float64)
            self.gamma = 1.0 - (1.0 + shrink) ** 2  # = S^2 / (1 + S^2)
            self.offset = np.zeros(basis.shape[1])
        for renderable, select, data, weight in zip(
            problem.renderables, problem.select, problem.data, problem.weight, strict=True
        ):
            form = bj.linear_form(
                renderable.prepared, renderable.model, renderable.terms, single_table=renderable.single_table
            )
            self.forms.append(form)
            rows = np.asarray(select)
            constant = np.asarray(form.constant, np.float64)[rows].T  # (3, n)
            # the constant as one more column of weight 1 (times the scale)
            operator = np.concatenate(
                [np.asarray(form.operator, np.float64)[:, rows, :], constant[:, :, None]], axis=-1
            )  # (3, n, K + 1)
            w = np.asarray(weight, np.float64).T
            b = w * np.asarray(data, np.float64).T
            r_channels, y_channels = [], []
            for c in range(3):
                q, r = np.linalg.qr(w[c][:, None] * operator[c])
                # R = U S V^T: directions of w with S < 1e-12 S_max change the residual by less
                # than 1e-12 of the signal; they are dropped (bins and path intervals are
                # nearly collinear: ~140 of 192 directions remain on the 128 px cube at 64
                # intervals, ~205 of 320 at 128), their data kept as a constant
                u, sv, vt = np.linalg.svd(r, full_matrices=False)
                keep = sv > _RANK_TOLERANCE * sv[0] if sv[0] > 0 else np.zeros_like(sv, bool)
                y = u[:, keep].T @ (q.T @ b[c])
                r_channels.append((sv[keep, None] * vt[keep]).T)  # (K, k)
                y_channels.append(y)
                self.unreachable += float(b[c] @ b[c] - y @ y)
            self.r_factors.append(r_channels)  # per channel (K, k)
            self.projected.append(y_channels)  # per channel (k,)
            if basis is not None:
                n = len(rows)
                block = basis[row : row + 3 * n].reshape(n, 3, -1)  # (n, 3, k), residual order
                row += 3 * n
                rows_w = np.stack([(w[c][:, None] * operator[c]).T @ block[:, c] for c in range(3)])
                self.offset -= sum(block[:, c].T @ b[c] for c in range(3))
                self.low_rank.append(rows_w)  # (3, K, k)
        forms = tuple(self.forms)
        parameters = problem.parameters

        def one(theta):
            material = parameters.materials(theta)[0]
            scale = parameters.scales(theta)[:, None]
            return [
                scale
                * jnp.concatenate([bj.linear_weights(form, material), jnp.ones((3, 1), scale.dtype)], axis=-1)
                for form in forms
            ]

        # a closure: only the small arrays the weights use (bin edges, path nodes, the base
        # material) enter the compiled function, so a call flattens no large pytree
        self._weights = jax.jit(jax.vmap(one))

    def __call__(self, thetas) -> np.ndarray:
        weights = self._weights(thetas)
        chi2 = np.full(len(thetas), self.unreachable)
        along = (
            None
            if not self.low_rank
            else np.broadcast_to(self.offset, (len(thetas), len(self.offset))).copy()
        )
        for k, (w, factors, projected) in enumerate(
            zip(weights, self.r_factors, self.projected, strict=True)
        ):
            w = np.asarray(w, np.float64)  # (n_walkers, 3, K)
            for c in range(3):
                # einsum's own loop, not BLAS: BLAS threads would contend with XLA's on few cores
                residual = np.einsum("nk,kj->nj", w[:, c], factors[c], optimize=False) - projected[c]
                chi2 += np.sum(residual**2, axis=1)
                if along is not None:
                    along += np.einsum("nk,kj->nj", w[:, c], self.low_rank[k][c], optimize=False)
        if along is not None:
            chi2 -= np.sum(self.gamma * along**2, axis=1)
        return chi2
