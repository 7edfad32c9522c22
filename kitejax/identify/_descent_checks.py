"""Plausibility and honesty checks of a point-mass descent fit, in words.

Before the fit, from the log alone ([`log_plausibility`][]):

- the drop below apogee against free fall (no recovery device makes a mass fall
  faster than gravity alone: a log that does has a wrong altitude or time unit);
- each phase's steady sink rate in the log against the one its *stated* drag area
  gives (`sqrt(2 m g / (rho C_D S))`): a ratio near 3.28 is feet read as metres;
- where the log says the descent ended: its first sample below 5 m after apogee, its
  `landed` state, or an extrapolation of its last seconds; a log that ends steady far
  above the ground is an altitude above sea level read as height above ground.

After the fit ([`descent_checks`][]): data gaps at phase changes (with the
uncertainty they leave on the change time), event-triggered changes the fitted model
does not reach, the fitted drag areas against the stated ones, the predicted landing
against the log's, and free parameters of a phase that the phase is too short to
determine. Each finding is a `warning` or, where the model cannot explain the data,
a `misfit` (the command line's exit code 3).
"""

from __future__ import annotations

import math

import numpy as np

from ..physics._descent import terminal_velocity

__all__ = ["FEET", "descent_checks", "log_plausibility"]

FEET = 1.0 / 0.3048  # feet per metre: feet read as metres are 3.28 times too large
_RATIO = 2.0  # a sink rate off the stated drag area's by more than this is flagged
_CDS_RATIO = 4.0  # ... and a fitted drag area off the stated one by more than this
_LANDED = 5.0  # m: the log has landed once below this after apogee
_REL_STD = 0.3  # a free phase parameter with a larger relative standard error
_CORR = 0.95  # two parameters of one phase correlated beyond this


def _series(log):
    for kind, col, sign in (("altitude", 0, 1.0), ("position_ned", 2, -1.0)):
        for ch in log:
            if ch.kind == kind:
                ok = np.isfinite(ch.values[:, col])
                sigma = (
                    float(np.atleast_1d(ch.sigma)[col]) if ch.sigma is not None else 1.0
                )
                return ch.t[ok], sign * ch.values[ok, col], sigma
    return None


def _sink(t, h, seconds=2.0):
    """Sink rates from differences over about `seconds` (midpoint times, heights)."""
    dt = np.diff(t)
    dt = dt[dt > 0]
    if t.size < 3 or not dt.size:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    k = max(1, min(t.size - 1, int(round(seconds / float(np.median(dt))))))
    span = t[k:] - t[:-k]
    ok = span > 0
    v = -(h[k:] - h[:-k])[ok] / span[ok]
    return (0.5 * (t[k:] + t[:-k]))[ok], v, (0.5 * (h[k:] + h[:-k]))[ok]


def _unit_hint(r: float) -> str:
    if abs(r / FEET - 1.0) < 0.25:
        return " (3.28x: an altitude in feet declared as metres?)"
    if abs(r * FEET - 1.0) < 0.25:
        return " (1/3.28: an altitude in metres declared as feet?)"
    return ""


def _phase_sinks(system, log, info) -> dict:
    """Per phase, the log's steady sink rate (median over the second half of its span
    after the exclusion window) against the stated drag area's terminal velocity."""
    s = _series(log)
    out = {}
    if s is None:
        return out
    tm, v, hm = _sink(s[0], s[1])
    order = [p.name for p in system.phases]
    for k, p in enumerate(system.phases):
        a = max(info["windows"][p.name][1], info["t0"])
        nxt = info["changes"][order[k + 1]] if k + 1 < len(order) else math.inf
        b = min(nxt, info["t1"])
        sel = (tm >= 0.5 * (a + b)) & (tm <= b) & (hm > _LANDED)
        if sel.sum() < 3 or not float(p.CdS) > 0:
            continue
        h_mid = float(np.median(hm[sel]))
        rho = float(system.atmosphere.density(h_mid))
        v_st = float(terminal_velocity(system.mass, system.g, rho, p.CdS))
        v_log = float(np.median(v[sel]))
        out[p.name] = dict(sink_log=v_log, sink_stated=v_st, ratio=v_log / v_st,
                           height=h_mid, CdS_stated=float(p.CdS))  # fmt: skip
    return out


