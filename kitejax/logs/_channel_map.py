"""CSV flight logs described by a TOML channel map: any logger, no code.

A channel map says which CSV columns make which channel, in which units and frame, with
which sensor placement, noise level and latency; which column is time; and which rows
to keep. Example (the full reference is in README section "Flight logs, channel maps and
virtual drop tests"):

```toml
[csv]
delimiter = ","          # default ","
comment = "#"            # data lines starting with it are skipped; a leading "#"
                         # on the header line is ignored

[log]
ground_altitude_msl = 1394.0        # m, for pressure channels and altitude datum "msl"
origin_lla = [32.9395, -106.9114, 1394.0]   # deg, deg, m: NED origin of "lla" frames

[time]
column = "time"
unit = "s"               # s, ms, us, min
offset = 0.0             # s, added after conversion
zero = "none"            # "first": the first kept row is t = 0
duplicates = "error"     # "drop-identical": drop rows repeating the previous row

[[filter]]               # optional, any number: rows must pass all of them
column = "state_name"
equals = ["main"]        # or min = ..., max = ... for a numeric column

[phases]                 # optional: a text column of flight phases (a flight
column = "state_name"    # computer's state); the log's meta["phases"] lists each
                         # change as [label, first time (s)] (descent fits use it)

[channels.gps]
kind = "position_ned"
frame = "lla"            # ned | enu | lla (lat/lon/alt -> NED about origin_lla)
columns = ["latitude", "longitude", "altitude#2"]   # "#2": 2nd column of that name
units = ["deg", "deg", "m"]
sigma = [1.0, 1.0, 2.0]  # SI, per component (or one number): white noise
markov_sigma = [0.3, 0.3, 0.5]  # optional Gauss-Markov part (SI) ...
markov_tau = 20.0        # ... with this correlation time (s): the fit then uses GLS
latency = 0.2            # s
hold = "drop"            # "drop": sample-and-hold repeats of the previous value -> gap

[channels.steering]      # a logged input (kind "control": [delta, deltaDelta])
kind = "control"
columns = ["depower", "steering"]
units = ["1", "1"]
interpolation = "previous"   # zero-order hold between samples (default "linear")

[channels.gps.sensor]
body = "canopy"
position = [0.0, 0.0, -0.5]       # m, body axes from the koush
euler321_deg = [0.0, 0.0, 0.0]    # or orientation = 3x3 C, v_body = C v_sensor
```

A unit written in a column header (`height (m)`, `Altitude (Ft-AGL)`, `t_ms`) must
agree with the map's unit for that column, and a channel may not name one column
twice (both errors). A CSV may start with a byte-order mark. Every loaded log then
goes through the plausibility checks of `kitejax.logs._sanity` (sample intervals for
the time unit, g at rest, pressure against height, free fall, jumps, positions
against velocities), each finding a `kitejax.LogWarning`.

Conversion of each column: `si = to_si(raw * scale + offset, unit)` (scale and offset in
the column's own units, for logger counts and zero offsets). Latitude/longitude/altitude
map to NED on a local tangent plane at `origin_lla` with the WGS-84 meridian and
prime-vertical radii of curvature at the origin (flat earth: good to ~1e-3 relative
within 10 km of the origin, not beyond).
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .._toml import ConfigError, Section, TomlDoc, load_toml, loads_toml
from ._flightlog import Channel, FlightLog, SensorPlacement, kind_dimension
from ._header_units import header_unit
from ._sanity import warn_log
from ._units import _SI, UNITS

__all__ = [
    "UNITS",
    "ChannelMap",
    "lla_to_ned",
    "load_channel_map",
    "load_log",
    "parse_channel_map",
    "read_csv_log",
    "read_csv_text",
    "unit_factor",
]

_KIND_FAMILY = {
    "position_ned": "length",
    "velocity_ned": "speed",
    "acceleration_ned": "acceleration",
    "altitude": "length",
    "pressure": "pressure",
    "angular_rate": "angular_rate",
    "specific_force": "acceleration",
    "attitude_quat": "dimensionless",
    "euler321": "angle",
    "seed_angles": "angle",
    "tether_force": "force",
    "control": "dimensionless",
    "reel_speed": "speed",
}
_FRAMES = {
    "position_ned": ("ned", "enu", "lla"),
    "velocity_ned": ("ned", "enu"),
    "acceleration_ned": ("ned", "enu"),
}

# WGS-84
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


def unit_factor(unit: str) -> tuple[str, float]:
    """`(family, factor to SI)` of a unit of the vocabulary [`UNITS`][].

    **Raises:** `ValueError` for an unknown unit.
    """
    try:
        return UNITS[unit]
    except KeyError:
        raise ValueError(f"unknown unit {unit!r}; known units: {list(UNITS)}") from None


def lla_to_ned(lat_deg, lon_deg, alt_m, origin_lla: Sequence[float]) -> np.ndarray:
    """Latitude/longitude/altitude to NED (m) on the local tangent plane at the origin.

    Flat-earth approximation with the WGS-84 meridian radius `M` and prime-vertical
    radius `N` at the origin: `n = (M + h0) dlat`, `e = (N + h0) cos(lat0) dlon`,
    `d = -(h - h0)`. Relative error about `d / R_earth` (1e-3 at 10 km); do not use it
    for records that go farther from the origin.

    **Arguments:** `lat_deg`, `lon_deg` (degrees), `alt_m` (m) arrays of equal shape;
    `origin_lla` = `[lat0_deg, lon0_deg, h0_m]`.

    **Returns:** array of shape `lat.shape + (3,)`.
    """
    lat0, lon0, h0 = (float(v) for v in origin_lla)
    phi0 = math.radians(lat0)
    s2 = math.sin(phi0) ** 2
    M = _A * (1.0 - _E2) / (1.0 - _E2 * s2) ** 1.5
    N = _A / math.sqrt(1.0 - _E2 * s2)
    dlat = np.radians(np.asarray(lat_deg, dtype=float) - lat0)
    dlon = np.radians(np.asarray(lon_deg, dtype=float) - lon0)
    n = (M + h0) * dlat
    e = (N + h0) * math.cos(phi0) * dlon
    d = -(np.asarray(alt_m, dtype=float) - h0)
    return np.stack([n, e, d], axis=-1)


# --------------------------------------------------------------------------------------
# The parsed map


@dataclass(frozen=True)
class ChannelSpec:
    name: str
    kind: str
    columns: tuple[str, ...]
    units: tuple[str, ...]
    scale: tuple[float, ...]
    offset: tuple[float, ...]
    frame: str
    datum: str
    components: tuple[str, ...]
    sigma: tuple[float, ...] | None
    latency: float
    hold: str
    sensor: SensorPlacement | None
    where: str  # "file:line" of the table, for messages
    columns_where: str
    markov_sigma: tuple[float, ...] | None = None
    markov_tau: float | None = None
    interpolation: str = "linear"


@dataclass(frozen=True)
class RowFilter:
    column: str
    equals: tuple[Any, ...] | None
    minimum: float | None
    maximum: float | None
    where: str


@dataclass(frozen=True)
class ChannelMap:
    """A parsed channel map (see the module docstring for the TOML format)."""

    path: str
    delimiter: str = ","
    comment: str = "#"
    time_column: str = "time"
    time_unit: str = "s"
    time_offset: float = 0.0
    time_zero: str = "none"
    duplicates: str = "error"
    filters: tuple[RowFilter, ...] = ()
    channels: tuple[ChannelSpec, ...] = ()
    meta: dict = field(default_factory=dict)
    csv_file: str | None = None
    time_where: str = ""
    phase_column: str | None = None
    phase_where: str = ""


def _floats_or_scalar(sec: Section, key: str, d: int, default: float):
    if key not in sec:
        sec.get_any(key, None)
        return (default,) * d
    v = sec.get_any(key)
    if isinstance(v, int | float) and not isinstance(v, bool):
        return (sec.get_float(key),) * d
    return tuple(sec.get_floats(key, length=d))


def _orientation(sec: Section) -> np.ndarray:
    has_m = "orientation" in sec
    has_e = "euler321_deg" in sec
    if has_m and has_e:
        raise sec.error("give either 'orientation' or 'euler321_deg', not both")
    if has_e:
        yaw, pitch, roll = np.radians(sec.get_floats("euler321_deg", length=3))
        cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        cr, sr = math.cos(roll), math.sin(roll)
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        return Rz @ Ry @ Rx
    if has_m:
        rows = sec.get_any("orientation")
        if (
            not isinstance(rows, list)
            or len(rows) != 3
            or not all(isinstance(r, list) and len(r) == 3 for r in rows)
            or not all(
                isinstance(x, int | float) and not isinstance(x, bool)
                for r in rows
                for x in r
            )
        ):
            raise sec.error(
                f"'orientation' must be a 3x3 list of numbers, got {rows!r}",
                "orientation",
            )
        return np.array(rows, dtype=float)
    sec.get_any("orientation", None)
    sec.get_any("euler321_deg", None)
    return np.eye(3)


def _parse_sensor(sec: Section) -> SensorPlacement:
    body = sec.get_str("body", "canopy")
    position = sec.get_floats("position", [0.0, 0.0, 0.0], length=3)
    C = _orientation(sec)
    sec.finish()
    try:
        return SensorPlacement(body=body, position=np.array(position), orientation=C)
    except ValueError as e:
        raise sec.error(str(e)) from None


def _channel_columns(sec: Section, kind: str) -> list[str]:
    """The `columns` of a channel table, checked against the kind's dimension."""
    try:
        d_kind = kind_dimension(kind)
    except ValueError as e:
        raise sec.error(str(e), "kind") from None
    columns = sec.get_any("columns")
    if isinstance(columns, str):
        columns = [columns]
    if (
        not isinstance(columns, list)
        or not columns
        or not all(isinstance(c, str) and c for c in columns)
    ):
        raise sec.error(
            f"'columns' must be a list of column names, got {columns!r}", "columns"
        )
    _no_repeated_columns(sec, columns)
    d = len(columns)
    if d_kind is not None and d != d_kind:
        raise sec.error(
            f"kind {kind!r} needs {d_kind} columns (one per component), got {d}: "
            f"{columns}",
            "columns",
        )
    return columns


