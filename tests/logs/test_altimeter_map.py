"""The generic altimeter channel map (descent fits)."""

import numpy as np
import pytest

import kitejax as kj
from kitejax.logs._channel_map import channel_map_from_text, read_csv_text

CSV = """\
t_ms,alt_ft,flight_state,ax,ay,az,lat,lon,galt
0,3280.84,drogue,0,0,-9.8,32.9395,-106.9114,2394
500,3200.0,drogue,0,0,-9.8,32.9396,-106.9114,2370
1000,3100.0,main,0,0,-9.8,32.9397,-106.9114,2340
"""


def test_altimeter_map_reads_units_datum_phases_accel_and_gnss():
    text = kj.altimeter_map_text(
        time="t_ms",
        time_unit="ms",
        altitude="alt_ft",
        altitude_unit="ft",
        ground_altitude_msl=1394.0,
        phase_column="flight_state",
        acceleration=["ax", "ay", "az"],
        gnss=["lat", "lon", "galt"],
        origin_lla=[32.9395, -106.9114, 1394.0],
    )
    log = read_csv_text(CSV, "alt.csv", channel_map_from_text(text))
    np.testing.assert_allclose(log["altitude"].t, [0.0, 0.5, 1.0])
    # 3280.84 ft above MSL = 1000 m, minus the 1394 m ground: -394 m above ground
    assert log["altitude"].values[0, 0] == pytest.approx(1000.0 - 1394.0, abs=1e-3)
    assert log["accel"].kind == "specific_force"
    assert log["gnss"].values[0, 2] == pytest.approx(-1000.0, abs=1e-6)
    assert log.meta["phases"] == [["drogue", 0.0], ["main", 1.0]]


def test_altimeter_map_needs_an_origin_for_gnss():
    with pytest.raises(ValueError, match="origin_lla"):
        kj.altimeter_map_text(gnss=["lat", "lon", "alt"])
    assert "altimeter" in kj.altimeter_map_text()
