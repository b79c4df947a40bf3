"""Model discrepancy: a smooth multiplicative error field over the surface, marginalised.

A half-space profile on an object a few diffusion lengths across misses the image by a smooth,
mostly multiplicative field (light the model returns through the lit face leaves through the
others).  Model it as

    observed = model(theta) (1 + delta(x)) + noise,   delta(x) = sum_k beta_k phi_k(x),

per channel, with phi_k the polynomials of total degree <= ``degree`` in the surface position x
(mm, scaled to [-1, 1] over the fitted pixels and orthonormalised over them, so each has an RMS of
1 over the image) and beta_k ~ N(0, relative_std^2 / K), so that delta's prior RMS over the image
is ``relative_std``.  Marginalising beta adds the low-rank covariance U U^T,
U[:, k] = relative_std / sqrt(K) model(theta) phi_k, to the noise's: the same Woodbury form as
:func:`fitting.renderer_error`, with the model image evaluated at a fit's material (refit and
rebuild once to make it self-consistent).  Profile rungs only: a path table is exact transport.  It does not know the direction of the misfit: it
trades the coefficients' precision for robustness to any smooth error of that size.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from ._renderable import ProfileRenderable
from ._result import FitResult

__all__ = ["ModelDiscrepancy", "model_discrepancy"]


@dataclasses.dataclass(frozen=True)
class ModelDiscrepancy:
    """A smooth multiplicative model discrepancy as a low-rank covariance (module docstring);
    pass it to :func:`fitting.fit` as ``discrepancy``.

    Attributes:
        factors: per target, an (H, W, 3, 3 K) array U in radiance units (the covariance it adds
            over the fitted pixels is U U^T); relative_std: the prior RMS of delta; degree: of
            the polynomial basis; n_basis: K, its size per channel.
    """

    factors: tuple
    relative_std: float
    degree: int
    n_basis: int


def _monomials(points, degree):
    """(n, K) monomials of total degree <= degree in the columns of points (n, 3)."""
    columns = [np.ones(len(points))]
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(points.shape[1]), d):
            columns.append(np.prod(points[:, list(combo)], axis=1))
    return np.stack(columns, axis=1)


def model_discrepancy(result: FitResult, relative_std: float = 0.1, degree: int = 2) -> ModelDiscrepancy:
    """A model-discrepancy covariance for the problem ``result`` solved (a profile rung), with the
    model image at its material; pass it to :func:`fitting.fit` as
    ``render=fitting.Render(discrepancy=...)``.

    Args:
        result: the fit whose material the model image is rendered at.
        relative_std: the prior RMS of the multiplicative field over the image, > 0 (0.1: 10%).
        degree: total degree of the polynomial basis in the surface position, 0 to 4
            (0: one unknown scale per channel; 2: 10 functions per channel).
    """
    if not isinstance(result, FitResult):
        raise TypeError(f"result must be a fitting.FitResult, got {type(result).__name__}")
    if not (np.isfinite(relative_std) and relative_std > 0):
        raise ValueError(f"relative_std must be > 0, got {relative_std}")
    if int(degree) != degree or not 0 <= degree <= 4:
        raise ValueError(f"degree must be an integer from 0 to 4, got {degree}")
    problem = result.problem
    if not all(isinstance(r, ProfileRenderable) for r in problem.renderables):
        raise ValueError("a model discrepancy is for profile models (path tables are exact transport)")
    predictions = [np.asarray(p, np.float64) for p in problem.predictions(np.asarray(result.params))]
    points = np.concatenate(
        [
            np.asarray(r.prepared.position, np.float64)[np.asarray(s)]
            for r, s in zip(problem.renderables, problem.select, strict=True)
        ]
    )
    low, high = points.min(axis=0), points.max(axis=0)
    scaled = 2.0 * (points - low) / np.where(high > low, high - low, 1.0) - 1.0
    basis, _ = np.linalg.qr(_monomials(scaled, int(degree)))  # orthonormal over the fitted pixels
    basis *= np.sqrt(len(points))  # RMS 1 each
    n_basis = basis.shape[1]
    weight = relative_std / np.sqrt(n_basis)
    factors, row = [], 0
    for renderable, rows, prediction in zip(
        problem.renderables, problem.fitted_rows(), predictions, strict=True
    ):
        n = len(rows)
        phi = basis[row : row + n]  # (n, K)
        row += n
        block = np.zeros((n, 3, 3 * n_basis))
        for c in range(3):  # one field per channel
            block[:, c, c * n_basis : (c + 1) * n_basis] = weight * prediction[:, c, None] * phi
        height, width = renderable.shape
        image = np.zeros((height * width, 3, 3 * n_basis))
        image[rows] = block
        factors.append(image.reshape(height, width, 3, -1))
    return ModelDiscrepancy(tuple(factors), float(relative_std), int(degree), int(n_basis))
