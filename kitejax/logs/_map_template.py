"""A channel-map starter: a commented TOML channel map guessed from a CSV header.

`map_template(csv)` reads the header (and the first rows, for the time unit, the origin
of latitude/longitude and units the names do not give) and proposes:

- the time column and its unit (`time_ms` -> ms, `t_us` -> us; else from the spacing
  of the first stamps), with `duplicates = "drop-identical"` when stamps repeat;
- GNSS position from latitude/longitude/altitude columns (`frame = "lla"`, origin at
  the first fix), NED/ENU positions and velocities (`pos_n`, `vel_e`, `vx`, ...);
- gyro (`gyro_x`, `gyr_p`, `roll_rate`, ...), accelerometer (`acc_x`, `accel_*`,
  `ax`, ...), Euler angles (`roll`/`pitch`/`yaw` of one prefix), quaternions,
  barometric altitude (`baro`, `alt`, `height`), static pressure, tether force, reel
  speed;
- units from the names (`_deg`, `_dps`, `[m/s^2]`, `_ms`, `_hpa`, `_kg`, ...), else
  from the data's magnitude (rates beyond 9.4 in deg/s, accelerations near 1 in g,
  pressures near 1e5 in Pa, ...).

Every guess is marked in a comment: `# from the name` (confident), `# GUESS from the
data: check` or `# GUESS: check`. What cannot be guessed is a `TODO` in a value, which
the loader rejects (unknown unit or kind, naming the line) until it is filled in; with
no TODO the map loads as written. Unmapped columns are listed in a comment.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import re
from collections.abc import Sequence

import numpy as np

from .._atomic import atomic_write_text
from ._header_units import UNIT_WORDS, header_datum, header_unit
from ._units import UNITS

__all__ = ["MapTemplate", "map_template", "write_map_template"]

_SAMPLE_ROWS = 5000

_UNIT_WORDS = UNIT_WORDS
_FAMILY = {
    "position_ned": "length",
    "velocity_ned": "speed",
    "acceleration_ned": "acceleration",
    "altitude": "length",
    "pressure": "pressure",
    "angular_rate": "angular_rate",
    "specific_force": "acceleration",
    "euler321": "angle",
    "tether_force": "force",
    "reel_speed": "speed",
}
_TIME_WORDS = {
    "time",
    "t",
    "timestamp",
    "stamp",
    "ts",
    "millis",
    "micros",
    "seconds",
    "sec",
    "epoch",
    "since",
    "boot",
    "elapsed",
    "ms",
    "us",
    "s",
}
_AXES = {
    "ned": ("n", "e", "d"),
    "north_east_down": ("north", "east", "down"),
    "enu": ("e", "n", "u"),
    "east_north_up": ("east", "north", "up"),
    "xyz": ("x", "y", "z"),
    "pqr": ("p", "q", "r"),
    "rpy": ("roll", "pitch", "yaw"),
}
_AXIS_WORDS = {w for axes in _AXES.values() for w in axes}
_ALL_UNIT_WORDS = {w for words in _UNIT_WORDS.values() for w in words}
_GYRO = {"gyro", "gyr", "gyroscope", "omega", "angular", "rate", "rates", "w"}
_ACC = {"acc", "accel", "acceleration", "accelerometer", "a", "imu"}
_VEL = {"vel", "velocity", "v", "speed"}
_POS = {"pos", "position", "p"}


@dataclasses.dataclass
class MapTemplate:
    """A channel-map starter (see the module docstring).

    - `text`: the TOML text.
    - `columns`: the CSV's column names.
    - `channels`: names of the proposed channels.
    - `todos`: number of `TODO` values left for the user.
    - `unmapped`: columns without a guess.
    - `guesses`: one line per guess that the data (not the names) decided.
    """

    text: str
    columns: list[str]
    channels: list[str]
    todos: int
    unmapped: list[str]
    guesses: list[str]

    def notes(self) -> list[str]:
        """Short human-readable notes for the command line."""
        out = [f"channels: {', '.join(self.channels) or 'none'}"]
        out += [f"guess: {g}" for g in self.guesses]
        if self.unmapped:
            out.append(f"not mapped: {', '.join(self.unmapped)}")
        return out

    def summary(self, path: str) -> str:
        """The closing line for the command line: what is left to fill in or check
        (it agrees with the TODO and GUESS marks in the map)."""
        check = f"check its {len(self.guesses)} GUESS line(s)" if self.guesses else ""
        if self.todos:
            return (
                f"edit the {self.todos} TODO(s) in {path}"
                + (f" and {check}" if check else "")
                + ", then fit with it"
            )
        if self.guesses:
            return (
                f"{path} loads as written, but {check} (listed above) before "
                f"fitting with it"
            )
        return (
            f"every value in {path} comes from the column names: it loads as written "
            "(check it anyway)"
        )


# ----------------------------------------------------------------------------------------
# Reading the header and a sample
# ----------------------------------------------------------------------------------------


def _read_sample(path: str, delimiter: str | None, comment: str = "#"):
    with open(path, encoding="utf-8-sig", newline="") as f:  # BOM accepted
        head = []
        for line in f:
            if line.strip():
                head.append(line)
                break
        if not head:
            raise ValueError(f"{path}: empty file, no CSV header")
        rows = []
        for line in f:
            if not line.strip() or line.lstrip().startswith(comment):
                continue
            rows.append(line)
            if len(rows) >= _SAMPLE_ROWS:
                break
    header = head[0]
    if header.startswith(comment):
        header = header[len(comment) :]
    if delimiter is None:
        counts = {d: header.count(d) for d in (",", ";", "\t", "|")}
        delimiter = max(counts, key=counts.get)
        if counts[delimiter] == 0:
            delimiter = ","
    names = [c.strip() for c in next(csv.reader([header], delimiter=delimiter))]
    data = np.full((len(rows), len(names)), np.nan)
    parsed = np.zeros(len(names), bool)  # some cell is a number (NaN included)
    text = np.zeros(len(names), bool)  # some non-empty cell is not a number
    for i, row in enumerate(csv.reader(io.StringIO("".join(rows)), delimiter=delimiter)):
        for j, cell in enumerate(row[: len(names)]):
            try:
                data[i, j] = float(cell)
                parsed[j] = True
            except ValueError:
                text[j] |= bool(cell.strip())
    return names, data, (parsed, text), delimiter


def _tokens(name: str) -> list[str]:
    s = re.sub(r"([a-z])([A-Z])", r"\1_\2", name)
    return [t for t in re.split(r"[^a-z0-9]+", s.lower()) if t]


def _strip(name: str) -> list[str]:
    """Tokens of a column name without a bracketed unit."""
    return _tokens(re.sub(r"[\[(][^\])]*[\])]", "", name))


def _unit_from_name(name: str, family: str) -> str | None:
    """A unit the header states ([`header_unit`][]: `(m)`, `(Ft-AGL)`, `_ms`), else a
    unit word after the first token (`baro_ft_raw`)."""
    u = header_unit(name, family)
    if u is not None:
        return u
    words = _UNIT_WORDS.get(family, {})
    for t in reversed(_strip(name)[1:]):
        if t in words and t not in ("s", "n", "g", "m"):  # too common as words
            return words[t]
    return None


# ----------------------------------------------------------------------------------------
# Guessing channels
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Chan:
    name: str
    kind: str
    cols: list[int]
    units: list[str]
    why: str
    unit_note: str
    frame: str | None = None
    hold: bool = False
    datum: tuple[str, str] | None = None  # (datum, why)


def _split_axis(toks: list[str]) -> tuple[list[str], str | None]:
    """(base tokens, axis word): `gyro_x` -> (['gyro'], 'x'), `vx` -> (['v'], 'x')."""
    if not toks:
        return toks, None
    if len(toks) >= 2 and toks[-2] in _AXIS_WORDS and toks[-1] in _ALL_UNIT_WORDS:
        toks = toks[:-1]  # gyro_x_dps, acc_x_mss
    last = toks[-1]
    if (
        last in ("rate", "rates")
        and len(toks) >= 2
        and toks[-2] in ("roll", "pitch", "yaw")
    ):
        return toks[:-2] + ["rate"], toks[-2]
    if last in _AXIS_WORDS:
        return toks[:-1], last
    m = re.fullmatch(r"(v|a|acc|accel|gyr|gyro|w|omega|pos|vel|q)([xyzned])", last)
    if m:
        return toks[:-1] + [m.group(1)], m.group(2)
    return toks, None


def _data_unit(kind: str, v: np.ndarray) -> tuple[str | None, str]:
    """A unit guessed from the data's magnitude; (None, why) when there is no data."""
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None, "no numeric data in the first rows"
    big = float(np.max(np.abs(v)))
    med = float(np.median(np.abs(v)))
    if kind == "angular_rate":
        return (
            ("deg/s", f"|value| up to {big:.3g}")
            if big > 3 * math.pi
            else ("rad/s", f"|value| up to {big:.3g}")
        )
    if kind == "euler321":
        return (
            ("deg", f"|angle| up to {big:.3g}")
            if big > 2 * math.pi + 0.5
            else ("rad", f"|angle| up to {big:.3g}")
        )
    if kind in ("specific_force", "acceleration_ned"):
        return (
            ("g", f"median |value| {med:.3g}")
            if big < 3.0
            else ("m/s^2", f"|value| up to {big:.3g}")
        )
    if kind == "pressure":
        for lo, unit in ((2.0e4, "Pa"), (200.0, "hPa"), (20.0, "kPa"), (0.0, "psi")):
            if med >= lo:
                return unit, f"median {med:.6g}"
    return _FALLBACK[kind], "the usual unit"


