"""Fits of the `point-mass-descent` kind from altimeter logs: the record, the landing
prediction and the identifiability report.

- [`descent_record`][]: binds the phases given by a log's phase column (the TeleMega's
  `state_name`) to their times, estimates the event-defined change times from the log
  (apogee: the highest altitude sample; a deployment altitude: its first crossing after
  apogee), leaves each phase's `exclude` window out of the fit (the samples become gaps),
  refuses a phase with no samples left, and starts the state from the log.
- [`predict_landing`][]: landing time, point and speed with their uncertainty, from a
  small Monte Carlo over the fitted (coloured-noise corrected) covariance, simulated as
  one ensemble (`kitejax.analysis.simulate_ensemble`).
- [`descent_report`][]: what a vertical-only log cannot separate (wind against drag
  area), phases that never reached steady descent, and identify's own warnings.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from ..analysis._ensemble import batch_parameters, simulate_ensemble
from ..physics._descent import terminal_velocity
from ..systems._descent import PointMassDescent
from ._descent_checks import descent_checks, log_plausibility
from ._records import FitRecord

__all__ = [
    "bind_log_phases",
    "descent_figure",
    "descent_record",
    "descent_report",
    "descent_summary",
    "fitted_change_times",
    "fixed_parameters",
    "follow_fitted_changes",
    "horizontal_determined",
    "landing_from_fit",
    "landing_lines",
    "phase_change_times",
    "predict_landing",
    "write_descent_summary",
]

_LANDED_MARGIN = 5.0  # m: a record ends before the altitude first drops below this


def _altitude_series(log) -> tuple[np.ndarray, np.ndarray] | None:
    """(t, height above ground) of the log's altitude channel, else GNSS down."""
    for kind, col, sign in (("altitude", 0, 1.0), ("position_ned", 2, -1.0)):
        for ch in log:
            if ch.kind == kind:
                ok = np.isfinite(ch.values[:, col])
                return ch.t[ok], sign * ch.values[ok, col]
    return None


def _log_phase_times(system: PointMassDescent, log) -> dict[str, float]:
    """Times of the `"log"` phases from the log's phase column."""
    wanted = [p for p in system.phases if p.trigger == "log"]
    if not wanted:
        return {}
    where = log.source or "the log"
    if "phases" not in log.meta:
        raise ValueError(
            f"phase(s) {[p.name for p in wanted]} take their times from the log's phase "
            f'column, but {where} has none: add [phases] column = "..." to its '
            "channel map (the TeleMega preset has state_name)"
        )
    changes = log.meta["phases"]
    first = {}
    for lab, t in changes:
        first.setdefault(lab, t)
    missing = [p for p in wanted if p.label not in first]
    if missing:
        raise ValueError(
            f"{log.meta.get('phase_where', where)}: the phase column "
            f"{log.meta.get('phase_column')!r} of {where} has the phases "
            f"{list(first)}, not {[p.label for p in missing]} (phase(s) "
            f"{[p.name for p in missing]} of the system)"
        )
    return {p.name: float(first[p.label]) for p in wanted}


def bind_log_phases(system: PointMassDescent, log) -> PointMassDescent:
    """The system with its `"log"` phases at the times of the log's phase column."""
    return system.with_phase_times(_log_phase_times(system, log))


def phase_change_times(system: PointMassDescent, log) -> dict[str, float]:
    """Time (s) of every phase change, from the system's given times and, for events,
    from the log (apogee: its highest altitude sample; a deployment altitude: its first
    crossing after apogee, interpolated linearly between the samples either side).

    These are the log's own crossings, a start: [`descent_record`][] takes the event
    times of a fitted model through `event_times` ([`fitted_change_times`][]).

    **Raises:** `ValueError` naming the phase: no altitude in the log, a deployment
    altitude at or above the log's apogee, or never crossed after it.
    """
    series = _altitude_series(log)
    t_apo = _apogee_time(log)
    out = {}
    for p in system.phases:
        at = float(p.at)
        if p.trigger in ("time", "log"):
            out[p.name] = at
            continue
        if series is None or t_apo is None:
            raise ValueError(f"phase {p.name!r} ({p.trigger}): the log has no altitude")
        if p.trigger == "apogee":
            out[p.name] = t_apo + at
            continue
        out[p.name] = _altitude_crossing(p, *series, t_apo)
    return out


def _altitude_crossing(p, t, h, t_apo) -> float:
    """The log's first crossing of `p`'s deployment altitude after apogee."""
    h_apo = float(np.max(h))
    at = float(p.at)
    if not at < h_apo:
        raise ValueError(
            f"phase {p.name!r}: deployment altitude {at:g} m is at or above the log's "
            f"apogee ({h_apo:.6g} m above ground at {t_apo:.6g} s), so {p.name!r} "
            f"would open at apogee: check {p.parameter} (m above ground) and the "
            "altitude's unit and reference"
        )
    below = np.flatnonzero((t >= t_apo) & (h < at))
    if not below.size:
        raise ValueError(
            f"phase {p.name!r}: the log never descends below its deployment "
            f"altitude {at:g} m after apogee ({t_apo:g} s)"
        )
    i = int(below[0])
    if i == 0 or t[i - 1] < t_apo or not h[i - 1] >= at:
        return float(t[i])
    f = (h[i - 1] - at) / (h[i - 1] - h[i])
    return float(t[i - 1] + f * (t[i] - t[i - 1]))


# -- data gaps at phase changes -------------------------------------------------------


