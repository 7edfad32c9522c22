"""Channel maps: unit conversion, frames, placement, filters and validation errors."""

import math

import numpy as np
import pytest

from kitejax._toml import ConfigError
from kitejax.logs._channel_map import UNITS, lla_to_ned, load_log, read_csv_log

CSV = """\
#time_ms,phase,lat,lon,alt_ft,vE,vN,vU,gx,gy,gz,load,ctl_sym,ctl_asym,speed_kn
0,drogue,52.0,4.0,1000,1,2,-3,10,0,0,100,0,50,10
100,main,52.0001,4.0001,990,1,2,-3,10,0,0,100,10,50,10
200,main,52.0002,4.0002,980,1,2,-3,nan,nan,nan,101,20,50,10
300,main,52.0003,4.0003,970,1,2,-3,10,5,0,102,30,50,10
"""

MAP = """\
[log]
origin_lla = [52.0, 4.0, 304.8]
ground_altitude_msl = 10.0

[time]
column = "time_ms"
unit = "ms"
offset = 1.5

[channels.gps]
kind = "position_ned"
frame = "lla"
columns = ["lat", "lon", "alt_ft"]
units = ["deg", "deg", "ft"]
sigma = [1.0, 1.0, 2.0]
latency = 0.2
[channels.gps.sensor]
position = [0.5, 0.0, 0.0]

[channels.vel]
kind = "velocity_ned"
frame = "enu"
columns = ["vE", "vN", "vU"]
units = "km/h"

[channels.gyro]
kind = "angular_rate"
columns = ["gx", "gy", "gz"]
units = "deg/s"
scale = 2.0
offset = [0.0, -1.0, 0.0]
[channels.gyro.sensor]
body = "canopy"
position = [1.0, 0.0, 0.0]
euler321_deg = [90.0, 0.0, 0.0]

[channels.load]
kind = "tether_force"
columns = ["load"]
units = "kg"

[channels.ctl]
kind = "control"
columns = ["ctl_sym", "ctl_asym"]
units = ["%", "%"]

[channels.airspeed]
kind = "output:airspeed"
columns = ["speed_kn"]
units = ["kn"]
"""


@pytest.fixture
def files(tmp_path):
    def write(csv_text=CSV, map_text=MAP):
        c = tmp_path / "log.csv"
        m = tmp_path / "log.map.toml"
        c.write_text(csv_text)
        m.write_text(map_text)
        return c, m

    return write


def test_units_vocabulary():
    assert UNITS["kn"][1] == pytest.approx(0.514444, rel=1e-6)
    assert UNITS["kg"] == ("force", 9.80665)
    assert UNITS["lbf"][1] == pytest.approx(4.448222, rel=1e-6)
    assert UNITS["mbar"][1] == UNITS["hPa"][1] == 100.0
    assert UNITS["g"][1] == 9.80665 and UNITS["ft"][1] == 0.3048


def test_conversions_frames_and_placement(files):
    c, m = files()
    log = read_csv_log(c, m)
    assert log.names() == ("gps", "vel", "gyro", "load", "ctl", "airspeed")
    np.testing.assert_allclose(log["gps"].t, 1.5 + np.array([0.0, 0.1, 0.2, 0.3]))
    np.testing.assert_allclose(log["vel"].t, 1.5 + np.array([0.0, 0.1, 0.2, 0.3]))
    # ENU km/h -> NED m/s
    np.testing.assert_allclose(log["vel"].values[0], np.array([2.0, 1.0, 3.0]) / 3.6)
    # gyro: (raw * 2 + offset) deg/s; the all-NaN row is dropped from this channel
    g = log["gyro"]
    assert g.t.shape == (3,)
    np.testing.assert_allclose(g.values[-1], np.radians([20.0, 9.0, 0.0]))
    np.testing.assert_allclose(
        g.sensor.orientation,
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        atol=1e-15,
    )
    np.testing.assert_allclose(
        log["load"].values[:, 0], 9.80665 * np.array([100, 100, 101, 102])
    )
    np.testing.assert_allclose(log["ctl"].values[1], [0.1, 0.5])
    assert log["airspeed"].units == ("m/s",)
    np.testing.assert_allclose(log["airspeed"].values[0], 10 * 1852 / 3600)
    gps = log["gps"]
    assert gps.latency == 0.2 and gps.sigma.tolist() == [1.0, 1.0, 2.0]
    np.testing.assert_allclose(gps.sensor.position, [0.5, 0.0, 0.0])
    # altitude 1000 ft = origin altitude 304.8 m -> D = 0
    assert gps.values[0, 2] == pytest.approx(0.0, abs=1e-9)
    assert gps.values[1, 2] == pytest.approx(10 * 0.3048)
    assert log.meta["ground_altitude_msl"] == 10.0