_FALLBACK = {
    "position_ned": "m",
    "velocity_ned": "m/s",
    "altitude": "m",
    "tether_force": "N",
    "reel_speed": "m/s",
}


def _units(names, data, cols, kind, fixed=None):
    """(units, note) for a channel: from the names, else the data."""
    if fixed is not None:
        return list(fixed), "units: fixed by the kind (confident)"
    family = _FAMILY[kind]
    from_names = [_unit_from_name(names[c], family) for c in cols]
    if all(u is not None for u in from_names):
        return from_names, "units from the column names (confident)"
    unit, why = _data_unit(kind, data[:, cols].ravel())
    if unit is None:
        return ["TODO"] * len(cols), f"TODO units: {why}"
    return [unit] * len(cols), f"GUESS units from the data ({why}): check"


class _Guesser:
    def __init__(self, names, data, cells):
        parsed, text = cells
        self.names, self.data = names, data
        self.toks = [_strip(n) for n in names]
        self.numeric = [bool(np.any(np.isfinite(data[:, j]))) for j in range(len(names))]
        self.parsed = [bool(x) for x in parsed]
        self.text = [bool(x) for x in text]
        self.used: set[int] = set()
        self.chans: list[_Chan] = []
        self.meta: dict = {}

    def ref(self, j: int) -> str:
        """Column reference, with `#k` for the k-th column of a repeated name."""
        k = sum(1 for i in range(j + 1) if self.names[i] == self.names[j])
        return self.names[j] if k == 1 else f"{self.names[j]}#{k}"

    def add(self, name, kind, cols, why, fixed=None, frame=None):
        units, note = _units(self.names, self.data, cols, kind, fixed)
        base = re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or kind
        taken = {c.name for c in self.chans}
        nm, i = base, 1
        while nm in taken:
            nm, i = f"{base}_{i}", i + 1
        self.chans.append(_Chan(nm, kind, cols, units, why, note, frame))
        self.used.update(cols)
        return self.chans[-1]

    def time(self) -> tuple[int | None, str, str]:
        for j, t in enumerate(self.toks):
            if t and set(t) <= _TIME_WORDS:
                if not self.numeric[j]:
                    continue
                self.used.add(j)
                u = _unit_from_name(self.names[j], "time")
                if u is not None:
                    return j, u, "from the name (confident)"
                u, why = _time_unit_from_data(self.data[:, j], self._heights())
                return j, u, f"GUESS from the data ({why}): check"
        return None, "s", "TODO: no time column recognised"

    def _heights(self) -> list[np.ndarray]:
        """The columns that look like heights (m, or the unit their names give)."""
        out = []
        for j, t in enumerate(self.toks):
            if self.numeric[j] and set(t) & _HEIGHT_WORDS:
                u = _unit_from_name(self.names[j], "length") or "m"
                out.append(self.data[:, j] * UNITS[u][1])
        return out

    def phases(self) -> int | None:
        """A text column of flight phases (`state_name`, `flight_phase`, `mode`)."""
        for j, t in enumerate(self.toks):
            if self.text[j] and set(t) & _PHASE_WORDS:
                self.used.add(j)
                return j
        return None

    def lla(self):
        lat = [j for j, t in enumerate(self.toks) if t and t[-1] in ("lat", "latitude")]
        lon = [
            j
            for j, t in enumerate(self.toks)
            if t and t[-1] in ("lon", "lng", "long", "longitude")
        ]
        for a in lat:
            if not lon or not self.numeric[a]:
                continue
            b = min(lon, key=lambda j: abs(j - a))
            prefix = self.toks[a][:-1]
            alts = [
                j
                for j, t in enumerate(self.toks)
                if j not in self.used
                and j not in (a, b)
                and t
                and t[-1] in ("alt", "altitude", "height", "h", "msl", "hmsl")
            ]
            if not alts:
                continue
            same = [j for j in alts if self.toks[j][:-1] == prefix]
            c = min(same or alts, key=lambda j: abs(j - b))
            ok = np.isfinite(self.data[:, [a, b, c]]).all(axis=1)
            ok &= (self.data[:, a] != 0) | (self.data[:, b] != 0)
            if ok.any():
                i = int(np.flatnonzero(ok)[0])
                self.meta["origin_lla"] = [float(x) for x in self.data[i, [a, b, c]]]
            name = "_".join(prefix + ["gnss"]) if prefix else "gnss"
            alt_unit = _unit_from_name(self.names[c], "length")
            ch = self.add(
                name,
                "position_ned",
                [a, b, c],
                "latitude/longitude/altitude",
                fixed=["deg", "deg", alt_unit or "m"],
                frame="lla",
            )
            if alt_unit is None:
                ch.unit_note = (
                    "GUESS units: deg, deg and the altitude in m (no unit in the "
                    "name): check"
                )
            self.meta["gnss_alt"] = self.data[:, c] * UNITS[alt_unit or "m"][1]
            col = self.data[:, a]
            col = col[np.isfinite(col)]
            if col.size > 10 and np.mean(col[1:] == col[:-1]) > 0.5:
                ch.hold = True

    def vectors(self):
        groups: dict[tuple, dict[str, int]] = {}
        for j, t in enumerate(self.toks):
            if j in self.used or not self.parsed[j]:
                continue
            base, axis = _split_axis(t)
            if axis is not None:
                groups.setdefault(tuple(base), {}).setdefault(axis, j)
        for base, axes in groups.items():
            for label, words in _AXES.items():
                if all(w in axes for w in words):
                    self.vector(list(base), label, [axes[w] for w in words])
                    break

    def vector(self, base, label, cols):
        b = set(base)
        prefix = "_".join(t for t in base if t not in _GYRO | _ACC | _VEL | _POS)
        nm = lambda s: f"{prefix}_{s}" if prefix else s  # noqa: E731
        if label == "rpy" and not (b & _GYRO or "rate" in b):
            # 3-2-1 Euler angles: kitejax order yaw, pitch, roll
            self.add(
                nm("attitude"),
                "euler321",
                [cols[2], cols[1], cols[0]],
                "roll/pitch/yaw angles (3-2-1 Euler: yaw, pitch, roll)",
            )
        elif b & _GYRO or "rate" in b:
            self.add(nm("gyro"), "angular_rate", cols, "angular rates, sensor axes")
        elif b & _ACC and label in ("ned", "north_east_down"):
            self.add(nm("accel"), "acceleration_ned", cols, "NED acceleration")
        elif b & _ACC:
            self.accelerometer(nm("accel"), cols)
        elif b & _VEL or b & _POS:
            kind = "velocity_ned" if b & _VEL else "position_ned"
            frame = "enu" if label in ("enu", "east_north_up") else "ned"
            sure = label != "xyz"
            self.add(
                nm("velocity" if b & _VEL else "position"),
                kind,
                cols,
                f"{'velocity' if b & _VEL else 'position'}, frame {frame}"
                + ("" if sure else " (GUESS: x, y, z read as N, E, D: check)"),
                frame=frame,
            )

    def accelerometer(self, name, cols):
        """Specific force (an accelerometer: |f| = g where steady), unless the
        steady magnitude is far below g: then the kinematic acceleration."""
        ch = self.add(
            name,
            "specific_force",
            cols,
            'accelerometer, sensor axes (GUESS: use kind = "acceleration_ned" if the '
            "logger gives the kinematic acceleration in NED)",
        )
        level = _steady_level(self.data[:, cols]) * UNITS.get(ch.units[0], ("", 1.0))[1]
        if level < 0.5 * UNITS["g"][1] and level > 0.0:
            ch.kind, ch.frame = "acceleration_ned", "ned"
            ch.why = (
                f"kinematic acceleration (GUESS: |a| = {level:.3g} m/s^2 where steady, "
                "not g as an accelerometer reads; frame ned: check)"
            )

    def quaternion(self):
        for j, t in enumerate(self.toks):
            if j in self.used or not t:
                continue
            m = re.fullmatch(r"(q|quat)(0|w)", t[-1])
            if not m and not (len(t) >= 2 and t[-2] in ("q", "quat") and t[-1] in "0w"):
                continue
            pre = t[:-1] if m else t[:-2]
            stem = m.group(1) if m else t[-2]
            find = {}
            for k, u in enumerate(self.toks):
                for a in ("0123", "wxyz"):
                    for i, c in enumerate(a):
                        if u in (pre + [stem + c], pre + [stem, c]):
                            find.setdefault((a, i), k)
            for a in ("0123", "wxyz"):
                cols = [find.get((a, i)) for i in range(4)]
                if None not in cols:
                    self.add(
                        "_".join(pre + ["quat"]),
                        "attitude_quat",
                        cols,
                        "attitude quaternion (scalar first)",
                        fixed=["1"] * 4,
                    )
                    return

    def scalars(self):
        for j, t in enumerate(self.toks):
            if j in self.used or not self.parsed[j] or not t:
                continue
            s = set(t)
            pressure_unit = header_unit(self.names[j], "pressure") is not None
            if (
                s & {"pressure", "press", "pstatic"}
                or t == ["baro", "p"]
                or ("baro" in s and pressure_unit)  # baro_pa, baro (hPa)
            ):
                self.add("_".join(t), "pressure", [j], "static pressure")
            elif s & {"tether", "load", "tension"} and s & {"force", "tension", "load"}:
                self.add(
                    "_".join(t),
                    "tether_force",
                    [j],
                    "tether force (GUESS: kg means kilogram-force)",
                )
            elif s & {"reel", "reelout", "reeling"} and s & {"speed", "velocity", "v"}:
                self.add("_".join(t), "reel_speed", [j], "reel-out speed")
            elif s & _HEIGHT_WORDS and not s & _TIME_WORDS - {"s"}:
                ch = self.add("_".join(t), "altitude", [j], "barometric altitude")
                ch.datum = self.datum(j, ch.units[0])

    def datum(self, j: int, unit: str) -> tuple[str, str]:
        """`(datum, why)` of an altitude column: from the name (AGL/MSL), else from
        the data (near the GNSS altitude or the ISA height of the pressure, or at
        rest high above 0 where the record starts: MSL)."""
        said = header_datum(self.names[j])
        if said is not None:
            return said, f"{'AGL' if said == 'ground' else 'MSL'} in the name (confident)"
        factor = UNITS[unit][1] if unit in UNITS else 1.0
        h = self.data[:, j] * factor
        why = _msl_evidence(h, self.meta.get("gnss_alt"), self._pressure_pa())
        if why is None:
            return "ground", (
                'GUESS: above the ground; if it is above MSL, set datum = "msl" and '
                "[log] ground_altitude_msl"
            )
        first = h[np.isfinite(h)]
        if _rests(first[:20]):
            self.meta.setdefault("ground_altitude_msl", float(np.median(first[:20])))
        else:
            self.meta.setdefault("ground_altitude_msl", None)
        return "msl", f"GUESS: above MSL ({why})"

    def _pressure_pa(self) -> np.ndarray | None:
        for c in self.chans:
            if c.kind == "pressure" and c.units[0] in UNITS:
                return self.data[:, c.cols[0]] * UNITS[c.units[0]][1]
        return None