def _no_repeated_columns(sec: Section, columns: list[str]) -> None:
    """A channel's components must come from different columns (`"x"` and `"x#1"`
    name the same one)."""
    seen: dict[str, int] = {}
    for i, col in enumerate(columns):
        key = col[: -len("#1")] if col.endswith("#1") else col
        if key in seen:
            raise sec.error(
                f"channel {sec.name.split('.', 1)[-1]!r} names column {col!r} twice "
                f"(components {seen[key] + 1} and {i + 1} of {columns}); each component "
                f"needs its own column",
                "columns",
            )
        seen[key] = i


def _channel_frame(sec: Section, name: str, kind: str, meta: dict) -> tuple[str, str]:
    """The `frame` and `datum` of a channel table, checked against the kind and the
    `[log]` metadata they need."""
    frame = sec.get_str("frame", "ned")
    if kind in _FRAMES:
        if frame not in _FRAMES[kind]:
            raise sec.error(
                f"frame for kind {kind!r} must be one of {list(_FRAMES[kind])}, got "
                f"{frame!r}",
                "frame",
            )
    elif "frame" in sec.data:
        raise sec.error(
            f"'frame' applies only to kinds {sorted(_FRAMES)}; kind {kind!r} is in "
            f"sensor axes (use [channels.{name}.sensor] orientation) or scalar",
            "frame",
        )
    datum = sec.get_str("datum", "ground", choices=("ground", "msl"))
    if "datum" in sec.data and kind != "altitude":
        raise sec.error("'datum' applies only to kind 'altitude'", "datum")
    if datum == "msl" and "ground_altitude_msl" not in meta:
        raise sec.error(
            "datum 'msl' needs [log] ground_altitude_msl (m) to refer to the ground",
            "datum",
        )
    if frame == "lla" and "origin_lla" not in meta:
        raise sec.error(
            "frame 'lla' needs [log] origin_lla = [lat_deg, lon_deg, h_m]", "frame"
        )
    return frame, datum


