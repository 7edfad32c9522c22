"""Profile likelihood: the cost along one parameter with the others refitted.

A module of its own because it calls the fit (`kitejax.identify._fit`), which in turn
calls the uncertainty analysis: keeping it apart keeps the import graph acyclic.

[`profile_likelihood`][] evaluates the profile on given values; [`profile_interval`][]
finds where it crosses chosen levels of `delta_chi2 = 2 (J - J_min)` (1 for the
one-sigma interval, 9 for three sigma), stepping out from the estimate in units of its
linearised standard error and closing in on each crossing by the secant of the signed
root `sqrt(delta_chi2)` (exactly linear in the parameter when the cost is quadratic).
Every refit starts from the nearest profile point already refitted, the other system
parameters moved along the linearised profile path (their regression on the profiled
one through the fit's covariance), so a refit near a quadratic optimum needs one or two
steps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from ._fit import fit

__all__ = ["format_interval", "interval_record", "profile_interval", "profile_likelihood"]


def _check(result, name: str) -> list:
    """The free specs of the refits (all but `name`); errors for what cannot be
    profiled."""
    if name not in result.names[: result.n_physical]:
        raise ValueError(
            f"profile_likelihood: {name!r} is not a free parameter of this fit "
            f"(free: {result.names[: result.n_physical]})"
        )
    if name not in set(result.system.parameter_refs()):
        raise ValueError(
            f"profile_likelihood: only system parameters can be profiled, not {name!r}"
        )
    others = [s for s in result.extra["free_specs"] if s.name != name]
    if not others:
        raise ValueError("profile_likelihood: needs at least one other free parameter")
    return others


def _path_slope(result, name: str, others) -> dict[str, float]:
    """`d other / d name` along the linearised profile path, `Sigma[o, n] / Sigma[n,
    n]` from the fit's Cramér-Rao covariance, for the other free system parameters
    (none without an uncertainty analysis)."""
    unc = result.uncertainty
    if unc is None:
        return {}
    names = list(unc.names)
    cov = np.asarray(unc.covariance)
    i = names.index(name)
    if not (np.isfinite(cov[i, i]) and cov[i, i] > 0):
        return {}
    sys_names = set(result.system.parameter_refs())
    return {
        s.name: float(cov[names.index(s.name), i] / cov[i, i])
        for s in others
        if s.name in sys_names and s.name in names
    }


def _moved(value: float, new: float, spec) -> float:
    """`new`, unless it leaves the spec's bounds or changes the sign of `value` (a
    log-transformed parameter): then `value`."""
    inside = spec.lower < new < spec.upper
    return new if inside and (value == 0.0 or new * value > 0.0) else value


def _refit(result, name, value, others, start, slope, **fit_kwargs):
    """The refit with `name` fixed at `value`, starting from `start` (a refit or the
    fit itself) with the other system parameters moved along `slope`."""
    system = start.system
    dv = float(value) - float(np.asarray(system.get_parameters([name]))[0])
    moved = [s for s in others if s.name in slope]
    if moved and dv != 0.0:
        now = np.asarray(system.get_parameters([s.name for s in moved]), float)
        new = [
            _moved(v, v + slope[s.name] * dv, s) for v, s in zip(now, moved, strict=True)
        ]
        system = system.with_parameters([s.name for s in moved], np.asarray(new))
    system = system.with_parameters([name], np.array([float(value)]))
    # Start from the fitted initial states and measurement models, with the noise
    # levels fixed at the fit's final estimates.
    recs = [
        dataclasses.replace(
            r, y0=start.y0s[k], sigma=dict(result.sigma[k]),
            measurements=dict(start.measurements[k]),
        )
        for k, r in enumerate(result.records)
    ]  # fmt: skip
    return fit(system, recs, others, reestimate_noise=False, uncertainty=False,
               **fit_kwargs)  # fmt: skip


def profile_likelihood(
    result,
    name: str,
    values: Sequence[float],
    **fit_kwargs,
) -> dict:
    """Profile of the cost in one parameter: at each value, that parameter is fixed and
    the others are refitted (noise levels fixed at the fit's final estimates).

    With fixed noise levels, `2 (J(value) - J_min)` is asymptotically chi-square with one
    degree of freedom, so the 95% profile interval is where it stays below 3.84; it does
    not assume the cost is quadratic, unlike the Cramér-Rao interval.

    **Arguments:**

    - `result`: a [`FitResult`][kitejax.FitResult] from [`fit`][kitejax.fit].
    - `name`: a physical free parameter of the fit.
    - `values`: the values to profile over.
    - `fit_kwargs`: passed to the refits (e.g. `max_steps`).

    **Returns:** dict with `values`, `cost`, `delta_chi2` (= 2 (cost - min cost)) and
    `interval95` (the range of the profiled values with delta_chi2 < 3.84, or None).
    """
    others = _check(result, name)
    slope = _path_slope(result, name, others)
    costs = []
    for v in values:
        costs.append(_refit(result, name, v, others, result, slope, **fit_kwargs).cost)
    costs = np.asarray(costs)
    base = min(result.cost, float(costs.min()))
    dchi2 = 2.0 * (costs - base)
    vals = np.asarray(values, float)
    inside = vals[dchi2 < 3.841]
    interval = (float(inside.min()), float(inside.max())) if inside.size else None
    return dict(values=vals, cost=costs, delta_chi2=dchi2, interval95=interval)


@dataclasses.dataclass
class _Side:
    """The profile points evaluated on one side of the estimate: distance from it
    (in the parameter, >= 0), signed root `sqrt(delta_chi2)` and the refit."""

    dist: list[float]
    root: list[float]
    fits: list

    def bracket(self, target: float):
        """`(i_below, i_above or None)`: the farthest point below `target` and the
        nearest above it."""
        below = [k for k, r in enumerate(self.root) if r < target]
        above = [k for k, r in enumerate(self.root) if r >= target]
        i_lo = max(below, key=lambda k: self.dist[k])
        i_hi = min(above, key=lambda k: self.dist[k]) if above else None
        return i_lo, i_hi


def _secant(side: _Side, target: float, idx=None) -> float | None:
    """The distance where the line through the two points nearest `target` (in the
    signed root) reaches it; None when they do not rise."""
    idx = sorted(idx if idx is not None else range(len(side.dist)),
                 key=lambda k: abs(side.root[k] - target))[:2]  # fmt: skip
    if len(idx) < 2:
        return None
    a, b = idx
    dr, dd = side.root[b] - side.root[a], side.dist[b] - side.dist[a]
    if not (dd != 0.0 and dr / dd > 0.0):
        return None
    return side.dist[a] + (target - side.root[a]) * dd / dr


def _next_distance(side: _Side, target: float, se: float, max_dist: float) -> float:
    """The secant through the two points nearest the level; inside a bracket kept in
    it (else regula falsi on the bracket), outside one at most `4x` the farthest
    distance and at least 0.05 se beyond it."""
    i_lo, i_hi = side.bracket(target)
    d = _secant(side, target)
    if i_hi is not None:
        d_lo, d_hi = side.dist[i_lo], side.dist[i_hi]
        if d is None or not (d_lo < d < d_hi):
            d = _secant(side, target, [i_lo, i_hi])
        return float(d if d is not None else 0.5 * (d_lo + d_hi))
    d_far = max(side.dist)
    if d is None:
        return float(min(2.0 * d_far, max_dist))
    return float(min(max(d, d_far + 0.05 * se), 4.0 * d_far, max_dist))


def profile_interval(
    result,
    name: str,
    levels: Sequence[float] = (1.0, 9.0),
    *,
    tol: float = 0.05,
    max_se: float = 12.0,
    max_refits: int = 8,
    **fit_kwargs,
) -> dict:
    """Profile-likelihood interval(s) of one parameter: where `delta_chi2 = 2 (J -
    J_min)`, with the other free parameters refitted (noise levels fixed at the fit's
    final estimates), crosses each of `levels` on either side of the estimate.

    `levels` are chi-square quantiles with one degree of freedom: 1, 4 and 9 give the
    one-, two- and three-sigma intervals (3.84 the 95 % one). Unlike `estimate +- k std`
    (the Cramér-Rao interval, which assumes the cost quadratic) the interval follows
    the cost where it is not: a skewed or flat cost valley widens one side. The
    half-width of the level-1 interval on each side is the profile standard error of
    that side.

    Each side steps out from the estimate: first to the linearised prediction
    `sqrt(level) * std`, then by the secant of the signed root `sqrt(delta_chi2)`
    (kept inside a bracket once one is found) until `delta_chi2` is within
    `tol * level` of the level; the reported bound interpolates the signed root
    between the two points that bracket the level, or extrapolates it from the two
    nearest when none lies beyond (linear in the parameter for a quadratic cost).

    **Arguments:**

    - `result`: a [`FitResult`][kitejax.FitResult] with its uncertainty analysis.
    - `name`: a free system parameter of the fit.
    - `levels`: the `delta_chi2` levels, ascending.
    - `tol`: relative tolerance on `delta_chi2` at a crossing.
    - `max_se`: give up on a side beyond this many linearised standard errors (its
      bound is then None: the profile stays below the level there).
    - `max_refits`: at most this many refits per side and level.
    - `fit_kwargs`: passed to the refits (e.g. `max_steps`, `ties`).

    **Returns:** dict with `name`, `estimate`, `std` (linearised), `levels`,
    `intervals` (per level `(lower, upper)`, a bound None when not reached),
    `z_interval` (the bounds as `(bound - estimate) / std`), `profile_std` (the
    level-1 half-widths `(lower side, upper side)`, or None when 1 is not among the
    levels), `points` (every refit: `value`, `delta_chi2`, `iterations`, `status`,
    sorted by value), `cost_min` (the reference cost: the fit's, or a lower refit's),
    and `refits` (their count).
    """
    levels = [float(x) for x in levels]
    if not levels or any(not (x > 0 and math.isfinite(x)) for x in levels):
        raise ValueError(f"profile_interval: levels must be positive, got {levels}")
    if levels != sorted(levels):
        raise ValueError(f"profile_interval: levels must be ascending, got {levels}")
    if result.uncertainty is None:
        raise ValueError("profile_interval: needs a fit with its uncertainty analysis")
    others = _check(result, name)
    slope = _path_slope(result, name, others)
    i = result.names.index(name)
    est = float(result.values[i])
    se = float(result.uncertainty.std[i])
    if not (np.isfinite(se) and se > 0):
        raise ValueError(f"profile_interval: {name!r} has no finite standard error")
    base = [float(result.cost)]
    every: list = []

    def evaluate(side_sign, d, start):
        res = _refit(result, name, est + side_sign * d, others, start, slope,
                     **fit_kwargs)  # fmt: skip
        every.append((est + side_sign * d, res))
        if res.cost < base[0]:
            base[0] = float(res.cost)
        return res

    sides = {}
    for sign in (-1.0, 1.0):
        sides[sign] = _Side([0.0], [0.0], [result])
        for level in levels:
            _close_in(sides[sign], sign, math.sqrt(level), tol, se, max_se, max_refits,
                      evaluate, base)  # fmt: skip
    return _interval_summary(name, est, se, levels, sides, every, base[0], tol)


def _roots(side: _Side, base: float):
    """Signed roots of a side's points with the current reference cost."""
    side.root = [0.0] + [
        math.sqrt(max(2.0 * (f.cost - base), 0.0)) for f in side.fits[1:]
    ]


def _close_in(side, sign, target, tol, se, max_se, max_refits, evaluate, base):
    """Refit on one side until a point's `delta_chi2` is within `tol` of `target^2`
    (or the side passes `max_se` standard errors without reaching it)."""
    for _ in range(max_refits):
        _roots(side, base[0])
        if any(abs(r * r - target * target) <= tol * target * target for r in side.root):
            return
        if len(side.dist) == 1:
            d = target * se  # the linearised prediction
        else:
            d = _next_distance(side, target, se, max_se * se)
        if d >= max_se * se and max(side.dist) >= max_se * se:
            return  # the profile stays below the level out to max_se
        near = min(range(len(side.dist)), key=lambda k: abs(side.dist[k] - d))
        res = evaluate(sign, d, side.fits[near])
        side.dist.append(d)
        side.fits.append(res)
        side.root.append(0.0)
    _roots(side, base[0])


def _crossing(side: _Side, target: float, tol: float):
    """The distance where the signed root crosses `target`: linear interpolation in
    the bracket, or the secant of the two nearest points when one of them is within
    `tol` of the level (in delta_chi2, relative); None when no point reaches it."""
    i_lo, i_hi = side.bracket(target)
    if i_hi is not None:
        return _secant(side, target, [i_lo, i_hi])
    if any(abs(r * r - target * target) <= tol * target * target for r in side.root):
        return _secant(side, target)
    return None


def _interval_summary(name, est, se, levels, sides, every, base, tol) -> dict:
    """The result dict of [`profile_interval`][] from the evaluated sides."""
    for side in sides.values():
        _roots(side, base)
    intervals, z = {}, {}
    for level in levels:
        lo = _crossing(sides[-1.0], math.sqrt(level), tol)
        hi = _crossing(sides[1.0], math.sqrt(level), tol)
        intervals[level] = (
            None if lo is None else est - lo,
            None if hi is None else est + hi,
        )
        z[level] = (
            None if lo is None else -lo / se,
            None if hi is None else hi / se,
        )
    prof_std = None
    if 1.0 in intervals:
        lo, hi = intervals[1.0]
        prof_std = (None if lo is None else est - lo, None if hi is None else hi - est)
    points = sorted(
        (dict(value=float(v), delta_chi2=2.0 * (float(r.cost) - base),
              iterations=int(r.n_iterations), status=r.status) for v, r in every),
        key=lambda p: p["value"],
    )  # fmt: skip
    return dict(name=name, estimate=est, std=se, levels=list(levels),
                intervals=intervals, z_interval=z, profile_std=prof_std,
                points=points, cost_min=base, refits=len(every))  # fmt: skip


def interval_record(prof: dict, truth: float | None = None) -> dict:
    """A [`profile_interval`][] result as plain JSON values (what `kitejax fit
    --profile` writes into `fit.json`): per level `lower`, `upper` and their
    `(bound - estimate) / std`; with a `truth`, whether each interval holds it.

    **Arguments:** `prof` from [`profile_interval`][]; `truth` optional.

    **Returns:** a dict (levels as strings `"1"`, `"9"`, ...).
    """
    levels = {}
    for level in prof["levels"]:
        lo, hi = prof["intervals"][level]
        zl, zh = prof["z_interval"][level]
        row = dict(lower=lo, upper=hi, z_lower=zl, z_upper=zh)
        if truth is not None:
            row["holds_truth"] = bool(
                (lo is None or lo <= truth) and (hi is None or truth <= hi)
            )
        levels[f"{level:g}"] = row
    out = dict(estimate=prof["estimate"], std=prof["std"], levels=levels,
               profile_std=prof["profile_std"], refits=prof["refits"],
               points=prof["points"])  # fmt: skip
    if truth is not None:
        out["truth"] = float(truth)
    return out


def format_interval(prof: dict) -> str:
    """One line per level: `name: delta_chi2 < L: [lower, upper] (z ..., ...)`."""
    lines = []
    for level in prof["levels"]:
        lo, hi = prof["intervals"][level]
        zl, zh = prof["z_interval"][level]

        def f(x, fmt):
            return "none" if x is None else format(x, fmt)

        lines.append(
            f"{prof['name']}: delta_chi2 < {level:g}: [{f(lo, '.6g')}, {f(hi, '.6g')}] "
            f"(estimate {prof['estimate']:.6g}, {f(zl, '+.2f')} / {f(zh, '+.2f')} "
            f"std {prof['std']:.3g})"
        )
    return "\n".join(lines)