def _ecef(lat, lon, h):
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    lat, lon = np.radians(lat), np.radians(lon)
    N = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    return np.array(
        [
            (N + h) * np.cos(lat) * np.cos(lon),
            (N + h) * np.cos(lat) * np.sin(lon),
            (N * (1 - e2) + h) * np.sin(lat),
        ]
    )


@pytest.mark.parametrize("lat0", [0.0, 32.94, 52.17, -70.0])
def test_lla_to_ned_against_exact_ecef(lat0):
    """Flat-earth NED vs the exact geodetic -> ECEF -> local NED rotation."""
    lon0, h0 = 4.43, 120.0
    rng = np.random.default_rng(0)
    for _ in range(20):
        dn, de, dh = rng.uniform(-3000, 3000, 3)
        lat = lat0 + dn / 111_000.0
        lon = lon0 + de / (111_000.0 * math.cos(math.radians(lat0)))
        h = h0 + dh / 10
        d = _ecef(lat, lon, h) - _ecef(lat0, lon0, h0)
        la, lo = math.radians(lat0), math.radians(lon0)
        R = np.array(
            [
                [
                    -math.sin(la) * math.cos(lo),
                    -math.sin(la) * math.sin(lo),
                    math.cos(la),
                ],
                [-math.sin(lo), math.cos(lo), 0.0],
                [
                    -math.cos(la) * math.cos(lo),
                    -math.cos(la) * math.sin(lo),
                    -math.sin(la),
                ],
            ]
        )
        exact = R @ d
        ned = lla_to_ned(lat, lon, h, [lat0, lon0, h0])
        dist = np.linalg.norm(exact)
        # flat-earth error: horizontal ~ d^2/R relative, vertical drop d^2 / (2 R)
        assert np.linalg.norm(ned - exact) < 1e-3 * dist + dist**2 / 6.0e6


def test_filter_hold_duplicates_and_zero(files, tmp_path):
    csv_text = CSV.replace("300,main", "200,main", 1)  # duplicate time, different row
    c, m = files(csv_text)
    with pytest.raises(
        ConfigError, match=r"log.csv: duplicate time stamps .* lines 4->5"
    ):
        read_csv_log(c, m)
    dup = CSV + CSV.splitlines()[-1] + "\n"  # an exact repeat of the last row
    c, m = files(dup)
    with pytest.raises(ConfigError, match="drop-identical"):
        read_csv_log(c, m)
    m.write_text(
        MAP.replace(
            "offset = 1.5", 'offset = 1.5\nduplicates = "drop-identical"\nzero = "first"'
        )
    )
    log = read_csv_log(c, m)
    assert log["load"].t.tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3])
    # filter + hold
    mp = MAP + '\n[[filter]]\ncolumn = "phase"\nequals = ["main"]\n'
    mp = mp.replace('units = ["%", "%"]', 'units = ["%", "%"]\nhold = "drop"')
    c, m = files(CSV, mp)
    log = read_csv_log(c, m)
    assert log["load"].t.shape == (3,)
    # ctl is unchanged between rows?  it changes each row: all kept
    assert log["ctl"].t.shape == (3,)
    mp2 = mp.replace(
        'columns = ["load"]\nunits = "kg"',
        'columns = ["load"]\nunits = "kg"\nhold = "drop"',
    )
    c, m = files(CSV, mp2)
    assert read_csv_log(c, m)["load"].t.shape == (3,)
    csv_hold = CSV.replace("101,20", "100,20")
    c, m = files(csv_hold, mp2)
    assert read_csv_log(c, m)["load"].t.shape == (2,)  # the held repeat is a gap


def test_numeric_filter_and_load_log_finds_map(files):
    c, m = files(CSV, MAP + '\n[[filter]]\ncolumn = "time_ms"\nmin = 100\nmax = 250\n')
    log = load_log(c)  # finds log.map.toml beside log.csv
    assert log["load"].t.shape == (2,)
    with pytest.raises(FileNotFoundError, match="no channel map"):
        other = c.with_name("other.csv")
        other.write_text(CSV)
        (c.parent / "log.map.toml").unlink()
        load_log(other)


def _err(files, map_text, match, csv_text=CSV):
    c, m = files(csv_text, map_text)
    with pytest.raises(ConfigError, match=match):
        read_csv_log(c, m)


