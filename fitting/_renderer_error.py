"""The fit renderer's own error in the likelihood: a low-rank covariance from re-preparations.

A binned render from a finite set of surface samples errs by a field eps that is correlated across
pixels, so it does not average away: left out of the likelihood, it shifts the estimate by
d_theta = (J^T J)^-1 J^T eps (J: the weighted Jacobian), which the noise's intervals do not
cover (benchmarks/calibration.py, part 1).  Its covariance over independent preparations (the same
settings, other sample seeds), C = cov(d_theta_j), is estimated from ``n_preparations`` renders of
the fitted material, and the likelihood's covariance of the weighted residuals becomes

    I + V V^T,  V = J L,  L L^T = C   (low-rank plus diagonal).

The rank is the number of parameters.  A low-rank covariance built from the renders' deviations
themselves would not do: a new preparation's error field is nearly orthogonal to any k draws of
it, so only its projection on J (what moves the estimate) is estimated.  With V in the span of J
the least-squares optimum is unchanged and the Laplace covariance becomes exactly
(J^T J)^-1 + C (Woodbury).  What this does not remove is the renderer's bias (the error the
preparations share), measured in benchmarks/calibration.py; more surface samples reduce both.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

import bssrdf_jax as bj

from ._least_squares import FitResult, fitted_problem, laplace
from ._problem import as_list

__all__ = ["RendererError", "renderer_error"]


@dataclasses.dataclass(frozen=True)
class RendererError:
    """The renderer's own error as a low-rank covariance (module docstring); pass it to
    :func:`fitting.fit` as ``renderer_error``.

    Attributes:
        factors: per target, an (H, W, 3, p) array U in radiance units: the render error's
            covariance over the fitted pixels is U U^T (its rows: pixels x channels).
        parameter_covariance: (p, p) C, the covariance of the estimate caused by the error, in
            the fit's parameters (``names``).
        spread_sigma: (p,) sqrt(diag C) over the noise's posterior standard deviation.
        names: parameter names; n_preparations: the preparations C was estimated from;
        seconds: the time the preparations and renders took.
    """

    factors: tuple
    parameter_covariance: np.ndarray
    spread_sigma: np.ndarray
    names: list
    n_preparations: int
    seconds: float


def renderer_error(
    targets,
    scenes,
    prepared,
    fit_result: FitResult,
    n_preparations: int = 8,
    seed: int = 1_000_003,
    progress: bool = False,
) -> RendererError:
    """Estimate the renderer's own error for the problem ``fit_result`` solved.

    Args:
        targets, prepared: as passed to :func:`fitting.fit` (targets with a noise model).
        scenes: the :class:`bssrdf_jax.Scene` each prepared scene was made from (one, or one
            per prepared scene).
        fit_result: the fit whose material and Jacobian the error is evaluated at.
        n_preparations: independent re-preparations (same settings as each prepared scene,
            seeds ``seed``, ``seed + 1``, ...); >= 3.  Each costs one :func:`bssrdf_jax.prepare`.
    Returns:
        a :class:`RendererError`.
    """
    if not isinstance(fit_result, FitResult):
        raise TypeError(f"fit_result must be a fitting.FitResult, got {type(fit_result).__name__}")
    if int(n_preparations) != n_preparations or n_preparations < 3:
        raise ValueError(f"n_preparations must be an integer >= 3, got {n_preparations}")
    if not fit_result.noise_known:
        raise ValueError("renderer_error needs targets with a noise model (noise_std > 0)")
    prepared_list = as_list(prepared, "prepared", bj.Prepared)
    scene_list = as_list(scenes, "scenes", bj.Scene)
    if len(scene_list) == 1 and len(prepared_list) > 1:
        scene_list = scene_list * len(prepared_list)
    if len(scene_list) != len(prepared_list):
        raise ValueError(f"got {len(scene_list)} scenes for {len(prepared_list)} prepared scenes")
    problem = fitted_problem(fit_result, targets, prepared)
    if len(prepared_list) == 1 and len(problem.prepared) > 1:
        scene_list = scene_list * len(problem.prepared)
    if len(fit_result.params) != len(problem.names):
        raise ValueError("fit_result was not fitted to these targets and prepared scenes")
    _, jac, *_ = laplace(problem, fit_result.params)  # without any earlier renderer error
    start = time.perf_counter()
    cache = {}  # one re-preparation per distinct prepared scene and seed
    deviations = []
    for j in range(int(n_preparations)):
        parts = []
        for prep, scene, select, weight in zip(
            problem.prepared, scene_list, problem.select, problem.weight, strict=True
        ):
            key = (id(prep), j)
            if key not in cache:
                settings = prep.settings_dict()
                settings.pop("seed")
                again = bj.prepare(scene, **settings, seed=int(seed) + j, progress=progress)
                cache[key] = np.asarray(
                    bj.render_pixels(
                        again,
                        fit_result.material,
                        terms=fit_result.terms,
                        mode=fit_result.mode,
                        model=fit_result.model,
                    ),
                    np.float64,
                )
            parts.append((cache[key][np.asarray(select)] * np.asarray(weight, np.float64)).reshape(-1))
        deviations.append(np.concatenate(parts))
    deviations = np.array(deviations)
    deviations -= deviations.mean(axis=0)
    normal = jac.T @ jac
    shifts = np.linalg.solve(normal, jac.T @ deviations.T).T  # (n_preparations, p)
    covariance = shifts.T @ shifts / (len(shifts) - 1)
    values, vectors = np.linalg.eigh(covariance)
    root = vectors * np.sqrt(np.clip(values, 0.0, None))  # L, L L^T = C
    v = jac @ root  # weighted residual units
    factors, row = [], 0
    for prep, select, weight in zip(problem.prepared, problem.select, problem.weight, strict=True):
        n = int(select.shape[0])
        block = v[row : row + 3 * n].reshape(n, 3, -1) / np.asarray(weight, np.float64)[..., None]
        row += 3 * n
        image = np.zeros((prep.height * prep.width, 3, v.shape[1]))
        image[np.asarray(prep.pixel_index)[np.asarray(select)]] = block
        factors.append(image.reshape(prep.height, prep.width, 3, -1))
    noise_sigma = np.sqrt(np.diag(np.linalg.inv(normal)))
    return RendererError(
        factors=tuple(factors),
        parameter_covariance=covariance,
        spread_sigma=np.sqrt(np.diag(covariance)) / noise_sigma,
        names=list(fit_result.names),
        n_preparations=int(n_preparations),
        seconds=time.perf_counter() - start,
    )
