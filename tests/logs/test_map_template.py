"""Channel-map starter (kitejax.logs._map_template): round trip on synthetic CSVs (names
that give the units load as written; units guessed from the data), TODOs that the loader
rejects until filled, overwrite protection, and the real logs (preset loaders as the
reference)."""

import math
import os
import pathlib
import warnings

import numpy as np
import pytest

from kitejax._toml import ConfigError
from kitejax.logs._channel_map import load_channel_map, load_log
from kitejax.logs._log_presets import kitepower_log, telemega_log
from kitejax.logs._map_template import map_template, write_map_template

N = 200
T = np.arange(N) * 0.01  # s


def _write_csv(path, cols: dict, fmt="{:.9g}"):
    names = list(cols)
    with open(path, "w") as f:
        f.write(",".join(names) + "\n")
        for i in range(N):
            f.write(",".join(fmt.format(cols[n][i]) for n in names) + "\n")
    return str(path)


def _signals():
    rng = np.random.default_rng(0)
    lat0, lon0 = 52.1701, 4.4272
    return dict(
        lat=lat0 + 1e-5 * np.arange(N),
        lon=lon0 + 2e-5 * np.arange(N),
        alt=1000.0 - 4.5 * T,
        rate=np.stack([np.sin(T), 0.5 * np.cos(3 * T), 0.2 + 0 * T], 1),  # rad/s
        f=np.stack([-9.7 + 0.1 * rng.standard_normal(N), 0.3 + 0 * T, 0.1 + 0 * T], 1),
        p=101325.0 - 12.0 * T,
    )


def test_confident_names_load_as_written(tmp_path):
    s = _signals()
    deg = 180 / math.pi
    csv = _write_csv(
        tmp_path / "drop.csv",
        {
            "time_ms": T * 1000,
            "lat": s["lat"],
            "lon": s["lon"],
            "alt": s["alt"] + 600.0,  # GNSS: above MSL, the ground at 600 m
            "gyro_x_dps": s["rate"][:, 0] * deg,
            "gyro_y_dps": s["rate"][:, 1] * deg,
            "gyro_z_dps": s["rate"][:, 2] * deg,
            "acc_x [m/s^2]": s["f"][:, 0],
            "acc_y [m/s^2]": s["f"][:, 1],
            "acc_z [m/s^2]": s["f"][:, 2],
            "baro_alt_ft": s["alt"] / 0.3048,
            "battery_v": 3.9 + 0 * T,
        },
    )
    path, tmpl = write_map_template(csv)
    assert path == str(tmp_path / "drop.map.toml")  # where `kitejax fit` looks
    assert tmpl.todos == 0 and tmpl.unmapped == ["battery_v"]
    assert "time unit" not in " ".join(tmpl.guesses)
    text = pathlib.Path(path).read_text()
    assert 'unit = "ms"' in text and "(confident)" in text and "battery_v" in text
    load_channel_map(path)
    log = load_log(csv, path)  # as written
    kinds = {ch.kind: ch for ch in log}
    assert set(kinds) == {"position_ned", "angular_rate", "specific_force", "altitude"}
    np.testing.assert_allclose(kinds["angular_rate"].t, T, atol=1e-12)
    np.testing.assert_allclose(kinds["angular_rate"].values, s["rate"], rtol=1e-8)
    np.testing.assert_allclose(kinds["specific_force"].values, s["f"], rtol=1e-8)
    np.testing.assert_allclose(kinds["altitude"].values[:, 0], s["alt"], rtol=1e-8)
    pos = kinds["position_ned"].values
    # The origin is the first fix; north along the latitude, east along the longitude,
    # and D = -(alt - alt0).
    np.testing.assert_allclose(pos[0], 0.0, atol=1e-6)
    assert np.all(np.diff(pos[:, 0]) > 1.0) and np.all(np.diff(pos[:, 1]) > 1.0)
    np.testing.assert_allclose(pos[:, 2], -(s["alt"] - s["alt"][0]), atol=1e-6)
    # An existing map is never overwritten without force; with it, atomically.
    with pytest.raises(FileExistsError, match="give --force"):
        write_map_template(csv)
    write_map_template(csv, force=True)
    assert sorted(os.listdir(tmp_path)) == ["drop.csv", "drop.map.toml"]
    with pytest.raises(ValueError, match="refusing to overwrite the input"):
        write_map_template(csv, csv, force=True)