_HEIGHT_WORDS = {"baro", "alt", "altitude", "height"}
_PHASE_WORDS = {"state", "phase", "mode", "stage"}


def _steady_level(v: np.ndarray) -> float:
    """Median magnitude of the quietest quarter of 10-row stretches (0 if too few)."""
    m = np.linalg.norm(v[np.all(np.isfinite(v), axis=1)], axis=1)
    k = m.size // 10
    if k < 5:
        return 0.0
    chunks = m[: k * 10].reshape(k, 10)
    sd = chunks.std(axis=1)
    return float(np.median(chunks.mean(axis=1)[sd <= np.quantile(sd, 0.25)]))


def _rests(h: np.ndarray) -> bool:
    """The first samples of a height stay within 3 m (on the ground)."""
    return h.size >= 5 and bool(np.ptp(h) <= 3.0)


def _msl_evidence(h, gnss_alt, pressure_pa) -> str | None:
    """Why a height column is above MSL, or None: in the first rows it is within
    100 m of the GNSS altitude or 300 m of the ISA height of the pressure while those
    are well above 0, or it starts at rest more than 150 m above 0."""
    for ref, tol, what in ((gnss_alt, 100.0, "the GNSS altitude"),
                           (None if pressure_pa is None else _isa(pressure_pa), 300.0,
                            "the ISA height of the pressure")):  # fmt: skip
        if ref is None:
            continue
        ok = np.flatnonzero(np.isfinite(h) & np.isfinite(ref))[:20]  # first rows
        if ok.size >= 5 and np.median(np.abs(ref[ok])) > 2 * tol:
            gap = float(np.median(np.abs(h[ok] - ref[ok])))
            return f"within {gap:.3g} m of {what}" if gap < tol else None
    first = h[np.isfinite(h)][:20]
    if _rests(first) and abs(float(np.median(first))) > 150.0:
        return f"the record starts at rest at {float(np.median(first)):.5g} m"
    return None