def test_missing_column_names_map_line_and_csv_columns(files):
    bad = MAP.replace('columns = ["load"]', 'columns = ["lod"]')
    line = bad.splitlines().index('columns = ["lod"]') + 1
    _err(
        files,
        bad,
        rf"missing column\(s\) 'lod' \(channel 'load', .*log.map.toml:{line} "
        r".*Columns in the file: \['time_ms'",
    )


def test_unit_mismatch_and_unknown_unit(files):
    _err(
        files,
        MAP.replace('units = "kg"', 'units = "m/s"'),
        r"unit 'm/s' of column 'load' is a speed unit, but kind 'tether_force' "
        r"needs force",
    )
    _err(
        files,
        MAP.replace('units = ["deg", "deg", "ft"]', 'units = ["deg", "m", "ft"]'),
        r"in frame 'lla' needs angle",
    )
    _err(
        files,
        MAP.replace('units = "deg/s"', 'units = "dps"'),
        r"log.map.toml:\d+ key 'channels.gyro.units': unknown unit 'dps'",
    )


def test_unknown_keys_and_bad_tables(files):
    _err(
        files,
        MAP.replace("latency = 0.2", "latncy = 0.2"),
        r"log.map.toml:\d+ key 'channels.gps.latncy': unknown key 'latncy'",
    )
    _err(files, MAP + "\n[extra]\nx = 1\n", r"unknown top-level key/table 'extra'")
    _err(
        files,
        MAP.replace(
            '[channels.gyro.sensor]\nbody = "canopy"',
            '[channels.gyro.sensor]\nbody = "canopy"\npos = [0, 0, 0]',
        ),
        r"unknown key 'pos'",
    )
    _err(
        files,
        MAP.replace('kind = "tether_force"', 'kind = "load_cell"'),
        r"unknown channel kind 'load_cell'",
    )
    _err(
        files,
        MAP.replace('columns = ["gx", "gy", "gz"]', 'columns = ["gx", "gy"]'),
        r"kind 'angular_rate' needs 3 columns",
    )
    _err(
        files,
        MAP.replace('kind = "tether_force"', 'kind = "tether_force"\nframe = "ned"'),
        r"'frame' applies only to kinds",
    )
    _err(
        files,
        MAP.replace(
            "euler321_deg = [90.0, 0.0, 0.0]",
            "orientation = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]",
        ),
        r"proper rotation",
    )
    _err(
        files,
        MAP.replace("origin_lla = [52.0, 4.0, 304.8]\n", ""),
        r"frame 'lla' needs \[log\] origin_lla",
    )


def test_time_errors_name_csv_lines(files):
    csv_text = CSV.replace("200,main", "50,main")
    _err(
        files,
        MAP,
        r"log.csv: non-increasing time stamps in column 'time_ms' at lines 3->4",
        csv_text,
    )
    _err(
        files,
        MAP.replace('column = "time_ms"', 'column = "t"'),
        r"missing column\(s\) 't' \(time",
    )
    _err(files, MAP.replace('unit = "ms"', 'unit = "m"'), r"time unit must be one of")
    _err(
        files,
        MAP,
        r"log.csv:2 column 'load': not a number: 'x'",
        CSV.replace("100,0,50,10\n1", "x,0,50,10\n1"),
    )


def test_all_nan_channel_and_filter_keeping_nothing(files):
    csv_text = (
        CSV.replace(",100,", ",nan,").replace(",101,", ",nan,").replace(",102,", ",nan,")
    )
    _err(files, MAP, r"channel 'load' is all NaN .*columns \['load'\]", csv_text)
    _err(
        files,
        MAP + '\n[[filter]]\ncolumn = "phase"\nequals = ["landed"]\n',
        r"keep no rows",
    )
    _err(
        files,
        MAP,
        r"log.csv:3: 14 fields, the header has 15",
        CSV.replace("100,main,", "100,", 1),
    )


def test_docs_examples_parse(repo_root):
    """The channel map of the flight-logs guide and the sensor file of the sensors
    reference are valid."""
    import re

    from kitejax._toml import loads_toml
    from kitejax.identify._virtual import parse_sensors
    from kitejax.logs._channel_map import channel_map_from_text

    guide = (repo_root / "docs" / "logs" / "index.md").read_text()
    block = re.findall(r"```toml\n(.*?)```", guide, re.S)[0]
    cmap = channel_map_from_text(block, "docs/logs/index.md")
    assert [c.name for c in cmap.channels] == ["gps", "baro"]
    sensors = (repo_root / "docs" / "reference" / "sensors.md").read_text()
    block = re.findall(r"```toml\n(.*?)```", sensors, re.S)[0]
    suite = parse_sensors(loads_toml(block, "docs/reference/sensors.md"))
    assert "baro" in [s.name for s in suite.sensors]
