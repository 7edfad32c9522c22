"""Log presets: the pad taken from the first real GPS fix, the altimeter preset's
defaults loadable as written.

Written to kill planted bugs the older tests missed; the expectations follow from
the presets' documented behaviour on small logs written here.
"""

import numpy as np

from kitejax.logs._channel_map import read_csv_text
from kitejax.logs._log_presets import (
    altimeter_map_text,
    channel_map_from_text,
    telemega_log,
)

HEADER = "#version,time,state_name,pressure,altitude,height,latitude,longitude,altitude"


def _telemega(tmp_path, rows):
    path = tmp_path / "telemega.csv"
    path.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    return path


def test_telemega_pad_is_the_first_row_with_a_complete_fix(tmp_path):
    """Rows without a fix (any of latitude, longitude, GPS altitude missing) do not
    make the pad: the first complete fix does."""
    rows = [
        "1,0.0,pad,85000,1400,0,nan,-106.9,1395",
        "1,0.1,pad,85000,1400,0,32.9,nan,1395",
        "1,0.2,pad,85000,1400,0,32.9,-106.9,nan",
        "1,0.3,pad,85000,1400,0,32.94,-106.91,1394",
        "1,0.4,boost,84000,1500,100,32.95,-106.92,1494",
    ]
    log = telemega_log(_telemega(tmp_path, rows))
    assert log.meta["origin_lla"] == [32.94, -106.91, 1394.0]
    assert log.meta["ground_altitude_msl"] == 1394.0
    gps = log["gps"]
    # the pad fix is the NED origin
    i = int(np.argmin(np.abs(gps.t - 0.3)))
    np.testing.assert_allclose(gps.values[i], 0.0, atol=1e-9)


def test_altimeter_preset_defaults_load_with_a_positive_noise():
    text = altimeter_map_text()
    cmap = channel_map_from_text(text, "<altimeter>")
    log = read_csv_text("time,altitude\n0,100\n1,95\n2,90\n", "alt.csv", cmap)
    ch = log["altitude"]
    assert ch.sigma.tolist() == [1.0]  # the documented default, 1 m
    np.testing.assert_allclose(ch.values[:, 0], [100.0, 95.0, 90.0])


def test_telemega_either_datum_given_the_other_from_the_pad(tmp_path):
    rows = [
        "1,0.0,pad,85000,1400,0,32.94,-106.91,1394",
        "1,0.4,boost,84000,1500,100,32.95,-106.92,1494",
    ]
    path = _telemega(tmp_path, rows)
    log = telemega_log(path, origin_lla=[32.9, -106.9, 1390.0])
    assert log.meta["origin_lla"] == [32.9, -106.9, 1390.0]
    assert log.meta["ground_altitude_msl"] == 1394.0  # from the pad fix
    log = telemega_log(path, ground_altitude_msl=1380.0)
    assert log.meta["origin_lla"] == [32.94, -106.91, 1394.0]
    assert log.meta["ground_altitude_msl"] == 1380.0
