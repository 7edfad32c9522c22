"""Bad flight-log input through the command line, one case per row: the input (a
bundled log or a small CSV, edited), the exit code and a fragment of the message.

- `error` rows: `kitejax fit` stops while loading the log with exit 2 and one line
  `kitejax: error: ...` on stderr (no traceback).
- `warn` rows: the log loads with a `kitejax.LogWarning` (the fragment is its text);
  the command is stopped right after loading by `--profile NOT_FREE` (exit 2 from
  that), so that no fit runs.
- `template` rows: `kitejax map-template`, its exit code and its stdout.
"""

import pathlib
import shutil
import warnings

import numpy as np
import pytest

from kitejax.cli._main import main
from kitejax.logs import LogWarning

ROOT = pathlib.Path(__file__).resolve().parents[2]
VIRTUAL = ROOT / "data" / "virtual"
DESCENT = ROOT / "data/systems/descent_drop.toml"
G0 = 9.80665
STOP = ["--profile", "NOT_FREE"]  # ends `fit` after loading, before any fit


def _copy(tmp_path, name="canopy_drop_60s", columns=None, edits=(), bom=False):
    """A bundled virtual log, columns rescaled ({name: factor}), map text edited."""
    src, dst = VIRTUAL / name, tmp_path / name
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
    for old, new in edits:
        assert old in mp, old
        mp = mp.replace(old, new)
    (dst / "map.toml").write_text(mp)
    return dst


def _csv(tmp_path, header, rows, map_text):
    """A small CSV log and its map (`<stem>.map.toml` beside it)."""
    csv = tmp_path / "log.csv"
    csv.write_text(",".join(header) + "\n" + "".join(r + "\n" for r in rows))
    (tmp_path / "log.map.toml").write_text(map_text)
    return csv


def _altimeter(tmp_path, header="altitude", unit="m", scale=1.0, msl=0.0, extra=""):
    """A rocket's altitude (and ISA pressure) from its own ballistics: 5 s on the pad,
    a boost to 200 m/s, apogee ~2.4 km, a drogue (18 m/s) 1 s after it."""
    dt, t, h, v, apo = 0.001, 0.0, 0.0, 0.0, None
    out = []
    while apo is None or h > 0 or t < 6:
        thrust = 80.0 if 5.0 <= t < 8.0 else 0.0
        if apo is None and t > 8.0 and v < 0:
            apo = t
        k = 0.03 if apo is not None and t > apo + 1.0 else 3.0e-4
        a = 0.0 if t < 5.0 else thrust - G0 - k * v * abs(v)
        v, h, t = v + a * dt, h + v * dt, t + dt
        if round(t / dt) % 50 == 0:
            p = 101325.0 * (1.0 - 2.25577e-5 * (h + 1200.0)) ** 5.25588
            out.append(f"{t:.3f},{(h + msl) / scale:.3f},{p:.2f}")
    return _csv(
        tmp_path,
        ["time", header, "pressure"],
        out,
        "[log]\nground_altitude_msl = 1200.0\n"
        '[time]\ncolumn = "time"\nunit = "s"\n'
        f'[channels.alt]\nkind = "altitude"\n{extra}columns = ["{header}"]\n'
        f'units = ["{unit}"]\n'
        '[channels.p]\nkind = "pressure"\ncolumns = ["pressure"]\nunits = ["Pa"]\n',
    )


_SMALL_MAP = (
    '[time]\ncolumn = "time"\nunit = "{tu}"\n'
    '[channels.h]\nkind = "altitude"\ncolumns = ["{col}"]\nunits = ["{u}"]\n{extra}'
)


def _small(tmp_path, col="h", u="m", tu="s", extra="", time="time", rows=None):
    rows = rows or [f"{0.1 * i:.1f},{100 - i}" for i in range(30)]
    return _csv(tmp_path, [time, col], rows,
                _SMALL_MAP.format(col=col, u=u, tu=tu, extra=extra).replace(
                    'column = "time"', f'column = "{time}"'))  # fmt: skip


def _descent_empty_span(tmp_path):
    """Seconds declared as ms with a time-triggered first phase: the record span."""
    log = _copy(tmp_path, "descent_drop", edits=[('unit = "s"', 'unit = "ms"')])
    text = DESCENT.read_text().replace("time = -100.0", "time = 2.0\nexclude = 1.0")
    system = tmp_path / "dd.toml"
    system.write_text(text)
    return [log, "--system", system]


def _gyro_cols(cols):
    return [('"gyro_p", "gyro_q", "gyro_r"', cols)]


