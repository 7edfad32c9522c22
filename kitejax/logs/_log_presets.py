"""Presets for two real logger formats: each is a channel map written out in TOML.

- `telemega_log(path)`: Altus Metrum TeleMega CSV export (`ao-dump`/AltosUI "Export
  CSV"), e.g. the Prometheus rocket log of RocketPy's data set.
- `altimeter_map_text(...)`: a generic altimeter (time, altitude, optional phase column,
  accelerometer and GNSS) for rocketry and airdrop recorders.
- `kitepower_log(path)`: Kitepower / TU Delft flight-data CSV (awegroup/
  Flightdata08102019, CC-BY 4.0), one pumping cycle per file.

Each preset is nothing but a channel map (`telemega_map_text`, `kitepower_map_text`
return the TOML; `write_preset_map` writes it), so a user with a similar logger can copy
and edit it instead of writing code.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence

from .._atomic import atomic_write_text
from .._toml import ConfigError
from ._channel_map import channel_map_from_text, read_csv_log
from ._flightlog import FlightLog

__all__ = [
    "altimeter_map_text",
    "kitepower_log",
    "kitepower_map_text",
    "telemega_log",
    "telemega_map_text",
    "write_preset_map",
]

TELEMEGA_PHASES = ("boost", "coast", "drogue", "main", "landed")
KITEPOWER_PHASES = ("pp-ro", "pp-ri", "pp-rori", "pp-riro")


def _fmt(x: float) -> str:
    return repr(float(x))


def _phase_filter(column: str, phases: Sequence[str] | None, known) -> str:
    if phases is None:
        return ""
    phases = list(phases)
    bad = [p for p in phases if p not in known]
    if bad or not phases:
        raise ValueError(f"unknown phase(s) {bad or phases}; known phases: {list(known)}")
    return (
        "\n[[filter]]\n"
        f'column = "{column}"\n'
        "equals = [" + ", ".join(f'"{p}"' for p in phases) + "]\n"
    )


def telemega_map_text(
    *,
    origin_lla: Sequence[float],
    ground_altitude_msl: float,
    phases: Sequence[str] | None = None,
) -> str:
    """The channel map of a TeleMega CSV export.

    **Arguments:**

    - `origin_lla`: `[lat_deg, lon_deg, h_msl_m]` of the NED origin (the pad).
    - `ground_altitude_msl`: pad altitude above MSL (m) (for static pressure).
    - `phases`: keep only these `state_name` phases (default: all rows).

    **Returns:** the TOML text.
    """
    lat, lon, h = (float(v) for v in origin_lla)
    return f"""\
# Channel map: Altus Metrum TeleMega CSV export (kitejax preset "telemega").
# The header line starts with "#version"; the leading "#" is ignored. The file has two
# columns named "altitude": the first is the barometric altitude above MSL, the second
# ("altitude#2") the GPS altitude above MSL.

[csv]
delimiter = ","
comment = "#"

[log]
description = "TeleMega flight computer (Altus Metrum) CSV export"
ground_altitude_msl = {_fmt(ground_altitude_msl)}   # m, pad
origin_lla = [{_fmt(lat)}, {_fmt(lon)}, {_fmt(h)}]   # deg, deg, m: NED origin (pad)

[time]
column = "time"
unit = "s"
# The export repeats some rows verbatim (same time stamp, same values): drop them.
duplicates = "drop-identical"
{_phase_filter("state_name", phases, TELEMEGA_PHASES)}
[phases]
column = "state_name"   # boost, coast, drogue, main, landed (descent fits use it)

[channels.pressure]
kind = "pressure"
columns = ["pressure"]
units = ["Pa"]
sigma = 5.0          # Pa, MS5607 barometer, nominal

[channels.height]
kind = "altitude"    # barometric height above the pad (TeleMega's own conversion)
columns = ["height"]
units = ["m"]
sigma = 0.5

[channels.gps]
kind = "position_ned"
frame = "lla"
columns = ["latitude", "longitude", "altitude#2"]
units = ["deg", "deg", "m"]
sigma = [2.0, 2.0, 4.0]
latency = 0.0
# GPS fixes come about once a second; the rows in between repeat the last fix.
hold = "drop"