def sample_times(log, channels=None) -> np.ndarray:
    """Sorted times at which any (fitted, non-control) channel has a finite value."""
    chans = [ch for ch in log if ch.kind != "control"]
    chans = [ch for ch in chans if channels is None or ch.name in channels]
    ts = [ch.t[np.any(np.isfinite(ch.values), axis=1)] for ch in chans]
    ts = [t for t in ts if t.size]
    return np.unique(np.concatenate(ts)) if ts else np.zeros(0)


def gap_threshold(times: np.ndarray) -> float:
    """The shortest interval between samples counted as a data gap: five typical
    (median) sample intervals, at least 0.5 s."""
    dt = np.diff(times)
    dt = dt[dt > 0]
    return max(5.0 * float(np.median(dt)), 0.5) if dt.size else 0.5


def gap_around(times: np.ndarray, c: float, threshold: float):
    """`(start, end)` of the data gap holding time `c` (the last sample before `c`,
    the first at or after it), or None when the samples either side are closer than
    `threshold` or `c` lies outside the samples."""
    i = int(np.searchsorted(times, c, side="left"))
    if i == 0 or i >= times.size:
        return None
    a, b = float(times[i - 1]), float(times[i])
    return (a, b) if b - a > threshold else None


def _gap_entry(a, b, how) -> dict:
    return dict(start_s=a, end_s=b, length_s=b - a, change_std_s=(b - a) / math.sqrt(12),
                how=how)  # fmt: skip


def _place_log_changes_in_gaps(system, log):
    """`"log"` phases whose first labelled row follows a data gap: the change lies
    somewhere in the gap, not at its end. The change time goes to the gap's middle
    (uniform uncertainty: std length / sqrt(12)); returns `(system, gaps)`."""
    times = sample_times(log)
    thr = gap_threshold(times)
    gaps, moved = {}, {}
    for p in system.phases:
        if p.trigger != "log":
            continue
        g = gap_around(times, float(p.at), thr)
        if g is None or float(p.at) != g[1]:
            continue
        gaps[p.name] = _gap_entry(*g, "log")
        gaps[p.name]["label_s"] = float(p.at)
        moved[p.name] = 0.5 * (g[0] + g[1])
    return (system.with_phase_times(moved) if moved else system), gaps


def _event_gaps(system, log, changes, channels) -> dict:
    """Event-defined changes (apogee, altitude) that fall inside a data gap of the
    fitted channels."""
    times = sample_times(log, channels)
    thr = gap_threshold(times)
    out = {}
    for p in system.phases:
        if p.trigger in ("apogee", "altitude"):
            g = gap_around(times, changes[p.name], thr)
            if g is not None:
                out[p.name] = _gap_entry(*g, "event")
    return out


def _windows(system, changes, gaps) -> dict[str, tuple[float, float]]:
    """Per phase, the span of samples left out: `[change, change + exclude)`; for a
    change inside a data gap whose time rests on the gap alone (`"log"` phases), from
    the gap's start to its end plus `exclude` (the opening may have begun anywhere in
    it)."""
    out = {}
    for p in system.phases:
        c = changes[p.name]
        g = gaps.get(p.name)
        if g is not None and g["how"] == "log":
            out[p.name] = (min(c, g["start_s"]), max(c, g["end_s"]) + p.exclude)
        else:
            out[p.name] = (c, c + p.exclude)
    return out


def _record_span(system, log, changes, t0, t1, windows) -> tuple[float, float]:
    lo, hi = log.span()
    if t0 is None:  # after the first change's exclusion window (data left out anyway)
        first = min(system.phases, key=lambda p: changes[p.name])
        t0 = max(lo, windows[first.name][1])
    if t1 is None:
        t1 = hi
        labels = {p.label for p in system.phases}  # a later label: e.g. "landed"
        later = [t for lab, t in log.meta.get("phases", [])
                 if t > max(changes.values()) and lab not in labels]  # fmt: skip
        if later:
            t1 = min(t1, later[0])
        series = _altitude_series(log)
        if series is not None:
            t, h = series
            low = np.flatnonzero((t > t0) & (h < _LANDED_MARGIN))
            if low.size:
                t1 = min(t1, float(t[low[0]]))
    if not t1 > t0:
        raise ValueError(f"empty record span: t0 = {t0}, t1 = {t1} (check the time "
                         f"unit of the log: [time] unit in its channel map)")  # fmt: skip
    return float(t0), float(t1)


def _exclude(log, system, windows, channels):
    """The log with each phase's exclusion window made a gap in the fitted channels."""
    new = {}
    for name, ch in log.channels.items():
        if channels is not None and name not in channels:
            new[name] = ch
            continue
        v = np.array(ch.values, dtype=float)
        for p in system.phases:
            lo, hi = windows[p.name]
            if hi > lo:
                v[(ch.t >= lo) & (ch.t < hi)] = np.nan
        new[name] = dataclasses.replace(ch, values=v)
    return dataclasses.replace(log, channels=new)


def _check_phase_samples(log, system, changes, t0, t1, channels):
    names = [n for n in log.names() if channels is None or n in channels]
    names = [n for n in names if log[n].kind != "control"]
    order = [p.name for p in system.phases]
    for k, p in enumerate(system.phases):
        a = changes[p.name]
        b = changes[order[k + 1]] if k + 1 < len(order) else math.inf
        lo, hi = max(a, t0), min(b, t1)
        n = 0
        for nm in names:
            ch = log[nm]
            sel = (ch.t >= lo) & (ch.t <= hi) & np.any(np.isfinite(ch.values), axis=1)
            n += int(sel.sum())
        if n == 0:
            raise ValueError(
                f"phase {p.name!r} has no samples left in the fit: it spans "
                f"[{a:.6g}, {b:.6g}] s, the record [{t0:.6g}, {t1:.6g}] s and its "
                f"exclusion window {p.exclude:g} s; shorten exclude or widen the record"
            )


