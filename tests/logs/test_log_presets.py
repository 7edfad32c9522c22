"""Presets for the two real logs in ../shared/data, checked against their READMEs."""

import csv
import pathlib

import jax
import numpy as np
import pytest

from kitejax.logs._channel_map import load_channel_map, read_csv_log
from kitejax.logs._log_presets import (
    kitepower_log,
    kitepower_map_text,
    telemega_log,
    telemega_map_text,
    write_preset_map,
)

TELEMEGA = "rocketpy-prometheus-2022/2022-06-24-serial-6583-flight-0003-TeleMega.csv"
KITEPOWER = "kitepower-2019-10-08/20191008_0001.csv"
SHARED_DATA = pathlib.Path(__file__).resolve().parents[3] / "shared" / "data"


def _sink_rate(ch, h_lo, h_hi, t_min):
    h = ch.values[:, 0]
    m = (h >= h_lo) & (h <= h_hi) & (ch.t > t_min)
    return -np.polyfit(ch.t[m], h[m], 1)[0]


@pytest.fixture(scope="module")
def telemega():
    # module scope (parsed once), so it checks for the data itself like `shared_data`
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real flight logs not present at {SHARED_DATA}")
    return telemega_log(SHARED_DATA / TELEMEGA)


def test_telemega_channels_apogee_and_sink_rates(telemega, shared_data):
    log = telemega
    assert log.names() == ("pressure", "height", "gps")
    h = log["height"]
    # README: apogee about 3895 m above the pad at 28.5 s
    i = np.nanargmax(h.values[:, 0])
    assert h.values[i, 0] == pytest.approx(3895, abs=10)
    assert h.t[i] == pytest.approx(28.5, abs=0.5)
    # README sink rates (linear fit of height): main 6.5 m/s at 400-200 m,
    # 5.9 at 150-50 m; drogue 28.6 at 3500-3000 m, 25.7 at 800-500 m
    assert _sink_rate(h, 200, 400, 158.0) == pytest.approx(6.5, abs=0.3)
    assert _sink_rate(h, 50, 150, 158.0) == pytest.approx(5.9, abs=0.3)
    assert _sink_rate(h, 3000, 3500, 29.0) == pytest.approx(28.6, abs=0.5)
    assert _sink_rate(h, 500, 800, 29.0) == pytest.approx(25.7, abs=0.5)
    # pad from the first GPS fix: ~1394 m MSL (README)
    assert log.meta["ground_altitude_msl"] == pytest.approx(1394, abs=2)
    gps = log["gps"]
    # sample-and-hold repeats dropped: ~1 Hz fixes, at the origin on the pad
    rate = (gps.t.shape[0] - 1) / (gps.t[-1] - gps.t[0])
    assert 0.8 < rate < 1.2
    np.testing.assert_allclose(gps.values[0], 0.0, atol=1e-9)


def test_telemega_phases_and_duplicates(shared_data):
    main = telemega_log(shared_data / TELEMEGA, phases=["main"])
    # README: main phase 158.0-237.8 s
    assert main.span()[0] == pytest.approx(158.0, abs=0.1)
    assert main.span()[1] == pytest.approx(237.8, abs=0.2)
    assert np.all(np.diff(main["height"].t) > 0)
    with pytest.raises(ValueError, match=r"unknown phase\(s\) \['parachute'\]"):
        telemega_log(shared_data / TELEMEGA, phases=["parachute"])


def test_telemega_pressure_matches_height_through_isa(telemega):
    """ISA inverse of the logged pressure reproduces the logged height (TeleMega
    converts with its own standard atmosphere) to a few metres over 3.9 km."""
    from kitejax.physics._atmosphere import ISA

    jax.config.update("jax_enable_x64", True)
    log = telemega.restrict(29.0, 237.0)
    isa = ISA(h_ground_msl=log.meta["ground_altitude_msl"])
    p = log["pressure"].values[:, 0]
    h = log["height"].values[:, 0]
    hp = np.asarray(jax.vmap(isa.altitude)(p))
    dev = (hp - hp[-1]) - (h - h[-1])
    assert np.max(np.abs(dev)) < 10.0


def test_kitepower_channels_units_and_readme_figures(shared_data):
    path = shared_data / KITEPOWER
    log = kitepower_log(path)
    assert set(log.names()) >= {"position", "velocity", "tether_force", "reel_speed"}
    t = log["position"].t
    assert t[0] == 0.0
    # README: 10 Hz
    assert np.median(np.diff(t)) == pytest.approx(0.1, abs=1e-4)
    # tether force kg -> N against the raw column
    with open(path, newline="") as f:
        raw = np.array([float(r["ground_tether_force"]) for r in csv.DictReader(f)])
    np.testing.assert_allclose(log["tether_force"].values[:, 0], 9.80665 * raw)
    # README: kite between ~130 m (lowest in traction) and ~270 m
    h = -log["position"].values[:, 2]
    assert 120 < h.min() < 150 and 230 < h.max() < 280
    # NED velocity is the time derivative of the ENU->NED position
    v = log["velocity"].values
    dp = np.gradient(log["position"].values, t, axis=0)
    for i in range(3):
        assert np.corrcoef(dp[:, i], v[:, i])[0, 1] > 0.98
    # flight-summary sheet (87-cycle averages): reel-out 298 kg at 1.11 m/s, reel-in
    # 100 kg at -3.38 m/s; the first cycle is within 20 % of them
    ro = kitepower_log(path, phases=["pp-ro"])
    ri = kitepower_log(path, phases=["pp-ri"])
    g = 9.80665
    assert ro["tether_force"].values.mean() / g == pytest.approx(298.4, rel=0.2)
    assert ri["tether_force"].values.mean() / g == pytest.approx(100.3, rel=0.2)
    assert ro["reel_speed"].values.mean() == pytest.approx(1.11, rel=0.2)
    assert ri["reel_speed"].values.mean() == pytest.approx(-3.38, rel=0.2)
    # steering/depower percentages as fractions
    c = log["control"].values
    assert np.all(np.abs(c) <= 1.0)


def test_written_preset_maps_read_like_the_presets(tmp_path, shared_data):
    m = tmp_path / "kitepower.map.toml"
    write_preset_map("kitepower", m, phases=["pp-ri"])
    assert m.read_text() == kitepower_map_text(phases=["pp-ri"])
    a = read_csv_log(shared_data / KITEPOWER, m)
    b = kitepower_log(shared_data / KITEPOWER, phases=["pp-ri"])
    for name in a.names():
        np.testing.assert_array_equal(a[name].values, b[name].values)
    m2 = tmp_path / "telemega.map.toml"
    write_preset_map(
        "telemega",
        m2,
        origin_lla=[32.9395109, -106.9114318, 1394.0],
        ground_altitude_msl=1394.0,
    )
    assert load_channel_map(m2).meta["ground_altitude_msl"] == 1394.0
    text = telemega_map_text(origin_lla=[0, 0, 0], ground_altitude_msl=0, phases=["main"])
    assert 'equals = ["main"]' in text
    with pytest.raises(ValueError, match="unknown preset"):
        write_preset_map("pixhawk", m)
