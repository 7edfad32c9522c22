"""Map templates: sample-and-hold GNSS columns are recognised from the data, and the
list of unmapped columns is complete and wrapped.

Written to kill planted bugs the older tests missed. The logs are written here: a 10 Hz
logger with a GNSS receiver that updates once a second repeats each fix ten times.
"""

import tomllib

import numpy as np

from kitejax.logs._map_template import map_template


def _csv(tmp_path, n, hold_every, extra=()):
    t = np.arange(n) * 0.1
    k = np.arange(n) // hold_every  # the fix updates every `hold_every` rows
    lat = 52.17 + 1e-5 * k
    lon = 4.42 + 2e-5 * k
    alt = 1000.0 - 5.0 * k
    names = ["time", "latitude", "longitude", "altitude", *extra]
    lines = [",".join(names)]
    for i in range(n):
        cells = [f"{t[i]:.3f}", f"{lat[i]:.7f}", f"{lon[i]:.7f}", f"{alt[i]:.2f}"]
        lines.append(",".join(cells + ["1"] * len(extra)))
    path = tmp_path / "gnss.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _gnss_table(tm):
    channels = tomllib.loads(tm.text.replace("TODO", "0"))["channels"]
    (table,) = [c for c in channels.values() if c.get("kind") == "position_ned"]
    return table


def test_repeated_fixes_make_a_hold_drop_channel(tmp_path):
    tm = map_template(_csv(tmp_path, 60, hold_every=10))
    assert _gnss_table(tm).get("hold") == "drop"


def test_a_fix_every_row_is_not_held(tmp_path):
    tm = map_template(_csv(tmp_path, 60, hold_every=1))
    assert "hold" not in _gnss_table(tm)


def test_too_few_fixes_to_judge_are_not_held(tmp_path):
    """Ten samples or fewer say nothing about a hold pattern."""
    tm = map_template(_csv(tmp_path, 8, hold_every=4))
    assert "hold" not in _gnss_table(tm)


def test_unmapped_columns_are_all_listed_in_packed_comment_lines(tmp_path):
    extra = [f"mystery_column_{i:02d}" for i in range(12)]
    tm = map_template(_csv(tmp_path, 20, hold_every=1, extra=extra))
    assert sorted(tm.unmapped) == extra
    lines = tm.text.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("# Columns not mapped"))
    listing = []
    for ln in lines[start + 2 :]:
        if not ln.startswith("#") or ln.strip() == "#":
            break
        listing.append(ln)
    listed = [c.strip() for ln in listing for c in ln[1:].split(",") if c.strip()]
    assert listed == extra
    assert all(len(ln) <= 88 for ln in listing)
    # packed: no line could have taken the next line's first column
    for a, b in zip(listing[:-1], listing[1:], strict=True):
        first = b[1:].split(",")[0].strip()
        assert len(a) + len(first) + 3 > 88


def test_quaternion_columns_make_an_attitude_channel_in_order(tmp_path):
    n = 30
    t = np.arange(n) * 0.1
    ang = 0.02 * np.arange(n)
    q = np.stack([np.cos(ang), np.zeros(n), np.zeros(n), np.sin(ang)], axis=1)
    lines = ["time,q2,q0,q3,q1"]  # any column order
    for i in range(n):
        lines.append(
            f"{t[i]:.2f},{q[i, 2]:.6f},{q[i, 0]:.6f},{q[i, 3]:.6f},{q[i, 1]:.6f}"
        )
    path = tmp_path / "quat.csv"
    path.write_text("\n".join(lines) + "\n")
    tm = map_template(path)
    channels = tomllib.loads(tm.text.replace("TODO", "0"))["channels"]
    (table,) = [c for c in channels.values() if c.get("kind") == "attitude_quat"]
    assert table["columns"] == ["q0", "q1", "q2", "q3"]
