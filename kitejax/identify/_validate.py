"""Validation of a fitted model on data it was not fitted to.

The fitted system is simulated (from the fitted initial state of the record, or a given
one) over a held-out span of the fitted record or over a second record, each channel's
measurement model (with the fitted calibration where the channel names match) predicts
the channel at its samples, and per channel component the same metrics as the fit
report are computed there (`channel_metrics`: RMS of `z - y`, `R^2`, Theil inequality
coefficient `TIC = RMS(z - y) / (sqrt(mean z^2) + sqrt(mean y^2))`).

- `holdout_split(log, t0, t1)`: the log without `[t0, t1]` (to fit) and the log of
  `[t0, t1]` alone (to validate on).
- `validate(fitted, log, span=...)`: a [`Validation`][] (metrics, predictions).
- `fitted_values(result)` / `fitted_from_summary(summary, system, log)`: what
  `fit.json` records so that a fit can be rebuilt without refitting (`kitejax predict`).
- `truth_comparison(result, truths)`: estimate, truth and error in standard errors.
- `write_validation(val, dir)`: `validation.json` and `validation.png`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._figures import TIME_LABEL, channel_display, record_title, shade_span
from ..analysis._simulate import failure_message, simulate
from ..logs._flightlog import FlightLog
from ..systems._base import AbstractSystem
from ._fitted import fitted_values, record_t0
from ._measurement import measurement_for
from ._records import _bucket, _jump_times, _nominal_count, _nominal_union
from ._report import _grid, channel_metrics

__all__ = [
    "Validation",
    "fitted_from_summary",
    "fitted_values",
    "format_recovery",
    "holdout_split",
    "truth_comparison",
    "validate",
    "write_validation",
]


# ----------------------------------------------------------------------------------------
# Held-out spans
# ----------------------------------------------------------------------------------------


def _check_span(log: FlightLog, t0: float, t1: float) -> None:
    t0, t1 = float(t0), float(t1)
    if not (math.isfinite(t0) and math.isfinite(t1)) or not t1 > t0:
        raise ValueError(f"validation span: need T0 < T1, got T0={t0:g}, T1={t1:g}")
    lo, hi = log.span()
    if t1 < lo or t0 > hi:
        raise ValueError(
            f"validation span [{t0:g}, {t1:g}] s lies outside the log "
            f"{log.source or '<memory>'} (it spans [{lo:g}, {hi:g}] s)"
        )


def holdout_split(log: FlightLog, t0: float, t1: float) -> tuple[FlightLog, FlightLog]:
    """Split a log into the part to fit and the held-out span `[t0, t1]`.

    **Arguments:** `log` a [`FlightLog`][]; `t0 < t1` the held-out span (s, the log's
    time stamps).

    **Returns:** `(fit_log, held_log)`. `held_log` has the samples with
    `t0 <= t <= t1`. `fit_log` has the others: a span at the end (or start) of the log
    is cut off, so the fit does not simulate it; a span inside the log becomes a gap
    (`NaN`, zero weight in the fit). Channels left without samples are dropped.

    **Raises:** `ValueError` for `t0 >= t1`, a span outside the log, or a span that
    leaves nothing to fit or nothing to validate on.
    """
    _check_span(log, t0, t1)
    held = log.restrict(t0, t1)
    channels = {}
    for name, ch in log.channels.items():
        keep = (ch.t < t0) | (ch.t > t1)
        if not np.any(keep) or np.all(np.isnan(ch.values[keep])):
            continue
        # Cut the ends off; a span strictly inside becomes a NaN gap.
        first, last = np.flatnonzero(keep)[[0, -1]]
        t = ch.t[first : last + 1]
        v = np.array(ch.values[first : last + 1])
        v[(t >= t0) & (t <= t1)] = np.nan
        channels[name] = dataclasses.replace(ch, t=t, values=v)
    if not channels:
        lo, hi = log.span()
        raise ValueError(
            f"validation span [{t0:g}, {t1:g}] s covers the whole log "
            f"{log.source or '<memory>'} ([{lo:g}, {hi:g}] s): nothing left to fit"
        )
    return dataclasses.replace(log, channels=channels), held


# ----------------------------------------------------------------------------------------
# Prediction and metrics
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class Validation:
    """Outcome of [`validate`][].

    - `log`: the log validated on (only the span validated).
    - `span`: `(t0, t1)` of the data compared (s).
    - `t_start`: time of the initial state the simulation started from (s).
    - `predictions`, `residuals`: per channel (N, d) model outputs and measured minus
      predicted (angles wrapped; NaN at gaps and after a failed simulation).
    - `metrics`: one dict per channel component: `channel`, `kind`, `component`,
      `unit`, `n`, `rms`, `r2`, `tic`.
    - `success`: whether the simulation reached the end of the span.
    - `calibrated`: channels whose fitted calibration (biases, ...) was applied.
    - `failure`: why the simulation failed (the reason, the time reached, what to
      try), or None.
    """

    log: FlightLog
    span: tuple[float, float]
    t_start: float
    predictions: dict[str, np.ndarray]
    residuals: dict[str, np.ndarray]
    metrics: list[dict]
    success: bool
    calibrated: list[str]
    failure: str | None = None

    def summary(self) -> dict:
        """The content of `validation.json` as a plain dict."""
        return dict(
            source=self.log.source,
            span=list(self.span),
            t_start=self.t_start,
            success=self.success,
            failure=self.failure,
            calibrated_channels=list(self.calibrated),
            channels=[{k: _f(v) for k, v in m.items()} for m in self.metrics],
        )

    def table(self) -> str:
        """Per-channel metrics as a text table."""
        w = max(12, max(len(f"{m['channel']}.{m['component']}") for m in self.metrics))
        head = (
            f"{'channel':<{w}}  {'n':>6}  {'RMS':>11}  {'unit':<6}  {'R^2':>8}  "
            f"{'TIC':>7}"
        )
        lines = [
            f"validation on [{self.span[0]:g}, {self.span[1]:g}] s of "
            f"{self.log.source or '<memory>'} (simulated from t = {self.t_start:g} s)"
            + ("" if self.success else f"; {self.failure or 'the simulation failed'}"),
            head,
            "-" * len(head),
        ]
        for m in self.metrics:
            lines.append(
                f"{m['channel'] + '.' + m['component']:<{w}}  {m['n']:>6d}  "
                f"{m['rms']:>11.4g}  {m['unit']:<6}  {m['r2']:>8.4f}  {m['tic']:>7.4f}"
            )
        return "\n".join(lines)


def _f(x):
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


@eqx.filter_jit
def _predict(
    system, y0, t0, t1, ts, controls, jump_ts, meas, idx, tms, rtol, atol, max_steps
):
    traj = simulate(
        system,
        y0,
        t0,
        t1,
        ts=ts,
        controls=controls,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
        adjoint="recursive",
        stop_at_ground=False,
        jump_ts=jump_ts,
        throw=False,
    )
    out = []
    for m, i, tm in zip(meas, idx, tms, strict=True):
        out.append(jax.vmap(lambda t, y, m=m: m(system, t, y, controls))(tm, traj.ys[i]))
    return out, traj


def _set_measurement(meas, values: Mapping[str, float]):
    """A copy of a measurement model with its named parameters set."""
    refs = meas.parameter_refs(lambda m: m)
    for name, v in values.items():
        if name not in refs:
            raise ValueError(
                f"measurement parameter {name!r} unknown for {type(meas).__name__}; "
                f"known: {sorted(refs)}"
            )
        r = refs[name]
        leaf = jnp.asarray(r.where(meas))
        new = leaf.at[r.index].set(v) if r.index else jnp.asarray(v, leaf.dtype)
        meas = eqx.tree_at(r.where, meas, new)
    return meas


def _pad(x: np.ndarray, length: int):
    """`x` padded with its last entry to `length`."""
    n = x.shape[0]
    return jnp.asarray(np.concatenate([x, np.full(length - n, x[-1], x.dtype)]))


class _Start(NamedTuple):
    """What a validation simulates: system, log, initial state and time, controls,
    and the fit's measurement models of the record (empty for a bare system)."""

    system: Any
    log: Any
    y0: Any
    t0: Any
    controls: Any
    fit_meas: dict


