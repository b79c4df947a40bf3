"""The one fitting problem: targets, what renders them, the parameters and the residual function.

Whatever the rung (a profile model on a prepared scene, a path table, a joint table of two
regions), a fit solves ``min |residuals(theta)|^2`` with

    residuals = W (scale(theta) * render_pixels(materials(theta))[fitted] - data)

(W: one over the noise std, with each table's Monte Carlo variance added to the noise's), whitened
by a low-rank covariance where the renderer's own error is in the likelihood (Woodbury on an
orthonormal basis: r -> r + P (c * P^T r)), and less the pooled tables' own noise where the fit
minimises the noise-corrected objective (:meth:`Problem.noise_correction`).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._parameters import Parameters
from ._renderable import pixel_rows

__all__ = [
    "Problem",
    "as_target",
    "build_problem",
    "floored_mask",
    "noise_known",
    "on_draws",
    "unscreenable",
    "whitening_of",
    "without_low_rank",
]


class ScreenedOut(ValueError):
    """No fitted pixel's path-table estimate passes the screen at the materials weighed at."""


def _passes(std, value, screen) -> np.ndarray:
    """(P,) whether a pixel's table estimate has a relative std <= ``screen`` in every channel."""
    return np.all(std <= screen * np.abs(value), axis=1)


def unscreenable(renderables, materials, screen) -> str | None:
    """Why no fit on these tables can be trusted, or None: where no lit pixel of some target's
    table (an estimate > 0 in every channel) has a relative std <= ``screen`` at ``materials``,
    the fit saw only pixels no path reached (no signal) or, past the screen, heavy-tailed ones
    (confidently wrong, measured on issue 45's softbox cube: docs/validation.md).  The reason
    names the lit pixels' median relative std and about how many paths would pass it."""
    if not screen:
        return None
    at = tuple(materials)
    for k, renderable in enumerate(renderables):
        if not renderable.is_table:
            continue
        n = len(pixel_rows(renderable))
        value = np.asarray(renderable.render_pixels(at), np.float64)[:n]
        std = np.sqrt(np.asarray(renderable.pixel_variance(at), np.float64)[:n])
        lit = np.all(value > 0, axis=1)  # (a smoothed entry may dip below 0 where paths are few)
        if np.any(lit & _passes(std, value, screen)):
            continue
        if not np.any(lit):
            return f"target {k}: no path of its tables reached a light at any pixel"
        relative = float(np.median(np.max(std[lit] / value[lit], axis=1)))
        stats = renderable.table.stats_dict()
        paths = int(stats.get("max_spp") or stats.get("spp") or 0)
        needed = paths * 2 ** int(np.ceil(np.log2(max((relative / screen) ** 2, 1.0))))
        return (
            f"target {k}: no lit pixel's path-table estimate has a relative std <= {screen:g} (over its "
            f"{int(lit.sum())} lit pixels the median is {relative:.0%} at {paths} paths), so the tables cannot "
            f"tell the coefficients apart; about {needed} paths per pixel would pass (Tables(max_spp={needed}))"
        )
    return None


def as_target(target):
    """(image (H, W, 3), mask (H, W) or None, noise std (H, W, 3) or None) from an array or Target."""
    if hasattr(target, "image"):
        image = np.asarray(target.image, np.float64)
        mask = None if getattr(target, "mask", None) is None else np.asarray(target.mask, bool)
        std = None if getattr(target, "noise_std", None) is None else np.asarray(target.noise_std, np.float64)
    else:
        image, mask, std = np.asarray(target, np.float64), None, None
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"a target image must have shape (H, W, 3), got {image.shape}")
    if std is not None:
        if std.shape != image.shape:
            raise ValueError(f"target noise_std must have the image's shape {image.shape}, got {std.shape}")
        if np.any(std < 0) or not np.all(np.isfinite(std)):
            raise ValueError("target noise_std must be finite and >= 0")
    if mask is not None and mask.shape != image.shape[:2]:
        raise ValueError(f"target mask has shape {mask.shape}, expected {image.shape[:2]}")
    return image, mask, std


def floored_mask(target):
    """A target's ``noise_floored`` (H, W, 3) bool: where its noise std is a floor, not the
    noise's own std (data_synth.NoiseModel.floored); None for an array or a target without it."""
    floored = getattr(target, "noise_floored", None)
    if floored is None:
        return None
    floored = np.asarray(floored, bool)
    shape = np.shape(target.image)
    if floored.shape != shape:
        raise ValueError(f"target noise_floored must have the image's shape {shape}, got {floored.shape}")
    return floored