def _apogee_time(log) -> float | None:
    series = _altitude_series(log)
    if series is None or not series[0].size:
        return None
    return float(series[0][np.argmax(series[1])])


def _start_from_log(system, log, t0, changes, t_apo) -> np.ndarray:
    """Position and velocity at `t0` from straight-line fits to the first 3 s of the
    altitude (and GNSS position), the trigger clocks from the change times."""
    series = _altitude_series(log)
    if series is None:
        raise ValueError("no altitude or GNSS position channel to start the state from")
    t, h = series
    sel = (t >= t0) & (t <= t0 + 3.0)
    if sel.sum() < 2:
        sel = np.argsort(np.abs(t - t0))[:5]
    slope, icpt = np.polyfit(t[sel] - t0, h[sel], 1)
    pos, vel = np.array([0.0, 0.0, -icpt]), np.array([0.0, 0.0, -slope])
    for ch in log:
        if ch.kind == "position_ned":
            ok = np.all(np.isfinite(ch.values), axis=1) & (ch.t >= t0 - 1) & (
                ch.t <= t0 + 6.0)  # fmt: skip
            if ok.sum() >= 2:
                c = [np.polyfit(ch.t[ok] - t0, ch.values[ok, i], 1) for i in range(2)]
                pos[:2] = [c[0][1], c[1][1]]
                vel[:2] = [c[0][0], c[1][0]]
            break
    apo = None if t_apo is None else max(0.0, t0 - t_apo)
    clocks = {p.name: max(0.0, t0 - changes[p.name]) for p in system.phases
              if p.trigger == "altitude"}  # fmt: skip
    return np.asarray(
        system.initial_state(
            pos, velocity_ned=vel, t0=t0, time_since_apogee=apo, clocks=clocks
        )
    )


def descent_record(
    system: PointMassDescent,
    log,
    *,
    y0=None,
    t0: float | None = None,
    t1: float | None = None,
    channels: Sequence[str] | None = None,
    segments: int = 1,
    event_times: Mapping[str, float] | None = None,
) -> tuple[PointMassDescent, FitRecord, dict]:
    """A fit record of a descent system on an altimeter log.

    **Arguments:**

    - `system`: the [`PointMassDescent`][] (its `"log"` phases get their times here).
    - `log`: the `FlightLog` (with a phase column when a phase has trigger `"log"`).
    - `y0`: the initial state (default: from the log at `t0`).
    - `t0`, `t1`: the record span (default: from the end of the first phase change's
      exclusion window to the log's next phase after the last one, e.g. `landed`, or
      the first sample below 5 m above ground).
    - `channels`: the channels to fit (default all but controls).
    - `segments`: multiple-shooting segments.
    - `event_times`: `{phase: time (s)}` of apogee- or altitude-triggered phases to
      use instead of the log's own crossings (the crossings of a fitted model,
      [`fitted_change_times`][]; [`follow_fitted_changes`][] refits with them).

    A `"log"` phase whose first labelled row follows a data gap changes somewhere in
    the gap: its time goes to the gap's middle, and the samples from the gap's start
    to its end plus `exclude` are left out (see `info["gaps"]`).

    **Returns:** `(system, record, info)`; `info` has `changes` (phase change times,
    s), `log_changes` (the log's own), `gaps` (per phase whose change lies in a data
    gap: `start_s`, `end_s`, `length_s`, `change_std_s`), `windows` (the spans left
    out), `t0`, `t1`, `excluded` (samples left out per channel) and `plausibility`
    (the log's sink rates against free fall and the stated drag areas).

    **Raises:** `ValueError` naming the phase or label: a `"log"` phase missing from
    the log's phase column, overlapping phases, a deployment altitude at or above the
    log's apogee, a phase with no samples left.
    """
    source = log
    system = bind_log_phases(system, log)
    system, gaps = _place_log_changes_in_gaps(system, log)
    log_changes = phase_change_times(system, log)
    changes = dict(log_changes)
    for name, t in (event_times or {}).items():
        k = system.phase_names().index(name)
        if system.phases[k].trigger not in ("apogee", "altitude"):
            raise ValueError(f"event_times: phase {name!r} is not event-triggered")
        changes[name] = float(t)
    gaps.update(_event_gaps(system, log, changes, channels))
    windows = _windows(system, changes, gaps)
    t0, t1 = _record_span(system, log, changes, t0, t1, windows)
    t_apo = _apogee_time(log)
    log = log.restrict(t0, t1)
    if y0 is None:
        y0 = _start_from_log(system, log, t0, changes, t_apo)
    before = {n: int(np.isfinite(log[n].values).any(axis=1).sum()) for n in log.names()}
    log = _exclude(log, system, windows, channels)
    excluded = {n: before[n] - int(np.isfinite(log[n].values).any(axis=1).sum())
                for n in log.names()}  # fmt: skip
    _check_phase_samples(log, system, changes, t0, t1, channels)
    rec = FitRecord(log=log, y0=np.asarray(y0), t0=t0, t1=t1, channels=channels,
                    segments=segments)  # fmt: skip
    info = dict(changes=changes, log_changes=log_changes, gaps=gaps, windows=windows,
                t0=t0, t1=t1, excluded=excluded, source_log=source,
                options=dict(channels=channels, segments=segments))  # fmt: skip
    info["plausibility"] = log_plausibility(system, source, info, channels)
    return system, rec, info