def _channel_units(
    doc: TomlDoc, sec: Section, name: str, kind: str, frame: str, columns
) -> list[str]:
    """The `units` of a channel table: one known unit per column, of the family the
    kind (and frame) needs."""
    d = len(columns)
    units = sec.get_any("units", None)
    if units is None:
        raise doc.error(f"missing required key 'units' in [channels.{name}]", sec.name)
    if isinstance(units, str):
        units = [units] * d
    if not isinstance(units, list) or not all(isinstance(u, str) for u in units):
        raise sec.error(
            f"'units' must be a unit or a list of units, got {units!r}", "units"
        )
    if len(units) != d:
        raise sec.error(
            f"need {d} units (one per column), got {len(units)}: {units}", "units"
        )
    if kind.startswith("output:"):
        families = [None] * d
    elif frame == "lla":
        families = ["angle", "angle", "length"]
    else:
        families = [_KIND_FAMILY[kind]] * d
    for col, u, fam in zip(columns, units, families, strict=True):
        if u not in UNITS:
            raise sec.error(
                f"unknown unit {u!r} for column {col!r}; known units: {list(UNITS)}",
                "units",
            )
        if fam is not None and UNITS[u][0] != fam:
            allowed = [k for k, v in UNITS.items() if v[0] == fam]
            raise sec.error(
                f"unit {u!r} of column {col!r} is a {UNITS[u][0]} unit, but kind "
                f"{kind!r}"
                + (" in frame 'lla'" if frame == "lla" else "")
                + f" needs {fam} here (one of {allowed})",
                "units",
            )
    return units


def _channel_components(sec: Section, d: int) -> tuple[str, ...]:
    """The optional `components` names of a channel table (`()` when absent)."""
    components = sec.get_any("components", None)
    if components is None:
        return ()
    if (
        not isinstance(components, list)
        or len(components) != d
        or not all(isinstance(c, str) for c in components)
    ):
        raise sec.error(
            f"'components' must be {d} names, got {components!r}", "components"
        )
    return tuple(components)


class _Noise(NamedTuple):
    sigma: tuple[float, ...] | None
    markov_sigma: tuple[float, ...] | None
    markov_tau: float | None


