"""Does a prediction explain a log? The adequacy statistics of a fit
(`kitejax.identify._adequacy`) for a simulation that was not fitted: a system file's
own values replayed against a flight log, or a fitted model on data it was not
fitted to.

Per channel component: the residual RMS against the sensor's stated noise, `R^2`,
Theil's inequality coefficient, the lag-1 autocorrelation and the Ljung-Box statistic
of the residual, and the verdict with the fit's criteria (so "explained" means the
same for a fit and for a prediction). A failed simulation is judged on nothing: its
verdict says so.
"""

from __future__ import annotations

import math
import types

import numpy as np

from ._adequacy import (
    CRITERIA,
    Adequacy,
    _severity,
    _summary,
    component_adequacy,
    row_cells,
    stated_sigma,
)
from ._validate import Validation

__all__ = ["format_prediction_adequacy", "prediction_adequacy"]

_NO_OVERRIDE = types.SimpleNamespace(sigma=None)


def prediction_adequacy(val: Validation) -> Adequacy:
    """The [`Adequacy`][] of a [`Validation`][]: one row per channel component of the
    compared log, against the noise each channel states (its `sigma` and
    `markov_sigma`). `sigma_fit` is NaN (nothing was fitted); the residual is judged
    as it is (a prediction has no whitening of its own).

    **Arguments:** `val` the output of [`validate`][].

    **Returns:** the `Adequacy` (`misfit`, `summary`: the worst component in words; for
    a failed simulation `misfit` is True and the summary is the failure).
    """
    rows = []
    for name, y in val.predictions.items():
        ch = val.log[name]
        stated, source = stated_sigma(_NO_OVERRIDE, ch)
        e = np.asarray(val.residuals[name], float)
        y = np.asarray(y, float)
        for j in range(ch.dim):
            rows.append(
                component_adequacy(
                    ch.values[:, j],
                    y[:, j],
                    e[:, j],
                    e[:, j],
                    stated=None if stated is None else float(stated[j]),
                    sigma_fit=math.nan,
                    record=0,
                    channel=name,
                    component=ch.components[j],
                    unit=ch.units[j],
                    sigma_source=source,
                    single=ch.dim == 1,
                )
            )
    if not val.success:
        why = val.failure or "the simulation failed"
        return Adequacy(tuple(rows), True, f"not judged: {why}", dict(CRITERIA))
    bad = sorted((r for r in rows if not r.explained), key=_severity, reverse=True)
    return Adequacy(tuple(rows), bool(bad), _summary(bad), dict(CRITERIA))


def format_prediction_adequacy(adq: Adequacy) -> str:
    """The per-component table of a prediction: RMS, stated noise, RMS over the
    stated (or the noise floor, marked `*`), `R^2`, TIC, lag-1 autocorrelation,
    Ljung-Box `q` against its 99 % point, verdict; then the verdict line."""
    w = max([len(r.label) for r in adq.rows] + [9])
    head = (
        f"{'channel':<{w}}  {'n':>6}  {'RMS':>10}  {'stated':>10}  {'RMS/stated':>10}  "
        f"{'R^2':>8}  {'TIC':>6}  {'lag-1':>6}  {'q/q_99':>15}  verdict"
    )
    lines = [head, "-" * len(head)]
    for r in adq.rows:
        stated, ratio, verdict = row_cells(r)
        q = f"{r.q:.3g}/{r.q_99:.3g}" if r.q_lags else "-"
        verdict = "no prediction" if r.n == 0 else verdict
        lines.append(
            f"{r.label:<{w}}  {r.n:>6d}  {r.rms:>10.3g}  {stated:>10}  {ratio:>10}  "
            f"{r.r2:>8.3g}  {r.tic:>6.2g}  {r.lag1:>6.2f}  {q:>15}  {verdict}"
        )
    if any(r.sigma_stated is None for r in adq.rows):
        lines.append(
            "* no stated sigma: RMS over the data's own sample-to-sample scatter"
        )
    if adq.misfit:
        lines.append(f"verdict: {adq.summary}")
    else:
        lines.append("verdict: the prediction explains every channel")
    return "\n".join(lines)