def noise_known(targets) -> bool:
    """Whether every target carries a positive noise std (ValueError if only some do)."""
    known = [(std := as_target(t)[2]) is not None and bool(np.any(std > 0)) for t in targets]
    if any(known) and not all(known):
        raise ValueError("either every target carries a positive noise std or none does")
    return bool(known and all(known))


class Problem(eqx.Module):
    """Fixed data of a fit (a pytree): per target, what renders it, the fitted pixels, the
    observed values and their weights; the parameters; the likelihood's extra terms."""

    renderables: tuple
    select: tuple  # per target: int indices into render_pixels' rows
    data: tuple  # per target: (n, 3) observed radiance
    weight: tuple  # per target: (n, 3) 1 / std (ones when the noise is unknown)
    parameters: Parameters
    # the renderer's own error (a low-rank covariance I + V V^T of the weighted residuals):
    # (basis P, shrink c) with r -> r + P (c * P^T r); None: diagonal noise only
    whiten: tuple | None = None
    # per target, the N >= 2 independent tables pooled into its table, for the noise correction of
    # the objective; None: no correction
    draws: tuple | None = None
    noise_known: bool = eqx.field(static=True, default=True)

    @property
    def names(self) -> list[str]:
        return self.parameters.names

    @property
    def n_residuals(self) -> int:
        return int(sum(3 * int(s.shape[0]) for s in self.select))

    def predictions(self, theta, renderables=None):
        """Rendered values at the fitted pixels, one (n, 3) array per target."""
        materials = self.parameters.materials(theta)
        scale = self.parameters.scales(theta)
        renderables = self.renderables if renderables is None else renderables
        return [r.render_pixels(materials)[s] * scale for r, s in zip(renderables, self.select, strict=True)]

    def residuals(self, theta):
        """Weighted (and, with a renderer error, whitened) residuals, flat (n_residuals,)."""
        parts = [
            ((p - d) * w).reshape(-1)
            for p, d, w in zip(self.predictions(theta), self.data, self.weight, strict=True)
        ]
        r = jnp.concatenate(parts)
        if self.whiten is not None:
            basis, shrink = self.whiten
            r = r + basis @ (shrink * (basis.T @ r))
        return r

    def noise_correction(self, theta):
        """What the pooled tables' own noise adds to |residuals|^2 in expectation, estimated
        without bias from their N draws: sum_i |r_i - r_mean|^2 / (N (N - 1)), r_i the residuals
        with draw i in place of the pooled table (0 without draws).

        |r|^2 on a noisy table is, in expectation over the table's noise, the exact table's plus
        that noise's variance, which depends on the material: its minimum is biased toward where
        the table is less noisy.  |r|^2 - noise_correction is an unbiased estimate of the exact
        table's |r|^2 (a corrected score, Nakamura 1990)."""
        if self.draws is None:
            return jnp.zeros((), jnp.result_type(float))
        materials = self.parameters.materials(theta)
        scale = self.parameters.scales(theta)
        parts = []
        for tables, rows, w in zip(self.draws, self.select, self.weight, strict=True):
            values = jnp.stack([t.render_pixels(materials)[rows] * scale for t in tables])
            parts.append(((values - values.mean(axis=0)) * w).reshape(len(tables), -1))
        deviations = jnp.concatenate(parts, axis=1)  # (N, n_residuals), weighted
        if self.whiten is not None:
            basis, shrink = self.whiten
            deviations = deviations + ((deviations @ basis) * shrink) @ basis.T
        n = deviations.shape[0]
        return jnp.sum(deviations**2) / (n * (n - 1))

    def fitted_rows(self) -> list[np.ndarray]:
        """Per target, the image rows (of H * W) of the fitted pixels."""
        return [pixel_rows(r)[np.asarray(s)] for r, s in zip(self.renderables, self.select, strict=True)]

    def residual_images(self, r: np.ndarray) -> list[np.ndarray]:
        """Flat weighted residuals ``r`` as one (H, W, 3) image per target (NaN where not fitted)."""
        images, start = [], 0
        for renderable, rows in zip(self.renderables, self.fitted_rows(), strict=True):
            height, width = renderable.shape
            n = len(rows)
            image = np.full((height * width, 3), np.nan)
            image[rows] = np.asarray(r)[start : start + 3 * n].reshape(n, 3)
            images.append(image.reshape(height, width, 3))
            start += 3 * n
        return images


