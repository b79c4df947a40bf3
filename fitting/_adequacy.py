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
flagged all 50 of 50 fits).  Without a noise model (unit weights, the residual
variance standing in for the noise) chi^2 is 1 by construction and only the structure is tested.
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


def _neighbour_correlation(images):
    """(rho, n_pairs) over horizontally and vertically adjacent covered pixels of residual images
    (H, W, 3) with NaN where not fitted."""
    num, den, pairs = 0.0, 0.0, 0
    for image in images:
        for a, b in ((image[:, :-1], image[:, 1:]), (image[:-1], image[1:])):
            both = np.isfinite(a) & np.isfinite(b)
            num += float(np.sum(a[both] * b[both]))
            den += 0.5 * float(np.sum(a[both] ** 2 + b[both] ** 2))
            pairs += int(both.sum())
    return (num / den if den > 0 else 0.0), pairs


def adequacy(
    residual_images, n_params: int, noise_known: bool, relative_rms: float = 1.0, floored=None
) -> Adequacy:
    """The verdict from weighted residual images (one (H, W, 3) per target, NaN off the fit).

    ``relative_rms``: the residuals' RMS over the data's; without a noise model a fit exact to
    the working precision (below 1e-5) is consistent whatever its rounding pattern.  ``floored``:
    None, or per image None or an (H, W, 3) bool mask of values whose std is a floor (left out of
    chi^2, module docstring)."""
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
    rho, pairs = _neighbour_correlation(residual_images)
    correlation_z = rho * np.sqrt(max(pairs, 1))
    reduced = spread = chi2_z = None
    problems = []
    if noise_known and len(values) > n_params:
        chi2 = float(np.sum(values**2))
        reduced, spread = chi2 / dof, float(np.sqrt(2.0 / dof))
        chi2_z = (chi2 - dof) / np.sqrt(2.0 * dof)
        if abs(chi2_z) > Z_LIMIT:
            problems.append(f"reduced chi^2 = {reduced:.3g} (expected 1 +- {spread:.2g}){floor_note}")
    if correlation_z > Z_LIMIT:  # one-sided: a missed smooth trend correlates neighbours positively
        problems.append(f"neighbouring residuals correlated (rho = {rho:.2f}, z = {correlation_z:.0f})")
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
            detail = f"reduced chi^2 = {reduced:.3g} (expected 1 +- {spread:.2g}){floor_note}, "
        elif noise_known:
            detail = f"chi^2 not tested{floor_note or ' (too few values)'}, "
        else:
            detail = "noise unknown, "
        message = f"consistent with the noise model: {detail}neighbour correlation {rho:.2f} (z = {correlation_z:.1f})"
        verdict = "consistent"
    return Adequacy(verdict, reduced, spread, chi2_z, float(rho), float(correlation_z), message)