def _validation_start(fitted, log, record, y0, t0, controls) -> _Start:
    """The defaults of [`validate`][] from a fit result (or a bare system)."""
    res = None if isinstance(fitted, AbstractSystem) else fitted
    system = fitted if res is None else res.system
    if res is not None:
        rec = res.records[record]
        log = rec.log if log is None else log
        if y0 is None:
            y0 = res.y0s[record]
            t0 = record_t0(rec, res.channel_names[record]) if t0 is None else t0
        controls = rec.controls if controls is None else controls
        fit_meas = dict(res.measurements[record])
    else:
        fit_meas = {}
    if log is None or y0 is None or t0 is None:
        raise ValueError("validate: give a log, y0 and t0 when `fitted` is a system")
    return _Start(system, log, y0, t0, controls, fit_meas)


def _validation_models(chans, given, fit_meas, system) -> tuple[list, list[str]]:
    """`(models, calibrated)`: per channel the given model, else the fit's (listed as
    calibrated), else `measurement_for`."""
    meas, calibrated = [], []
    for c in chans:
        if c.name in given:
            meas.append(given[c.name])
        elif c.name in fit_meas:
            meas.append(fit_meas[c.name])
            calibrated.append(c.name)
        else:
            meas.append(measurement_for(c, system))
    return meas, calibrated


