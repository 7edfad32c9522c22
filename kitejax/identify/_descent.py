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
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from ..analysis._ensemble import batch_parameters, simulate_ensemble
from ..physics._descent import terminal_velocity
from ..systems._descent import PointMassDescent
from ._records import FitRecord

__all__ = [
    "bind_log_phases",
    "descent_figure",
    "descent_record",
    "descent_report",
    "landing_from_fit",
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
    from the log (apogee: its highest altitude sample; a deployment altitude: the first
    sample below it after apogee)."""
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
        t, h = series
        if p.trigger == "apogee":
            out[p.name] = t_apo + at
            continue
        below = np.flatnonzero((t >= t_apo) & (h < at))
        if not below.size:
            raise ValueError(
                f"phase {p.name!r}: the log never descends below its deployment "
                f"altitude {at:g} m after apogee ({t_apo:g} s)"
            )
        out[p.name] = float(t[below[0]])
    return out


def _record_span(system, log, changes, t0, t1) -> tuple[float, float]:
    lo, hi = log.span()
    if t0 is None:  # after the first change's exclusion window (data left out anyway)
        first = min(system.phases, key=lambda p: changes[p.name])
        t0 = max(lo, changes[first.name] + first.exclude)
    if t1 is None:
        t1 = hi
        labels = {p.label for p in system.phases if p.trigger == "log"}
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
        raise ValueError(f"empty record span: t0 = {t0}, t1 = {t1}")
    return float(t0), float(t1)


def _exclude(log, system, changes, channels):
    """The log with each phase's exclusion window made a gap in the fitted channels."""
    new = {}
    for name, ch in log.channels.items():
        if channels is not None and name not in channels:
            new[name] = ch
            continue
        v = np.array(ch.values, dtype=float)
        for p in system.phases:
            c = changes[p.name]
            v[(ch.t >= c) & (ch.t < c + p.exclude)] = np.nan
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

    **Returns:** `(system, record, info)`; `info` has `changes` (phase change times,
    s), `t0`, `t1` and `excluded` (samples left out per channel).

    **Raises:** `ValueError` naming the phase or label: a `"log"` phase missing from
    the log's phase column, overlapping phases, a phase with no samples left.
    """
    system = bind_log_phases(system, log)
    changes = phase_change_times(system, log)
    t0, t1 = _record_span(system, log, changes, t0, t1)
    t_apo = _apogee_time(log)
    log = log.restrict(t0, t1)
    if y0 is None:
        y0 = _start_from_log(system, log, t0, changes, t_apo)
    before = {n: int(np.isfinite(log[n].values).any(axis=1).sum()) for n in log.names()}
    log = _exclude(log, system, changes, channels)
    excluded = {n: before[n] - int(np.isfinite(log[n].values).any(axis=1).sum())
                for n in log.names()}  # fmt: skip
    _check_phase_samples(log, system, changes, t0, t1, channels)
    rec = FitRecord(log=log, y0=np.asarray(y0), t0=t0, t1=t1, channels=channels,
                    segments=segments)  # fmt: skip
    return system, rec, dict(changes=changes, t0=t0, t1=t1, excluded=excluded)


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
    `sink_rate`, at the landing), `mean`, `std`,
    `p05`, `p95` of each, `samples`, `failed` (members that did not land).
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
    out = {"nominal": {k: float(v[0]) for k, v in q.items()}, "samples": int(samples),
           "failed": int((~land[1:]).sum())}  # fmt: skip
    for stat, fn in (("mean", np.mean), ("std", np.std),
                     ("p05", lambda x: np.percentile(x, 5)),
                     ("p95", lambda x: np.percentile(x, 95))):  # fmt: skip
        ok = land[1:]
        out[stat] = {k: float(fn(v[1:][ok])) if ok.any() else math.nan
                     for k, v in q.items()}  # fmt: skip
    return out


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
    - the fit's own identifiability warnings (poorly identifiable combinations, high
      correlations).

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
        a = max(changes[p.name] + p.exclude, info["t0"])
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
    u = getattr(result, "uncertainty", None)
    if u is not None:
        notes += [f"identify: {w}" for w in u.warnings]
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
    return predict_landing(system, y0, record.t0, names, mean, cov, samples=samples,
                           seed=seed)  # fmt: skip


def write_descent_summary(
    result, record: FitRecord, info: dict, out_dir, *, plots=True, samples=200
) -> dict[str, str]:
    """Write `descent.json` (phase change times, drag areas with plain and coloured
    standard errors, identifiability notes, the landing prediction) and
    `descent.png`; print the notes and the landing prediction.

    **Returns:** label -> path of the files written.
    """
    import json
    import os

    from .._atomic import atomic_savefig, atomic_write_text

    notes = descent_report(result, info, record)
    landing = landing_from_fit(result, record, samples=samples)
    u = result.uncertainty
    phases = {}
    for p in result.system.phases:
        row = {"change_s": info["changes"][p.name], "trigger": p.trigger,
               "CdS": float(p.CdS), "exclude_s": p.exclude}  # fmt: skip
        name = f"{p.name}.CdS"
        if name in result.names and u is not None:
            i = result.names.index(name)
            row.update(std=float(u.std[i]), std_coloured=float(u.std_coloured[i]))
        phases[p.name] = row
    summary = dict(phases=phases, t0=info["t0"], t1=info["t1"], notes=notes,
                   excluded_samples=info["excluded"], landing=landing)  # fmt: skip
    os.makedirs(out_dir, exist_ok=True)
    paths = {"descent.json": os.path.join(out_dir, "descent.json")}
    atomic_write_text(paths["descent.json"], json.dumps(summary, indent=2) + "\n")
    for n in notes:
        print(f"note: {n}")
    L, s = landing["nominal"], landing["std"]
    print(f"landing: t = {L['t']:.1f} +- {s['t']:.1f} s, north {L['north']:.0f} +- "
          f"{s['north']:.0f} m, east {L['east']:.0f} +- {s['east']:.0f} m, sink rate "
          f"{L['sink_rate']:.2f} +- {s['sink_rate']:.2f} m/s, ground speed "
          f"{L['speed']:.2f} m/s ({landing['samples']} samples)")  # fmt: skip
    if plots:
        paths["descent.png"] = os.path.join(out_dir, "descent.png")
        fig = descent_figure(result, record, info)
        atomic_savefig(fig, paths["descent.png"], dpi=110)
        import matplotlib.pyplot as plt

        plt.close(fig)
    return paths


def descent_figure(result, record: FitRecord, info: dict):
    """Altitude and sink rate against time: the log, the fitted model, the phase
    changes and the exclusion windows; the drag area of the model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    ax[2].plot(t, np.asarray(out["drag_area"]), "C1")
    for p in system.phases:
        c = info["changes"][p.name]
        for a in ax:
            a.axvline(c, color="k", lw=0.6, ls="--")
            if p.exclude > 0:
                a.axvspan(c, c + p.exclude, color="r", alpha=0.12)
        ax[2].annotate(p.name, (c, float(p.CdS)), textcoords="offset points",
                       xytext=(4, -12))  # fmt: skip
    ax[0].set_ylabel("height above ground (m)")
    ax[1].set_ylabel("sink rate (m/s)")
    ax[1].set_ylim(0, 1.3 * float(np.nanmax(np.asarray(out["sink_rate"]))))
    ax[2].set_ylabel("drag area C_D S (m^2)")
    ax[2].set_yscale("log")
    ax[2].set_xlabel("t (s)")
    for a in ax[:2]:
        a.legend(loc="upper right")
    fig.suptitle("point-mass descent fit (red: left out after each phase change)")
    fig.tight_layout()
    return fig