def _isa(p: np.ndarray) -> np.ndarray:
    return 44330.77 * (1.0 - (np.clip(p, 1.0, None) / 101325.0) ** 0.190263)


def _time_unit_from_data(v: np.ndarray, heights: list[np.ndarray]) -> tuple[str, str]:
    """`(unit, why)` of a time column from its stamps: the unit whose median step is
    a plausible sample interval (1e-4 to 10 s, the nearest 0.05 s) and that gives
    no height a rate of change beyond 1000 m/s."""
    traw = v
    v = v[np.isfinite(v)]
    dt = np.diff(v)
    if not np.any(dt > 0):
        return "s", "seconds; no increasing stamps in the first rows"
    step = float(np.median(dt[dt > 0]))
    fits = []
    for u in ("s", "ms", "us"):
        f = UNITS[u][1]
        if not 1.0e-4 <= step * f <= 10.0:
            continue
        if any(_max_rate(traw, h, f) > 1000.0 for h in heights):
            continue
        fits.append((abs(math.log(step * f / 0.05)), u))
    if not fits:
        return "s", f"median step {step:g}: no unit gives a plausible interval"
    u = min(fits)[1]
    why = f"median step {step:g} -> {step * UNITS[u][1]:g} s"
    return u, why + (", heights change plausibly" if heights else "")


