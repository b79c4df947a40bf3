"""A table entry's Monte Carlo variance from its pixel's neighbourhood.

A pixel's own sample variance is strongly anti-correlated with its sample mean: a pixel's paths end
with weight (albedo / alpha0)^n, a distribution with a long tail toward small values, so a draw
with few long paths reads high and its variance low.  Measured (docs/validation.md, the
uniform-light sphere): over 16 tables at 64 paths the correlation of the error with the estimated
std was -0.7, which put the z mean at +0.16..+0.24 and the mean z^2 at 1.23..1.40 although the
entries themselves are unbiased (0.04% +- 0.02%) and their variance right on average.  A fit
weighed by such variances leans toward the materials whose entries happen to read high, and a
profile likelihood sees chi^2 grow where the tables are noisier (large sigma_t).  The relative
variance per path varies slowly across a smoothly lit image, so there each pixel can take its
neighbourhood's (a 3 x 3 window, as a ratio of sums so that dim pixels weigh little): the z mean
fell to 0.01..0.07 and z^2 to 1.10..1.16.  It is opt-in (``trace_paths(..., variance_window=3)``):
where the relative variance is not smooth (a pixel lit by rare paths beside well-lit ones, a cube
under a directional light) it gives such a pixel its neighbours' relative variance times its own
tiny mean, and a fit on it ran 100-200% off in sigma_a.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["neighbourhood_variance"]

_CHUNK = 1 << 22  # grid cells filtered at once (memory stays bounded at large images)


def neighbourhood_variance(mean, variance, pixel_index, height: int, width: int, window: int = 3,
                           counts=None) -> np.ndarray:  # fmt: skip
    """Variances whose relative size per path is the mean over each pixel's neighbours.

    Args:
        mean: (..., P, S) Monte Carlo means (non-negative), pixels on the second-last axis.
        variance: (..., P, S) the variances of those means (each pixel's own estimate).
        pixel_index: (P,) the pixels' rows of the flattened (height * width) image.
        window: the side of the square of pixels averaged (odd; 1 returns ``variance``).
        counts: (P,) paths per pixel (default: the same for all).
    Returns:
        (..., P, S): per entry mean^2 / n times sum(variance * n) / sum(mean^2) over the pixels
        of the window that the table holds (the window's relative variance per path).
    """
    window = int(window)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"variance window must be an odd integer >= 1, got {window}")
    if window == 1:
        return np.asarray(variance)
    mean = np.moveaxis(np.asarray(mean, np.float64), -2, -1)  # (..., S, P)
    var = np.moveaxis(np.asarray(variance, np.float64), -2, -1)
    shape = mean.shape
    n_pixels = shape[-1]
    mean = mean.reshape(-1, n_pixels)
    var = var.reshape(-1, n_pixels)
    index = np.asarray(pixel_index, np.int64).reshape(-1)
    n = np.ones(n_pixels) if counts is None else np.asarray(counts, np.float64).reshape(-1)
    cells = int(height) * int(width)
    out = np.empty_like(var)
    step = max(1, _CHUNK // cells)
    for a in range(0, len(mean), step):
        m, v = mean[a : a + step], var[a : a + step]
        # a ratio of sums: a dim pixel (a huge relative variance on a tiny mean) weighs little
        spread = _window_sum(v * n, index, height, width, window)
        power = _window_sum(m * m, index, height, width, window)
        out[a : a + step] = np.where(power > 0, spread / np.where(power > 0, power, 1.0), 0.0) * m**2 / n
    return np.moveaxis(out.reshape(shape), -1, -2)


def _window_sum(values, index, height, width, window):
    """(L, P) -> (L, P): per pixel the sum of ``values`` over its window (pixels outside: 0)."""
    grid = np.zeros((len(values), height * width))
    grid[:, index] = values
    filtered = ndimage.uniform_filter(
        grid.reshape(-1, height, width), size=(1, window, window), mode="constant"
    )
    return filtered.reshape(len(values), -1)[:, index] * window**2