def fitted_change_times(system: PointMassDescent, y0, t0: float, t1: float) -> dict:
    """The change times of the event-triggered phases (apogee, deployment altitude)
    on the model's own trajectory from `y0` at `t0`: each trigger clock runs at rate
    1 once its event lies behind, so the event happened `clock(t1)` before `t1`.

    **Returns:** `{phase: time (s)}`; None for a phase the model does not reach by
    `t1`.
    """
    from ..analysis._simulate import simulate

    apogee, clocks = system._clock_layout()
    if apogee is None and not clocks:
        return {}
    tr = simulate(system, jnp.asarray(y0, float), t0, t1, ts=jnp.asarray([t0, t1]),
                  stop_at_ground=False)  # fmt: skip
    if not bool(tr.success):
        raise ValueError(f"the fitted descent could not be simulated ({tr.result})")
    y1 = np.asarray(tr.ys)[-1]
    return _changes_from_clocks(system, y1, t1)


def _changes_from_clocks(system, y_end, t_end) -> dict:
    apogee, clocks = system._clock_layout()
    out = {}
    for k, p in enumerate(system.phases):
        if p.trigger == "apogee":
            c = float(y_end[apogee])
            out[p.name] = t_end - c + float(p.at) if c > 1e-3 else None
        elif p.trigger == "altitude":
            c = float(y_end[clocks[k]])
            out[p.name] = t_end - c if c > 1e-3 else None
    return out


def _moved(info, new) -> bool:
    """Would the new event times leave out other samples than the record's?"""
    times = sample_times(info["source_log"], info["options"]["channels"])
    for name, t in new.items():
        if t is None:
            continue
        old = info["changes"][name]
        ex = info["windows"][name][1] - info["windows"][name][0]
        for lo, hi in (sorted((old, t)), sorted((old + ex, t + ex))):
            if np.any((times >= lo) & (times < hi)):
                return True
    return False


def follow_fitted_changes(result, record: FitRecord, info: dict, run_fit,
                          max_refits: int = 2):  # fmt: skip
    """Make the event-triggered change times, and the samples left out after them,
    those of the fitted model rather than of the log's crossing of the start values.

    After a fit, the fitted model's crossings ([`fitted_change_times`][]) are compared
    with the record's: when they would leave out other samples, the record is rebuilt
    with them (same span, the fitted start state) and `run_fit(system, record)` refits
    from the fitted values, at most `max_refits` times.

    **Returns:** `(result, record, info)`; `info["change_source"]` says per phase where
    its time comes from, `info["refits"]` how many refits were made and
    `info["unsettled"]` the phases whose time still moved after the last.
    """
    info = dict(info)
    plaus = info.get("plausibility")
    refits = 0
    while True:
        new = fitted_change_times(result.system, result.y0s[0], info["t0"], info["t1"])
        moved = _moved(info, new)
        if not moved or refits >= max_refits:
            break
        system, record, info = descent_record(
            result.system, info["source_log"], y0=np.asarray(result.y0s[0]),
            t0=info["t0"], t1=info["t1"], event_times={k: v for k, v in new.items()
                                                       if v is not None},
            **info["options"])  # fmt: skip
        info["plausibility"] = plaus
        result = run_fit(system, record)
        refits += 1
    info["refits"] = refits
    info["unsettled"] = (
        sorted(k for k, v in new.items() if v is not None) if moved else []
    )
    info["fitted_changes"] = new
    info["changes"] = {
        **info["changes"],
        **{k: v for k, v in new.items() if v is not None},
    }
    for p in result.system.phases:  # a free phase time: the fitted one
        if p.trigger in ("time", "log") and p.parameter in result.names:
            info["changes"][p.name] = float(result.value(p.parameter))
    info["change_source"] = _change_sources(result.system, info, result.names)
    return result, record, info


def _change_sources(system, info, free=()) -> dict:
    out = {}
    for p in system.phases:
        if p.trigger in ("apogee", "altitude"):
            out[p.name] = "fitted model"
        elif p.parameter in free:
            out[p.name] = f"fitted ({p.parameter} free)"
        elif p.name in info["gaps"]:
            out[p.name] = "middle of a data gap"
        else:
            out[p.name] = "log phase column" if p.trigger == "log" else "given time"
    return out


