"""One answer per coefficient: the fit's profile interval beside the chain's 95% band, and whether
they agree.

The two summarise one likelihood in two ways (the profile's rise against the posterior's mass), so
where both report a 95% range their widths should be within a factor 1.5, and where the profile
reports a bound or "unconstrained" the chain's band should run to the same limit rather than sit in
a narrow band inside a flat likelihood (issue 58's agreement rule; docs/guide.md states it).  A
disagreement is reported, never hidden.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Answer", "answers"]

WIDTH_RATIO = 1.5  # both ranges: their widths within this factor


@dataclasses.dataclass(frozen=True)
class Answer:
    """One coefficient (mm^-1): the fit's estimate and 95% range, the chain's, and their agreement.

    Attributes:
        name: e.g. ``sigma_s[R]``; estimate: the least-squares value.
        kind: the profile interval's kind (``"interval"``, ``"upper bound"``...).
        low95, high95: the profile's 95% limits (None: no limit on that side).
        chain_median, chain_low95, chain_high95: the chain's 50%, 2.5% and 97.5% quantiles
            (None without a chain).
        agree: whether the two agree (module docstring; None without a chain); why: when not, why.
    """

    name: str
    estimate: float
    kind: str
    low95: float | None
    high95: float | None
    chain_median: float | None = None
    chain_low95: float | None = None
    chain_high95: float | None = None
    agree: bool | None = None
    why: str = ""

    def contains(self, value: float) -> bool:
        """Whether the fit's 95% range holds ``value`` (as :meth:`fitting.Interval.contains`)."""
        return (self.low95 is None or value >= self.low95) and (self.high95 is None or value <= self.high95)

    def chain_contains(self, value: float) -> bool | None:
        if self.chain_median is None:
            return None
        return self.chain_low95 <= value <= self.chain_high95

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _agreement(interval, low, high) -> tuple[bool, str]:
    if interval.kind == "interval":
        width, chain_width = interval.high95 - interval.low95, high - low
        ratio = chain_width / width if width > 0 else np.inf
        if not 1 / WIDTH_RATIO <= ratio <= WIDTH_RATIO:
            return False, f"the chain's 95% band is {ratio:.2g}x as wide as the profile's"
        if high < interval.low95 or low > interval.high95:
            return False, "the chain's 95% band does not overlap the profile's"
        return True, ""
    # a bound: toward the open side the chain reaches at least half way (in log) to where the
    # profile looked and found the likelihood still flat
    reach_low, reach_high = interval.reach
    log_estimate = np.log(max(interval.estimate, 1e-300))
    problems = []
    if interval.low95 is None and reach_low > 0:
        if np.log(max(low, 1e-300)) > log_estimate - 0.5 * (log_estimate - np.log(reach_low)):
            problems.append(
                f"the chain's band stops at {low:.4g} on the open low side (profiled down to {reach_low:.4g})"
            )
    if interval.high95 is None and reach_high > 0:
        if np.log(high) < log_estimate + 0.5 * (np.log(reach_high) - log_estimate):
            problems.append(
                f"the chain's band stops at {high:.4g} on the open high side (profiled up to {reach_high:.4g})"
            )
    return (not problems), "; ".join(problems)


def answers(result, chain=None) -> list[Answer]:
    """Per coefficient of ``result`` (:func:`fitting.fit`), its :class:`Answer`, with the chain's
    band and the agreement where ``chain`` (:func:`fitting.mcmc` of that result) is given."""
    out = []
    for name, interval in result.intervals.items():
        key = name[:-3]
        if chain is None or not name.endswith("]") or key not in chain.samples:
            out.append(Answer(name, interval.estimate, interval.kind, interval.low95, interval.high95))
            continue
        values = np.asarray(chain.samples[key])[:, "RGB".index(name[-2])]
        low, median, high = (float(q) for q in np.quantile(values, [0.025, 0.5, 0.975]))
        agree, why = _agreement(interval, low, high)
        out.append(
            Answer(
                name,
                interval.estimate,
                interval.kind,
                interval.low95,
                interval.high95,
                median,
                low,
                high,
                agree,
                why,
            )
        )
    return out
