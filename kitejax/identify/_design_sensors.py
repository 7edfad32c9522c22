"""Sensor choice for a drop test: which sensor shrinks which predicted bound, and a
greedy choice of sensors under a cost budget.

Sensors with independent noise add their Fisher information: `M = sum_s M_s`
([`sensor_informations`][kitejax.sensor_informations]), so every subset's predicted
covariance follows from one evaluation of the per-sensor informations for a schedule.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np

from ._design import DesignProblem, sensor_informations

__all__ = ["SensorChoice", "choose_sensors", "sensor_table"]


def _std(M: np.ndarray) -> np.ndarray:
    """Predicted standard errors of information `M` (inf where it is singular)."""
    M = 0.5 * (M + M.T)
    s = np.linalg.eigvalsh(M)
    if s[0] <= 1e-12 * max(s[-1], 1e-300):
        return np.full(M.shape[0], math.inf)
    return np.sqrt(np.diag(np.linalg.inv(M)))


def _criterion(M: np.ndarray, scales: np.ndarray, criterion: str, names, ridge):
    """The design criterion of `M` on relative changes, with a ridge `ridge * I` on
    the scaled information (a prior relative standard deviation `1/sqrt(ridge)`)
    so that too small sets still compare."""
    Ms = M * np.outer(scales, scales) + ridge * np.eye(M.shape[0])
    Ms = 0.5 * (Ms + Ms.T)
    if criterion == "d":
        return -float(np.linalg.slogdet(Ms)[1])
    Cov = np.linalg.inv(Ms)
    if criterion == "a":
        return float(np.trace(Cov))
    i = list(names).index(criterion)
    return float(Cov[i, i])


def sensor_table(problem: DesignProblem, controls) -> dict:
    """Which sensor shrinks which bound: for the problem's sensors and `controls`.

    **Returns:** a dict with `names` (parameters), `sensors`, `all` (the predicted
    standard errors with every sensor), `alone` (per sensor, the errors with that
    sensor only; inf where it cannot determine them all) and `without` (per sensor,
    the errors with every other sensor: the ratio `without / all` says how much that
    sensor shrinks each bound).
    """
    Ms = [np.asarray(M) for M in sensor_informations(problem, _as(controls, problem))]
    total = sum(Ms)
    sensors = [s.name for s in problem.sensors]
    return dict(
        names=list(problem.names),
        sensors=sensors,
        all=_std(total).tolist(),
        alone={s: _std(M).tolist() for s, M in zip(sensors, Ms, strict=True)},
        without={s: _std(total - M).tolist() for s, M in zip(sensors, Ms, strict=True)},
    )


def _as(controls, problem):
    from ._design import _padded

    return _padded(controls, problem.t1)


@dataclasses.dataclass
class SensorChoice:
    """A greedy sensor choice: `chosen` in the order picked, `cost` spent,
    `steps` (per pick: sensor, cost, criterion after it) and `std` (the predicted
    standard errors of the chosen set)."""

    chosen: list[str]
    cost: float
    steps: list[tuple[str, float, float]]
    std: list[float]


def choose_sensors(
    problem: DesignProblem,
    controls,
    costs: Mapping[str, float],
    budget: float,
    *,
    criterion: str = "d",
    ridge: float = 1e-6,
    base: Sequence[str] = (),
) -> SensorChoice:
    """Greedy choice of sensors under a budget: starting from `base`, add the
    affordable sensor that lowers the criterion most per unit cost, until none is
    affordable or none lowers it.

    **Arguments:**

    - `problem`: its sensors are the candidates; `controls`: the schedule.
    - `costs`: per candidate name its cost (> 0); candidates without a cost cannot be
      chosen. `budget`: the total allowed (base sensors cost nothing).
    - `criterion`: `"d"`, `"a"` or a free parameter's name; `ridge`: see
      `_criterion` (a prior on the relative changes that keeps small sets finite).

    **Returns:** a [`SensorChoice`][]. Raises `ValueError` for an unknown sensor name
    or a cost that is not positive.
    """
    sensors = [s.name for s in problem.sensors]
    for nm in list(costs) + list(base):
        if nm not in sensors:
            raise ValueError(f"design: unknown sensor {nm!r}; candidates: {sensors}")
    for nm, c in costs.items():
        if not (math.isfinite(float(c)) and float(c) > 0):
            raise ValueError(f"design: the cost of sensor {nm!r} must be > 0, got {c!r}")
    if criterion not in ("d", "a") and criterion not in problem.names:
        raise ValueError(f"design: unknown criterion {criterion!r}")
    Ms = dict(
        zip(
            sensors,
            (np.asarray(M) for M in sensor_informations(problem, _as(controls, problem))),
            strict=True,
        )
    )
    p = len(problem.names)
    chosen = list(base)
    M = sum((Ms[s] for s in chosen), np.zeros((p, p)))

    def crit(Mx):
        return _criterion(Mx, problem.scales, criterion, problem.names, ridge)

    spent, steps, current = 0.0, [], crit(M)
    while True:
        best = None
        for s, c in costs.items():
            if s in chosen or spent + float(c) > budget:
                continue
            gain = (current - crit(M + Ms[s])) / float(c)
            if gain > 0 and (best is None or gain > best[0]):
                best = (gain, s, float(c))
        if best is None:
            break
        _, s, c = best
        chosen.append(s)
        M = M + Ms[s]
        spent += c
        current = crit(M)
        steps.append((s, c, current))
    return SensorChoice(chosen=chosen, cost=spent, steps=steps, std=_std(M).tolist())