def predict_landing(
    system: PointMassDescent,
    y0,
    t0: float,
    names: Sequence[str] = (),
    mean=None,
    covariance=None,
    *,
    samples: int = 200,
    seed: int = 0,
    t_max: float = 3600.0,
) -> dict:
    """Landing time, point and speed with their spread, by Monte Carlo over the
    parameters' covariance (one ensemble simulation to the ground).

    **Arguments:**

    - `system`, `y0`, `t0`: the fitted system and its state at `t0`.
    - `names`, `mean`, `covariance`: the uncertain parameters (e.g. a fit's free
      system parameters with their coloured-noise corrected covariance); none: the
      nominal landing only. Initial-state names (`"y0[i]"`) index the state.
    - `samples`, `seed`: Monte Carlo size and seed.
    - `t_max`: the latest landing time looked for (s).

    **Returns:** a dict with `nominal` (`t`, `north`, `east`, `speed` (ground speed),
    `sink_rate`, at the landing, and `<phase>.change_s` of each event-triggered
    phase, read off its trigger clock), `mean`, `std`, `p05`, `p95` of each,
    `samples`, `failed` (members that did not land) and `fixed`: the parameters and
    initial-state entries held at their values, and so not in the spread (those of
    phases fully open before `t0` left out: they no longer act).
    """
    names = list(names)
    rng = np.random.default_rng(seed)
    y0 = np.asarray(y0, dtype=float)
    if names:
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(covariance, dtype=float)
        w, V = np.linalg.eigh(0.5 * (cov + cov.T))
        draws = mean + (rng.standard_normal((samples, len(names))) * np.sqrt(
            np.clip(w, 0, None))) @ V.T  # fmt: skip
    else:
        draws = np.zeros((1, 0))
    draws = np.vstack([mean[None, :] if names else draws[:1], draws])
    sys_names = [n for n in names if not n.startswith("y0")]
    cols = [i for i, n in enumerate(names) if not n.startswith("y0")]
    y0s = np.repeat(y0[None, :], draws.shape[0], axis=0)
    for i, n in enumerate(names):
        if n.startswith("y0["):
            y0s[:, int(n[3:-1])] = draws[:, i]
    pos = set(system.positive_parameters())
    bad = np.zeros(draws.shape[0], bool)
    for j, n in zip(cols, sys_names, strict=True):
        if n in pos:
            bad |= draws[:, j] <= 0
    draws[bad] = draws[0]
    sysb = batch_parameters(system, sys_names, draws[:, cols]) if sys_names else None
    if sysb is None:
        masses = np.full((draws.shape[0], 1), float(system.mass))
        sysb = batch_parameters(system, ["mass"], masses)
    ts = jnp.asarray([t0, t0 + t_max])
    tr = simulate_ensemble(sysb, jnp.asarray(y0s), t0, t0 + t_max, ts=ts,
                           max_steps=200_000)  # fmt: skip
    land = np.asarray(tr.impacted) & np.asarray(tr.success) & ~bad
    ye = np.asarray(tr.y_end)
    q = dict(t=np.asarray(tr.t_end), north=ye[:, 0], east=ye[:, 1],
             speed=np.linalg.norm(ye[:, 3:6], axis=1), sink_rate=ye[:, 5])  # fmt: skip
    q.update(
        _ensemble_changes(system, ye, np.asarray(tr.t_end), sys_names, draws[:, cols])
    )
    out = {"nominal": {k: float(v[0]) for k, v in q.items()}, "samples": int(samples),
           "failed": int((~land[1:]).sum()),
           "fixed": fixed_parameters(system, names, y0, t0)}  # fmt: skip
    for stat, fn in (("mean", np.mean), ("std", np.std),
                     ("p05", lambda x: np.percentile(x, 5)),
                     ("p95", lambda x: np.percentile(x, 95))):  # fmt: skip
        ok = land[1:]
        out[stat] = {k: float(fn(v[1:][ok])) if ok.any() else math.nan
                     for k, v in q.items()}  # fmt: skip
    return out


def _ensemble_changes(system, ye, t_end, sys_names, values) -> dict:
    """Per event-triggered phase, its change time in every member (clock at the end)."""
    apogee, clocks = system._clock_layout()
    out = {}
    for k, p in enumerate(system.phases):
        if p.trigger == "apogee":
            delay = np.full(t_end.shape, float(p.at))
            if p.parameter in sys_names:
                delay = values[:, sys_names.index(p.parameter)]
            out[f"{p.name}.change_s"] = t_end - ye[:, apogee] + delay
        elif p.trigger == "altitude":
            out[f"{p.name}.change_s"] = t_end - ye[:, clocks[k]]
    return out


def _opened_before(system, p, k, y0, t0) -> bool:
    apogee, clocks = system._clock_layout()
    if p.trigger in ("time", "log"):
        return float(p.at) + float(p.t_fill) <= t0
    if p.trigger == "apogee":
        return float(y0[apogee]) - float(p.at) >= float(p.t_fill)
    return float(y0[clocks[k]]) >= float(p.t_fill)


def fixed_parameters(system: PointMassDescent, names, y0, t0) -> list[str]:
    """The system parameters and initial-state entries not among `names` (so not in
    a spread drawn over them), leaving out those of phases fully open before `t0`
    and the body's drag area once the first phase is (they no longer act)."""
    drawn = set(names)
    idle = set()
    for k, p in enumerate(system.phases):
        if _opened_before(system, p, k, np.asarray(y0), t0):
            idle |= {f"{p.name}.t_fill", p.parameter}
            if k == 0:
                idle.add("body.CdS")
    out = [n for n in system.parameter_refs() if n not in drawn and n not in idle]
    states = system.state_names()[:6]
    out += [f"y0[{i}] ({states[i].split(' ')[0]})" for i in range(6)
            if f"y0[{i}]" not in drawn]  # fmt: skip
    return out


def _wind_words(system) -> str:
    names = [n for n in system.parameter_refs() if n.startswith("wind.")]
    vals = np.asarray(system.get_parameters(names), float).reshape(-1) if names else []
    speeds = [v for n, v in zip(names, vals, strict=True) if "speed" in n]
    if not names or (speeds and all(v == 0 for v in speeds)):
        return "wind fixed at 0 m/s"
    return "wind fixed at " + ", ".join(
        f"{n} = {v:g}" for n, v in zip(names, vals, strict=True)
    )


def horizontal_determined(system, record, names) -> dict:
    """Whether the data determine the landing's horizontal position: a horizontal
    channel (GNSS position or velocity) was fitted, or the wind and the start position
    are in the spread. Otherwise it is the fixed wind's drift alone."""
    log = getattr(record, "log", None)
    if log is not None and _horizontal_channels(log, getattr(record, "channels", None)):
        return dict(determined=True, reason="a horizontal channel was fitted")
    if any(n.startswith("wind.") for n in names):
        return dict(determined=True, reason="the wind is in the spread")
    return dict(determined=False,
                reason=f"not determined ({_wind_words(system)}, no horizontal "
                       "channel fitted)")  # fmt: skip