def _max_rate(t: np.ndarray, h: np.ndarray, factor: float) -> float:
    """95th percentile of |dh/dt| (m/s) with stamps `t` in a unit of `factor` s."""
    ok = np.isfinite(h) & np.isfinite(t)
    if ok.sum() < 5:
        return 0.0
    dt = np.diff(t[ok]) * factor
    dh = np.abs(np.diff(h[ok]))
    good = dt > 0
    return float(np.percentile(dh[good] / dt[good], 95)) if good.any() else 0.0


def _toml_list(xs: Sequence) -> str:
    return "[" + ", ".join(f'"{x}"' if isinstance(x, str) else repr(x) for x in xs) + "]"


def map_template(
    csv_path: str | os.PathLike, *, delimiter: str | None = None
) -> MapTemplate:
    """Guess a commented channel map from a CSV file's header and first rows.

    **Arguments:** `csv_path` the logger's CSV; `delimiter` (default: the most frequent
    of `, ; tab |` in the header).

    **Returns:** a [`MapTemplate`][] (its `text` is the TOML).

    **Raises:** `FileNotFoundError`, `ValueError` for an empty file.
    """
    path = os.fspath(csv_path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"CSV log {path!r} not found")
    names, data, parsed, delim = _read_sample(path, delimiter)
    g = _Guesser(names, data, parsed)
    tcol, tunit, tnote = g.time()
    g.lla()
    g.vectors()
    g.quaternion()
    g.scalars()
    phase_col = g.phases()
    dup = epoch = False
    if tcol is not None:
        tv = data[:, tcol]
        tv = tv[np.isfinite(tv)]
        dup = bool(np.any(np.diff(tv) == 0))
        epoch = bool(tv.size and tv[0] * UNITS[tunit][1] > 1.0e8)
    g.meta["phases"] = phase_col
    return _render(path, names, delim, g, tcol, (tunit, tnote), dup, epoch)