def _free_fall(system, log) -> dict | None:
    """The largest drop below a genuine apogee (one with a climb before it) beyond
    what free fall allows, or None when there is no such apogee."""
    s = _series(log)
    if s is None or s[0].size < 3:
        return None
    t, h, sigma = s
    i = int(np.argmax(h))
    if not t[i] - t[0] > 1.0:  # the log starts at (or after) its highest point
        return None
    after = t > t[i]
    drop = h[i] - h[after]
    ff = 0.5 * float(system.g) * (t[after] - t[i]) ** 2
    excess = drop - ff - (5.0 + 5.0 * sigma)
    if not excess.size or not np.max(excess) > 0:
        return None
    j = int(np.argmax(excess))
    return dict(t=float(t[after][j]), drop=float(drop[j]), free_fall=float(ff[j]),
                t_apogee=float(t[i]))  # fmt: skip


def _log_landing(log) -> dict | None:
    """Where the log says the descent ended: its first sample below 5 m after apogee,
    else its `landed` state, else an extrapolation of its last 5 s."""
    s = _series(log)
    if s is None or not s[0].size:
        return None
    t, h, _ = s
    i = int(np.argmax(h))
    low = np.flatnonzero((t > t[i]) & (h < _LANDED))
    if low.size:
        return dict(t=float(t[low[0]]), how="its first sample below 5 m")
    for lab, tl in log.meta.get("phases", []):
        if str(lab).lower() == "landed":
            return dict(t=float(tl), how="its 'landed' state")
    end = t > t[-1] - 5.0
    _, v, _ = _sink(t[end], h[end], seconds=1.0)
    v_end = float(np.median(v)) if v.size else 0.0
    if v_end > 0.5:
        return dict(t=float(t[-1] + h[-1] / v_end), how="its last 5 s extrapolated")
    return dict(t=float(t[-1]), how="its end")


def _steady_end(log) -> float | None:
    """The height at which the log's last 5 s hold steady (sink under 0.5 m/s), when
    that is more than 20 m above the ground; else None."""
    s = _series(log)
    if s is None or s[0].size < 3:
        return None
    t, h, _ = s
    end = t > t[-1] - 5.0
    _, v, _ = _sink(t[end], h[end], seconds=1.0)
    if not v.size or abs(float(np.median(v))) > 0.5:
        return None
    level = float(np.median(h[end]))
    return level if level > 20.0 else None


def log_plausibility(system, log, info: dict, channels=None) -> dict:
    """The log's descent against the physics and the stated phases (before a fit).

    **Arguments:** the start `system` (its stated drag areas), the whole `log`, the
    record's `info` (phase changes, windows, span) and the fitted `channels`.

    **Returns:** a dict with `phases` (per phase: `sink_log`, `sink_stated`, `ratio`,
    `height`, `CdS_stated`), `free_fall` (the worst drop beyond free fall, or None),
    `landing` (the log's end of descent: `t`, `how`) and `warnings` (strings).
    """
    del channels
    res = dict(phases=_phase_sinks(system, log, info), free_fall=_free_fall(system, log),
               landing=_log_landing(log), warnings=[], misfit=[])  # fmt: skip
    for name, r in res["phases"].items():
        if not 1.0 / _RATIO <= r["ratio"] <= _RATIO:
            res["warnings"].append(
                f"phase {name!r}: the log descends at {r['sink_log']:.1f} m/s near "
                f"{r['height']:.0f} m, {r['ratio']:.2f}x the {r['sink_stated']:.1f} m/s "
                f"that its stated drag area {r['CdS_stated']:.4g} m^2 gives"
                + _unit_hint(r["ratio"])
            )
    ff = res["free_fall"]
    if ff is not None:
        res["misfit"].append(
            f"the log falls faster than free fall: {ff['drop']:.0f} m below its apogee "
            f"{ff['t'] - ff['t_apogee']:.1f} s after it (t = {ff['t']:.2f} s), where "
            f"free fall gives {ff['free_fall']:.0f} m: check the altitude unit (feet "
            "declared as metres are 3.28x) and the time unit"
        )
    level = _steady_end(log)
    if level is not None:
        res["warnings"].append(
            f"the log ends steady at {level:.0f} m above ground: if "
            "its altitude is above sea level, set [log] ground_altitude_msl in the "
            "map (or map the height above the pad)"
        )
    return res


