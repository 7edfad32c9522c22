"""Channel-map starter (kitejax.logs._map_template): round trip on synthetic CSVs (names
that give the units load as written; units guessed from the data), TODOs that the loader
rejects until filled, overwrite protection, and the real logs (preset loaders as the
reference)."""

import math
import os
import pathlib
import re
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


# -- units, datums and phases from headers and data; a summary that agrees with the
# -- GUESS marks


def _body(lines: str) -> str:
    """The map without its explanatory comment header."""
    return lines[lines.index("[csv]") :]


def _rows(path, header, cols, bom=False):
    text = ",".join(header) + "\n"
    text += "".join(
        ",".join(str(c) for c in row) + "\n" for row in zip(*cols, strict=True)
    )
    pathlib.Path(path).write_text(("\ufeff" if bom else "") + text, encoding="utf-8")
    return path


def test_units_and_datum_from_the_header(tmp_path):
    t = np.arange(300) * 0.05
    h = np.maximum(0.0, 800.0 - 6.0 * t)  # m above the ground
    csv = _rows(tmp_path / "alt.csv", ["Time (s)", "Altitude (Ft-AGL)"],
                [t.round(3), (h / 0.3048).round(2)])  # fmt: skip
    path, tmpl = write_map_template(csv)
    text = pathlib.Path(path).read_text()
    assert 'units = ["ft"]' in text and 'unit = "s"   # from the name' in text
    assert 'datum = "ground"   # AGL in the name (confident)' in text
    log = load_log(csv, path)
    np.testing.assert_allclose(log["altitude"].values[:, 0], h, atol=0.01)


def test_integer_seconds_are_read_as_seconds_by_the_heights(tmp_path):
    # a 1 Hz altimeter: integer stamps 1 apart; in ms it would fall at 7000 m/s
    t = np.arange(250)
    h = 2000.0 - 7.0 * t
    csv = _rows(tmp_path / "a.csv", ["t", "alt"], [t, h])
    tmpl = map_template(csv)
    assert 'unit = "s"   # GUESS from the data (median step 1 -> 1 s' in tmpl.text
    assert any(g.startswith("line ") and '[time]: unit = "s"' in g for g in tmpl.guesses)
    # a 0.2 Hz logger: stamps 5 apart would be a 200 Hz ms counter, but then the
    # altitude would fall at 7000 m/s
    csv = _rows(tmp_path / "c.csv", ["t", "alt"], [5 * t, 2000.0 - 35.0 * t])
    assert 'unit = "s"   # GUESS from the data (median step 5 -> 5 s' in (
        map_template(csv).text
    )
    # a millisecond counter at 100 Hz: integer stamps 10 apart
    csv = _rows(tmp_path / "b.csv", ["t", "alt"], [10 * t, 2000.0 - 0.07 * t])
    assert 'unit = "ms"   # GUESS from the data (median step 10 -> 0.01 s' in (
        map_template(csv).text
    )


def test_a_height_above_msl_is_recognised_from_the_data(tmp_path):
    # the record starts at rest 1500 m above MSL (on the ground), then climbs
    t = np.arange(400) * 0.05
    h = np.where(t < 5.0, 0.0, 0.5 * 9.0 * (t - 5.0) ** 2)
    csv = _rows(tmp_path / "r.csv", ["time", "baro_alt"], [t.round(3), 1500.0 + h])
    path, tmpl = write_map_template(csv)
    text = pathlib.Path(path).read_text()
    assert 'datum = "msl"   # GUESS: above MSL (the record starts at rest at 1500' in text
    assert "ground_altitude_msl = 1500.0   # m; GUESS" in text
    log = load_log(csv, path)
    np.testing.assert_allclose(log["baro_alt"].values[:, 0], h, atol=1e-9)


def test_a_state_column_gives_the_phases(tmp_path):
    t = np.arange(100) * 0.1
    state = np.where(t < 3.0, "boost", np.where(t < 6.0, "drogue", "main"))
    csv = _rows(tmp_path / "s.csv", ["time", "state", "height"],
                [t.round(2), state, (1000 - 5 * t).round(2)])  # fmt: skip
    path, tmpl = write_map_template(csv)
    assert '[phases]\ncolumn = "state"' in tmpl.text
    log = load_log(csv, path)
    assert log.meta["phases"] == [["boost", 0.0], ["drogue", 3.0], ["main", 6.0]]


def test_the_summary_agrees_with_the_guess_marks(tmp_path):
    t = np.arange(200) * 0.01
    sure = _rows(tmp_path / "sure.csv",
                 ["time_ms", "gyro_x_dps", "gyro_y_dps", "gyro_z_dps", "height (m AGL)"],
                 [(1000 * t).round(3), 0 * t, 0 * t, 0 * t, 100 - t])  # fmt: skip
    unsure = _rows(tmp_path / "unsure.csv", ["t", "alt", "gx", "gy", "gz"],
                   [t, 100 - t, 0 * t + 0.1, 0 * t, 0 * t])  # fmt: skip
    for csv in (sure, unsure):
        tmpl = map_template(csv)
        marks = [ln for ln in _body(tmpl.text).splitlines() if "GUESS" in ln]
        assert len(marks) == len(tmpl.guesses), (marks, tmpl.guesses)
        s = tmpl.summary("m.toml")
        if marks:
            assert f"check its {len(marks)} GUESS line(s)" in s
            assert "every value" not in s
        else:
            assert s.startswith("every value in m.toml comes from the column names")
    assert map_template(sure).guesses == []
    assert len(map_template(unsure).guesses) >= 3  # time unit, units, datum


def test_a_byte_order_mark_is_not_part_of_the_first_name(tmp_path):
    t = np.arange(50) * 0.01
    csv = _rows(tmp_path / "bom.csv", ["time_ms", "height (m)"], [1000 * t, 10 + t],
                bom=True)  # fmt: skip
    path, tmpl = write_map_template(csv)
    assert tmpl.columns[0] == "time_ms" and 'column = "time_ms"' in tmpl.text
    load_log(csv, path)


def test_a_baro_column_with_a_pressure_unit_is_a_pressure(tmp_path):
    t = np.arange(60) * 0.1
    csv = _rows(tmp_path / "p.csv", ["time_s", "baro_hpa", "baro (mbar)", "baro_alt_m"],
                [t, 1000.0 - t, 1000.0 - t, 100.0 + t])  # fmt: skip
    kinds = {c: k for c, k in re.findall(r'\[channels\.(\w+)\]\nkind = "(\w+)"',
                                         map_template(csv).text)}  # fmt: skip
    assert kinds == {"baro_hpa": "pressure", "baro": "pressure", "baro_alt_m": "altitude"}