def _render(path, names, delim, g, tcol, tu, dup, epoch) -> MapTemplate:
    tunit, tnote = tu
    L = _header_lines(path, delim, g) + _time_lines(g, tcol, tunit, tnote, dup, epoch)
    if g.meta.get("phases") is not None:
        L += [
            "[phases]",
            f'column = "{g.ref(g.meta["phases"])}"   # flight phases: a text column '
            "named like a state (from the name)",
            "",
        ]
    todos = int(tcol is None) + int("TODO" in g.meta.get("ground_line", ""))
    for c in g.chans:
        L += _channel_lines(c, g)
        todos += sum(u == "TODO" for u in c.units)
    if not g.chans:
        L += [
            "# TODO: no channel recognised; describe at least one",
            "[channels.TODO]",
            'kind = "TODO"',
            'columns = ["TODO"]',
            'units = ["TODO"]',
            "",
        ]
        todos += 1
    unmapped = [g.ref(j) for j in range(len(names)) if j not in g.used]
    L += _unmapped_lines(unmapped)
    guesses = _guess_lines(L)
    return MapTemplate(
        text="\n".join(L) + "\n",
        columns=list(names),
        channels=[c.name for c in g.chans],
        todos=todos,
        unmapped=unmapped,
        guesses=guesses,
    )