def _padded_grids(chans, union: np.ndarray, t0: float):
    """`(idx, tms, ts)`: per channel its rows in the union grid and its model times,
    and the union grid, each padded to the bucketed nominal length (as the fit does),
    so that records and spans of the same channels (other gaps) share one
    compilation."""
    t_hi = float(union[-1])
    lens = [_nominal_count(c.model_times, t0, t_hi) for c in chans]
    idx = [
        _pad(np.searchsorted(union, c.model_times), n)
        for c, n in zip(chans, lens, strict=True)
    ]
    tms = [_pad(c.model_times, n) for c, n in zip(chans, lens, strict=True)]
    n_union = _nominal_union(union, [c.model_times for c in chans], t0, t_hi).size
    return idx, tms, _pad(union, _bucket(n_union))


def _compare(chans, meas, preds, ok: bool):
    """`(predictions, residuals, metrics)` per channel (NaN predictions when the
    simulation failed; NaN residuals at gaps)."""
    predictions, residuals, metrics = {}, {}, []
    for c, m, p in zip(chans, meas, preds, strict=True):
        n = c.values.shape[0]
        p = np.asarray(p)[:n] if ok else np.full(c.values.shape, np.nan)
        z = np.where(c.valid, c.values, 0.0)
        e = np.asarray(jax.vmap(m.residual)(jnp.asarray(z), jnp.asarray(p)))
        e = np.where(c.valid, e, np.nan)
        predictions[c.name], residuals[c.name] = p, e
        for j, mt in enumerate(channel_metrics(c.values, p, e)):
            metrics.append(
                dict(
                    channel=c.name,
                    kind=c.kind,
                    component=c.components[j],
                    unit=c.units[j],
                    **mt,
                )
            )
    return predictions, residuals, metrics


def validate(
    fitted: Any,
    log: FlightLog | None = None,
    *,
    span: tuple[float, float] | None = None,
    record: int = 0,
    y0=None,
    t0: float | None = None,
    controls: Any = None,
    measurements: Mapping[str, Any] | None = None,
    channels: Sequence[str] | None = None,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    max_steps: int = 50_000,
) -> Validation:
    """Simulate a fitted system over a span of a log and compare it with the data.

    **Arguments:**

    - `fitted`: a [`FitResult`][] (its system, and for `record` its fitted initial
      state, start time, controls and measurement models), or an `AbstractSystem`
      (then `y0`, `t0` are required).
    - `log`: the log to validate on (default: the fitted record's log). For a second
      record give its own `y0`, `t0` and `controls`.
    - `span`: `(t0, t1)` of the samples compared (default: the whole log).
    - `record`: which record of a joint fit provides the defaults.
    - `y0`, `t0`: initial state and its time (default: the fitted record's). The
      simulation runs from `t0` through the span, so a span after a fitted record
      is a free-run prediction from the fitted start.
    - `controls`: known inputs (default: the fitted record's).
    - `measurements`: channel name -> measurement model (default: the fit's model of
      a channel of the same name, with its fitted calibration; else
      `measurement_for(channel, system)`, uncalibrated).
    - `channels`: channels to compare (default: every non-`control` channel).
    - `rtol`, `atol`, `max_steps`: integration settings (the fit's defaults).

    **Returns:** a [`Validation`][].

    **Raises:** `ValueError` for a bad span, a span before `t0`, or no channels.
    """
    system, log, y0, t0, controls, fit_meas = _validation_start(
        fitted, log, record, y0, t0, controls
    )
    if span is not None:
        _check_span(log, *span)
        log = log.restrict(float(span[0]), float(span[1]))
    names = [c.name for c in log if c.kind != "control"] if channels is None else channels
    if not names:
        raise ValueError(f"validate: no channels to compare in {log.source or 'the log'}")
    chans = [log[n] for n in names]
    lo = min(float(c.t[0]) for c in chans)
    hi = max(float(c.t[-1]) for c in chans)
    tm_all = np.concatenate([c.model_times for c in chans])
    if float(np.min(tm_all)) < float(t0):
        raise ValueError(
            f"validate: data from t = {float(np.min(tm_all)):g} s precede the initial "
            f"state at t0 = {float(t0):g} s"
        )
    meas, calibrated = _validation_models(
        chans, dict(measurements or {}), fit_meas, system
    )
    union = np.unique(tm_all)
    idx, tms, ts = _padded_grids(chans, union, float(t0))
    preds, traj = _predict(
        system,
        jnp.asarray(y0),
        jnp.asarray(float(t0)),
        jnp.asarray(float(union[-1])),
        ts,
        controls,
        _jump_times(controls),
        meas,
        idx,
        tms,
        rtol,
        atol,
        max_steps,
    )
    ok = bool(traj.success)
    failure = failure_message(traj, system, float(t0), float(union[-1]))
    predictions, residuals, metrics = _compare(chans, meas, preds, ok)
    return Validation(
        log=log,
        span=(lo, hi),
        t_start=float(t0),
        predictions=predictions,
        residuals=residuals,
        metrics=metrics,
        success=ok,
        calibrated=calibrated,
        failure=failure,
    )


