"""Intervals that hold along flat directions: the profile likelihood of every coefficient.

The Laplace covariance is the curvature of chi^2 at one point.  Where the image hardly constrains a
coefficient (sigma_s of a convex object under uniform light: the mean path length inside a
scattering object does not depend on its scattering coefficient, Blanco & Fournier 2003) that
curvature says little about the likelihood a factor of two away, and on a noisy path table it
measures the table's wiggles rather than the valley.  So each coefficient's interval comes from its
profile: chi^2 minimised over every other parameter with the coefficient held at a ladder of values
from the estimate out to a factor ``max_factor`` either way (steps of the Laplace sigma first, then
growing factors: the scale that matters; a side stops once it has passed its 95% limit), and the 68% and 95% limits are where the profile rises
by 1 and 3.84 (Wilks).  A side whose profile stays below 3.84 out to the ladder's end (or to the
edge of what the renderer can evaluate) has no limit there: the coefficient is reported as a bound
(``"lower bound"``: above the other side's limit) or ``"unconstrained"``.

On path tables the rise itself is uncertain: the tables' noise at a profile point a factor of a few
away is not the noise at the estimate, and its cross term with the image's noise moves the rise by
about 2 sqrt(n share) (n residuals, share the tables' variance over the image's: tens at 64 px
for a share of 0.1, against a 95% level of 3.84).  Given N independent tables (the splits of the
fit's tables' paths behind their own error) each profile point's rise is also taken on each table alone;
their spread over sqrt(N) is the pooled rise's std s, and a point lies outside the 68% (95%) region
only where the rise exceeds 1 + s (3.84 + 2 s).  The rise itself is corrected for the pooled tables'
variance term: |r|^2 on them is the exact |r|^2 plus sum_j |r_j - mean r|^2 / (N (N - 1)) in
expectation, which grows where the tables are noisier (large sigma_t), so its growth from the
estimate is subtracted (a corrected score, unbiased without the per-pixel variance).

Every profile point also bounds every other coefficient's profile from above at its own value (the
profile is the minimum over the others).  A coefficient's refits can stay in a local minimum while
another coefficient's profile walks the valley past it (sigma_a held on the marble sphere above
stays near the first tables' sigma_s, while sigma_s's profile carries sigma_a along the flat
valley to the truth), so a limit is placed beyond the farthest point of any profile inside its
level, and the profile is walked on from there; the region is taken as connected.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ._solve import solve, value_and_jacobian

__all__ = ["Interval", "inside_95", "profile_intervals"]

DELTA_68, DELTA_95 = 1.0, 3.841458820694124  # chi^2 of one degree of freedom
# how many stds of its tables' noise a rise must clear beyond each level (one-sided normal quantiles)
_NOISE_Z = {DELTA_68: 1.0, DELTA_95: 2.0}
# the profile's steps beyond the Laplace sigmas: factors 1.1 .. max_factor on each side
_FACTORS = (1.1, 1.25, 1.6, 2.5, 5.0, 10.0, 30.0, 100.0, 1000.0)


@dataclasses.dataclass(frozen=True)
class Interval:
    """One coefficient's interval from its profile likelihood (module docstring).

    Attributes:
        name: e.g. ``sigma_s[R]`` or ``core.sigma_a[B]``; estimate: the fit's value (mm^-1, or the
            scale); kind: ``"interval"``, ``"lower bound"`` (no upper limit within the ladder),
            ``"upper bound"`` or ``"unconstrained"``.
        low68, high68, low95, high95: the limits (None where the profile stays under the level:
            no limit on that side); laplace_std: the Laplace standard error, for comparison.
        reach: (lowest, highest) value the profile was evaluated at; edge: the side(s) where the
            renderer's domain (a table's ladder or albedo grid), not the factor ladder, stopped it.
        reason: why an interval is reported unconstrained whatever its profile (e.g. tables
            noisier than the image), or "".
        rise_noise: the largest std of the profile's rise from the tables' own noise over the
            points evaluated (0 without independent tables to measure it).
    """

    name: str
    estimate: float
    kind: str
    low68: float | None
    high68: float | None
    low95: float | None
    high95: float | None
    laplace_std: float
    reach: tuple
    edge: tuple = ()
    reason: str = ""
    rise_noise: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def contains(self, value: float, level: int = 95) -> bool:
        low, high = (self.low95, self.high95) if level == 95 else (self.low68, self.high68)
        return (low is None or value >= low) and (high is None or value <= high)

    def describe(self) -> str:
        if self.reason:
            return f"{self.name} = {self.estimate:.4g} unconstrained ({self.reason})"
        edge = (
            f"; the tables end on the {' and '.join(self.edge)} side (a wider ladder: Tables(spread=...))"
            if self.edge
            else ""
        )
        if self.kind != "interval" and self.reach[0] == self.reach[1]:
            return f"{self.name} = {self.estimate:.4g} not profiled: the tables end at the estimate (a wider ladder: Tables(spread=...))"
        return self._describe() + ("" if self.kind == "interval" else edge)

    def _describe(self) -> str:
        if self.kind == "interval":
            return f"{self.name} = {self.estimate:.4g} (95%: {self.low95:.4g} .. {self.high95:.4g})"
        if self.kind == "lower bound":
            return f"{self.name} > {self.low95:.4g} (95%; no upper limit up to {self.reach[1]:.4g})"
        if self.kind == "upper bound":
            return f"{self.name} < {self.high95:.4g} (95%; no lower limit down to {self.reach[0]:.4g})"
        return f"{self.name} unconstrained over {self.reach[0]:.4g} .. {self.reach[1]:.4g}"


def _residuals(problem, theta) -> np.ndarray:
    # through the fit's one compiled program (an eager evaluation would trace the render anew)
    r, _ = value_and_jacobian(jnp.asarray(theta, jnp.result_type(float)), problem)
    return np.asarray(r, np.float64)


def _chi2(problem, theta) -> float:
    r = _residuals(problem, theta)
    return float(r @ r)


def profile_intervals(problem, theta, covariance, solver, *, indices=None, labels=None, max_factor: float = 1000.0,
                      domain=None, transform=np.exp, scale: float = 1.0, bounds=None, draws=None, known=(),
                      return_points: bool = False):  # fmt: skip
    """The profile-likelihood :class:`Interval` of each parameter in ``indices`` (default all).

    Args:
        problem: the fitted :class:`fitting._problem_core.Problem` (its |r|^2 is profiled, the
            nuisance parameters refitted by least squares).
        theta, covariance: the estimate and its Laplace covariance.
        solver: a :class:`fitting.Solver`.
        labels: per parameter, the name an interval gets (default the problem's, ``log_`` dropped).
        max_factor: how far either side the profile reaches (a factor in the coefficient).
        domain: ``theta -> str | None``, why a point lies outside what the renderer evaluates
            (tables), or None for everywhere.
        transform: the parameter to the reported value (exp: log coefficients).
        scale: the residual variance standing in for the noise's (no noise model), else 1.
        bounds: ((p,) lower, (p,) upper) a box the other parameters stay in (tables), or None.
        draws: N >= 3 problems like ``problem`` each on one of the independent tables pooled into
            its tables (:func:`fitting._problem.on_draws`): the rise's own noise (module
            docstring); None: the rise is taken as exact.
        known: points of other profiles on the same problem and draws, [(rise, spread, held)], as
            evidence of where the region reaches (below).
        return_points: also return every profile point, [(rise, spread, held)].
    Returns:
        {name: Interval}, and the points where ``return_points``.
    """
    theta = np.asarray(theta, np.float64)
    names = labels or [n.replace("log_", "").replace("atanh_", "") for n in problem.names]
    indices = range(len(theta)) if indices is None else indices
    base = _chi2(problem, theta)
    draws = list(draws or [])
    if draws and len(draws) < 3:
        raise ValueError(f"the rise's noise needs >= 3 independent tables, got {len(draws)}")

    def on_each(point):
        """(per draw |r_j|^2, V): V = sum_j |r_j - mean r|^2 / (N (N - 1)), what the pooled tables'
        own noise adds to |r|^2 in expectation (its growth along the profile is subtracted)."""
        r = np.stack([_residuals(d, point) for d in draws])
        n = len(draws)
        return np.sum(r**2, axis=1), float(np.sum((r - r.mean(axis=0)) ** 2) / (n * (n - 1)))

    draw_base, variance_base = on_each(theta) if draws else (None, 0.0)

    def noise(held) -> tuple[float, float]:
        """(the rise's std from the tables' noise, the growth of their variance term)."""
        if not draws:
            return 0.0, 0.0
        chi2s, variance = on_each(held)
        rises = chi2s - draw_base
        return float(np.std(rises, ddof=1) / np.sqrt(len(draws)) / scale), variance - variance_base

    held_solver = dataclasses.replace(solver, name="lm", max_steps=min(int(solver.max_steps), 60))
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, np.inf))

    def walk(i, sign, start, steps):
        """The profile of parameter ``i`` on one side at ``steps`` (log distances from the estimate),
        each refitted from the last: [(step, rise, spread, held)], and whether the domain stopped it."""
        points = []
        for step in steps:
            value = theta[i] + sign * step
            trial = theta.copy()
            trial[i] = value
            if domain is not None and domain(trial):
                return points, True
            trial_start = start.copy()
            trial_start[i] = value
            held, _, _ = solve(trial_start, problem, held_solver, held=int(i), bounds=bounds)
            if domain is not None and domain(held):  # the others ran out of the domain
                return points, True
            if _pinned(held, i, bounds):
                # another coefficient stopped at the tables' edge: the profile there is the
                # tables' limit, not the likelihood's, so it is not a limit
                return points, True
            spread, growth = noise(held)
            rise = max(_chi2(problem, held) - base - growth, 0.0) / scale
            points.append((step, rise, spread, held))
            start = held
            if rise - _NOISE_Z[DELTA_95] * spread > DELTA_95:  # past the 95% limit: both bracketed
                break
        return points, False

    ladders, sides, edges = {}, {}, {i: set() for i in indices}
    for i in indices:
        sigma = float(std[i]) if np.isfinite(std[i]) else np.inf
        steps = sorted({*(s for s in (sigma, 2 * sigma) if s < np.log(1.1)), *np.log(_FACTORS)})
        ladders[i] = [s for s in steps if s <= np.log(max_factor) + 1e-12]
        for sign in (-1.0, 1.0):
            sides[(i, sign)], stopped = walk(i, sign, theta.copy(), ladders[i])
            if stopped:
                edges[i].add(sign)

    # Every point of every profile bounds each coefficient's profile from above at its own value
    # (the profile is the minimum over the others).  Where a point found along another coefficient's
    # valley lies inside a level beyond this coefficient's own limit (its refits stayed in a local
    # minimum), the region reaches that point, and the profile is walked on from there (each step
    # then has two refits, and the lower counts).
    def every_point():
        return [
            *known,
            *((rise, spread, held) for points in sides.values() for _, rise, spread, held in points),
        ]

    found = every_point()
    for i in indices:
        for sign in (-1.0, 1.0):
            own = sides[(i, sign)]
            last = _last_inside(own, DELTA_95)
            inside = [
                p for p in _foreign(found, theta, i, sign) if p[0] > last and _inside(p[1], p[2], DELTA_95)
            ]
            beyond = max(inside, key=lambda p: p[0], default=None)
            if beyond is None:
                continue
            more, stopped = walk(i, sign, beyond[3], [s for s in ladders[i] if s > beyond[0]])
            sides[(i, sign)] = own + more
            if stopped:
                edges[i].add(sign)
    out = {}
    for i in indices:
        sigma = float(std[i]) if np.isfinite(std[i]) else np.inf
        limits, reach, worst = {}, [theta[i], theta[i]], 0.0
        for sign in (-1.0, 1.0):
            own = [(0.0, 0.0, 0.0), *((s, r, n) for s, r, n, _ in sides[(i, sign)])]
            foreign = [p[:3] for p in _foreign(found, theta, i, sign)]
            for step, _, spread in own + foreign:
                worst = max(worst, spread)
                k = 0 if sign < 0 else 1
                reach[k] = min(reach[k], theta[i] - step) if sign < 0 else max(reach[k], theta[i] + step)
            for level, key in ((DELTA_68, "68"), (DELTA_95, "95")):
                limits[(sign, key)] = _crossing(own, foreign, level, theta[i], sign)
        low95, high95 = limits[(-1.0, "95")], limits[(1.0, "95")]
        kind = (
            "interval"
            if low95 is not None and high95 is not None
            else "lower bound"
            if low95 is not None
            else "upper bound"
            if high95 is not None
            else "unconstrained"
        )
        edge = tuple(("low" if sign < 0 else "high") for sign in (-1.0, 1.0) if sign in edges[i])
        out[names[i]] = Interval(
            names[i], float(transform(theta[i])), kind,
            _value(limits[(-1.0, "68")], transform), _value(limits[(1.0, "68")], transform),
            _value(low95, transform), _value(high95, transform),
            float(transform(theta[i]) * sigma) if transform is np.exp else sigma,
            (float(transform(reach[0])), float(transform(reach[1]))), edge, rise_noise=worst,
        )  # fmt: skip
    if return_points:  # with the walks on from another's point
        return out, every_point()
    return out


def _foreign(found, theta, i, sign):
    """The profile points (of every profile, this coefficient's own among them) on ``sign``'s side of
    parameter ``i``: [(step, rise, spread, held)], step the log distance from the estimate."""
    out = []
    for rise, spread, held in found:
        step = sign * (held[i] - theta[i])
        if step > 1e-9:
            out.append((float(step), rise, spread, held))
    return out


def _inside(rise, spread, level) -> bool:
    return rise - _NOISE_Z[level] * spread < level


def inside_95(rise, spread) -> bool:
    """Whether a profile point (its rise and the rise's std) lies inside the 95% level."""
    return _inside(rise, spread, DELTA_95)


def _last_inside(points, level) -> float:
    """The farthest step of ``points`` [(step, rise, spread, ...)] inside ``level`` (0: none)."""
    return max((p[0] for p in points if _inside(p[1], p[2], level)), default=0.0)


def _pinned(held, i, bounds, tolerance: float = 1e-4) -> bool:
    """Whether a parameter other than ``i`` of ``held`` sits on the box ``bounds``."""
    if bounds is None:
        return False
    others = np.arange(len(held)) != i
    lower, upper = (np.asarray(b, np.float64) for b in bounds)
    return bool(np.any((held <= lower + tolerance) & others) or np.any((held >= upper - tolerance) & others))


def _value(x, transform):
    return None if x is None else float(transform(x))


def _crossing(own, foreign, level, centre, sign):
    """The limit at ``level`` on one side: linear between the farthest point inside the level and
    the profile's next point beyond it, the rise less its noise's share (module docstring); None
    where the profile has no point beyond it (the region is taken as connected).  The farther of
    that limit on this coefficient's own profile (``own``: [(step, rise, spread)]) and on it with
    the points of the others (``foreign``), which bound the profile from above but are not on it,
    so they move a limit out, never in."""
    z = _NOISE_Z[level]

    def limit(points):
        inside = [(s, max(r - z * n, 0.0)) for s, r, n in points if _inside(r, n, level)]
        s0, r0 = max(inside)
        after = sorted((s, max(r - z * n, 0.0)) for s, r, n in own if s > s0)
        if not after:
            return None
        s1, r1 = after[0]
        frac = (level - r0) / max(r1 - r0, 1e-300) if r1 > r0 else 1.0
        return s0 + np.clip(frac, 0.0, 1.0) * (s1 - s0)

    alone, joint = limit(own), limit(own + foreign)
    if alone is None or joint is None:
        return None
    return centre + sign * max(alone, joint)
