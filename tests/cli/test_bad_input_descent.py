"""`kitejax fit` of the point-mass descent kind on wrong inputs: each row is the
input, the exit code and a fragment of the one message that says what is wrong.

Exit codes: 2 bad input (one line on stderr, before any fit), 3 a converged fit whose
model cannot explain the data (a descent misfit), 0 a fit that says what it could not
determine (a warning)."""

import pathlib

import pytest

from kitejax.cli._main import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
DROP = ROOT / "data" / "virtual" / "descent_drop"
DESIGN = DROP / "design.toml"
PROM = ROOT / "data" / "systems" / "prometheus_descent.toml"
PROM_MAP = ROOT / "data" / "systems" / "telemega_prometheus.map.toml"
PROM_CSV = "rocketpy-prometheus-2022/2022-06-24-serial-6583-flight-0003-TeleMega.csv"


def _run(capsys, argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _edited(tmp_path, path, *pairs, name="system.toml"):
    text = pathlib.Path(path).read_text()
    for old, new in pairs:
        assert old in text, old
        text = text.replace(old, new, 1)
    out = tmp_path / name
    out.write_text(text)
    return out


def _apogee_log(tmp_path, stop=None, states=("coast", "drogue", "main", "landed")):
    """A climb to 1000 m at 10 s, 25 m/s down to 300 m, 6 m/s to the ground (cut at
    `stop` s), with a state column; and its map."""
    rows = []
    t = 0.0
    while t < (stop or 140.0):
        if t < 10:
            h, s = 1000 - 4 * (10 - t) ** 2, states[0]
        elif t < 38:
            h, s = 1000 - 25 * (t - 10), states[1]
        else:
            h, s = max(300 - 6 * (t - 38), 0.0), states[2] if t < 88 else states[3]
        rows.append(f"{t:.2f},{h:.3f},{s}")
        t += 0.1
    csv = tmp_path / "alt.csv"
    csv.write_text("time,altitude,state\n" + "\n".join(rows) + "\n")
    import kitejax as kj

    cmap = tmp_path / "alt.map.toml"
    cmap.write_text(kj.altimeter_map_text(phase_column="state"))
    return csv, cmap


ALT_SYSTEM = """[system]
kind = "point-mass-descent"
[body]
mass = 16.91
[phases.drogue]
CdS = 0.86
trigger = "apogee"
exclude = 1.0
[phases.main]
CdS = 7.5
{main}
[fit]
free = ["drogue.CdS", "main.CdS", "y0[2]"]
"""


def _alt(tmp_path, main, stop=None):
    """Arguments of a fit of the climbing log with the main phase `main`."""
    csv, cmap = _apogee_log(tmp_path, stop)
    system = tmp_path / "alt.toml"
    system.write_text(ALT_SYSTEM.format(main=main))
    return [csv, "--map", cmap, "--system", system]


# (case, how to build argv from tmp_path, exit code, fragment)
FAST = [
    ("main above apogee",
     lambda tp: [DROP, "--system", _edited(tp, DESIGN, ("altitude = 380.0",
                                                        "altitude = 2000.0"))],
     "phase 'main': deployment altitude 2000 m is at or above the log's apogee"),
    ("main above apogee, climbing log",
     lambda tp: _alt(tp, 'trigger = "altitude"\naltitude = 1500.0'),
     "apogee (1000 m above ground at 10 s)"),
    ("exclusion window past the record",
     lambda tp: [DROP, "--system", _edited(tp, DESIGN, ("exclude = 4.0",
                                                        "exclude = 200.0"))],
     "phase 'main' has no samples left in the fit"),
    ("log phase without a phase column",
     lambda tp: [DROP, "--system", _edited(
         tp, DESIGN, ('trigger = "altitude"\naltitude = 380.0', 'trigger = "log"'))],
     "add [phases] column"),
    ("log label the phase column lacks",
     lambda tp: _alt(tp, 'trigger = "log"\nlabel = "deploy"'),
     "not ['deploy']"),
    ("deployment altitude never crossed",
     lambda tp: _alt(tp, 'trigger = "altitude"\naltitude = 300.0', stop=30.0),
     "never descends below its deployment altitude 300 m"),
    ("overlapping time phases",
     lambda tp: [DROP, "--system", _edited(
         tp, DESIGN, ('trigger = "altitude"\naltitude = 380.0',
                      'trigger = "time"\ntime = -99.5'))],
     "overlapping phases"),
    ("zero fill time",
     lambda tp: [DROP, "--system", _edited(tp, DESIGN, ("t_fill = 3.0", "t_fill = 0.0"))],
     "t_fill"),
    ("trigger key of another trigger",
     lambda tp: [DROP, "--system", _edited(
         tp, DESIGN, ('trigger = "altitude"', 'trigger = "apogee"'))],
     "'altitude' does not apply to trigger 'apogee'"),
]  # fmt: skip


@pytest.mark.parametrize("case, argv, fragment", FAST, ids=[c[0] for c in FAST])
def test_descent_bad_input(tmp_path, capsys, case, argv, fragment):
    code, out, err = _run(capsys, ["fit", *argv(tmp_path), "--out", tmp_path / "o"])
    assert code == 2, (case, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], (case, err)
    assert "Traceback" not in err


# -- slow: cases that need the fit ----------------------------------------------------


def _telemega(shared_data, tmp_path, *, scale=1.0, offset=0.0, cut=None):
    """The Prometheus log with the barometric height scaled/offset, or rows cut."""
    lines = (shared_data / PROM_CSV).read_text().splitlines(True)
    cols = lines[0].lstrip("#").strip().split(",")
    it, ih = cols.index("time"), cols.index("height")
    out = [lines[0]]
    for line in lines[1:]:
        f = line.rstrip("\n").split(",")
        if cut is not None and cut[0] < float(f[it]) < cut[1]:
            continue
        f[ih] = repr(float(f[ih]) * scale + offset)
        out.append(",".join(f) + "\n")
    path = tmp_path / "telemega.csv"
    path.write_text("".join(out))
    return path


def _height_only(tmp_path):
    text = PROM.read_text().split("[fit]")[0]
    text += '[fit]\nfree = ["drogue.CdS", "main.CdS", "y0[2]"]\nchannels = ["height"]\n'
    p = tmp_path / "prometheus_height.toml"
    p.write_text(text)
    return p


def _fit(capsys, tmp_path, log, system, *extra):
    return _run(capsys, ["fit", log, "--system", system, *extra, "--out",
                         tmp_path / "o", "--quiet", "--no-plot"])  # fmt: skip


@pytest.mark.slow
@pytest.mark.filterwarnings("always::kitejax.LogWarning")  # the log's checks warn too
def test_feet_declared_as_metres_is_a_misfit(shared_data, tmp_path, capsys):
    log = _telemega(shared_data, tmp_path, scale=1 / 0.3048)
    code, out, err = _fit(capsys, tmp_path, log, _height_only(tmp_path), "--map",
                          PROM_MAP)  # fmt: skip
    assert code == 3, (out, err)
    assert "feet declared as metres" in out and "misfit:" in out


@pytest.mark.slow
@pytest.mark.filterwarnings("always::kitejax.LogWarning")  # the log's checks warn too
def test_sea_level_heights_land_long_after_the_log(shared_data, tmp_path, capsys):
    log = _telemega(shared_data, tmp_path, offset=1394.0)
    code, out, err = _fit(capsys, tmp_path, log, _height_only(tmp_path), "--map",
                          PROM_MAP)  # fmt: skip
    assert code == 3, (out, err)
    assert "after the log's end of descent" in out
    assert "ends steady at 139" in out


@pytest.mark.slow
# the GPS altitude is ~200 m off the barometric height at the start (fitted as a bias)
@pytest.mark.filterwarnings("ignore:record 0. the initial position")
def test_gap_across_the_main_is_a_warning(shared_data, tmp_path, capsys):
    log = _telemega(shared_data, tmp_path, cut=(150.0, 165.0))
    # the bundled Prometheus model does not explain its GPS track (exit 3 without
    # --allow-misfit); the gap is what this case is about
    code, out, err = _fit(capsys, tmp_path, log, PROM, "--map", PROM_MAP,
                          "--allow-misfit")  # fmt: skip
    assert code == 0, (out, err)
    assert "phase 'main': its change lies in a data gap 149.91-165.01 s" in out


@pytest.mark.slow
def test_barometer_only_landing_is_not_determined(tmp_path, capsys):
    system = _edited(
        tmp_path, DESIGN, ("speed = 3.0", "speed = 0.0"),
        ('"wind.speed", "wind.direction_deg",\n        "y0[0]", "y0[1]", "y0[2]"]',
         '"y0[2]"]\nchannels = ["baro"]'),
    )  # fmt: skip
    code, out, err = _fit(capsys, tmp_path, DROP, system)
    assert code == 0, (out, err)
    assert "horizontal position not determined (wind fixed at 0 m/s" in out
    assert "+- 0 m" not in out
    assert "fixed, so not in it: mass, drogue.t_fill" not in out  # drogue open before
    assert "wind.speed" in out.split("landing spread:")[1].splitlines()[0]


def test_simulate_main_above_the_apogee_start(tmp_path, capsys):
    """`kitejax simulate` from apogee with the main's altitude above it: exit 2 naming
    the main and the apogee (not the drogue)."""
    system = _edited(
        tmp_path, PROM,
        ('trigger = "log"         # state_name = "main"\ntime = 158.0',
         'trigger = "altitude"\naltitude = 5000.0'),
    )  # fmt: skip
    code, out, err = _run(capsys, ["simulate", system, "--out", tmp_path / "o"])
    assert code == 2, err
    line = err.strip()
    assert "\n" not in line and "drogue" not in line
    assert (
        "phase 'main': deployment altitude 5000 m is at or above the start at apogee"
        in line
    )
