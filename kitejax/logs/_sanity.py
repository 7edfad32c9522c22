"""Plausibility checks of a loaded flight log: units and timing, with the physics as
the judge.

A wrong unit in a channel map (feet read as metres, a millisecond clock read as
seconds, g read as m/s^2) gives a log that loads and a fit that converges to wrong
values. [`check_log`][] looks for what such mistakes leave in the data:

- `interval`: the median sample interval of each channel must be plausible for its
  sensor kind (a gyro logging every 10 s is a millisecond clock read as seconds);
- `specific-force`: an accelerometer reads |f| = g wherever it is steady (at rest, in
  steady descent, in steady flight);
- `pressure-range`: static pressure within the standard atmosphere (1 to 110 kPa);
- `altitude-pressure`: barometric height changes as the ISA height of the pressure;
- `altitude-gnss`: barometric height changes as the GNSS height, and sits at the
  same level (a height above MSL read as above the ground sits G metres higher);
- `altitude-rest`: a height above the ground rests near 0 where the record starts or
  ends on the ground;
- `free-fall`: nothing unpowered descends with a growing speed faster than in free
  fall (1 g);
- `position-jump`: positions do not jump farther between samples than any flight
  speed allows; `lla` positions lie near `origin_lla`;
- `position-velocity`: position changes equal the integrated velocity.

Each finding is a message; [`warn_log`][] issues each as a [`LogWarning`][] (the
loaders call it), so a user can silence or escalate them with the `warnings` filters
(`warnings.simplefilter("error", kitejax.LogWarning)`). The thresholds leave the
bundled virtual logs, the Prometheus TeleMega log and the Kitepower logs without a
finding; `docs/logs/checks.md` lists every check and its remedy.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ._flightlog import Channel, FlightLog
from ._units import _G0, UNITS

__all__ = ["LogWarning", "check_log", "warn_log"]


class LogWarning(UserWarning):
    """A flight log that loads but looks wrong for its declared units or timing (see
    [`check_log`][])."""


# (shortest, longest) plausible median sample interval (s) of each kind's sensor.
_IMU = (1.0e-4, 0.5)
_INTERVALS: dict[str, tuple[float, float]] = {
    "angular_rate": _IMU,
    "specific_force": _IMU,
    "acceleration_ned": _IMU,
    "attitude_quat": _IMU,
    "euler321": _IMU,
    "seed_angles": _IMU,
    "altitude": (1.0e-3, 5.0),
    "pressure": (1.0e-3, 5.0),
    "position_ned": (5.0e-3, 10.0),
    "velocity_ned": (5.0e-3, 10.0),
    "tether_force": (1.0e-5, 5.0),
    "reel_speed": (1.0e-4, 5.0),
    "control": (1.0e-4, 5.0),
}
_OUTPUT_INTERVALS = {"angle": _IMU, "angular_rate": _IMU, "acceleration": _IMU}
_ANY_INTERVAL = (1.0e-5, 10.0)

_SF_RATIO = (0.6, 1.6)  # steady |f| / g
_PRESSURE_PA = (1.0e3, 1.1e5)
_SLOPE = (0.8, 1.25)  # height change ratios
_MIN_RANGE_M = 50.0  # heights must change this much for a slope
_GNSS_LEVEL_M = 150.0
_PRESSURE_LEVEL_M = 400.0  # weather moves the ISA level by up to ~300 m
_REST_M = 150.0
_FREE_FALL_G = 1.8
_APEX_G = (0.4, 1.8)  # -h''/g at a ballistic apogee
_V_MAX = 1500.0  # m/s: beyond any parachute, kite or amateur-rocket flight
_LLA_KM = 100.0
_PV_RATIO = (0.7, 1.4)


@dataclass
class _Context:
    """What the checks know about the map: time unit, per-channel location and
    declared units, `[log]` metadata."""

    time_unit: str = "s"
    where: dict[str, str] = field(default_factory=dict)
    units: dict[str, tuple[str, ...]] = field(default_factory=dict)
    frames: dict[str, str] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    source: str = ""

    def at(self, name: str) -> str:
        return self.where.get(name) or self.source or "<log>"


def _context(log: FlightLog, cmap) -> _Context:
    ctx = _Context(meta=dict(log.meta), source=log.source)
    if cmap is None:
        return ctx
    ctx.time_unit = cmap.time_unit
    ctx.meta.update(cmap.meta)
    for spec in cmap.channels:
        ctx.where[spec.name] = spec.where
        ctx.units[spec.name] = spec.units
        ctx.frames[spec.name] = spec.frame
    return ctx


def check_log(log: FlightLog, channel_map=None) -> list[str]:
    """Plausibility findings of a flight log (see the module docstring), one message
    per finding, each naming the channel (and the map's file:line when
    `channel_map`, the [`ChannelMap`][] it was read with, is given) and the likely
    remedy. An empty list: nothing looks wrong."""
    ctx = _context(log, channel_map)
    out: list[str] = []
    for ch in log:
        out += _interval_findings(ch, ctx)
        if ch.kind == "specific_force":
            out += _specific_force_findings(ch, ctx)
        elif ch.kind == "pressure":
            out += _pressure_range_findings(ch, ctx)
        elif ch.kind == "altitude":
            out += _free_fall_findings(ch, ctx) + _rest_findings(ch, ctx)
        elif ch.kind == "position_ned":
            out += _jump_findings(ch, ctx)
    out += _pair_findings(log, ctx)
    return out


def warn_log(log: FlightLog, channel_map=None) -> list[str]:
    """Issue each finding of [`check_log`][] as a [`LogWarning`][]; returns them."""
    found = check_log(log, channel_map)
    for msg in found:
        warnings.warn(msg, LogWarning, stacklevel=3)
    return found


def _pair_findings(log: FlightLog, ctx: _Context) -> list[str]:
    """The checks between channels: heights against pressure and GNSS, positions
    against velocities."""
    kinds: dict[str, list[Channel]] = {}
    for ch in log:
        kinds.setdefault(ch.kind, []).append(ch)
    out = []
    for alt in kinds.get("altitude", []):
        for p in kinds.get("pressure", []):
            out += _altitude_pressure_findings(alt, p, ctx)
        for pos in kinds.get("position_ned", []):
            out += _altitude_gnss_findings(alt, pos, ctx)
    for pos in kinds.get("position_ned", []):
        for vel in kinds.get("velocity_ned", []):
            out += _position_velocity_findings(pos, vel, ctx)
    return out


# --------------------------------------------------------------------------------------
# helpers


def _present(ch: Channel, cols=None) -> tuple[np.ndarray, np.ndarray]:
    """`(t, values)` of the samples where all (or the given) components are present."""
    v = ch.values if cols is None else ch.values[:, cols]
    ok = np.all(np.isfinite(v), axis=1)
    return ch.t[ok], v[ok]


def _unit_of(ch: Channel, ctx: _Context, i: int = 0) -> str | None:
    units = ctx.units.get(ch.name)
    return units[i] if units else None


def _unit_hint(ratio: float, family: str, declared: str | None) -> str:
    """' is its unit X?' for the unit of `family` that would turn a value `ratio`
    times too large (declared unit) into the expected one; '' if none fits."""
    if declared is None or declared not in UNITS or not ratio > 0:
        return ""
    f0 = UNITS[declared][1]
    best = None
    for u, (fam, f) in UNITS.items():
        if fam != family or math.isclose(f, f0):
            continue
        err = abs(math.log(ratio * f / f0))
        if err < math.log(1.25) and (best is None or err < best[0]):
            best = (err, u)
    return "" if best is None else f"; is its unit {best[1]!r}?"


def _rescale_hint(value: float, lo: float, hi: float, family: str, declared) -> str:
    """' is its unit X?' for the unit of `family` that brings a `value` read in the
    `declared` unit into [lo, hi] (nearest the middle); '' if none does."""
    if declared is None or declared not in UNITS or not value > 0:
        return ""
    f0, centre = UNITS[declared][1], math.sqrt(lo * hi)
    fits = [
        (abs(math.log(value * f / f0 / centre)), u)
        for u, (fam, f) in UNITS.items()
        if fam == family and not math.isclose(f, f0) and lo <= value * f / f0 <= hi
    ]
    return f"; is its unit {min(fits)[1]!r}?" if fits else ""


def _regress(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """`(slope, offset)` of the least-squares line `y = offset + slope x`."""
    xm, ym = float(np.mean(x)), float(np.mean(y))
    dx = x - xm
    k = float(np.sum(dx * (y - ym)) / np.sum(dx * dx))
    return k, ym - k * xm


def _overlap(ta, a, tb, b) -> tuple[np.ndarray, np.ndarray]:
    """`a` at its own times and `b` interpolated there, where the two overlap and `b`
    has a sample within 1 s."""
    inside = (ta >= tb[0]) & (ta <= tb[-1])
    j = np.clip(np.searchsorted(tb, ta), 1, len(tb) - 1)
    near = np.minimum(np.abs(tb[j] - ta), np.abs(tb[j - 1] - ta)) <= 1.0
    keep = inside & near
    return a[keep], np.interp(ta[keep], tb, b)


def _span(x: np.ndarray) -> float:
    lo, hi = np.percentile(x, [5, 95])
    return float(hi - lo)


# --------------------------------------------------------------------------------------
# single channels


def _interval_window(ch: Channel, ctx: _Context) -> tuple[float, float]:
    if ch.kind.startswith("output:"):
        u = _unit_of(ch, ctx)
        family = UNITS[u][0] if u in UNITS else None
        return _OUTPUT_INTERVALS.get(family, _ANY_INTERVAL)
    return _INTERVALS.get(ch.kind, _ANY_INTERVAL)


def _interval_findings(ch: Channel, ctx: _Context) -> list[str]:
    """`interval`: the median interval between present samples within the kind's
    window."""
    t = ch.t[~np.all(np.isnan(ch.values), axis=1)]
    if t.size < 3:
        return []
    dt = float(np.median(np.diff(t)))
    lo, hi = _interval_window(ch, ctx)
    if lo <= dt <= hi:
        return []
    unit = ctx.time_unit
    raw = dt / UNITS[unit][1]
    centre = math.sqrt(lo * hi)
    fits = [
        (abs(math.log(raw * f / centre)), u)
        for u, (fam, f) in UNITS.items()
        if fam == "time" and u != unit and lo <= raw * f <= hi
    ]
    hint = (
        f"is the time column in {min(fits)[1]}?"
        if fits
        else "check the [time] unit of the map"
    )
    return [
        f"{ctx.at(ch.name)}: median sample interval of {ch.name!r} is {dt:.3g} s with "
        f"time unit {unit!r} (a {ch.kind!r} channel samples every {lo:g} to {hi:g} s); "
        f"{hint}"
    ]


def _specific_force_findings(ch: Channel, ctx: _Context) -> list[str]:
    """`specific-force`: |f| = g where the accelerometer is steady (the quietest
    quarter of its 1-s stretches)."""
    t, v = _present(ch)
    if t.size < 50:
        return []
    dt = float(np.median(np.diff(t)))
    n = max(10, round(1.0 / dt))
    m = np.linalg.norm(v, axis=1)
    k = m.size // n
    if k < 5:
        return []
    chunks = m[: k * n].reshape(k, n)
    sd = chunks.std(axis=1)
    steady = chunks.mean(axis=1)[sd <= np.quantile(sd, 0.25)]
    level = float(np.median(steady))
    ratio = level / _G0
    if _SF_RATIO[0] <= ratio <= _SF_RATIO[1]:
        return []
    hint = _unit_hint(ratio, "acceleration", _unit_of(ch, ctx))
    if ratio < 0.05:
        hint = "; is the sensor logging (a column frozen at 0)?"
    return [
        f"{ctx.at(ch.name)}: accelerometer {ch.name!r} reads |f| = {level:.3g} m/s^2 "
        f"where it is steady, {ratio:.3g} g (at rest, in steady descent or steady "
        f"flight it reads 1 g = {_G0} m/s^2){hint}"
    ]


def _pressure_range_findings(ch: Channel, ctx: _Context) -> list[str]:
    """`pressure-range`: static pressure between 1 and 110 kPa."""
    _, v = _present(ch)
    med = float(np.median(v))
    lo, hi = _PRESSURE_PA
    if lo <= med <= hi:
        return []
    hint = _rescale_hint(med, lo, hi, "pressure", _unit_of(ch, ctx))
    return [
        f"{ctx.at(ch.name)}: pressure {ch.name!r} has a median of {med:.4g} Pa, outside "
        f"the standard atmosphere's {lo:g} to {hi:g} Pa (0 to 30 km){hint}"
    ]


def _smoothed_rates(t: np.ndarray, h: np.ndarray):
    """`(t, v, dt)`: the vertical rate dh/dt of a height series on a uniform grid,
    after a 0.5-s median filter (spikes), by 2-s local linear fits."""
    dt = max(float(np.median(np.diff(t))), 0.02)
    if (t[-1] - t[0]) / dt > 2.0e6:  # a stamp far off the rest: no uniform grid
        return None
    tg = np.arange(t[0], t[-1], dt)
    n_med, n_fit = max(3, round(0.5 / dt) | 1), max(3, round(2.0 / dt) | 1)
    if tg.size < n_fit + n_med:
        return None
    hg = np.interp(tg, t, h)
    pad = np.pad(hg, n_med // 2, mode="edge")
    hg = np.median(np.lib.stride_tricks.sliding_window_view(pad, n_med), axis=1)
    w = np.arange(n_fit) - (n_fit - 1) / 2
    w = w / np.sum(w * w) / dt
    v = np.lib.stride_tricks.sliding_window_view(hg, n_fit) @ w
    half = (n_fit - 1) // 2
    return tg[half : half + v.size], v, dt


def _free_fall_findings(ch: Channel, ctx: _Context) -> list[str]:
    """`free-fall`: at a ballistic apogee the height curves down at ~1 g; over any
    4 s that end descending (and do not start climbing fast), the descent speed
    grows by at most ~g per second."""
    t, v = _present(ch)
    if t.size < 20:
        return []
    apex = _apogee_curvature(t, v[:, 0])
    if apex is not None and not _APEX_G[0] <= apex[0] <= _APEX_G[1]:
        hint = _unit_hint(apex[0], "length", _unit_of(ch, ctx))
        return [
            f"{ctx.at(ch.name)}: altitude {ch.name!r} curves over its apogee at "
            f"t = {apex[1]:.5g} s with {apex[0]:.2g} g (a coasting body turns over "
            f"at 1 g){hint}"
        ]
    rates = _smoothed_rates(t, v[:, 0])
    if rates is None:
        return []
    tv, dh, dt = rates
    m = max(1, round(4.0 / dt))
    if dh.size <= m:
        return []
    down0, down1 = -dh[:-m], -dh[m:]
    a = (down1 - down0) / (m * dt) / _G0
    ok = (down1 > 3.0) & (down0 > -5.0)
    if not np.any(ok & (a > _FREE_FALL_G)):
        return []
    i = int(np.argmax(np.where(ok, a, -np.inf)))
    hint = _unit_hint(float(a[i]), "length", _unit_of(ch, ctx))
    return [
        f"{ctx.at(ch.name)}: altitude {ch.name!r} descends with a downward acceleration "
        f"of {a[i]:.2g} g around t = {0.5 * (tv[i] + tv[m + i]):.4g} s (reaching "
        f"{down1[i]:.3g} m/s); nothing unpowered falls faster than 1 g{hint}"
    ]


def _apogee_curvature(t: np.ndarray, h: np.ndarray) -> tuple[float, float] | None:
    """`(-h'' / g, t_apogee)` of a parabola fitted over [-3, +0.5] s about the
    highest point, for a ballistic apogee: a rise of >= 20 m in the 3 s before it and
    a descent of >= 50 m after it; else None."""
    i = int(np.argmax(h))
    ta = float(t[i])
    before = (t >= ta - 3.0) & (t <= ta - 2.5)
    if t[0] > ta - 3.0 or t[-1] < ta + 0.5 or not np.any(before):
        return None
    if h[i] - float(np.median(h[before])) < 20.0 or h[i] - np.min(h[i:]) < 50.0:
        return None
    sel = (t >= ta - 3.0) & (t <= ta + 0.5)
    if sel.sum() < 10:
        return None
    c = np.polyfit(t[sel] - ta, h[sel], 2)[0]
    return -2.0 * float(c) / _G0, ta


def _rest_findings(ch: Channel, ctx: _Context) -> list[str]:
    """`altitude-rest`: where the record starts or ends resting (10 s within 3 m), a
    height above the ground is near 0."""
    t, v = _present(ch)
    h = v[:, 0]
    if t.size < 20 or t[-1] - t[0] < 30.0:
        return []
    out = []
    for what, sel in (("starts", t <= t[0] + 10.0), ("ends", t >= t[-1] - 10.0)):
        seg = h[sel]
        if seg.size < 5 or np.ptp(seg) > 6.0:
            continue
        level = float(np.median(seg))
        if abs(level) > max(_REST_M, 0.05 * _span(h)):
            g = ctx.meta.get("ground_altitude_msl")
            msl = (
                f"; [log] ground_altitude_msl is {g:g} m"
                if g is not None and abs(level - g) < 0.1 * abs(level) + 50.0
                else ""
            )
            out.append(
                f"{ctx.at(ch.name)}: altitude {ch.name!r} {what} at rest at "
                f"{level:.5g} m, not near 0; if the record {what} on the ground, the "
                f'height is above MSL, not the ground (set datum = "msl" and [log] '
                f"ground_altitude_msl){msl}"
            )
            break
    return out


def _jump_findings(ch: Channel, ctx: _Context) -> list[str]:
    """`position-jump`: no step faster than `_V_MAX` (beyond the noise); `lla` fixes
    within `_LLA_KM` of `origin_lla`."""
    t, r = _present(ch)
    if t.size < 3:
        return []
    out = []
    if ctx.frames.get(ch.name) == "lla":
        far = float(np.max(np.linalg.norm(r[:, :2], axis=1))) / 1000.0
        if far > _LLA_KM:
            out.append(
                f"{ctx.at(ch.name)}: position {ch.name!r} lies up to {far:.4g} km from "
                f"[log] origin_lla; check origin_lla and the latitude/longitude units "
                f"(deg or rad)"
            )
            return out
    sigma = 5.0 if ch.sigma is None else float(np.linalg.norm(ch.sigma))
    step = np.linalg.norm(np.diff(r, axis=0), axis=1)
    dts = np.diff(t)
    bad = step > _V_MAX * dts + 6.0 * sigma
    if np.any(bad):
        i = int(np.argmax(np.where(bad, step / dts, 0.0)))
        out.append(
            f"{ctx.at(ch.name)}: position {ch.name!r} jumps {step[i]:.4g} m in "
            f"{dts[i]:.3g} s at t = {t[i]:.6g} s ({int(bad.sum())} step(s) faster than "
            f"{_V_MAX:g} m/s); check its units and the time unit, or remove the glitch"
        )
    return out


# --------------------------------------------------------------------------------------
# pairs of channels


def _isa_height(p: np.ndarray) -> np.ndarray:
    """ISA (troposphere) pressure height (m) of a static pressure (Pa)."""
    return 44330.77 * (1.0 - (np.clip(p, 1.0, None) / 101325.0) ** 0.190263)


def _altitude_pressure_findings(alt: Channel, p: Channel, ctx: _Context) -> list[str]:
    """`altitude-pressure`: height changes 1:1 with the ISA height of the pressure;
    with [log] ground_altitude_msl G, height ~ ISA height - G (weather +- 300 m)."""
    ta, a = _present(alt)
    tp, pv = _present(p)
    if ta.size < 10 or tp.size < 10:
        return []
    if not (_PRESSURE_PA[0] <= float(np.median(pv)) <= _PRESSURE_PA[1]):
        return []  # pressure-range says it
    h, hp = _overlap(ta, a[:, 0], tp, _isa_height(pv[:, 0]))
    if h.size < 10 or _span(hp) < _MIN_RANGE_M:
        return []
    k, c = _regress(hp, h)
    where = ctx.at(alt.name)
    if not (_SLOPE[0] <= k <= _SLOPE[1]):
        hint = _unit_hint(k, "length", _unit_of(alt, ctx))
        return [
            f"{where}: altitude {alt.name!r} changes {k:.3g} times as much as the "
            f"ISA pressure height of {p.name!r} (expected 1){hint}"
        ]
    g = ctx.meta.get("ground_altitude_msl")
    if g is None or abs(c + g) <= _PRESSURE_LEVEL_M:
        return []
    return [
        f"{where}: altitude {alt.name!r} is {c + g:+.4g} m from the ISA pressure "
        f"height of {p.name!r} less [log] ground_altitude_msl = {g:g} m"
        + (
            '; it looks like a height above MSL: set datum = "msl"'
            if abs(c) <= _PRESSURE_LEVEL_M
            else "; check ground_altitude_msl and the altitude's datum"
        )
    ]


def _altitude_gnss_findings(alt: Channel, pos: Channel, ctx: _Context) -> list[str]:
    """`altitude-gnss`: height changes 1:1 with the GNSS height -D; for an `lla`
    GNSS and a known ground altitude G, height ~ -D + origin height - G."""
    ta, a = _present(alt)
    tp, r = _present(pos, [2])
    if ta.size < 10 or tp.size < 10:
        return []
    h, up = _overlap(ta, a[:, 0], tp, -r[:, 0])
    if h.size < 10 or _span(up) < _MIN_RANGE_M:
        return []
    k, c = _regress(up, h)
    where = ctx.at(alt.name)
    if not (_SLOPE[0] <= k <= _SLOPE[1]):
        hint = _unit_hint(k, "length", _unit_of(alt, ctx))
        return [
            f"{where}: altitude {alt.name!r} changes {k:.3g} times as much as the "
            f"GNSS height of {pos.name!r} (expected 1){hint}"
        ]
    g = ctx.meta.get("ground_altitude_msl")
    if ctx.frames.get(pos.name) != "lla" or "origin_lla" not in ctx.meta or g is None:
        return []
    h0 = float(ctx.meta["origin_lla"][2])
    level = c - (h0 - g)  # at the ground (up = 0)
    if abs(level) <= _GNSS_LEVEL_M:
        return []
    return [
        f"{where}: altitude {alt.name!r} sits {level:+.4g} m from the GNSS height of "
        f"{pos.name!r} above the ground"
        + (
            '; it looks like a height above MSL: set datum = "msl" and [log] '
            "ground_altitude_msl"
            if abs(level - h0) < 0.1 * abs(h0) + _GNSS_LEVEL_M
            else "; check the altitude's datum and [log] origin_lla"
        )
    ]


def _position_velocity_findings(pos: Channel, vel: Channel, ctx: _Context) -> list[str]:
    """`position-velocity`: position changes over 5 s equal the velocity integrated
    over the same 5 s (a ratio off 1 is a unit error in one of them, or in time)."""
    tp, r = _present(pos)
    tv, v = _present(vel)
    if tp.size < 10 or tv.size < 10:
        return []
    cum = np.concatenate(
        [np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(tv)[:, None], 0)]
    )
    ok = (tp >= tv[0]) & (tp <= tv[-1])
    tp, r = tp[ok], r[ok]
    j = np.searchsorted(tp, tp + 5.0)
    i = np.flatnonzero(j < tp.size)
    if i.size < 5:
        return []
    j = j[i]
    dr = r[j] - r[i]
    integ = np.stack(
        [
            np.interp(tp[j], tv, cum[:, c]) - np.interp(tp[i], tv, cum[:, c])
            for c in range(3)
        ],
        axis=1,
    )
    noise = 5.0 if pos.sigma is None else float(np.linalg.norm(pos.sigma))
    if np.median(np.linalg.norm(integ, axis=1)) < 10.0 * noise:
        return []  # too little motion to tell
    k = float(np.sum(dr * integ) / np.sum(integ * integ))
    if _PV_RATIO[0] <= k <= _PV_RATIO[1]:
        return []
    return [
        f"{ctx.at(pos.name)}: position {pos.name!r} changes {k:.3g} times the integral "
        f"of velocity {vel.name!r} (expected 1); check the units of both and the time "
        f"unit"
    ]