def _horizontal_channels(log, channels) -> list[str]:
    return [ch.name for ch in log if (channels is None or ch.name in channels)
            and ch.kind in ("position_ned", "velocity_ned")]  # fmt: skip


def descent_report(result, info: dict, record: FitRecord) -> list[str]:
    """Identifiability notes for a descent fit, in words.

    - wind parameters without a horizontal channel (GNSS): a steady horizontal drift
      leaves the sink rate unchanged, so a vertical-only log cannot see the wind; and,
      the other way round, a fixed wind is harmless to the drag areas there;
    - each phase's fitted span against the time to reach steady descent
      (`3 v_t / g`, from the fitted drag area at the phase's lowest altitude): a phase
      that never got there has a drag area informed by its deceleration only,
      correlated with its inflation time and the mass;
    (the fit's own identifiability warnings are the fit's: `result.uncertainty`).

    **Arguments:** `result` (a `FitResult`), `info` and `record` of
    [`descent_record`][].

    **Returns:** the notes (strings).
    """
    system = result.system
    notes = []
    wind_free = [n for n in result.names if n.startswith("wind.")]
    if not _horizontal_channels(record.log, record.channels):
        if wind_free:
            notes.append(
                f"{wind_free} free, but the fitted channels are vertical only: a steady "
                "horizontal drift leaves the sink rate unchanged, so the wind is not "
                "identifiable here (fix it, or fit a GNSS position channel too)"
            )
        else:
            notes.append(
                "vertical-only channels: the drag areas do not depend on a steady wind "
                "(the mass drifts with it), only on wind shear through transients"
            )
    changes = info["changes"]
    order = [p.name for p in system.phases]
    series = _altitude_series(record.log)
    for k, p in enumerate(system.phases):
        a = max(
            info.get("windows", {}).get(p.name, (0, changes[p.name] + p.exclude))[1],
            info["t0"],
        )
        b = min(changes[order[k + 1]] if k + 1 < len(order) else math.inf, info["t1"])
        if series is None or not b > a:
            continue
        t, h = series
        sel = (t >= a) & (t <= b)
        if not sel.any():
            continue
        h_low = float(np.min(h[sel]))
        rho = float(system.atmosphere.density(h_low))
        vt = float(terminal_velocity(system.mass, system.g, rho, p.CdS))
        t_ss = 3.0 * vt / float(system.g)
        if b - a < t_ss + float(p.t_fill):
            notes.append(
                f"phase {p.name!r}: fitted over {b - a:.1f} s, shorter than the "
                f"{t_ss + float(p.t_fill):.1f} s it needs to reach steady descent "
                f"(3 v_t / g with v_t = {vt:.1f} m/s, plus t_fill): {p.name}.CdS is "
                "informed by the deceleration only (correlated with t_fill and mass)"
            )
    return notes


def _state_index(system, name: str) -> int | None:
    if name.startswith("y0[") and name.endswith("]"):
        return int(name[3:-1])
    if name.startswith("y0."):
        for i, s in enumerate(system.state_names()):
            if s.split(" ")[0] == name[3:]:
                return i
    return None


def landing_from_fit(result, record: FitRecord, *, samples: int = 200, seed: int = 0,
                     extra_sigma=None):  # fmt: skip
    """[`predict_landing`][] from a fit: the fitted system and start, the free system
    parameters and initial-state entries with the coloured-noise corrected
    covariance (plain where the correction is unavailable).

    `extra_sigma`: `{name: standard deviation}` of further, independent uncertain
    system parameters that the fit did not free (the wind of a vertical-only log:
    `{"wind.speed": 2.0, "wind.direction_deg": 30.0}`), drawn about their values."""
    system = result.system
    u = result.uncertainty
    names, idx = [], []
    for i, n in enumerate(result.names):
        if n in system.parameter_refs() or _state_index(system, n) is not None:
            names.append(n)
            idx.append(i)
    y0 = np.asarray(result.y0s[0], dtype=float)
    mean = np.asarray(result.values)[idx]
    cov = None
    if u is not None and idx:
        c = u.covariance_coloured if u.covariance_coloured is not None else u.covariance
        cov = np.asarray(c)[np.ix_(idx, idx)]
    if cov is None or not np.all(np.isfinite(cov)):
        names, mean, cov = [], None, None
    ynames = [(n, _state_index(system, n)) for n in names]
    names = [f"y0[{j}]" if j is not None else n for n, j in ynames]
    if extra_sigma:
        extra = [n for n in extra_sigma if n not in names]
        sig = np.array([float(extra_sigma[n]) for n in extra])
        k = len(names)
        big = np.zeros((k + len(extra),) * 2)
        if k:
            big[:k, :k] = cov
        big[k:, k:] = np.diag(sig**2)
        mean = np.concatenate([mean if k else np.zeros(0),
                               np.asarray(system.get_parameters(extra))])  # fmt: skip
        names, cov = names + extra, big
    res = predict_landing(system, y0, record.t0, names, mean, cov, samples=samples,
                          seed=seed)  # fmt: skip
    res["horizontal"] = horizontal_determined(system, record, names)
    if not res["horizontal"]["determined"]:
        for stat in ("mean", "std", "p05", "p95"):
            res[stat]["north"] = res[stat]["east"] = None
    return res