# ----------------------------------------------------------------------------------------
# Rebuilding a fit from fit.json
# ----------------------------------------------------------------------------------------


def fitted_from_summary(
    summary: Mapping,
    system: AbstractSystem,
    log: FlightLog,
    *,
    record: int = 0,
    where: str = "fit.json",
):
    """Rebuild a fitted system, initial state and measurement models from `fit.json`.

    **Arguments:** `summary` the parsed `fit.json`; `system` the system file's system
    (start values); `log` the log to predict (its channels get measurement models);
    `record` which record's initial state and calibration to take; `where` the file
    name for messages.

    **Returns:** `(system, y0, t0, measurements)`: the system with the fitted values,
    the record's fitted initial state and its time, and channel -> measurement model
    with the fitted calibration for the log's channels that the fit had.

    **Raises:** `ValueError` naming the file and the key for missing or mismatched
    content (a system parameter the system does not have, a wrong state length).
    """
    fitted = summary.get("fitted")
    if not isinstance(fitted, Mapping) or "system" not in fitted:
        raise ValueError(
            f"{where}: no 'fitted' block (written by kitejax >= this version); refit "
            f"to record the fitted system"
        )
    values = fitted["system"]
    refs = system.parameter_refs()
    unknown = sorted(set(values) - set(refs))
    if unknown:
        raise ValueError(
            f"{where}: fitted.system names parameters {unknown[:8]} that the system "
            f"{type(system).__name__} does not have (another system file?)"
        )
    names = list(values)
    system = system.with_parameters(names, jnp.asarray([values[n] for n in names]))
    recs = fitted.get("records", [])
    if not 0 <= record < len(recs):
        raise ValueError(f"{where}: no record {record} (it has {len(recs)})")
    rec = recs[record]
    y0 = np.asarray(rec["y0"], float)
    n = len(system.state_names())
    if y0.shape != (n,):
        raise ValueError(
            f"{where}: fitted.records[{record}].y0 has {y0.size} values, the system "
            f"has {n} states"
        )
    meas = {}
    for ch in log:
        vals = rec.get("measurements", {}).get(ch.name)
        if vals is None or ch.kind == "control":
            continue
        m = measurement_for(ch, system, free=list(vals))
        meas[ch.name] = _set_measurement(m, vals)
    return system, y0, float(rec["t0"]), meas


# ----------------------------------------------------------------------------------------
# Recovery against a known truth (virtual records)
# ----------------------------------------------------------------------------------------


def _truth_value(name: str, truth: Mapping, state_names: Sequence[str]):
    if name in truth.get("parameters", {}):
        return float(truth["parameters"][name])
    if name in truth.get("measurement_parameters", {}):
        return float(truth["measurement_parameters"][name])
    y0 = truth.get("y0")
    if y0 is not None and name.startswith("y0"):
        key = name[2:]
        if key.startswith("[") and key.endswith("]") and key[1:-1].isdigit():
            i = int(key[1:-1])
            return float(y0[i]) if i < len(y0) else None
        if key.startswith("."):
            alias = key[1:]
            for i, s in enumerate(state_names):
                if s.split(" ")[0] == alias:
                    return float(y0[i])
    return None


