"""How much of what the image knows an exact fit keeps: each coefficient's standard error against
the one the image alone would give (the same pixels and Jacobian, the tables' noise left out), and
the paths per pixel that would bring the worst within a target ratio.

The weighted Jacobian J of a fit on tables has rows w_i dR_i/dtheta with w_i = 1 / sqrt(s_i^2 + t_i)
(s the target's noise std, t the table's variance at the weighing point), so the image alone has
rows J_i / sqrt(1 - t_i w_i^2) and its covariance (J_img^T J_img)^-1 (the Cramer-Rao bound of
these pixels).  What the fit reports above it (the per-pixel table variance and the tables'
correlated error) falls as 1 / paths, so ``spp x (var - var_img) / ((ratio^2 - 1) var_img)`` paths
bring a coefficient's ratio to ``ratio``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._problem import without_low_rank
from ._solve import laplace
from ._tables import _table_diagonal

__all__ = ["Efficiency", "efficiency"]

TARGET_RATIO = 1.2


@dataclasses.dataclass(frozen=True)
class Efficiency:
    """Per coefficient (``sigma_a[R]`` ...) the ratio of the fit's standard error (its covariance,
    the tables' noise and error included) to the image's own; ``worst`` their largest;
    ``spp`` the fit's paths per pixel and node; ``spp_for_target``: the paths per pixel and node
    that would bring every ratio within ``target`` (None where it already is)."""

    ratio: dict
    worst: float
    spp: int
    target: float
    spp_for_target: int | None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def describe(self) -> str:
        text = (
            f"the intervals are up to {self.worst:.2f}x as wide as the image alone allows at {self.spp} paths"
        )
        if self.spp_for_target is not None:
            text += (
                f"; Tables(spp={self.spp_for_target}) (bssrdf fit --paths {self.spp_for_target}) would bring them "
                f"within {self.target:g}x"
            )
        return text


def efficiency(problem, theta, covariance, at, labels, spp: int, target: float = TARGET_RATIO) -> Efficiency:
    """The :class:`Efficiency` of a fit on tables with a noise model.

    Args:
        problem: the fitted problem (its weights hold the tables' variance at ``at``).
        theta: (p,) the estimate; covariance: (p, p) the fit's covariance of it.
        at: the materials (one per region) the weights were computed at.
        labels: (p,) the coefficients' names; spp: the tables' paths per pixel and node.
        target: the ratio ``spp_for_target`` aims at (> 1)."""
    bare = dataclasses.replace(without_low_rank(problem), draws=None)
    jac = np.asarray(laplace(bare, theta).jacobian, np.float64)
    share = np.clip(_table_diagonal(problem, at), 0.0, 1.0 - 1e-12)  # t w^2 per residual
    image = jac / np.sqrt(1.0 - share)[:, None]
    image_var = np.diag(np.linalg.pinv(image.T @ image))
    fit_var = np.diag(np.asarray(covariance, np.float64))
    ratio = np.sqrt(np.maximum(fit_var, image_var) / image_var)
    worst = float(ratio.max())
    needed = None
    if worst > target:
        excess = np.max((fit_var - image_var) / ((target**2 - 1.0) * image_var))
        needed = int(2 ** math.ceil(math.log2(max(spp * float(excess), spp + 1))))
    return Efficiency(
        {name: float(r) for name, r in zip(labels, ratio, strict=True)},
        worst,
        int(spp),
        float(target),
        needed,
    )