# -- after the fit -----------------------------------------------------------------


def _gap_warnings(result, info, landing) -> list[str]:
    out = []
    for name, g in info.get("gaps", {}).items():
        where = (
            f"a data gap {g['start_s']:.2f}-{g['end_s']:.2f} s ({g['length_s']:.2f} s)"
        )
        if g["how"] == "log" and f"{name}.time" in result.names:
            s = _std_of(result.uncertainty, f"{name}.time")
            unc = "" if s is None else f" +- {s:.2g}"
            out.append(
                f"phase {name!r}: its change lies in {where} (the phase column first "
                f"shows it at {g['label_s']:.2f} s); {name}.time is free and fitted at "
                f"{float(result.value(f'{name}.time')):.2f}{unc} s; the samples to "
                f"{info['windows'][name][1]:.2f} s are left out"
            )
        elif g["how"] == "log":
            out.append(
                f"phase {name!r}: its change lies in {where}: the phase column first "
                f"shows it at {g['label_s']:.2f} s, after the gap; the change is taken "
                f"at the gap's middle, {info['changes'][name]:.2f} +- "
                f"{g['change_std_s']:.2f} s (uniform over the gap), the samples to "
                f"{info['windows'][name][1]:.2f} s are left out, and the landing spread "
                f"includes that uncertainty; free {name}.time to let the data place it"
            )
            continue
        std = (landing or {}).get("std", {}).get(f"{name}.change_s")
        unc = "" if std is None or not math.isfinite(std) else f" +- {std:.2f} s"
        out.append(
            f"phase {name!r}: its change at {info['changes'][name]:.2f}{unc} s (the "
            f"fitted model's crossing) lies in {where} of the fitted channels: the "
            "data do not see it, only the model places it within the gap"
        )
    return out


def _event_warnings(system, info) -> list[str]:
    out = []
    fitted = info.get("fitted_changes", {})
    for p in system.phases:
        if p.name in fitted and fitted[p.name] is None:
            out.append(
                f"phase {p.name!r}: the fitted model does not reach its trigger "
                f"({p.parameter} = {float(p.at):g}) by the record's end "
                f"{info['t1']:.2f} s; its samples are those after the log's crossing"
            )
    for name in info.get("unsettled", []):
        if info.get("refits", 0) == 0 and name in info.get("record_changes", {}):
            out.append(
                f"phase {name!r}: the fitted model changes at "
                f"{info['changes'][name]:.2f} s, but the samples left out follow the "
                f"record's {info['record_changes'][name]:.2f} s: rebuild the record "
                "at the fitted time (follow_fitted_changes) and refit"
            )
            continue
        out.append(
            f"phase {name!r}: its fitted change time still moved after "
            f"{info.get('refits', 0)} refit(s); the samples left out follow the last"
        )
    return out


def _cds_misfits(system, plaus) -> list[str]:
    out = []
    for p in system.phases:
        r = plaus["phases"].get(p.name)
        if r is None or 1.0 / _RATIO <= r["ratio"] <= _RATIO:
            continue
        q = float(p.CdS) / r["CdS_stated"]
        if 1.0 / _CDS_RATIO <= q <= _CDS_RATIO:
            continue
        out.append(
            f"phase {p.name!r}: the fitted drag area {float(p.CdS):.4g} m^2 is "
            f"{q:.3g}x the stated {r['CdS_stated']:.4g} m^2, and the log's sink rate "
            f"{r['sink_log']:.1f} m/s is {r['ratio']:.2f}x what the stated area gives: "
            f"no plausible {p.name} descends so{_unit_hint(r['ratio'])}; check the "
            "altitude unit, the mass and the phase"
        )
    return out