def without_low_rank(problem: Problem) -> Problem:
    """``problem`` with its low-rank term zeroed (the same shapes: it shares compiled programs)."""
    basis, shrink = problem.whiten
    return eqx.tree_at(lambda p: p.whiten, problem, (basis, jnp.zeros_like(shrink)))


def on_draws(problem: Problem, drawn) -> list[Problem]:
    """Per independent table j, ``problem`` with draw j in place of its pooled tables (the same
    pixels, weights and low-rank term, so the same compiled programs), and without draws.

    Args:
        drawn: per target the N tables pooled into ``problem``'s renderable of that target.
    """
    n = len(drawn[0])
    out = []
    for j in range(n):
        tables = tuple(d[j] for d in drawn)
        out.append(eqx.tree_at(lambda p: (p.renderables, p.draws), problem, (tables, None),
                               is_leaf=lambda x: x is None))  # fmt: skip
    return out


def build_problem(
    targets,
    renderables,
    parameters: Parameters,
    weigh_at=None,
    screen=None,
    low_rank=(),
    draws=None,
    keep=None,
) -> Problem:
    """Validate and assemble the fixed data (before any tracing).

    Args:
        targets: one per renderable (images or ``data_synth`` targets).
        renderables: :class:`fitting._renderable.Renderable` s.
        parameters: the :class:`Parameters` (their regions must be the renderables').
        weigh_at: the free regions' materials at which each table's Monte Carlo variance joins
            the targets' noise variance (None: the targets' noise only).
        screen: with ``weigh_at``, leave out the pixels whose table estimate there has a larger
            relative std (in any channel) than this (None: keep every pixel).
        low_rank: covariance terms beside the noise, each with ``factors`` (one (H, W, 3, rank)
            image per target, radiance): :class:`fitting.RendererError`, :class:`fitting.ModelDiscrepancy`.
        draws: per target, the N tables pooled into its table (the noise correction), or None.
        keep: per target the pixels to fit (another problem's ``select``: indices into the
            object's rows) in place of the mask and the screen: the same pixels, so the same
            compiled programs.
    """
    targets, renderables = list(targets), list(renderables)
    if len(targets) != len(renderables):
        raise ValueError(f"got {len(targets)} targets for {len(renderables)} scenes")
    known = noise_known(targets)
    selects, data, weights = [], [], []
    for k, (target, renderable) in enumerate(zip(targets, renderables, strict=True)):
        if tuple(renderable.regions) != tuple(parameters.regions):
            raise ValueError(
                f"scene {k} renders regions {renderable.regions}, the fit frees {parameters.regions}"
            )
        image, mask, std = as_target(target)
        floored_mask(target)  # its shape, before any rendering
        if image.shape[:2] != tuple(renderable.shape):
            raise ValueError(
                f"target {k} has shape {image.shape[:2]} but its scene renders {tuple(renderable.shape)}"
            )
        rows = pixel_rows(renderable)
        use = np.ones(len(rows), bool)
        if keep is not None:
            use = np.zeros(len(rows), bool)
            use[np.asarray(keep[k])] = True
        elif mask is not None:
            use &= mask.reshape(-1)[rows]
        if not np.any(use):
            raise ValueError(f"target {k}: no pixel is both in its mask and covered by the object")
        table_var = None
        if weigh_at is not None and renderable.is_table:
            at = tuple(weigh_at)
            table_var = np.asarray(renderable.pixel_variance(at), np.float64)[: len(rows)]
            if screen and keep is None:
                value = np.asarray(renderable.render_pixels(at), np.float64)[: len(rows)]
                reliable = _passes(np.sqrt(table_var), value, screen)
                if not np.any(use & reliable):
                    raise ScreenedOut(
                        f"target {k}: no fitted pixel's path-table estimate has a relative std <= {screen} "
                        "at the current coefficients: trace with more paths"
                    )
                use &= reliable
        values = image.reshape(-1, 3)[rows[use]]
        if not np.all(np.isfinite(values)):
            raise ValueError(f"target {k} has NaN or inf pixels inside the object")
        if known:
            pixel_std = std.reshape(-1, 3)[rows[use]]
            zero = int(np.sum(np.any(pixel_std <= 0, axis=1)))
            if zero:
                raise ValueError(
                    f"target {k}: noise_std is 0 at {zero} of {len(pixel_std)} fitted pixels but positive "
                    "elsewhere; give every fitted pixel a positive std (> 0), or none (all 0: noise "
                    "unknown, estimated from the residuals), or exclude those pixels with the mask"
                )
            if table_var is not None:
                pixel_std = np.sqrt(pixel_std**2 + table_var[use])
            w = 1.0 / pixel_std
        else:  # no noise model: unit weights, the scale from the residuals
            w = np.ones_like(values)
        dtype = jnp.result_type(float)
        selects.append(jnp.asarray(np.flatnonzero(use), jnp.int32))
        data.append(jnp.asarray(values, dtype))
        weights.append(jnp.asarray(w, dtype))
    low_rank = tuple(term for term in low_rank if term is not None)
    n_residuals = sum(3 * int(s.shape[0]) for s in selects)
    rank = len(parameters.names)  # a renderer's or tables' error has the parameters' rank
    if low_rank:
        if not known:
            raise ValueError("renderer_error and discrepancy need targets with a noise model (noise_std > 0)")
        whiten = _whitening(low_rank, renderables, selects, weights, rank)
    else:  # a zero term of the same shape: problems with and without one share compiled programs
        whiten = whitening_of(np.zeros((n_residuals, 0)), rank)
    if draws is not None:
        draws = tuple(tuple(d) for d in draws)
        if len(draws) != len(renderables) or len({len(d) for d in draws}) != 1 or len(draws[0]) < 2:
            raise ValueError("every pooled table needs the same number (>= 2) of draws")
    return Problem(
        tuple(renderables), tuple(selects), tuple(data), tuple(weights), parameters, whiten, draws, known
    )