def _channel_noise(sec: Section, d: int) -> _Noise:
    """The stated noise of a channel table: white `sigma`, optional Gauss-Markov
    `markov_sigma` with its correlation time `markov_tau`."""
    sigma = None
    if "sigma" in sec:
        sigma = _floats_or_scalar(sec, "sigma", d, 1.0)
        if not all(s > 0 for s in sigma):
            raise sec.error(f"sigma must be > 0, got {list(sigma)}", "sigma")
    else:
        sec.get_any("sigma", None)
    markov_sigma, markov_tau = None, None
    if "markov_sigma" in sec:
        markov_sigma = _floats_or_scalar(sec, "markov_sigma", d, 0.0)
        if not all(s >= 0 for s in markov_sigma):
            raise sec.error(
                f"markov_sigma must be >= 0, got {list(markov_sigma)}", "markov_sigma"
            )
        if sigma is None:
            raise sec.error(
                "markov_sigma (the Gauss-Markov part of the noise) needs the "
                "white-noise 'sigma' of the channel too",
                "markov_sigma",
            )
        markov_tau = sec.get_float("markov_tau", None, positive=True)
        if markov_tau is None:
            raise sec.error(
                "markov_sigma needs markov_tau, the correlation time (s)",
                "markov_sigma",
            )
    elif "markov_tau" in sec:
        raise sec.error("markov_tau given without markov_sigma", "markov_tau")
    return _Noise(sigma, markov_sigma, markov_tau)


_INTERPOLATIONS = ("linear", "previous")


def _channel_interpolation(sec: Section, kind: str) -> str:
    """`interpolation` of a control channel: how the simulation reads the logged
    input between its samples, `"linear"` (default) or `"previous"` (zero-order
    hold: each sample held until the next, a step in the log a step in the input)."""
    if "interpolation" not in sec:
        return "linear"
    if kind != "control":
        raise sec.error(
            f'interpolation is an option of control channels (kind = "control"), '
            f"not of kind {kind!r}",
            "interpolation",
        )
    value = sec.get_any("interpolation")
    if value not in _INTERPOLATIONS:
        raise sec.error(
            f"unknown interpolation {value!r}; one of {list(_INTERPOLATIONS)} "
            f'("previous": zero-order hold)',
            "interpolation",
        )
    return value


def _parse_channel(doc: TomlDoc, name: str, sec: Section, meta: dict) -> ChannelSpec:
    where = doc.where(sec.name)
    kind = sec.get_str("kind")
    columns = _channel_columns(sec, kind)
    d = len(columns)
    frame, datum = _channel_frame(sec, name, kind, meta)
    units = _channel_units(doc, sec, name, kind, frame, columns)
    scale = _floats_or_scalar(sec, "scale", d, 1.0)
    offset = _floats_or_scalar(sec, "offset", d, 0.0)
    components = _channel_components(sec, d)
    noise = _channel_noise(sec, d)
    latency = sec.get_float("latency", 0.0)
    hold = sec.get_str("hold", "keep", choices=("keep", "drop"))
    interpolation = _channel_interpolation(sec, kind)
    sensor = None
    if "sensor" in sec:
        sensor = _parse_sensor(sec.sub("sensor"))
    else:
        sec.get_any("sensor", None)
    sec.finish()
    return ChannelSpec(
        name=name,
        kind=kind,
        columns=tuple(columns),
        units=tuple(units),
        scale=scale,
        offset=offset,
        frame=frame,
        datum=datum,
        components=components,
        sigma=noise.sigma,
        markov_sigma=noise.markov_sigma,
        markov_tau=noise.markov_tau,
        latency=latency,
        hold=hold,
        interpolation=interpolation,
        sensor=sensor,
        where=where,
        columns_where=doc.where(sec.name, "columns"),
    )


def _parse_csv_options(root: Section) -> tuple[str, str, str | None]:
    """`[csv]`: `(delimiter, comment, file)`."""
    csv_sec = root.sub("csv")
    delimiter = csv_sec.get_str("delimiter", ",")
    if len(delimiter) != 1:
        raise csv_sec.error(
            f"delimiter must be one character, got {delimiter!r}", "delimiter"
        )
    comment = csv_sec.get_str("comment", "#")
    csv_file = csv_sec.get_str("file", None)
    csv_sec.finish()
    return delimiter, comment, csv_file


def _parse_log_meta(root: Section) -> dict[str, Any]:
    """`[log]`: the log metadata (`ground_altitude_msl`, `origin_lla`, `description`)."""
    log_sec = root.sub("log")
    meta: dict[str, Any] = {}
    if "ground_altitude_msl" in log_sec:
        meta["ground_altitude_msl"] = log_sec.get_float("ground_altitude_msl")
    if "origin_lla" in log_sec:
        lat, lon, h = log_sec.get_floats("origin_lla", length=3)
        if not (-90 <= lat <= 90 and -180 <= lon <= 360):
            raise log_sec.error(
                f"origin_lla latitude/longitude out of range: {[lat, lon, h]}",
                "origin_lla",
            )
        meta["origin_lla"] = [lat, lon, h]
    if "description" in log_sec:
        meta["description"] = log_sec.get_str("description")
    log_sec.get_any("ground_altitude_msl", None)
    log_sec.get_any("origin_lla", None)
    log_sec.get_any("description", None)
    log_sec.finish()
    return meta