def _landing_misfit(plaus, landing, t0) -> list[str]:
    log_land = plaus.get("landing")
    if log_land is None or landing is None:
        return []
    t_m = landing["nominal"]["t"]
    std = landing["std"].get("t", 0.0)
    std = std if std is not None and math.isfinite(std) else 0.0
    tol = max(10.0, 0.1 * (log_land["t"] - t0)) + 3.0 * std
    d = t_m - log_land["t"]
    if not math.isfinite(t_m) or abs(d) <= tol:
        return []
    side = "after" if d > 0 else "before"
    return [
        f"the fitted model lands at {t_m:.1f} s, {abs(d):.0f} s {side} the log's end "
        f"of descent ({log_land['how']}, {log_land['t']:.1f} s; tolerance "
        f"{tol:.0f} s): check the altitude reference (above ground, not sea level) "
        "and unit"
    ]


def _phase_span(system, info, k) -> tuple[float, float]:
    p = system.phases[k]
    order = [q.name for q in system.phases]
    a = max(info["windows"][p.name][1], info["t0"])
    nxt = info["changes"][order[k + 1]] if k + 1 < len(order) else math.inf
    return a, min(nxt, info["t1"])


def _std_of(u, name):
    if u is None or name not in u.names:
        return None
    i = list(u.names).index(name)
    s = u.std_coloured if u.std_coloured is not None else u.std
    return float(np.asarray(s)[i])


def _corr_of(u, a, b):
    if u is None or a not in u.names or b not in u.names or u.correlation is None:
        return None
    n = list(u.names)
    return float(np.asarray(u.correlation)[n.index(a), n.index(b)])


def _short_phase_warnings(result, info) -> list[str]:
    """Free parameters of a phase that the phase does not determine."""
    system, u = result.system, result.uncertainty
    out = []
    for k, p in enumerate(system.phases):
        mine = [n for n in result.names if n.startswith(f"{p.name}.")]
        if not mine:
            continue
        a, b = _phase_span(system, info, k)
        span = max(b - a, 0.0)
        why = f"fitted over {span:.1f} s after its {p.exclude:g} s exclusion window"
        for n in mine:
            v, s = float(result.value(n)), _std_of(u, n)
            if s is not None and math.isfinite(s) and s > _REL_STD * abs(v):
                out.append(
                    f"phase {p.name!r} does not determine {n}: {v:.4g} +- "
                    f"{s:.2g} ({100 * s / max(abs(v), 1e-300):.0f} %), {why}"
                )
        tf = f"{p.name}.t_fill"
        if tf in mine:
            out += _fill_warnings(p, u, span, why)
    return out


def _fill_warnings(p, u, span, why) -> list[str]:
    tf, cds = float(p.t_fill), f"{p.name}.CdS"
    out = []
    if span < 5.0 * tf:
        out.append(
            f"phase {p.name!r} is only {span / tf:.1f} fill times long ({why}): too "
            f"short to determine {p.name}.t_fill = {tf:.3g} s, which trades against "
            f"{cds}; fix t_fill, or fit a longer part of the phase"
        )
    if tf <= p.exclude:
        out.append(
            f"phase {p.name!r}: the opening ({p.name}.t_fill = {tf:.3g} s) lies inside "
            f"the {p.exclude:g} s exclusion window, so the fit sees only its integrated "
            f"effect on the height, which trades against {cds}; fix t_fill unless the "
            "opening is sampled (a shorter exclude)"
        )
    r = _corr_of(u, cds, f"{p.name}.t_fill")
    if r is not None and abs(r) > _CORR:
        out.append(
            f"phase {p.name!r}: {cds} and {p.name}.t_fill correlate at {r:+.3f}: "
            "this phase does not separate them"
        )
    return out


def descent_checks(result, info: dict, landing: dict | None) -> dict:
    """Warnings and misfits of a descent fit, in words.

    **Arguments:** `result` (a `FitResult`, or anything with `system`, `names`,
    `value`, `uncertainty`), the record's `info` (with `plausibility`) and the
    landing prediction.

    **Returns:** `{"warnings": [...], "misfit": [...]}`.
    """
    plaus = info.get("plausibility") or dict(phases={}, warnings=[], misfit=[])
    warnings = list(plaus["warnings"])
    warnings += _gap_warnings(result, info, landing)
    warnings += _event_warnings(result.system, info)
    warnings += _short_phase_warnings(result, info)
    misfit = list(plaus["misfit"]) + _cds_misfits(result.system, plaus)
    misfit += _landing_misfit(plaus, landing, info["t0"])
    return dict(warnings=warnings, misfit=misfit)