# The IMU columns (accel_x.., gyro_roll..) are left out: in this export they are frozen
# during the descent (TeleMega stops logging the IMU after boost/coast at low rates).
"""


def _telemega_pad(path: str) -> tuple[list[float], float]:
    """GPS latitude, longitude, altitude of the first data row (the pad)."""
    with open(path, encoding="utf-8-sig", newline="") as f:
        reader = csv.reader(f)
        header = [c.strip() for c in next(reader)]
        header[0] = header[0].lstrip("#").strip()
        try:
            i_lat = header.index("latitude")
            i_lon = header.index("longitude")
            i_alt = [i for i, c in enumerate(header) if c == "altitude"][1]
        except (ValueError, IndexError):
            raise ConfigError(
                f"{path}:1: not a TeleMega CSV export (needs columns latitude, longitude "
                f"and two 'altitude' columns); header: {header}"
            ) from None
        for row in reader:
            try:
                lat, lon, alt = float(row[i_lat]), float(row[i_lon]), float(row[i_alt])
            except (ValueError, IndexError):
                continue
            if lat == lat and lon == lon and alt == alt:  # not NaN
                return [lat, lon, alt], alt
    raise ConfigError(f"{path}: no row with a GPS fix")


def telemega_log(
    path: str | os.PathLike,
    *,
    phases: Sequence[str] | None = None,
    origin_lla: Sequence[float] | None = None,
    ground_altitude_msl: float | None = None,
) -> FlightLog:
    """Load a TeleMega CSV export.

    **Arguments:**

    - `path`: the CSV file.
    - `phases`: keep only these `state_name` phases (e.g. `["main"]`).
    - `origin_lla`, `ground_altitude_msl`: NED origin and pad altitude; default: the
      GPS fix of the first row with one (the pad).

    **Returns:** a [`FlightLog`][] with channels `pressure` (Pa), `height` (m above
    the pad), `gps` (NED position, m).
    """
    path = os.fspath(path)
    if origin_lla is None or ground_altitude_msl is None:
        pad, alt = _telemega_pad(path)
        origin_lla = pad if origin_lla is None else origin_lla
        ground_altitude_msl = alt if ground_altitude_msl is None else ground_altitude_msl
    text = telemega_map_text(
        origin_lla=origin_lla, ground_altitude_msl=ground_altitude_msl, phases=phases
    )
    return read_csv_log(path, channel_map_from_text(text, "<preset telemega>"))


def kitepower_map_text(*, phases: Sequence[str] | None = None) -> str:
    """The channel map of a Kitepower flight-data CSV (awegroup/Flightdata08102019).

    **Arguments:**

    - `phases`: keep only these `flight_phase` labels (`"pp-ro"` reel-out,
      `"pp-ri"` reel-in, `"pp-rori"`, `"pp-riro"` transitions); default all rows.

    **Returns:** the TOML text.
    """
    return f"""\
# Channel map: Kitepower / TU Delft kite flight data, 10 Hz (kitejax preset "kitepower").
# Data: awegroup/Flightdata08102019 (CC-BY 4.0). Two Pixhawk units on the kite: kite_0
# (velocity, attitude) and kite_1 (velocity, attitude, NED acceleration, body rates);
# tether force and reel-out speed at the ground station.

[log]
description = "Kitepower V3 kite, pumping cycle (awegroup/Flightdata08102019)"

[time]
column = "time"      # Unix time stamp
unit = "s"
zero = "first"       # t = 0 at the first kept row
{_phase_filter("flight_phase", phases, KITEPOWER_PHASES)}
[channels.position]
kind = "position_ned"
frame = "enu"        # east, north, up of the kite relative to the ground station
columns = ["kite_pos_east", "kite_pos_north", "kite_height"]
units = ["m", "m", "m"]

[channels.velocity]
kind = "velocity_ned"
columns = ["kite_0_vx", "kite_0_vy", "kite_0_vz"]
units = ["m/s", "m/s", "m/s"]

[channels.velocity_1]
kind = "velocity_ned"
columns = ["kite_1_vx", "kite_1_vy", "kite_1_vz"]
units = ["m/s", "m/s", "m/s"]

[channels.attitude]
kind = "euler321"    # kitejax order: yaw, pitch, roll (NED -> FRD of the sensor)
columns = ["kite_1_yaw", "kite_1_pitch", "kite_1_roll"]
units = ["deg", "deg", "deg"]

[channels.angular_rate]
kind = "angular_rate"
columns = ["kite_1_roll_rate", "kite_1_pitch_rate", "kite_1_yaw_rate"]
units = ["rad/s", "rad/s", "rad/s"]

[channels.acceleration]
kind = "acceleration_ned"   # kinematic acceleration in NED (not specific force)
columns = ["kite_1_ax", "kite_1_ay", "kite_1_az"]
units = ["m/s^2", "m/s^2", "m/s^2"]

[channels.tether_force]
kind = "tether_force"
columns = ["ground_tether_force"]
units = ["kg"]       # kilogram-force, converted to N

[channels.reel_speed]
kind = "reel_speed"
columns = ["ground_tether_reelout_speed"]
units = ["m/s"]

[channels.control]
kind = "control"     # [delta, deltaDelta] = [depower, steering] as fractions
columns = ["kite_actual_depower", "kite_actual_steering"]
units = ["%", "%"]