class _TimeOptions(NamedTuple):
    column: str
    unit: str
    offset: float
    zero: str
    duplicates: str


def _parse_time(root: Section) -> _TimeOptions:
    """`[time]` (required): the time column and its handling."""
    time_sec = root.sub("time", required=True)
    time_column = time_sec.get_str("column")
    time_unit = time_sec.get_str("unit", "s")
    if UNITS.get(time_unit, ("",))[0] != "time":
        allowed = [k for k, v in UNITS.items() if v[0] == "time"]
        raise time_sec.error(
            f"time unit must be one of {allowed}, got {time_unit!r}", "unit"
        )
    time_offset = time_sec.get_float("offset", 0.0)
    time_zero = time_sec.get_str("zero", "none", choices=("none", "first"))
    duplicates = time_sec.get_str(
        "duplicates", "error", choices=("error", "drop-identical")
    )
    time_sec.finish()
    return _TimeOptions(time_column, time_unit, time_offset, time_zero, duplicates)


def _parse_filters(doc: TomlDoc, root: Section) -> tuple[RowFilter, ...]:
    """`[[filter]]` tables: the row filters."""
    filters = []
    raw_filters = root.get_any("filter", [])
    if isinstance(raw_filters, dict):
        raw_filters = [raw_filters]
    if not isinstance(raw_filters, list):
        raise doc.error(
            f"'filter' must be [[filter]] tables, got {raw_filters!r}", None, "filter"
        )
    for i, fd in enumerate(raw_filters):
        if not isinstance(fd, dict):
            raise doc.error(f"filter {i + 1} must be a table, got {fd!r}", None, "filter")
        fs = Section(doc, "filter", fd)
        col = fs.get_str("column")
        equals = fs.get_any("equals", None)
        if equals is not None and not isinstance(equals, list):
            equals = [equals]
        lo = fs.get_float("min", None)
        hi = fs.get_float("max", None)
        if equals is None and lo is None and hi is None:
            raise fs.error(f"filter on column {col!r} needs 'equals' or 'min'/'max'")
        fs.finish()
        filters.append(
            RowFilter(
                column=col,
                equals=None if equals is None else tuple(equals),
                minimum=lo,
                maximum=hi,
                where=doc.where("filter", "column"),
            )
        )
    return tuple(filters)


def _parse_channels(doc: TomlDoc, root: Section, meta: dict) -> tuple[ChannelSpec, ...]:
    """`[channels.<name>]` tables (required, at least one)."""
    ch_root = root.sub("channels", required=True)
    specs = []
    for name in ch_root.keys():
        sub = ch_root.sub(name)
        if not isinstance(ch_root.data[name], dict):
            raise ch_root.error(f"channel {name!r} must be a table", name)
        specs.append(_parse_channel(doc, name, sub, meta))
    ch_root.finish()
    if not specs:
        raise doc.error("the channel map defines no channels", "channels")
    return tuple(specs)


def parse_channel_map(doc: TomlDoc) -> ChannelMap:
    """Validate a channel-map TOML document (see the module docstring).

    **Raises:** [`ConfigError`][] naming file:line and key for unknown keys, bad units
    (unknown, or not valid for the kind), wrong numbers of columns, bad frames.
    """
    root = doc.root()
    delimiter, comment, csv_file = _parse_csv_options(root)
    meta = _parse_log_meta(root)
    time = _parse_time(root)
    filters = _parse_filters(doc, root)
    specs = _parse_channels(doc, root, meta)
    # phase column
    ph_sec = root.sub("phases")
    phase_column = ph_sec.get_str("column", None)
    ph_sec.finish()
    # unknown top-level tables
    for key in doc.data:
        if key not in ("csv", "log", "time", "filter", "channels", "phases"):
            raise doc.error(
                f"unknown top-level key/table '{key}'; allowed: csv, log, time, filter, "
                f"channels, phases",
                None,
                key,
            )
    return ChannelMap(
        path=doc.path,
        delimiter=delimiter,
        comment=comment,
        time_column=time.column,
        time_unit=time.unit,
        time_offset=time.offset,
        time_zero=time.zero,
        duplicates=time.duplicates,
        filters=filters,
        channels=specs,
        meta=meta,
        csv_file=csv_file,
        time_where=doc.where("time", "column"),
        phase_column=phase_column,
        phase_where=doc.where("phases", "column"),
    )


def load_channel_map(path: str | os.PathLike) -> ChannelMap:
    """Read and validate a channel-map TOML file."""
    return parse_channel_map(load_toml(path))


# --------------------------------------------------------------------------------------
# CSV reading