def _guess_lines(lines: list[str]) -> list[str]:
    """One entry per line of the map marked GUESS: `line N [table]: text`."""
    out, table = [], None
    for n, line in enumerate(lines, 1):
        if table is None and not line.startswith("["):
            continue  # the comment header explains the marks
        if line.startswith("[") and not line.startswith("[["):
            table = line.split("]")[0] + "]"
        elif line.startswith("# [channels."):
            continue
        if "GUESS" in line:
            nxt = next((x for x in lines[n:] if x.startswith("[")), "")
            where = nxt if line.startswith("#") and nxt.startswith("[channels") else table
            out.append(f"line {n} {where}: {line.lstrip('# ').strip()}")
    return out


def _header_lines(path, delim, g) -> list[str]:
    """The starter's comment header, `[csv]` and (for an lla frame) `[log]`."""
    L = [
        f"# Channel map STARTER for {os.path.basename(path)}, written by "
        "`kitejax map-template`.",
        "# Every kind and unit below is a guess from the column names and the first "
        "rows:",
        "# '(confident)' = from the names, 'GUESS' = check it, 'TODO' = fill it in (the",
        "# loader rejects a TODO, naming its line). Add sigma (white noise, SI), "
        "latency (s)",
        "# and each sensor's placement ([channels.NAME.sensor]) from your datasheets.",
        "",
        "[csv]",
        f'delimiter = "{delim}"' if delim != "\t" else 'delimiter = "\\t"',
        'comment = "#"',
        "",
    ]
    log = []
    if "origin_lla" in g.meta:
        log += [
            f"origin_lla = {_toml_list(g.meta['origin_lla'])}   # GUESS: the first "
            "fix; NED origin of the lla frame"
        ]
    if "ground_altitude_msl" in g.meta:
        h = g.meta["ground_altitude_msl"]
        g.meta["ground_line"] = (
            f"ground_altitude_msl = {h!r}   # m; GUESS: the MSL altitude where the "
            "record starts at rest (the ground)"
            if h is not None
            else 'ground_altitude_msl = "TODO"   # TODO: the ground\'s altitude above '
            "MSL (m)"
        )
        log.append(g.meta["ground_line"])
    return L + (["[log]", *log, ""] if log else [])


