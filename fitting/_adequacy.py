"""Does the model explain the image?  A goodness-of-fit verdict for every fit.

Two tests of the weighted residuals r = (model - data) / noise std at the optimum, which are
independent standard normal if the model and the noise model are right:

- their sum of squares: chi^2 ~ dof +- sqrt(2 dof) (dof = residuals - parameters);
- their structure: the correlation of the residuals of neighbouring pixels (right and below, per
  channel), rho = sum r_i r_j / sum r^2, which is ~ N(0, 1 / n_pairs) for independent residuals.
  A model that misses a smooth trend (a profile that is wrong in its shape, a half-space model on
  a small object) leaves positively correlated residuals even when chi^2 looks fine (the test is
  one-sided: rounding and resampling patterns can anti-correlate neighbours, a misfit does not).

A fit whose residuals fail either test (|z| > 5) is *inadequate*: its error bars describe the noise
only and do not cover the model's own error.  Pixels whose noise std is a floor rather than the
noise's own std (shot noise below one expected photon, ``Target.noise_floored``) average r^2 < 1
by construction: they stay in the fit and in the structure test but not in chi^2 (measured: on
own-model skin1 targets, 64 px at 2e4 photons, they pulled the median reduced chi^2 to 0.76 and
flagged all 50 of 50 fits).  Where the likelihood carries the renderer's own error
(:class:`fitting.RendererError`), both tests expect what its part outside the Jacobian's span adds
(it moves no estimate, so the intervals rightly leave it out, but it is in the residuals): the
verdict judges the residuals against the covariance the intervals use.  Without a noise model
(unit weights, the residual variance standing in for the noise) chi^2 is 1 by construction and
only the structure is tested.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Adequacy", "adequacy"]

Z_LIMIT = 5.0


@dataclasses.dataclass(frozen=True)
class Adequacy:
    """The verdict on a fit (module docstring).

    Attributes:
        verdict: ``"consistent"``, ``"inadequate"``.
        reduced_chi2, expected_spread: chi^2 / dof and sqrt(2 / dof) (None without a noise model).
        chi2_z: (chi^2 - dof) / sqrt(2 dof) (None without a noise model).
        neighbour_correlation, correlation_z: rho and rho sqrt(n_pairs).
        message: one line for people.
    """

    verdict: str
    reduced_chi2: float | None
    expected_spread: float | None
    chi2_z: float | None
    neighbour_correlation: float
    correlation_z: float
    message: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _neighbour_sums(images):
    """(sum r_i r_j, sum (r_i^2 + r_j^2) / 2, n_pairs) over horizontally and vertically adjacent
    covered pixels of residual images (H, W, 3) with NaN where not fitted."""
    num, den, pairs = 0.0, 0.0, 0
    for image in images:
        for a, b in ((image[:, :-1], image[:, 1:]), (image[:-1], image[1:])):
            both = np.isfinite(a) & np.isfinite(b)
            num += float(np.sum(a[both] * b[both]))
            den += 0.5 * float(np.sum(a[both] ** 2 + b[both] ** 2))
            pairs += int(both.sum())
    return num, den, pairs


def adequacy(
    residual_images, n_params: int, noise_known: bool, relative_rms: float = 1.0, floored=None, expected=None
) -> Adequacy:
    """The verdict from weighted residual images (one (H, W, 3) per target, NaN off the fit).

    ``relative_rms``: the residuals' RMS over the data's; without a noise model a fit exact to
    the working precision (below 1e-5) is consistent whatever its rounding pattern.  ``floored``:
    None, or per image None or an (H, W, 3) bool mask of values whose std is a floor (left out of
    chi^2, module docstring).  ``expected``: None, or a term of the likelihood beside the noise with
    ``chi2_excess``, ``chi2_excess_std`` and ``pair_excess`` (a :class:`fitting.RendererError`)."""
    floored = [None] * len(residual_images) if floored is None else list(floored)
    if len(floored) != len(residual_images):
        raise ValueError(f"floored has {len(floored)} masks for {len(residual_images)} residual images")
    left_out = 0
    chi2_values = []
    for image, mask in zip(residual_images, floored, strict=True):
        use = np.isfinite(image)
        if mask is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != image.shape:
                raise ValueError(f"a floored mask has shape {mask.shape}, its residual image {image.shape}")
            left_out += int(np.sum(use & mask))
            use &= ~mask
        chi2_values.append(image[use])
    values = np.concatenate(chi2_values)
    if not noise_known and relative_rms < 1e-5:
        return Adequacy(
            "consistent",
            None,
            None,
            None,
            0.0,
            0.0,
            f"exact to the working precision (relative RMS {relative_rms:.1e})",
        )
    dof = max(len(values) - n_params, 1)
    floor_note = f" ({left_out} values at the noise floor left out of chi^2)" if left_out else ""
    excess = float(getattr(expected, "chi2_excess", 0.0) or 0.0)
    excess_std = float(getattr(expected, "chi2_excess_std", 0.0) or 0.0)
    num, den, pairs = _neighbour_sums(residual_images)
    num -= float(getattr(expected, "pair_excess", 0.0) or 0.0)
    rho = num / den if den > 0 else 0.0
    correlation_z = rho * np.sqrt(max(pairs, 1))
    reduced = spread = chi2_z = None
    problems = []
    with_error = " with the renderer's own error" if excess else ""
    mean = 1.0 + excess / dof
    if noise_known and len(values) > n_params:
        chi2 = float(np.sum(values**2))
        reduced, spread = chi2 / dof, float(np.sqrt(2.0 * dof + excess_std**2) / dof)
        chi2_z = (chi2 - dof - excess) / np.sqrt(2.0 * dof + excess_std**2)
        if abs(chi2_z) > Z_LIMIT:
            problems.append(
                f"reduced chi^2 = {reduced:.3g} (expected {mean:.3g} +- {spread:.2g}{with_error}){floor_note}"
            )
    if correlation_z > Z_LIMIT:  # one-sided: a missed smooth trend correlates neighbours positively
        beyond = " beyond the renderer's own error" if with_error else ""
        problems.append(
            f"neighbouring residuals correlated{beyond} (rho = {rho:.2f}, z = {correlation_z:.0f})"
        )
    if problems:
        message = (
            "the model does not explain the image: "
            + "; ".join(problems)
            + ". The error bars cover the noise "
            "only, not the model's own error: do not read them as calibrated"
        )
        verdict = "inadequate"
    else:
        if reduced is not None:
            detail = f"reduced chi^2 = {reduced:.3g} (expected {mean:.3g} +- {spread:.2g}){floor_note}, "
        elif noise_known:
            detail = f"chi^2 not tested{floor_note or ' (too few values)'}, "
        else:
            detail = "noise unknown, "
        model = "the noise model and the renderer's own error" if with_error else "the noise model"
        message = (
            f"consistent with {model}: {detail}neighbour correlation {rho:.2f} (z = {correlation_z:.1f})"
        )
        verdict = "consistent"
    return Adequacy(verdict, reduced, spread, chi2_z, float(rho), float(correlation_z), message)