@dataclass
class _Table:
    path: str
    header: list[str]
    rows: list[list[str]]
    lines: np.ndarray  # 1-based file line of each row
    index: dict[str, int]

    def column_index(self, name: str, where: str) -> int:
        if name in self.index:
            return self.index[name]
        raise ConfigError(
            f"{where}: column {name!r} not found in {self.path}; columns are "
            f"{self.header}"
        )

    def strings(self, name: str, where: str) -> np.ndarray:
        j = self.column_index(name, where)
        return np.array([r[j] for r in self.rows], dtype=object)

    def numbers(self, name: str, where: str) -> np.ndarray:
        j = self.column_index(name, where)
        out = np.empty(len(self.rows))
        for i, r in enumerate(self.rows):
            s = r[j]
            if s == "" or s.lower() in ("nan", "na", "null", "none"):
                out[i] = np.nan
                continue
            try:
                out[i] = float(s)
            except ValueError:
                raise ConfigError(
                    f"{self.path}:{self.lines[i]} column {name!r}: not a number: {s!r} "
                    f"(referenced by {where})"
                ) from None
        return out


def _read_file(path: str) -> str:
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:  # BOM accepted
            return f.read()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read file: {e.strerror}") from None


def _read_table(path: str, text: str, delimiter: str, comment: str) -> _Table:
    reader = csv.reader(io.StringIO(text), delimiter=delimiter)
    header = None
    rows: list[list[str]] = []
    lines: list[int] = []
    for raw in reader:
        line = reader.line_num
        if not raw or all(not c.strip() for c in raw):
            continue
        if header is None:
            header = [c.strip() for c in raw]
            if comment and header[0].startswith(comment):
                header[0] = header[0][len(comment) :].strip()
            continue
        if comment and raw[0].lstrip().startswith(comment):
            continue
        if len(raw) != len(header):
            raise ConfigError(
                f"{path}:{line}: {len(raw)} fields, the header has {len(header)}"
            )
        rows.append([c.strip() for c in raw])
        lines.append(line)
    if header is None or not rows:
        raise ConfigError(f"{path}: no header or no data rows")
    index: dict[str, int] = {}
    counts: dict[str, int] = {}
    for j, name in enumerate(header):
        counts[name] = counts.get(name, 0) + 1
        if counts[name] == 1:
            index[name] = j
        index[f"{name}#{counts[name]}"] = j
    return _Table(path, header, rows, np.array(lines), index)


def _apply_filters(table: _Table, cmap: ChannelMap) -> np.ndarray:
    keep = np.ones(len(table.rows), dtype=bool)
    for flt in cmap.filters:
        if flt.equals is not None:
            strings = table.strings(flt.column, flt.where)
            wanted = set()
            for v in flt.equals:
                wanted.add(str(v))
                if isinstance(v, int | float) and not isinstance(v, bool):
                    wanted.add(repr(float(v)))
            vals = np.array([s in wanted for s in strings])
            if not any(isinstance(v, str) for v in flt.equals):
                nums = table.numbers(flt.column, flt.where)
                vals = np.isin(nums, np.array([float(v) for v in flt.equals]))
            keep &= vals
        if flt.minimum is not None or flt.maximum is not None:
            nums = table.numbers(flt.column, flt.where)
            if flt.minimum is not None:
                keep &= nums >= flt.minimum
            if flt.maximum is not None:
                keep &= nums <= flt.maximum
    if not np.any(keep):
        raise ConfigError(
            f"{cmap.path}: the [[filter]] tables keep no rows of {table.path}"
        )
    return keep


def _convert(spec: ChannelSpec, raw: np.ndarray, meta: dict) -> np.ndarray:
    """Raw (N, d) columns -> SI values in the kind's frame."""
    scale = np.array(spec.scale)
    offset = np.array(spec.offset)
    x = raw * scale + offset
    if spec.frame == "lla":
        lat = x[:, 0] * (UNITS[spec.units[0]][1] * 180.0 / math.pi)
        lon = x[:, 1] * (UNITS[spec.units[1]][1] * 180.0 / math.pi)
        alt = x[:, 2] * UNITS[spec.units[2]][1]
        return lla_to_ned(lat, lon, alt, meta["origin_lla"])
    x = x * np.array([UNITS[u][1] for u in spec.units])
    if spec.frame == "enu":
        x = np.stack([x[:, 1], x[:, 0], -x[:, 2]], axis=1)
    if spec.kind == "altitude" and spec.datum == "msl":
        x = x - meta["ground_altitude_msl"]
    if spec.kind == "attitude_quat":
        # q and -q are one attitude: store the hemisphere with q0 >= 0.
        x = np.where(x[:, :1] < 0, -x, x)
    return x