# (id, kind, input builder -> log or argv head, exit code, message fragment)
CASES = [
    ("duplicate-column", "error",
     lambda p: _copy(p, edits=_gyro_cols('"gyro_p", "gyro_p", "gyro_r"')), 2,
     "channel 'gyro' names column 'gyro_p' twice"),
    ("duplicate-column-alias", "error",
     lambda p: _copy(p, edits=_gyro_cols('"gyro_p", "gyro_q", "gyro_q#1"')), 2,
     "names column 'gyro_q#1' twice"),
    ("header-ft-agl-declared-m", "error",
     lambda p: _small(p, col="Altitude (Ft-AGL)"), 2,
     "'Altitude (Ft-AGL)' of "),
    ("header-m-declared-ft", "error", lambda p: _small(p, col="height (m)", u="ft"), 2,
     "says its unit is 'm' in the header, but the map declares 'ft'"),
    ("header-t_ms-declared-s", "error", lambda p: _small(p, time="t_ms"), 2,
     "column 't_ms' of"),
    ("header-deg-per-s-declared-rad-per-s", "error",
     lambda p: _csv(p, ["time", "rate [deg/s]", "q", "r"],
                    [f"{0.01 * i:.2f},1,2,3" for i in range(30)],
                    '[time]\ncolumn = "time"\n[channels.gyro]\nkind = "angular_rate"\n'
                    'columns = ["rate [deg/s]", "q", "r"]\nunits = "rad/s"\n'), 2,
     "says its unit is 'deg/s' in the header, but the map declares 'rad/s'"),
    ("missing-column", "error", lambda p: _small(p, col="h").rename(p / "x.csv") and
     _csv(p, ["time", "baro_h"], ["0,1", "1,2"], (p / "log.map.toml").read_text()), 2,
     "missing column(s) 'h' (channel 'h'"),
    ("unknown-unit", "error", lambda p: _small(p, u="feet"), 2,
     "unknown unit 'feet' for column 'h'"),
    ("time-unit-sec", "error", lambda p: _small(p, tu="sec"), 2,
     "time unit must be one of ['s', 'ms', 'us', 'min'], got 'sec'"),
    ("not-a-number", "error",
     lambda p: _small(p, rows=["0.0,1", "0.1,2", "0.2,1O0"]), 2,
     "column 'h': not a number: '1O0'"),
    ("duplicate-stamps", "error", lambda p: _small(p, rows=["0.0,1", "0.1,2", "0.1,3"]),
     2, "duplicate time stamps in column 'time'"),
    ("msl-without-ground", "error", lambda p: _small(p, extra='datum = "msl"\n'), 2,
     "datum 'msl' needs [log] ground_altitude_msl"),
    ("seconds-as-ms-empty-span", "argv", _descent_empty_span, 2,
     "t1 = 0.1086 (check the time unit of the log"),
    ("bom-accepted", "bom", lambda p: _copy(p, bom=True), 2,
     "--profile NOT_FREE: not free in this fit"),
    ("ms-declared-as-s", "warn", lambda p: _copy(p, columns={"time": 1000.0}), 2,
     "median sample interval of 'gyro' is 10 s with time unit 's' (a 'angular_rate' "
     "channel samples every 0.0001 to 0.5 s); is the time column in ms?"),
    ("s-declared-as-ms", "warn",
     lambda p: _copy(p, "descent_drop", edits=[('unit = "s"', 'unit = "ms"')]), 2,
     "median sample interval of 'baro' is 5e-05 s with time unit 'ms'"),
    ("ft-declared-as-m", "warn", lambda p: _altimeter(p, scale=0.3048), 2,
     "(a coasting body turns over at 1 g); is its unit 'ft'?"),
    ("ft-declared-as-m-pressure", "warn", lambda p: _altimeter(p, scale=0.3048), 2,
     "altitude 'alt' changes 3.28 times as much as the ISA pressure height of 'p'"),
    ("msl-declared-as-ground", "warn", lambda p: _altimeter(p, msl=1200.0), 2,
     'it looks like a height above MSL: set datum = "msl"'),
    ("g-declared-as-m-per-s2", "warn",
     lambda p: _copy(p, columns={f"accel_f{c}": 1 / G0 for c in "xyz"}), 2,
     "accelerometer 'accel' reads |f| = 1.01 m/s^2 where it is steady"),
    ("kmh-declared-as-m-per-s", "warn",
     lambda p: _copy(p, columns={f"gnss_vel_v{c}": 3.6 for c in "NED"}), 2,
     "position 'gnss_pos' changes 0.278 times the integral of velocity 'gnss_vel'"),
    ("template-ft-agl", "template",
     lambda p: _small(p, col="Altitude (Ft-AGL)", time="Time (s)"), 0,
     "comes from the column names: it loads as written"),
    ("template-integer-seconds", "template",
     lambda p: _small(p, col="alt", time="t",
                      rows=[f"{i},{2000 - 7 * i}" for i in range(100)]), 0,
     "loads as written, but check its 3 GUESS line(s)"),
]  # fmt: skip


def _run(capsys, argv):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = main([str(a) for a in argv])
        except SystemExit as e:  # argparse
            code = e.code
    cap = capsys.readouterr()
    found = [str(w.message) for w in caught if issubclass(w.category, LogWarning)]
    return code, cap.out, cap.err, found


@pytest.mark.parametrize(("name", "kind", "build", "code", "fragment"), CASES,
                         ids=[c[0] for c in CASES])  # fmt: skip
def test_bad_log_input(tmp_path, capsys, name, kind, build, code, fragment):
    made = build(tmp_path)
    if kind == "template":
        argv = ["map-template", made, "--out", tmp_path / "t.map.toml"]
    else:
        head = made if isinstance(made, list) else [made, "--system", DESCENT]
        argv = ["fit", *head, "--free", "x", "--out", tmp_path / "o", "--no-plot",
                "--quiet", "--no-cache"]  # fmt: skip
        if kind in ("warn", "bom"):
            argv += STOP
    got, out, err, found = _run(capsys, argv)
    assert got == code, (got, out, err)
    if kind == "template":
        assert fragment in out, out
        return
    # stderr: one line per load warning, then one error line; no traceback
    lines = err.splitlines()
    assert lines and lines[-1].startswith("kitejax: error: "), err
    assert all(line.startswith("warning: ") for line in lines[:-1]), err
    assert "Traceback" not in err
    if kind == "warn":
        assert any(fragment in m for m in found + lines[:-1]), (found, err)
    else:
        assert fragment in lines[-1], err
        assert "\ufeff" not in err
    assert not (tmp_path / "o").exists()  # nothing written


def test_the_corpus_covers_each_kind():
    kinds = [c[1] for c in CASES]
    assert len(CASES) >= 20 and kinds.count("error") >= 10 and kinds.count("warn") >= 6