def _gap_sigma(result, info) -> dict:
    """The change-time uncertainty of `"log"` phases placed in a data gap (when their
    time is not free): drawn in the landing spread."""
    return {f"{n}.time": g["change_std_s"] for n, g in info.get("gaps", {}).items()
            if g["how"] == "log" and f"{n}.time" not in result.names}  # fmt: skip


def _phase_rows(result, info, landing) -> dict:
    u = result.uncertainty
    rows = {}
    for p in result.system.phases:
        row = {"change_s": info["changes"][p.name], "trigger": p.trigger,
               "change_from": info.get("change_source", {}).get(p.name),
               "CdS": float(p.CdS), "exclude_s": p.exclude,
               "excluded_span_s": list(info["windows"][p.name])}  # fmt: skip
        std = landing["std"].get(f"{p.name}.change_s")
        if p.name in info.get("gaps", {}) and info["gaps"][p.name]["how"] == "log":
            std = info["gaps"][p.name]["change_std_s"]
        row["change_std_s"] = std
        if p.name in info.get("log_changes", {}) and p.trigger in ("apogee", "altitude"):
            row["log_crossing_s"] = info["log_changes"][p.name]
        name = f"{p.name}.CdS"
        if name in result.names and u is not None:
            i = result.names.index(name)
            row.update(std=float(u.std[i]), std_coloured=float(u.std_coloured[i]))
        rows[p.name] = row
    return rows


def descent_summary(result, record: FitRecord, info: dict, *, samples: int = 200) -> dict:
    """Everything `descent.json` holds: per phase its change time (where it comes
    from, its uncertainty, the span left out) and drag area with plain and coloured
    standard errors; the identifiability notes; the landing prediction with the
    parameters its spread leaves out; the plausibility `warnings` and `misfit`
    findings (`kitejax.identify._descent_checks.descent_checks`) and `status`
    (`"misfit"` when there is one, else `"ok"`).

    Without [`follow_fitted_changes`][] first, the fitted model's event change
    times are still read and reported, and a warning says when the samples left out
    follow the log's crossing instead."""
    if "fitted_changes" not in info and "source_log" in info:
        info = _read_fitted_changes(result, info)
    notes = descent_report(result, info, record)
    landing = landing_from_fit(result, record, samples=samples,
                               extra_sigma=_gap_sigma(result, info) or None)  # fmt: skip
    checks = descent_checks(result, info, landing)
    gaps = {k: {kk: vv for kk, vv in g.items()} for k, g in info.get("gaps", {}).items()}
    return dict(status="misfit" if checks["misfit"] else "ok",
                misfit=checks["misfit"], warnings=checks["warnings"],
                phases=_phase_rows(result, info, landing), t0=info["t0"],
                t1=info["t1"], gaps=gaps, refits=info.get("refits", 0), notes=notes,
                excluded_samples=info["excluded"], landing=landing,
                fixed_parameters=landing["fixed"])  # fmt: skip


def _read_fitted_changes(result, info) -> dict:
    """`info` with the fitted model's event change times (no refit): phases whose
    samples left out would differ are `unsettled`."""
    info = dict(info)
    new = fitted_change_times(result.system, result.y0s[0], info["t0"], info["t1"])
    info["unsettled"] = [
        k for k in new if new[k] is not None and _moved(info, {k: new[k]})
    ]
    info["record_changes"] = {k: info["changes"][k] for k in info["unsettled"]}
    info["refits"] = 0
    info["fitted_changes"] = new
    info["changes"] = {
        **info["changes"],
        **{k: v for k, v in new.items() if v is not None},
    }
    info["change_source"] = _change_sources(result.system, info, result.names)
    return info


def _pm(x, s, fmt) -> str:
    if s is None:
        return f"{x:{fmt}}"
    return f"{x:{fmt}} +- {s:.2g}" if 0 < abs(s) < 0.1 else f"{x:{fmt}} +- {s:{fmt}}"


def landing_lines(landing: dict) -> list[str]:
    """The landing prediction in words: time, point (or why it is not determined),
    sink rate, and the parameters its spread leaves out."""
    L, s = landing["nominal"], landing["std"]
    hz = landing.get("horizontal", {"determined": True})
    if hz["determined"]:
        where = (f"north {_pm(L['north'], s['north'], '.0f')} m, east "
                 f"{_pm(L['east'], s['east'], '.0f')} m")  # fmt: skip
    else:
        where = f"horizontal position {hz['reason']}"
    first = (f"landing: t = {_pm(L['t'], s['t'], '.1f')} s, {where}, sink rate "
             f"{_pm(L['sink_rate'], s['sink_rate'], '.2f')} m/s, ground speed "
             f"{L['speed']:.2f} m/s ({landing['samples']} samples)")  # fmt: skip
    fixed = landing.get("fixed", [])
    second = ("landing spread: fixed, so not in it: " + ", ".join(fixed)) if fixed else (
        "landing spread: every parameter is in it")  # fmt: skip
    return [first, second]


