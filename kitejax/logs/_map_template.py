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
from ._channel_map import UNITS

__all__ = ["MapTemplate", "map_template", "write_map_template"]

_SAMPLE_ROWS = 5000

# Unit words in column names -> kitejax unit, per quantity family.
_UNIT_WORDS: dict[str, dict[str, str]] = {
    "time": {
        "s": "s",
        "sec": "s",
        "secs": "s",
        "seconds": "s",
        "ms": "ms",
        "msec": "ms",
        "millis": "ms",
        "milliseconds": "ms",
        "us": "us",
        "usec": "us",
        "micros": "us",
        "microseconds": "us",
        "min": "min",
    },
    "length": {"m": "m", "km": "km", "cm": "cm", "mm": "mm", "ft": "ft", "feet": "ft"},
    "speed": {
        "ms": "m/s",
        "mps": "m/s",
        "kmh": "km/h",
        "kph": "km/h",
        "fps": "ft/s",
        "kn": "kn",
        "kt": "kn",
        "kts": "kn",
        "knots": "kn",
        "mph": "mph",
    },
    "acceleration": {
        "mss": "m/s^2",
        "ms2": "m/s^2",
        "mps2": "m/s^2",
        "g": "g",
        "fss": "ft/s^2",
    },
    "angle": {"deg": "deg", "degrees": "deg", "rad": "rad", "radians": "rad"},
    "angular_rate": {
        "dps": "deg/s",
        "degs": "deg/s",
        "degps": "deg/s",
        "rads": "rad/s",
        "radps": "rad/s",
        "rps": "rad/s",
        "rpm": "rpm",
    },
    "pressure": {
        "pa": "Pa",
        "hpa": "hPa",
        "kpa": "kPa",
        "mbar": "mbar",
        "bar": "bar",
        "psi": "psi",
    },
    "force": {"n": "N", "kn": "kN", "kg": "kg", "kgf": "kgf", "lbf": "lbf", "lb": "lb"},
}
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


# ----------------------------------------------------------------------------------------
# Reading the header and a sample
# ----------------------------------------------------------------------------------------


def _read_sample(path: str, delimiter: str | None, comment: str = "#"):
    with open(path, newline="") as f:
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
    for i, row in enumerate(csv.reader(io.StringIO("".join(rows)), delimiter=delimiter)):
        for j, cell in enumerate(row[: len(names)]):
            try:
                data[i, j] = float(cell)
                parsed[j] = True
            except ValueError:
                pass
    return names, data, parsed, delimiter


def _tokens(name: str) -> list[str]:
    s = re.sub(r"([a-z])([A-Z])", r"\1_\2", name)
    return [t for t in re.split(r"[^a-z0-9]+", s.lower()) if t]


def _bracket_unit(name: str) -> str | None:
    m = re.search(r"[\[(]([^\])]+)[\])]", name)
    if not m:
        return None
    u = m.group(1).strip().replace("²", "^2").replace("s2", "s^2")
    aliases = {"m/s/s": "m/s^2", "degrees": "deg", "dps": "deg/s", "sec": "s"}
    u = aliases.get(u, u)
    for k in UNITS:
        if k.lower() == u.lower():
            return k
    return None


def _strip(name: str) -> list[str]:
    """Tokens of a column name without a bracketed unit."""
    return _tokens(re.sub(r"[\[(][^\])]*[\])]", "", name))


def _unit_from_name(name: str, family: str) -> str | None:
    u = _bracket_unit(name)
    if u is not None and UNITS[u][0] == family:
        return u
    toks = _strip(name)
    words = _UNIT_WORDS.get(family, {})
    cand = toks if family == "time" else toks[1:]
    for t in reversed(cand):
        if t in words:
            return words[t]
    # "deg_s", "m_s2", "rad_s"
    joined = "".join(toks[-2:]) if len(toks) >= 3 else ""
    return words.get(joined)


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
    def __init__(self, names, data, parsed):
        self.names, self.data = names, data
        self.toks = [_strip(n) for n in names]
        self.numeric = [bool(np.any(np.isfinite(data[:, j]))) for j in range(len(names))]
        self.parsed = [bool(x) for x in parsed]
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
                v = self.data[:, j]
                dt = np.diff(v[np.isfinite(v)])
                dt = dt[dt > 0]
                if (
                    dt.size
                    and np.median(dt) >= 1.0
                    and np.all(v[np.isfinite(v)] % 1 == 0)
                ):
                    return (
                        j,
                        "ms",
                        (f"GUESS from integer stamps {np.median(dt):g} apart: check"),
                    )
                return j, "s", "GUESS (seconds): check"
        return None, "s", "TODO: no time column recognised"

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
            alt_unit = _unit_from_name(self.names[c], "length") or "m"
            ch = self.add(
                name,
                "position_ned",
                [a, b, c],
                "latitude/longitude/altitude",
                fixed=["deg", "deg", alt_unit],
                frame="lla",
            )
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
            self.add(
                nm("accel"),
                "specific_force",
                cols,
                'accelerometer, sensor axes (GUESS: use kind = "acceleration_ned" '
                "if the logger gives the kinematic acceleration in NED)",
            )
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
            if s & {"pressure", "press", "pstatic"} or t == ["baro", "p"]:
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
            elif s & {"baro", "alt", "altitude", "height"} and not s & _TIME_WORDS - {
                "s"
            }:
                self.add(
                    "_".join(t),
                    "altitude",
                    [j],
                    "barometric altitude above the ground (GUESS: if it is above "
                    'MSL, set datum = "msl" and [log] ground_altitude_msl)',
                )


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
    dup = epoch = False
    if tcol is not None:
        tv = data[:, tcol]
        tv = tv[np.isfinite(tv)]
        dup = bool(np.any(np.diff(tv) == 0))
        epoch = bool(tv.size and tv[0] * UNITS[tunit][1] > 1.0e8)
    return _render(path, names, delim, g, tcol, (tunit, tnote), dup, epoch)


def _render(path, names, delim, g, tcol, tu, dup, epoch) -> MapTemplate:
    tunit, tnote = tu
    L = _header_lines(path, delim, g) + _time_lines(g, tcol, tunit, tnote, dup, epoch)
    guesses = [] if "GUESS" not in tnote else [f"time unit {tunit}"]
    todos = int(tcol is None)
    for c in g.chans:
        L += _channel_lines(c, g)
        todos += sum(u == "TODO" for u in c.units)
        if "GUESS" in c.unit_note or "GUESS" in c.why:
            guesses.append(f"{c.name}: {c.kind} in {', '.join(sorted(set(c.units)))}")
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
    return MapTemplate(
        text="\n".join(L) + "\n",
        columns=list(names),
        channels=[c.name for c in g.chans],
        todos=todos,
        unmapped=unmapped,
        guesses=guesses,
    )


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
    if "origin_lla" in g.meta:
        L += [
            "[log]",
            f"origin_lla = {_toml_list(g.meta['origin_lla'])}   # GUESS: the first "
            "fix; NED origin of the lla frame",
            "",
        ]
    return L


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
