"""Profile likelihood: the cost along one parameter with the others refitted.

A module of its own because it calls the fit (`kitejax.identify._fit`), which in turn
calls the uncertainty analysis: keeping it apart keeps the import graph acyclic.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ._fit import fit

__all__ = ["profile_likelihood"]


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
    if name not in result.names[: result.n_physical]:
        raise ValueError(
            f"profile_likelihood: {name!r} is not a free parameter of this fit "
            f"(free: {result.names[: result.n_physical]})"
        )
    specs = result.extra["free_specs"]
    others = [s for s in specs if s.name != name]
    if not others:
        raise ValueError("profile_likelihood: needs at least one other free parameter")
    sys_names = set(result.system.parameter_refs())
    costs = []
    for v in values:
        system = result.system
        records = list(result.records)
        if name in sys_names:
            system = system.with_parameters([name], np.array([float(v)]))
        else:
            raise ValueError(
                f"profile_likelihood: only system parameters can be profiled, "
                f"not {name!r}"
            )
        recs = []
        for k, r in enumerate(records):
            # Start from the fitted initial state and measurement models, with the
            # noise levels fixed at the fit's final estimates.
            recs.append(
                dataclasses.replace(
                    r,
                    y0=result.y0s[k],
                    sigma=dict(result.sigma[k]),
                    measurements=dict(result.measurements[k]),
                )
            )
        res = fit(
            system, recs, others, reestimate_noise=False, uncertainty=False, **fit_kwargs
        )
        costs.append(res.cost)
    costs = np.asarray(costs)
    base = min(result.cost, float(costs.min()))
    dchi2 = 2.0 * (costs - base)
    vals = np.asarray(values, float)
    inside = vals[dchi2 < 3.841]
    interval = (float(inside.min()), float(inside.max())) if inside.size else None
    return dict(values=vals, cost=costs, delta_chi2=dchi2, interval95=interval)