def truth_comparison(result, truths: Sequence[Mapping | None]) -> list[dict]:
    """Estimates against known true values (virtual records' `truth.json`).

    **Arguments:** `result` a [`FitResult`][]; `truths` per record the parsed
    `truth.json` (or None): its `parameters`, `measurement_parameters` and `y0`.
    Names with a record suffix `#k` are looked up in record k's truth, system
    parameters in the first truth that has them.

    **Returns:** per free parameter a dict `name`, `estimate`, `truth` (None where
    unknown), `std` (the coloured-corrected standard error), `z` = (estimate -
    truth) / std.
    """
    states = result.system.state_names()
    u = result.uncertainty
    out = []
    for i in range(result.n_physical):
        name = result.names[i]
        base, _, k = name.partition("#")
        cands = [truths[int(k)]] if k.isdigit() and int(k) < len(truths) else truths
        true = None
        for t in cands:
            if t is not None:
                true = _truth_value(base, t, states)
                if true is not None:
                    break
        est = float(result.values[i])
        std = float(u.std_coloured[i]) if u is not None else math.nan
        z = (est - true) / std if true is not None and std > 0 else math.nan
        out.append(dict(name=name, estimate=est, truth=true, std=std, z=z))
    return out


def format_recovery(rows: Sequence[dict]) -> str:
    """The recovery table printed by `kitejax fit` when a truth is known."""
    w = max(10, max(len(r["name"]) for r in rows))
    head = f"{'parameter':<{w}}  {'estimate':>13}  {'truth':>13}  {'(est-truth)/std':>15}"
    lines = [
        "recovery against the truth (std: coloured-corrected)",
        head,
        "-" * len(head),
    ]
    zs = []
    for r in rows:
        if r["truth"] is None:
            lines.append(
                f"{r['name']:<{w}}  {r['estimate']:>13.6g}  {'-':>13}  {'-':>15}"
            )
            continue
        zs.append(abs(r["z"]))
        lines.append(
            f"{r['name']:<{w}}  {r['estimate']:>13.6g}  {r['truth']:>13.6g}  "
            f"{r['z']:>+15.2f}"
        )
    if zs:
        lines.append(
            f"largest |error| {max(zs):.2f} standard errors over {len(zs)} parameters "
            f"with a known truth"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------


def _xlim(val: Validation) -> tuple[float, float]:
    """The held-out span and a tenth of its width before it (back to the time the
    prediction starts from at most), so that the shading shows where it begins."""
    t0, t1 = val.span
    return max(min(val.t_start, t0), t0 - 0.1 * (t1 - t0)), t1


def _figure(val: Validation):
    """Measured vs predicted per channel component on the held-out span (shaded),
    simulated from `val.t_start`."""
    import matplotlib.pyplot as plt

    series = []
    for name, p in val.predictions.items():
        ch = val.log[name]
        for j in range(ch.dim):
            title, ylab, f = channel_display(name, ch.kind, ch.components[j],
                                             ch.units[j])  # fmt: skip
            series.append((title, ylab, ch.t, f * ch.values[:, j], f * p[:, j]))
    rows, cols = _grid(len(series))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.4 * rows), squeeze=False)
    for ax, (title, ylab, t, z, y) in zip(axes.flat, series, strict=False):
        shade_span(ax, val.span)
        ax.plot(t, z, ".", ms=1.5, color="0.55", label="measured")
        ax.plot(t, y, "-", lw=1.0, color="C1", label="predicted")
        ax.set_xlim(_xlim(val))
        ax.set_title(title, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_xlabel(TIME_LABEL, fontsize=7)
        ax.set_ylabel(ylab, fontsize=7)
    for ax in list(axes.flat)[len(series) :]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    name = record_title(val.log.source, 0)
    fig.suptitle(
        f"{name}: validation, measured vs predicted on the held-out span "
        f"[{val.span[0]:g}, {val.span[1]:g}] s (shaded; simulated from t = "
        f"{val.t_start:g} s)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def write_validation(
    val: Validation,
    out_dir: str | os.PathLike,
    *,
    inputs: Mapping[str, Any] | None = None,
    plots: bool = True,
    stem: str = "validation",
    extra: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """Write `<stem>.json` (and `<stem>.png`: measured vs predicted per channel);
    `extra` adds top-level entries to the JSON (e.g. the prediction's adequacy).

    **Returns:** mapping label -> path written. Never overwrites one of `inputs`.
    """
    out_dir = os.fspath(out_dir)
    paths = {"json": os.path.join(out_dir, f"{stem}.json")}
    if plots:
        paths["figure"] = os.path.join(out_dir, f"{stem}.png")
    ins = [os.fspath(v) for v in (inputs or {}).values() if v is not None]
    check_not_input(paths.values(), ins)
    d = val.summary()
    d.update(extra or {})
    if inputs:
        d["inputs"] = {k: os.fspath(v) for k, v in inputs.items() if v is not None}
    atomic_write_text(paths["json"], json.dumps(d, indent=1) + "\n")
    if plots:
        import matplotlib.pyplot as plt

        fig = _figure(val)
        atomic_savefig(fig, paths["figure"], dpi=110)
        plt.close(fig)
    return paths
