"""Units and timing sanity at load time (kitejax.logs._sanity, the channel-map checks):
each wrong input gives its error or LogWarning, judged by physics computed here
independently (free fall, ISA pressure, integrated velocity, g); the bundled and real
logs give none."""

import math
import pathlib
import shutil
import warnings

import numpy as np
import pytest

import kitejax
from kitejax._toml import ConfigError
from kitejax.logs import (
    Channel,
    FlightLog,
    LogWarning,
    check_log,
    kitepower_log,
    load_log,
    telemega_log,
)

ROOT = pathlib.Path(__file__).resolve().parents[2]
VIRTUAL = ROOT / "data" / "virtual"
G0 = 9.80665
FT = 0.3048  # m, exactly (international foot)
PROMETHEUS = "rocketpy-prometheus-2022/2022-06-24-serial-6583-flight-0003-TeleMega.csv"


def _load(csv, mp=None):
    """(log, [warning messages])."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = load_log(csv, mp)
    return log, [str(w.message) for w in caught if w.category is LogWarning]


def _virtual(tmp_path, name, columns=None, map_edit=None, bom=False):
    """A copy of a bundled virtual log with columns rescaled (`{name: factor}`) and
    the map text edited (`[(old, new), ...]`)."""
    src = VIRTUAL / name
    dst = tmp_path / name
    shutil.copytree(src, dst)
    lines = (src / "log.csv").read_text().splitlines()
    header = lines[0].split(",")
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    for col, factor in (columns or {}).items():
        data[:, header.index(col)] *= factor
    body = "\n".join(",".join(f"{x:.12g}" for x in row) for row in data)
    text = ("\ufeff" if bom else "") + ",".join(header) + "\n" + body + "\n"
    (dst / "log.csv").write_text(text, encoding="utf-8")
    mp = (src / "map.toml").read_text()
    for old, new in map_edit or []:
        assert old in mp, old
        mp = mp.replace(old, new)
    (dst / "map.toml").write_text(mp)
    return dst


# --------------------------------------------------------------------------------------
# a rocket flight from its own physics (independent of kitejax)


def _rocket(dt_log=0.05):
    """(t, h) of a rocket: 5 s on the pad, 3 s boost at 80 m/s^2, coast, a drogue
    opening 1 s after apogee (18 m/s), the main at 300 m (6.4 m/s), 20 s landed."""
    dt, t, h, v = 1.0e-3, [0.0], [0.0], 0.0
    apogee = None
    while True:
        tt, hh = t[-1], h[-1]
        if tt < 5.0:
            a = 0.0
        else:
            thrust = 80.0 if tt < 8.0 else 0.0
            if apogee is None and tt > 8.0 and v < 0:
                apogee = tt
            k = 3.0e-4
            if apogee is not None and tt > apogee + 1.0:
                k = 0.03 if hh > 300.0 else 0.24
            a = thrust - G0 - k * v * abs(v)
        v += a * dt
        hh += v * dt
        if apogee is not None and hh <= 0.0:
            break
        t.append(tt + dt)
        h.append(hh)
    t_land = t[-1]
    t = np.concatenate([t, t_land + np.arange(1, 20001) * dt])
    h = np.concatenate([h, np.zeros(20000)])
    every = round(dt_log / dt)
    return t[::every], h[::every]


def _isa_pressure(h_msl):
    return 101325.0 * (1.0 - 2.25577e-5 * h_msl) ** 5.25588


def _rocket_csv(tmp_path, alt_factor=1.0, alt_header="altitude", msl=0.0):
    t, h = _rocket()
    rng = np.random.default_rng(1)
    alt = (h + msl) / alt_factor + rng.normal(0.0, 0.5, t.size)
    p = _isa_pressure(h + 1200.0) + rng.normal(0.0, 3.0, t.size)
    path = tmp_path / "rocket.csv"
    rows = [f"time,{alt_header},pressure"]
    rows += [f"{a:.3f},{b:.3f},{c:.2f}" for a, b, c in zip(t, alt, p, strict=True)]
    path.write_text("\n".join(rows) + "\n")
    return path, t, h


def _rocket_map(tmp_path, unit="m", column="altitude", datum=""):
    mp = tmp_path / "rocket.map.toml"
    mp.write_text(
        "[log]\nground_altitude_msl = 1200.0\n\n"
        '[time]\ncolumn = "time"\nunit = "s"\n\n'
        f'[channels.alt]\nkind = "altitude"\n{datum}columns = ["{column}"]\n'
        f'units = ["{unit}"]\nsigma = 0.5\n\n'
        '[channels.p]\nkind = "pressure"\ncolumns = ["pressure"]\nunits = ["Pa"]\n'
    )
    return mp


# --------------------------------------------------------------------------------------
# no false alarm


def test_bundled_and_real_logs_raise_no_alarm(shared_data):
    with warnings.catch_warnings():
        warnings.simplefilter("error", LogWarning)
        logs = [load_log(d) for d in sorted(VIRTUAL.iterdir()) if d.name != "sources"]
        tm = shared_data / PROMETHEUS
        logs.append(load_log(tm, ROOT / "data/systems/telemega_prometheus.map.toml"))
        logs.append(telemega_log(tm))
        kp = sorted((shared_data / "kitepower-2019-10-08").glob("20191008_000*.csv"))
        assert len(kp) == 5
        logs += [kitepower_log(f) for f in kp]
    assert len(logs) == 13
    assert all(check_log(lg) == [] for lg in logs)


def test_rocket_in_the_right_units_raises_no_alarm(tmp_path):
    csv, t, h = _rocket_csv(tmp_path, alt_factor=FT)  # logged in ft ...
    log, found = _load(csv, _rocket_map(tmp_path, unit="ft"))  # ... declared ft
    assert found == []
    np.testing.assert_allclose(log["alt"].values[:, 0], h, atol=2.5)


# --------------------------------------------------------------------------------------
# errors: the map contradicts itself or the file


def test_a_column_named_twice_in_a_channel_is_an_error(tmp_path):
    for cols in ('"gyro_p", "gyro_p", "gyro_r"', '"gyro_p", "gyro_q", "gyro_q#1"'):
        d = _virtual(
            tmp_path / cols[1:7] / str(len(cols)),
            "canopy_drop_60s",
            map_edit=[('"gyro_p", "gyro_q", "gyro_r"', cols)],
        )
        with pytest.raises(ConfigError) as e:
            load_log(d)
        msg = str(e.value)
        assert f"{d / 'map.toml'}:" in msg and "key 'channels.gyro.columns'" in msg
        assert "channel 'gyro' names column" in msg and "twice" in msg


@pytest.mark.parametrize(
    ("header", "declared", "said"),
    [
        ("Altitude (Ft-AGL)", "m", "ft"),
        ("height (m)", "ft", "m"),
        ("alt_ft", "m", "ft"),
        ("baro_alt_ft_msl", "m", "ft"),
        ("altitude [km]", "m", "km"),
    ],
)
def test_a_header_unit_contradicting_the_map_is_an_error(
    tmp_path, header, declared, said
):
    csv, _, _ = _rocket_csv(tmp_path, alt_header=header)
    mp = _rocket_map(tmp_path, unit=declared, column=header)
    with pytest.raises(ConfigError) as e:
        load_log(csv, mp)
    msg = str(e.value)
    assert f"column {header!r}" in msg and f"says its unit is {said!r}" in msg
    assert f"the map declares {declared!r}" in msg and f"{mp}:" in msg


@pytest.mark.parametrize(
    ("time_header", "declared", "said"),
    [("t_ms", "s", "ms"), ("time_s", "ms", "s"), ("millis", "s", "ms"),
     ("time [us]", "ms", "us")],
)  # fmt: skip
def test_a_time_header_unit_contradicting_the_map_is_an_error(
    tmp_path, time_header, declared, said
):
    d = _virtual(
        tmp_path,
        "descent_drop",
        map_edit=[('column = "time"\nunit = "s"', f'column = "{time_header}"\n'
                   f'unit = "{declared}"')],
    )  # fmt: skip
    text = (d / "log.csv").read_text()
    (d / "log.csv").write_text(time_header + text[len("time") :])
    with pytest.raises(ConfigError, match=f"says its unit is '{said}' in the header, "
                       f"but the map declares '{declared}'"):  # fmt: skip
        load_log(d)


def test_a_rate_header_in_deg_per_s_declared_rad_per_s_is_an_error(tmp_path):
    d = _virtual(tmp_path, "canopy_drop_60s", map_edit=[('"gyro_q"', '"rate [deg/s]"')])
    text = (d / "log.csv").read_text()
    (d / "log.csv").write_text(text.replace(",gyro_q,", ",rate [deg/s],", 1))
    msg = r"column 'rate \[deg/s\]' .* says its unit is 'deg/s' in the header, but "
    with pytest.raises(ConfigError, match=msg + "the map declares 'rad/s'"):
        load_log(d)


def test_header_units_that_agree_with_the_map_load(tmp_path):
    csv, _, h = _rocket_csv(tmp_path, alt_factor=FT, alt_header="Altitude (Ft-AGL)")
    log, found = _load(csv, _rocket_map(tmp_path, unit="ft", column="Altitude (Ft-AGL)"))
    assert found == []
    np.testing.assert_allclose(log["alt"].values[:, 0], h, atol=2.5)


def test_a_csv_with_a_byte_order_mark_loads(tmp_path):
    d = _virtual(tmp_path, "descent_drop", bom=True)
    assert (d / "log.csv").read_bytes()[:3] == b"\xef\xbb\xbf"
    ours, ref = load_log(d), load_log(VIRTUAL / "descent_drop")
    for name in ref.names():
        np.testing.assert_array_equal(ours[name].t, ref[name].t)
        np.testing.assert_allclose(ours[name].values, ref[name].values, rtol=1e-11)


def test_feet_per_second_and_friends_convert_exactly(tmp_path):
    """1 ft = 0.3048 m, 1 kn = 1852 m / 3600 s, 1 mph = 0.44704 m/s (definitions)."""
    csv = tmp_path / "reel.csv"
    t = np.arange(20) * 0.1
    csv.write_text(
        "time,v_fps,v_kn,v_mph,a_fss\n" + "".join(f"{x:.1f},100,10,10,32\n" for x in t)
    )
    mp = tmp_path / "reel.map.toml"
    chans = [("a", "v_fps", "ft/s"), ("b", "v_kn", "kn"), ("c", "v_mph", "mph")]
    mp.write_text(
        '[time]\ncolumn = "time"\n'
        + "".join(
            f'[channels.{n}]\nkind = "reel_speed"\ncolumns = ["{c}"]\nunits = ["{u}"]\n'
            for n, c, u in chans
        )
        + '[channels.acc]\nkind = "output:acc"\ncolumns = ["a_fss"]\n'
        'units = ["ft/s^2"]\n'
    )
    log = load_log(csv, mp)
    assert log["a"].values[0, 0] == pytest.approx(100 * 0.3048, rel=1e-15)
    assert log["b"].values[0, 0] == pytest.approx(10 * 1852.0 / 3600.0, rel=1e-15)
    assert log["c"].values[0, 0] == pytest.approx(10 * 0.44704, rel=1e-15)
    assert log["acc"].values[0, 0] == pytest.approx(32 * 0.3048, rel=1e-15)


# --------------------------------------------------------------------------------------
# warnings: the data do not fit the declared units


def test_a_millisecond_clock_declared_as_seconds_warns(tmp_path):
    d = _virtual(tmp_path, "canopy_drop_60s", columns={"time": 1000.0})
    _, found = _load(d)
    gyro = [m for m in found if "'gyro'" in m]
    # the gyro logs every 0.01 s: 10 "s" with the stamps in ms
    assert len(gyro) == 1, found
    assert "median sample interval of 'gyro' is 10 s with time unit 's'" in gyro[0]
    assert gyro[0].endswith("is the time column in ms?")
    assert f"{d / 'map.toml'}:" in gyro[0]


def test_seconds_declared_as_milliseconds_warns(tmp_path):
    d = _virtual(tmp_path, "descent_drop", map_edit=[('unit = "s"', 'unit = "ms"')])
    _, found = _load(d)
    baro = [m for m in found if "'baro'" in m]
    assert len(baro) == 1 and "is 5e-05 s with time unit 'ms'" in baro[0], found
    assert baro[0].endswith("is the time column in s?")


def test_feet_declared_as_metres_warns_by_free_fall_and_pressure(tmp_path):
    csv, _, _ = _rocket_csv(tmp_path, alt_factor=FT)  # ft ...
    _, found = _load(csv, _rocket_map(tmp_path, unit="m"))  # ... read as m
    fall = [m for m in found if "curves over its apogee" in m]
    assert len(fall) == 1, found
    # at apogee the coasting rocket turns over at 1 g: read in ft that is 3.28 g
    a = float(fall[0].split(" s with ")[1].split(" g")[0])
    assert 3.0 < a < 3.6, fall
    assert fall[0].endswith("is its unit 'ft'?")
    isa = [m for m in found if "ISA pressure height" in m]
    assert len(isa) == 1 and "changes 3.28 times as much" in isa[0], found
    assert isa[0].endswith("is its unit 'ft'?")


def test_a_height_above_msl_declared_above_the_ground_warns(tmp_path):
    csv, _, _ = _rocket_csv(tmp_path, msl=1200.0)
    _, found = _load(csv, _rocket_map(tmp_path))
    assert any("at rest at 1200" in m and "ground_altitude_msl is 1200" in m
               for m in found), found  # fmt: skip
    assert any("looks like a height above MSL" in m for m in found), found
    _, found = _load(csv, _rocket_map(tmp_path, datum='datum = "msl"\n'))
    assert found == []


def test_the_prometheus_msl_altitude_read_as_height_above_the_pad_warns(
    shared_data, tmp_path
):
    mp = (ROOT / "data/systems/telemega_prometheus.map.toml").read_text()
    mp = mp.replace('columns = ["height"]', 'columns = ["altitude"]')
    path = tmp_path / "tm.map.toml"
    path.write_text(mp)
    _, found = _load(shared_data / PROMETHEUS, path)
    gnss = [m for m in found if "GNSS height of 'gps'" in m]
    assert len(gnss) == 1 and "looks like a height above MSL" in gnss[0], found
    isa = [m for m in found if "ISA pressure height" in m]
    assert len(isa) == 1 and "looks like a height above MSL" in isa[0], found


def test_an_accelerometer_in_g_declared_as_m_per_s2_warns(tmp_path):
    cols = {f"accel_f{c}": 1.0 / G0 for c in "xyz"}
    d = _virtual(tmp_path, "canopy_drop_60s", columns=cols)
    _, found = _load(d)
    assert len(found) == 1 and "accelerometer 'accel' reads |f| = 1.01 m/s^2" in found[0]
    assert found[0].endswith("is its unit 'g'?")
    cols = {f"accel_f{c}": 1.0 / FT for c in "xyz"}  # ft/s^2
    d = _virtual(tmp_path / "ft", "canopy_drop_60s", columns=cols)
    _, found = _load(d)
    assert len(found) == 1 and found[0].endswith("is its unit 'ft/s^2'?"), found


def test_pressure_in_hpa_declared_as_pa_warns(tmp_path):
    csv, _, _ = _rocket_csv(tmp_path)
    text = csv.read_text().splitlines()
    rows = [text[0]] + [
        ",".join(r.split(",")[:2] + [f"{float(r.split(',')[2]) / 100:.4f}"])
        for r in text[1:]
    ]
    csv.write_text("\n".join(rows) + "\n")
    _, found = _load(csv, _rocket_map(tmp_path))
    assert len(found) == 1 and "pressure 'p' has a median of" in found[0], found
    assert found[0].endswith("is its unit 'hPa'?")


def test_positions_and_velocities_in_the_wrong_units_warn(tmp_path):
    # velocities logged in km/h, declared m/s: the positions move 1/3.6 as far
    cols = {f"gnss_vel_v{c}": 3.6 for c in "NED"}
    d = _virtual(tmp_path / "v", "canopy_drop_60s", columns=cols)
    _, found = _load(d)
    assert len(found) == 1, found
    assert "position 'gnss_pos' changes 0.278 times the integral of velocity" in found[0]
    # positions logged in m, declared km: jumps no flight makes
    d = _virtual(
        tmp_path / "p",
        "canopy_drop_60s",
        map_edit=[('units = ["m", "m", "m"]\nsigma = [0.8', 'units = ["km", "km", '
                   '"km"]\nsigma = [0.8')],
    )  # fmt: skip
    _, found = _load(d)
    assert any("position 'gnss_pos' jumps" in m and "faster than 1500 m/s" in m
               for m in found), found  # fmt: skip
    assert any("changes 999 times the integral" in m for m in found), found


def test_latitude_in_degrees_declared_as_radians_warns(tmp_path):
    csv = tmp_path / "g.csv"
    n = 60
    lat = 52.0 + 1e-5 * np.arange(n)
    csv.write_text(
        "time,lat,lon,alt\n"
        + "".join(f"{i:.1f},{lat[i]:.7f},4.4,{100 - i:.1f}\n" for i in range(n))
    )
    mp = tmp_path / "g.map.toml"
    mp.write_text(
        "[log]\norigin_lla = [52.0, 4.4, 0.0]\n"
        '[time]\ncolumn = "time"\n'
        '[channels.gnss]\nkind = "position_ned"\nframe = "lla"\n'
        'columns = ["lat", "lon", "alt"]\nunits = ["rad", "rad", "m"]\n'
    )
    _, found = _load(csv, mp)
    assert len(found) == 1 and "from [log] origin_lla" in found[0], found
    assert "(deg or rad)" in found[0]
    mp.write_text(mp.read_text().replace('"rad", "rad"', '"deg", "deg"'))
    # an origin 2 deg of latitude off: 222 km
    mp.write_text(mp.read_text().replace("[52.0, 4.4,", "[50.0, 4.4,"))
    _, found = _load(csv, mp)
    assert len(found) == 1 and " km from [log] origin_lla" in found[0], found
    # 2 deg of latitude on a ~6373 km meridian radius
    assert 222.0 < float(found[0].split("lies up to ")[1].split(" km")[0]) < 223.0
    mp.write_text(mp.read_text().replace("[50.0, 4.4,", "[52.0, 4.4,"))
    log, found = _load(csv, mp)
    assert found == []
    # 1e-5 deg of latitude per second ~ 1.11 m/s north
    assert np.diff(log["gnss"].values[:, 0]).mean() == pytest.approx(1.11, rel=0.01)


def test_check_log_on_a_log_built_in_python():
    t = np.arange(50) * 10.0  # a gyro "every 10 s"
    ch = Channel("gyro", "angular_rate", t, np.zeros((50, 3)))
    found = check_log(FlightLog({"gyro": ch}, source="mem.csv"))
    assert found == [
        "mem.csv: median sample interval of 'gyro' is 10 s with time unit 's' (a "
        "'angular_rate' channel samples every 0.0001 to 0.5 s); is the time column "
        "in ms?"
    ]
    assert kitejax.LogWarning is LogWarning and issubclass(LogWarning, UserWarning)
    assert kitejax.check_log is check_log
    assert math.isclose(kitejax.UNITS["ft/s"][1], FT, rel_tol=0, abs_tol=0)


def test_the_planar_record_in_ms_declared_as_seconds_warns(tmp_path):
    """The planar drop's outputs (an angle at 500 Hz, a rate at 1 kHz) logged with a
    millisecond clock read as seconds: a 2-s and a 1-s 'attitude sensor'."""
    d = _virtual(tmp_path, "planar_1964", columns={"time": 1000.0})
    _, found = _load(d)
    by = {m.split("interval of ")[1].split(" is")[0]: m for m in found}
    assert set(by) == {"'theta'", "'omega'"}, found
    assert "is 2 s with time unit 's'" in by["'theta'"]
    assert "is 1 s with time unit 's'" in by["'omega'"]
    assert all(m.endswith("is the time column in ms?") for m in found)