def _time_lines(g, tcol, tunit, tnote, dup, epoch) -> list[str]:
    """The `[time]` table: column, unit and the guessed zero/duplicates options."""
    L = ["[time]"]
    if tcol is None:
        L += ['column = "TODO"   # TODO: the time stamp column']
    else:
        L += [f'column = "{g.ref(tcol)}"']
    L += [f'unit = "{tunit}"   # {tnote}']
    if epoch:
        L += ['zero = "first"   # GUESS: Unix time stamps; t = 0 at the first row']
    if dup:
        L += [
            'duplicates = "drop-identical"   # GUESS: the first rows repeat time stamps'
        ]
    return L + [""]


def _channel_lines(c, g) -> list[str]:
    """One guessed `[channels.NAME]` table with its commented-out noise/sensor keys."""
    L = [f"# {c.why}", f"# {c.unit_note}", f"[channels.{c.name}]"]
    L += [f'kind = "{c.kind}"']
    if c.frame is not None:
        L += [f'frame = "{c.frame}"']
    if c.datum is not None:
        L += [f'datum = "{c.datum[0]}"   # {c.datum[1]}']
    L += [
        f"columns = {_toml_list([g.ref(j) for j in c.cols])}",
        f"units = {_toml_list(c.units)}",
    ]
    if c.hold:
        L += ['hold = "drop"   # GUESS: fixes repeat between updates -> gaps']
    return L + [
        "# sigma = 1.0        # white-noise std (SI), per component or one number",
        "# latency = 0.0      # s",
        f"# [channels.{c.name}.sensor]",
        '# body = "canopy"',
        "# position = [0.0, 0.0, 0.0]      # m, body axes, from the koush",
        "# euler321_deg = [0.0, 0.0, 0.0]  # sensor axes in body axes",
        "",
    ]


def _unmapped_lines(unmapped) -> list[str]:
    """Comment lines listing the columns no channel uses (wrapped at 88)."""
    if not unmapped:
        return []
    L = [
        "# Columns not mapped (no guess; add channels for those you need,",
        '# e.g. kind = "control" or "output:<key>"):',
    ]
    line = "#"
    for u in unmapped:
        if len(line) + len(u) + 2 > 88:
            L.append(line)
            line = "#"
        line += f" {u},"
    L.append(line.rstrip(","))
    return L


def write_map_template(
    csv_path: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    force: bool = False,
    delimiter: str | None = None,
) -> tuple[str, MapTemplate]:
    """Write [`map_template`][]'s text to `out` (default `<csv stem>.map.toml` beside
    the CSV, where `kitejax fit` looks for it), atomically.

    **Raises:** `FileExistsError` if `out` exists and not `force`; `ValueError` if
    `out` is the CSV itself.
    """
    path = os.fspath(csv_path)
    tmpl = map_template(path, delimiter=delimiter)
    if out is None:
        out = os.path.splitext(path)[0] + ".map.toml"
    out = os.fspath(out)
    if os.path.exists(out) and os.path.samefile(out, path):
        raise ValueError(f"refusing to overwrite the input {path!r} with the map")
    if os.path.exists(out) and not force:
        raise FileExistsError(
            f"{out!r} exists; give --force (force=True) to overwrite it"
        )
    atomic_write_text(out, tmpl.text)
    return out, tmpl