def write_descent_summary(
    result, record: FitRecord, info: dict, out_dir, *, plots=True, samples=200
) -> dict[str, str]:
    """Write `descent.json` ([`descent_summary`][]) and `descent.png`; print the
    notes, warnings, misfit findings and the landing prediction. The summary's
    `status` and `misfit` also go into `info` (`info["status"]`,
    `info["misfit"]`) for the caller's exit code.

    **Returns:** label -> path of the files written.
    """
    import json
    import os

    from .._atomic import atomic_savefig, atomic_write_text

    summary = descent_summary(result, record, info, samples=samples)
    info["status"], info["misfit"] = summary["status"], summary["misfit"]
    for n in summary["notes"]:
        print(f"note: {n}")
    for w in summary["warnings"]:
        print(f"warning: {w}")
    for line in landing_lines(summary["landing"]):
        print(line)
    for m in summary["misfit"]:
        print(f"misfit: {m}")
    os.makedirs(out_dir, exist_ok=True)
    paths = {"descent.json": os.path.join(out_dir, "descent.json")}
    atomic_write_text(paths["descent.json"], json.dumps(summary, indent=2) + "\n")
    if plots:
        paths["descent.png"] = os.path.join(out_dir, "descent.png")
        fig = descent_figure(result, record, info)
        atomic_savefig(fig, paths["descent.png"], dpi=110)
        import matplotlib.pyplot as plt

        plt.close(fig)
    return paths


def _drag_area_note(result, p) -> str:
    """`"drogue: C_D S = 0.47 +- 0.01 m^2"`: a phase's fitted drag area (with its
    standard error when it was fitted)."""
    name, u = f"{p.name}.CdS", result.uncertainty
    std = ""
    if name in result.names and u is not None:
        std = f" +- {float(u.std_coloured[result.names.index(name)]):.2g}"
    elif name not in result.names:
        std = " (held)"
    return f"{p.name}: C_D S = {float(p.CdS):.3g}{std} m^2"


def _descent_xlim(series, t0: float, t1: float) -> tuple[float, float]:
    """Time axis from the launch (t = 0) or the log's first sample, whichever is
    later, or the fit's start if that is earlier, to the end of the fit."""
    lo = min(t0, 0.0)
    if series is not None and series[0].size:
        lo = max(lo, float(series[0][0]))
    lo = min(lo, t0)
    pad = 0.02 * (t1 - lo)
    return lo - pad, t1 + pad


def _annotate_phases(ax, result, info, xlim: tuple[float, float]) -> None:
    """Per phase: the change time, the span left out, and the fitted drag area
    written over the visible part of its phase."""
    phases = list(result.system.phases)
    starts = [info["changes"][p.name] for p in phases]
    labelled = False
    for i, p in enumerate(phases):
        c = starts[i]
        lo, hi = info["windows"][p.name]
        for a in ax:
            a.axvline(c, color="k", lw=0.6, ls="--")
            if hi > lo:
                a.axvspan(lo, hi, color="r", alpha=0.12, lw=0,
                          label=None if labelled else "left out")  # fmt: skip
        labelled = labelled or hi > lo
        end = min(starts[i + 1] if i + 1 < len(phases) else xlim[1], xlim[1])
        mid = 0.5 * (max(c, xlim[0]) + end)
        box = dict(boxstyle="round", fc="w", ec="0.7")
        ax[2].annotate(_drag_area_note(result, p), (mid, float(p.CdS)),
                       textcoords="offset points", xytext=(0, 6), ha="center",
                       fontsize=8, bbox=box)  # fmt: skip


def descent_figure(result, record: FitRecord, info: dict):
    """Altitude and sink rate against time: the log, the fitted model, the phase
    changes and the spans left out after each; the model's drag area with the fitted
    value of each phase written on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogFormatter

    from .._figures import TIME_LABEL, record_title
    from ..analysis._simulate import simulate

    system = result.system
    t0, t1 = info["t0"], info["t1"]
    ts = jnp.linspace(t0, t1, 1200)
    tr = simulate(system, jnp.asarray(result.y0s[0]), t0, t1, ts=ts,
                  stop_at_ground=False, throw=False)  # fmt: skip
    out = tr.outputs(system)
    t = np.asarray(ts)
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    series = _altitude_series(record.log)
    if series is not None:
        tl, hl = series
        ax[0].plot(tl, hl, ".", ms=2, color="0.5", label="log")
        dt = np.diff(tl)
        ok = dt > 0
        k = max(1, int(round(3.0 / np.median(dt[ok]))))
        ax[1].plot(0.5 * (tl[k:] + tl[:-k]), -(hl[k:] - hl[:-k]) / (tl[k:] - tl[:-k]),
                   ".", ms=2, color="0.5", label="log (3 s difference)")  # fmt: skip
    ax[0].plot(t, np.asarray(out["altitude"]), "C0", label="fitted model")
    ax[1].plot(t, np.asarray(out["sink_rate"]), "C0", label="fitted model")
    ax[2].plot(t, np.asarray(out["drag_area"]), "C1", label="fitted model")
    xlim = _descent_xlim(series, t0, t1)
    _annotate_phases(ax, result, info, xlim)
    ax[0].set_ylabel("altitude above ground h (m)")
    ax[1].set_ylabel("sink rate (m/s)")
    ax[1].set_ylim(0, 1.3 * float(np.nanmax(np.asarray(out["sink_rate"]))))
    ax[2].set_ylabel("drag area C_D S (m^2)")
    ax[2].set_yscale("log")
    ax[2].yaxis.set_major_formatter(LogFormatter())  # 0.5, 1, 2: plain numbers
    ax[2].yaxis.set_minor_formatter(LogFormatter(minor_thresholds=(2, 0.4)))
    ax[2].set_xlabel(TIME_LABEL)
    ax[2].set_xlim(*xlim)
    for a, where in zip(ax, ("upper right", "upper right", "lower right"), strict=True):
        a.legend(loc=where, fontsize=8)
        a.grid(alpha=0.3)
    fig.suptitle(f"{record_title(record.log.source, 0)}\npoint-mass descent fit "
                 "(dashed: phase changes; red: left out after each)")  # fmt: skip
    fig.tight_layout()
    return fig