def read_csv_log(
    csv_path: str | os.PathLike, channel_map: ChannelMap | TomlDoc | str | os.PathLike
) -> FlightLog:
    """Read a CSV flight log with a channel map.

    **Arguments:**

    - `csv_path`: the CSV file (first non-empty line is the header).
    - `channel_map`: a [`ChannelMap`][], a parsed TOML document, or the map's path.

    **Returns:** a [`FlightLog`][]: one [`Channel`][] per map entry, each keeping the
    rows where at least one of its components is present.

    **Raises:** [`ConfigError`][] naming the file and line (of the CSV or the map) for
    missing columns, non-numeric cells, non-monotonic or duplicate time stamps (with
    the CSV lines), channels that are all NaN, and filters that keep nothing.
    """
    path = os.fspath(csv_path)
    return read_csv_text(_read_file(path), path, channel_map)


def read_csv_text(
    text: str, path: str, channel_map: ChannelMap | TomlDoc | str | os.PathLike
) -> FlightLog:
    """As [`read_csv_log`][] for CSV text already in memory (`path` names it in
    messages)."""
    if isinstance(channel_map, TomlDoc):
        cmap = parse_channel_map(channel_map)
    elif isinstance(channel_map, ChannelMap):
        cmap = channel_map
    else:
        cmap = load_channel_map(channel_map)
    table = _read_table(path, text.removeprefix("\ufeff"), cmap.delimiter, cmap.comment)
    _check_columns(table, cmap, path)
    _check_header_units(table, cmap, path)
    idx = _kept_rows(table, cmap)
    t = _time_stamps(table, cmap, idx, path)
    channels = {
        spec.name: _read_channel(table, cmap, spec, idx, t, path)
        for spec in cmap.channels
    }
    meta = dict(cmap.meta)
    meta["map"] = cmap.path
    if cmap.phase_column is not None:
        meta.update(_phase_changes(table, cmap, idx, t))
    log = FlightLog(channels=channels, source=path, meta=meta)
    warn_log(log, cmap)
    return log


def _check_columns(table: _Table, cmap: ChannelMap, path: str) -> None:
    """Stage: every referenced column exists (one message listing all missing)."""
    missing = []
    for spec in cmap.channels:
        for col in spec.columns:
            if col not in table.index:
                missing.append(f"{col!r} (channel {spec.name!r}, {spec.columns_where})")
    if cmap.time_column not in table.index:
        missing.insert(0, f"{cmap.time_column!r} (time, {cmap.time_where})")
    if cmap.phase_column is not None and cmap.phase_column not in table.index:
        missing.append(f"{cmap.phase_column!r} (phases, {cmap.phase_where})")
    if missing:
        raise ConfigError(
            f"{path}: missing column(s) " + "; ".join(missing) + f". Columns in the "
            f"file: {table.header}"
        )


def _check_header_units(table: _Table, cmap: ChannelMap, path: str) -> None:
    """Stage: a unit written in a column header (`height (m)`, `t_ms`, `Altitude
    (Ft-AGL)`) must be the map's unit for that column (same factor to SI)."""
    pairs = [(cmap.time_column, cmap.time_unit, "time", cmap.time_where)]
    for spec in cmap.channels:
        pairs += [
            (col, u, f"channel {spec.name!r}", spec.columns_where)
            for col, u in zip(spec.columns, spec.units, strict=True)
        ]
    for col, unit, what, where in pairs:
        family, factor = UNITS[unit]
        if family == "dimensionless":
            continue
        header = table.header[table.index[col]]
        said = header_unit(header, family)
        if said is not None and not math.isclose(UNITS[said][1], factor, rel_tol=1e-9):
            raise ConfigError(
                f"{where}: column {header!r} of {path} ({what}) says its unit is "
                f"{said!r} in the header, but the map declares {unit!r}; correct the "
                f"map's unit (or the header if it is wrong)"
            )


def _kept_rows(table: _Table, cmap: ChannelMap) -> np.ndarray:
    """Stage: indices of the rows the filters keep (and, with `duplicates =
    "drop-identical"`, not repeating the previous row exactly)."""
    keep = _apply_filters(table, cmap)
    if cmap.duplicates == "drop-identical":
        same = np.zeros(len(table.rows), dtype=bool)
        for i in range(1, len(table.rows)):
            same[i] = table.rows[i] == table.rows[i - 1]
        keep &= ~same
    return np.flatnonzero(keep)


def _time_stamps(table: _Table, cmap: ChannelMap, idx: np.ndarray, path: str):
    """Stage: the kept rows' times in s (unit, offset, zero), checked to be numbers
    and strictly increasing (the CSV lines named otherwise)."""
    lines = table.lines
    t_all = table.numbers(cmap.time_column, cmap.time_where)
    t = t_all[idx] * UNITS[cmap.time_unit][1] + cmap.time_offset
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ConfigError(
            f"{path}: time column {cmap.time_column!r} is not a number at line(s) "
            f"{lines[idx[bad[:10]]].tolist()}"
        )
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        desc = ", ".join(
            f"lines {lines[idx[i]]}->{lines[idx[i + 1]]} "
            f"(t = {t[i]:.6g} -> {t[i + 1]:.6g})"
            for i in bad[:5]
        )
        what = "duplicate" if np.all(dt[bad] == 0) else "non-increasing"
        hint = (
            " (rows repeating the previous row exactly can be dropped with "
            '[time] duplicates = "drop-identical")'
            if cmap.duplicates == "error"
            else ""
        )
        raise ConfigError(
            f"{path}: {what} time stamps in column {cmap.time_column!r} at {desc}"
            + (f" and {bad.size - 5} more" if bad.size > 5 else "")
            + hint
        )
    return t - t[0] if cmap.time_zero == "first" else t