def test_units_guessed_from_the_data(tmp_path):
    s = _signals()
    deg = 180 / math.pi
    csv = _write_csv(
        tmp_path / "log.csv",
        {
            "t": T,
            "gyroX": s["rate"][:, 0] * deg * 20,  # deg/s, up to 1146
            "gyroY": s["rate"][:, 1] * deg,
            "gyroZ": s["rate"][:, 2] * deg,
            "ax": s["f"][:, 0] / 9.80665,  # in g
            "ay": s["f"][:, 1] / 9.80665,
            "az": s["f"][:, 2] / 9.80665,
            "pressure": s["p"] / 100.0,  # hPa
            "roll": 10 + 0 * T,  # deg
            "pitch": -5 + 0 * T,
            "yaw": 270 + 0 * T,
        },
    )
    tmpl = map_template(csv)
    assert tmpl.todos == 0
    g = "\n".join(tmpl.guesses)
    for what in ('[time]: unit = "s"', "[channels.gyro]: GUESS units", "|value| up to",
                 "[channels.accel]: GUESS units", "[channels.pressure]: GUESS units",
                 "[channels.attitude]: GUESS units"):  # fmt: skip
        assert what in g, (what, g)
    text = tmpl.text
    assert (
        'units = ["deg/s", "deg/s", "deg/s"]' in text
        and 'units = ["g", "g", "g"]' in text
    )
    assert 'units = ["hPa"]' in text and 'units = ["deg", "deg", "deg"]' in text
    out = tmp_path / "m.toml"
    out.write_text(tmpl.text)
    log = load_log(csv, out)
    kinds = {ch.kind: ch for ch in log}
    np.testing.assert_allclose(
        kinds["angular_rate"].values[:, 1:], s["rate"][:, 1:], rtol=1e-7
    )
    np.testing.assert_allclose(kinds["specific_force"].values, s["f"], rtol=1e-7)
    np.testing.assert_allclose(kinds["pressure"].values[:, 0], s["p"], rtol=1e-7)
    # kitejax's 3-2-1 order: yaw, pitch, roll
    np.testing.assert_allclose(
        kinds["euler321"].values[0], np.radians([270.0, -5.0, 10.0]), rtol=1e-9
    )


def test_todos_are_rejected_until_filled(tmp_path):
    csv = tmp_path / "x.csv"
    lines = ["stamp,gyro_x,gyro_y,gyro_z,speed"]
    lines += [f"{i * 0.1:.1f},nan,nan,nan,{i}" for i in range(20)]
    csv.write_text("\n".join(lines) + "\n")
    tmpl = map_template(csv)
    assert tmpl.todos == 3  # gyro units: no data to guess from
    out = tmp_path / "x.map.toml"
    out.write_text(tmpl.text)
    with pytest.raises(ConfigError, match=r"x\.map\.toml:\d+ .*unknown unit 'TODO'"):
        load_channel_map(out)
    out.write_text(tmpl.text.replace('"TODO"', '"rad/s"'))
    load_channel_map(out)
    # Nothing recognised at all: a TODO channel and a TODO time column.
    bare = tmp_path / "bare.csv"
    bare.write_text("foo,bar\n1,2\n3,4\n")
    tmpl = map_template(bare)
    assert tmpl.todos == 2 and tmpl.channels == []
    out.write_text(tmpl.text)
    with pytest.raises(ConfigError, match="unknown channel kind 'TODO'"):
        load_channel_map(out)
    with pytest.raises(FileNotFoundError, match="not found"):
        map_template(tmp_path / "missing.csv")
    (tmp_path / "empty.csv").write_text("\n\n")
    with pytest.raises(ValueError, match="empty file"):
        map_template(tmp_path / "empty.csv")


def test_real_logs_round_trip(shared_data, tmp_path):
    tm = shared_data / "rocketpy-prometheus-2022"
    tm_csv = next(iter(sorted(tm.glob("*TeleMega.csv"))))
    kp_csv = shared_data / "kitepower-2019-10-08" / "20191008_0001.csv"
    logs = {}
    for csv in (tm_csv, kp_csv):
        out = tmp_path / (csv.stem + ".map.toml")
        _, tmpl = write_map_template(csv, out)
        assert tmpl.todos == 0, csv
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            logs[csv] = load_log(csv, out)  # as written
        assert len(logs[csv]) >= 5
        # True alarms only: the TeleMega export's IMU columns are frozen at 0; the
        # Kitepower ground station's GNSS stands still while the kite flies.
        found = [str(w.message) for w in caught]
        if csv == tm_csv:
            assert len(found) == 1 and "accelerometer 'accel' reads |f| = 0" in found[0]
        else:
            assert len(found) == 2, found
            assert all("'ground_pos_gnss' changes -0.007" in m for m in found), found
    # The barometric altitude above MSL is recognised as such (GNSS altitude beside
    # it), the height above the pad as above the ground, the state as the phases.
    text = (tmp_path / (tm_csv.stem + ".map.toml")).read_text()
    assert 'datum = "msl"   # GUESS: above MSL (within 64.2 m of the GNSS' in text
    assert "ground_altitude_msl = 1329.755" in text
    assert '[phases]\ncolumn = "state_name"' in text
    # The guessed channels agree with the hand-written presets where they overlap.
    ours = logs[tm_csv]
    ref = telemega_log(tm_csv)
    np.testing.assert_array_equal(ours["pressure"].t, ref["pressure"].t)
    np.testing.assert_allclose(ours["pressure"].values, ref["pressure"].values)
    np.testing.assert_allclose(ours["height"].values, ref["height"].values)
    # MSL altitude - the pad's MSL altitude = the logger's own height above the pad
    np.testing.assert_allclose(ours["altitude"].values, ref["height"].values, atol=1.5)
    ours = logs[kp_csv]
    ref = kitepower_log(kp_csv)
    np.testing.assert_allclose(ours["kite_1_gyro"].t, ref["angular_rate"].t)
    np.testing.assert_allclose(ours["kite_1_gyro"].values, ref["angular_rate"].values)
    np.testing.assert_allclose(
        ours["kite_1_attitude"].values, ref["attitude"].values, atol=1e-12
    )
