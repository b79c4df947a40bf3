"""The binned renderer's own error in the likelihood: a low-rank covariance from re-preparations.

A binned render from a finite set of surface samples errs by a field eps that is correlated across
pixels, so it does not average away: left out of the likelihood, it shifts the estimate by
d_theta = (J^T J)^-1 J^T eps (J: the weighted Jacobian), which the noise's intervals do not cover
(measured: over 8 own-model cube targets at 65,536 samples the 68% intervals held the truth for 15
of 48 coefficients; docs/validation.md).  Its covariance over independent preparations (the same
settings, other sample seeds), C = cov(d_theta_j), is estimated from a few renders of the fitted
material, and the likelihood's covariance of the weighted residuals becomes I + V V^T, V = J L,
L L^T = C (low-rank plus diagonal).  With V in the span of J the least-squares optimum is unchanged
and the Laplace covariance becomes exactly (J^T J)^-1 + C (Woodbury).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

import bssrdf_jax as bj

from ._adequacy import _neighbour_sums
from ._problem import without_low_rank
from ._renderable import ProfileRenderable, pixel_rows
from ._solve import laplace
from ._tables import psd_root, shift_covariance

__all__ = ["RendererError", "error_from_covariance", "estimate_renderer_error", "renderer_error"]


@dataclasses.dataclass(frozen=True)
class RendererError:
    """The renderer's own error as a low-rank covariance (module docstring); pass it to
    :func:`fitting.fit` as ``render=fitting.Render(renderer_error=...)``.

    Attributes:
        factors: per target, an (H, W, 3, p) array U in radiance units: the render error's
            covariance over the fitted pixels is U U^T.
        parameter_covariance: (p, p) C, the covariance of the estimate it causes (``names``).
        spread_sigma: (p,) sqrt(diag C) over the noise's posterior standard deviation.
        names: parameter names; n_preparations: the preparations C was estimated from;
        seconds: the time they and their renders took.
        chi2_excess, chi2_excess_std: what the error's part outside the Jacobian's span (which
            moves no estimate, so C leaves it out) adds to chi^2 of the weighted residuals in
            expectation, and its spread for one renderer (the fit's own preparation is one draw;
            with the estimate's own noise): the adequacy verdict expects it.  (Not seen: the
            renderer's bias at few samples, about half its variance again at 1,024 samples.)
        pair_excess: the same for the sum of products of neighbouring residuals (the verdict's
            structure test; the error is correlated across pixels).
    """

    factors: tuple
    parameter_covariance: np.ndarray
    spread_sigma: np.ndarray
    names: list
    n_preparations: int
    seconds: float
    chi2_excess: float = 0.0
    chi2_excess_std: float = 0.0
    pair_excess: float = 0.0

    @property
    def matters(self) -> bool:
        """Whether it moves the intervals: any coefficient's spread above 0.2 noise sigma (the
        68% interval then widens by more than 2%)."""
        return bool(np.max(self.spread_sigma, initial=0.0) > 0.2)


def error_from_covariance(problem, jac, covariance, n, seconds, deviations=None) -> RendererError:
    """The :class:`RendererError` of parameter covariance C for ``problem`` (weighted Jacobian
    ``jac``): the factors U of its residual covariance, V = J L with L L^T = C.  ``deviations``:
    (m, n_residuals) the weighted renders' deviations from their mean, for the verdict's excess."""
    v = jac @ psd_root(covariance)
    factors, row = [], 0
    for renderable, select, weight in zip(problem.renderables, problem.select, problem.weight, strict=True):
        m = int(select.shape[0])
        block = v[row : row + 3 * m].reshape(m, 3, -1) / np.asarray(weight, np.float64)[..., None]
        row += 3 * m
        height, width = renderable.shape
        image = np.zeros((height * width, 3, v.shape[1]))
        image[pixel_rows(renderable)[np.asarray(select)]] = block
        factors.append(image.reshape(height, width, 3, -1))
    noise_sigma = np.sqrt(np.diag(np.linalg.pinv(jac.T @ jac)))
    excess = (0.0, 0.0, 0.0) if deviations is None else _verdict_excess(problem, jac, deviations)
    return RendererError(
        tuple(factors), covariance, np.sqrt(np.diag(covariance)) / np.maximum(noise_sigma, 1e-300),
        list(problem.names), int(n), float(seconds), *excess,
    )  # fmt: skip


def _verdict_excess(problem, jac, deviations):
    """(chi2 excess, its spread for one draw, neighbour-pair excess) of the renderer's error outside
    J's span, from m >= 3 weighted deviations about their mean (unbiased: / (m - 1))."""
    m = deviations.shape[0]
    outside = deviations - (jac @ (np.linalg.pinv(jac) @ deviations.T)).T
    per_draw = np.sum(outside**2, axis=1) * m / (m - 1)  # each unbiased (deviations about their mean)
    pairs = [_neighbour_sums(problem.residual_images(draw))[0] for draw in outside]
    # the fit's own preparation is one more draw: its excess spreads as one draw's, plus the mean's
    spread = float(np.std(per_draw, ddof=1) * np.sqrt(1.0 + 1.0 / m))
    return float(per_draw.mean()), spread, float(np.sum(pairs) / (m - 1))