def _read_channel(table, cmap, spec: ChannelSpec, idx, t, path: str) -> Channel:
    """Stage: one map entry's [`Channel`][] (rows where any component is present)."""
    raw = np.stack([table.numbers(c, spec.columns_where)[idx] for c in spec.columns], 1)
    if spec.hold == "drop":
        rep = np.zeros(raw.shape[0], dtype=bool)
        rep[1:] = np.all(raw[1:] == raw[:-1], axis=1)
        raw = np.where(rep[:, None], np.nan, raw)
    if np.all(np.isnan(raw)):
        raise ConfigError(
            f"{spec.where}: channel {spec.name!r} is all NaN in {path} (columns "
            f"{list(spec.columns)}" + (" after the row filter)" if cmap.filters else ")")
        )
    values = _convert(spec, raw, cmap.meta)
    present = ~np.all(np.isnan(values), axis=1)
    d = values.shape[1]
    si_units = ()
    if spec.kind.startswith("output:"):
        si_units = tuple(_SI[UNITS[u][0]] for u in spec.units)
    meta = {}
    if spec.kind == "control":
        meta["interpolation"] = spec.interpolation
    if spec.kind == "pressure" and "ground_altitude_msl" in cmap.meta:
        meta["ground_altitude_msl"] = cmap.meta["ground_altitude_msl"]
    markov = None if spec.markov_sigma is None else np.array(spec.markov_sigma)[:d]
    try:
        return Channel(
            name=spec.name,
            kind=spec.kind,
            t=t[present],
            values=values[present],
            components=spec.components,
            units=si_units,
            sigma=None if spec.sigma is None else np.array(spec.sigma)[:d],
            markov_sigma=markov,
            markov_tau=spec.markov_tau,
            sensor=spec.sensor,
            latency=spec.latency,
            meta=meta,
        )
    except ValueError as e:
        raise ConfigError(f"{spec.where}: {e}") from None


def _phase_changes(table: _Table, cmap: ChannelMap, idx: np.ndarray, t) -> dict:
    """`phases`: `[label, first time]` at every change of the phase column's label
    (kept rows, in time order); `phase_column`, `phase_where` for messages."""
    labels = table.strings(cmap.phase_column, cmap.phase_where)[idx]
    changes = []
    for i, lab in enumerate(labels):
        if lab and (not changes or changes[-1][0] != lab):
            changes.append([str(lab), float(t[i])])
    return dict(phases=changes, phase_column=cmap.phase_column,
                phase_where=cmap.phase_where)  # fmt: skip


def find_map(csv_path: str | os.PathLike) -> str:
    """The channel map beside a CSV log: `<stem>.map.toml`, else `map.toml` in its
    folder.

    **Raises:** `FileNotFoundError` naming both candidates.
    """
    path = os.fspath(csv_path)
    stem = os.path.splitext(path)[0]
    candidates = [stem + ".map.toml", os.path.join(os.path.dirname(path), "map.toml")]
    for c in candidates:
        if os.path.isfile(c):
            return c
    raise FileNotFoundError(
        f"no channel map for {path}: looked for {candidates}; pass one explicitly"
    )


def load_log(
    log: str | os.PathLike, channel_map: str | os.PathLike | None = None
) -> FlightLog:
    """Load a flight log: a CSV file (with its map, found beside it if not given) or a
    virtual drop-test folder (`log.csv` + `map.toml` [+ `truth.json`]).

    **Returns:** the [`FlightLog`][]; for a folder with `truth.json`, `meta["truth"]`
    is its path.
    """
    log = os.fspath(log)
    truth = None
    if os.path.isdir(log):
        folder = log
        log = os.path.join(folder, "log.csv")
        if not os.path.isfile(log):
            raise FileNotFoundError(f"{folder}: no log.csv in this folder")
        if os.path.isfile(os.path.join(folder, "truth.json")):
            truth = os.path.join(folder, "truth.json")
    elif not os.path.isfile(log):
        raise FileNotFoundError(f"flight log {log!r} not found")
    mp = os.fspath(channel_map) if channel_map is not None else find_map(log)
    out = read_csv_log(log, mp)
    if truth is not None:
        out.meta["truth"] = truth
    return out


def channel_map_from_text(text: str, path: str = "<map>") -> ChannelMap:
    """Parse a channel map from TOML text (used by the presets)."""
    return parse_channel_map(loads_toml(text, path))