[channels.airspeed]
kind = "output:airspeed"   # Pitot apparent wind speed
columns = ["airspeed_apparent_windspeed"]
units = ["m/s"]
"""


def kitepower_log(
    path: str | os.PathLike, *, phases: Sequence[str] | None = None
) -> FlightLog:
    """Load a Kitepower flight-data CSV.

    **Arguments:**

    - `path`: the CSV file.
    - `phases`: keep only these `flight_phase` labels.

    **Returns:** a [`FlightLog`][] with channels `position`, `velocity`, `velocity_1`
    (NED), `attitude` (3-2-1 Euler), `angular_rate`, `acceleration` (NED),
    `tether_force` (N), `reel_speed` (m/s), `control` (depower, steering as fractions)
    and `airspeed` (m/s).
    """
    text = kitepower_map_text(phases=phases)
    return read_csv_log(path, channel_map_from_text(text, "<preset kitepower>"))


def altimeter_map_text(
    *,
    time: str = "time",
    time_unit: str = "s",
    altitude: str = "altitude",
    altitude_unit: str = "m",
    ground_altitude_msl: float | None = None,
    sigma: float = 1.0,
    phase_column: str | None = None,
    acceleration: Sequence[str] | None = None,
    acceleration_unit: str = "m/s^2",
    gnss: Sequence[str] | None = None,
    origin_lla: Sequence[float] | None = None,
) -> str:
    """A generic altimeter's channel map (rocketry and airdrop recorders): time, the
    altitude, and optionally a phase column, a 3-axis accelerometer and GNSS.

    **Arguments:**

    - `time`, `time_unit`: the time column and its unit.
    - `altitude`, `altitude_unit`: the altitude column; above ground unless
      `ground_altitude_msl` (m) is given, then above mean sea level.
    - `sigma`: the altitude noise (m).
    - `phase_column`: a text column of flight phases (`[phases] column`).
    - `acceleration`: three columns of specific force (accelerometer, sensor axes
      aligned with north, east, down; give a `[channels.accel.sensor]` orientation
      by editing the map otherwise).
    - `gnss`: latitude, longitude (deg) and altitude (m MSL) columns; needs
      `origin_lla`.

    **Returns:** the TOML text (edit it freely: it is an ordinary channel map).
    """
    if gnss is not None and origin_lla is None:
        raise ValueError("gnss columns need origin_lla = [lat_deg, lon_deg, h_msl_m]")
    log = ['description = "altimeter log (kitejax preset altimeter)"']
    if ground_altitude_msl is not None:
        log.append(f"ground_altitude_msl = {_fmt(ground_altitude_msl)}   # m")
    if origin_lla is not None:
        log.append("origin_lla = [" + ", ".join(_fmt(v) for v in origin_lla) + "]")
    datum = "" if ground_altitude_msl is None else 'datum = "msl"\n'
    text = '# Channel map: a generic altimeter (kitejax preset "altimeter").\n\n'
    text += "[log]\n" + "\n".join(log) + "\n\n"
    text += f'[time]\ncolumn = "{time}"\nunit = "{time_unit}"\n\n'
    if phase_column is not None:
        text += f'[phases]\ncolumn = "{phase_column}"\n\n'
    text += (
        f'[channels.altitude]\nkind = "altitude"\n{datum}columns = ["{altitude}"]\n'
        f'units = ["{altitude_unit}"]\nsigma = {_fmt(sigma)}\n'
    )
    if acceleration is not None:
        cols = ", ".join(f'"{c}"' for c in acceleration)
        text += (
            f'\n[channels.accel]\nkind = "specific_force"\ncolumns = [{cols}]\n'
            f'units = ["{acceleration_unit}", "{acceleration_unit}", '
            f'"{acceleration_unit}"]\n'
        )
    if gnss is not None:
        cols = ", ".join(f'"{c}"' for c in gnss)
        text += (
            f'\n[channels.gnss]\nkind = "position_ned"\nframe = "lla"\n'
            f'columns = [{cols}]\nunits = ["deg", "deg", "m"]\n'
            f'sigma = [2.0, 2.0, 4.0]\nhold = "drop"\n'
        )
    return text


def write_preset_map(name: str, path: str | os.PathLike, **kwargs) -> None:
    """Write a preset's channel map to a TOML file (atomically).

    **Arguments:** `name`: `"telemega"` or `"kitepower"`; `kwargs` as for
    [`telemega_map_text`][] / [`kitepower_map_text`][].
    """
    if name == "telemega":
        text = telemega_map_text(**kwargs)
    elif name == "kitepower":
        text = kitepower_map_text(**kwargs)
    elif name == "altimeter":
        text = altimeter_map_text(**kwargs)
    else:
        raise ValueError(
            f"unknown preset {name!r}; presets: 'telemega', 'kitepower', 'altimeter'"
        )
    atomic_write_text(path, text)