def estimate_renderer_error(problem, theta, scenes, n_preparations: int = 8, seed: int = 1_000_003,
                            progress: bool = False) -> RendererError:  # fmt: skip
    """Estimate the binned renderer's own error for ``problem`` at ``theta`` from
    ``n_preparations`` re-preparations of each distinct scene (same settings, seeds ``seed``,
    ``seed + 1``...): the linearised shifts (J^T J)^-1 J^T eps_j of the estimate."""
    if not problem.noise_known:
        raise ValueError("the renderer's error needs targets with a noise model (noise_std > 0)")
    for r in problem.renderables:
        if not isinstance(r, ProfileRenderable):
            raise TypeError(
                "the renderer's error of re-preparations is for profile models on prepared scenes"
            )
    if len(scenes) != len(problem.renderables):
        raise ValueError(f"got {len(scenes)} scenes for {len(problem.renderables)} prepared scenes")
    jac = laplace(problem, theta).jacobian
    material = problem.parameters.concrete_materials(theta)[0]
    scale = np.asarray(problem.parameters.scales(np.asarray(theta)), np.float64)
    start = time.perf_counter()
    cache = {}
    draws = []
    for j in range(int(n_preparations)):
        parts = []
        for renderable, scene, select, weight in zip(
            problem.renderables, scenes, problem.select, problem.weight, strict=True
        ):
            key = (id(renderable.prepared), j)
            if key not in cache:
                settings = renderable.prepared.settings_dict()
                settings.pop("seed")
                again = bj.prepare(scene, **settings, seed=int(seed) + j, progress=progress)
                image = bj.render_pixels(
                    again, material, terms=renderable.terms, mode=renderable.mode, model=renderable.model
                )
                cache[key] = np.asarray(image, np.float64) * scale
            parts.append((cache[key][np.asarray(select)] * np.asarray(weight, np.float64)).reshape(-1))
        draws.append(np.concatenate(parts))
    deviations = np.array(draws)
    deviations -= deviations.mean(axis=0)
    shifts = (np.linalg.pinv(jac) @ deviations.T).T
    covariance, _ = shift_covariance(jac, shifts)
    return error_from_covariance(
        problem, jac, covariance, n_preparations, time.perf_counter() - start, deviations=deviations
    )


def renderer_error(
    result, scenes, n_preparations: int = 8, seed: int = 1_000_003, progress: bool = False
) -> RendererError:
    """The binned renderer's own error for the profile-model fit ``result`` (:func:`fitting.fit`),
    from ``n_preparations`` (>= 3) re-preparations of ``scenes`` (the :class:`bssrdf_jax.Scene`
    of each target, or one for all).  :func:`fitting.fit` estimates it itself by default
    (``Render(renderer_error="auto")``, 4 re-preparations); this is for more of them, or for a
    fit given prepared scenes."""
    if int(n_preparations) != n_preparations or n_preparations < 3:
        raise ValueError(f"n_preparations must be an integer >= 3, got {n_preparations}")
    scene_list = list(scenes) if isinstance(scenes, list | tuple) else [scenes]
    if len(scene_list) == 1 and len(result.problem.renderables) > 1:
        scene_list = scene_list * len(result.problem.renderables)
    for k, s in enumerate(scene_list):
        if not isinstance(s, bj.Scene):
            raise TypeError(f"scenes[{k}] must be a bssrdf_jax.Scene, got {type(s).__name__}")
    problem = result.problem
    problem = without_low_rank(problem)  # the error of the noise's own fit, not of one that carries it
    return estimate_renderer_error(problem, result.params, scene_list, int(n_preparations), seed, progress)