def _whitening(terms, renderables, selects, weights, rank: int):
    """(basis P (n_residuals, k), shrink c (k,)) of Problem.whiten from low-rank covariance terms."""
    columns = []
    for term in terms:
        if not hasattr(term, "factors"):
            raise TypeError(
                f"a low-rank covariance term must be a fitting.RendererError or ModelDiscrepancy, got {type(term).__name__}"
            )
        factors = list(term.factors)
        if len(factors) == 1 and len(renderables) > 1:
            factors = factors * len(renderables)
        if len(factors) != len(renderables):
            raise ValueError(
                f"{type(term).__name__} has {len(factors)} factor images for {len(renderables)} targets"
            )
        blocks = []
        for k, (factor, renderable, select, w) in enumerate(
            zip(factors, renderables, selects, weights, strict=True)
        ):
            factor = np.asarray(factor, np.float64)
            height, width = renderable.shape
            if factor.ndim != 4 or factor.shape[:3] != (height, width, 3):
                raise ValueError(
                    f"{type(term).__name__} factor {k} must have shape ({height}, {width}, 3, rank), got {factor.shape}"
                )
            rows = pixel_rows(renderable)[np.asarray(select)]
            picked = factor.reshape(-1, 3, factor.shape[-1])[rows]  # (n, 3, rank), radiance
            blocks.append((picked * np.asarray(w, np.float64)[..., None]).reshape(-1, factor.shape[-1]))
        if len({b.shape[1] for b in blocks}) != 1:
            raise ValueError(f"{type(term).__name__}'s factor images must share one rank")
        columns.append(np.concatenate(blocks))
    v = np.concatenate(columns, axis=1)
    if not np.all(np.isfinite(v)):
        raise ValueError("the low-rank covariance factors must be finite inside the fitted pixels")
    return whitening_of(v, rank)


def whitening_of(v: np.ndarray, rank: int = 0):
    """(basis P, shrink c) that whiten residuals of covariance I + V V^T (V: (n, k), weighted
    residual units): r -> r + P (c * P^T r), Woodbury on V's orthonormal basis; padded with zero
    columns (c = 0) to at least ``rank`` columns, so that terms of one rank share one shape."""
    v = np.asarray(v, np.float64)
    basis, singular, _ = np.linalg.svd(v, full_matrices=False)
    keep = singular > 1e-12 * max(singular.max(initial=0.0), 1e-300)
    basis, singular = basis[:, keep], singular[keep]
    shrink = 1.0 / np.sqrt(1.0 + singular**2) - 1.0
    if basis.shape[1] < rank:
        pad = rank - basis.shape[1]
        basis = np.concatenate([basis, np.zeros((v.shape[0], pad))], axis=1)
        shrink = np.concatenate([shrink, np.zeros(pad)])
    dtype = jnp.result_type(float)
    return jnp.asarray(basis, dtype), jnp.asarray(shrink, dtype)
