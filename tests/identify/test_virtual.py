"""Virtual drop tests: sensor configuration, noise statistics, latency, quantisation,
gaps, ground impact, written files and bit-exact regeneration (CLI included)."""

import dataclasses
import json
import os
import shlex

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax._toml import ConfigError, loads_toml
from kitejax.cli._main import main
from kitejax.identify._virtual import (
    SENSOR_PRESETS,
    load_sensors,
    make_virtual_log,
    parse_sensors,
)
from kitejax.logs._channel_map import load_log
from kitejax.systems._base import AbstractSystem, ParamRef

from .test_measurement import SYSTEM, Y0

SENSORS = """\
presets = ["gnss-10hz", "imu-100hz"]

[sensors.gyro]                  # replaces the preset's gyro: white noise only
kind = "angular_rate"
rate = 200.0
sigma = 0.01
bias = [0.02, 0.0, -0.01]

[sensors.baro]                  # Gauss-Markov only (tiny white part), quantised
kind = "altitude"
rate = 50.0
sigma = 1e-6
markov_sigma = 0.5
markov_tau = 0.5
[sensors.baro.sensor]
position = [0.9, -0.25, 0.4]

[sensors.quant]
kind = "output:altitude"
rate = 20.0
sigma = 1e-9
quantum = 0.25
units = "m"
gap_rate = 2.0
gap_length = 0.3
gap_group = "logger"

[sensors.quant2]                # same logger: outages at the same times
kind = "output:altitude"
rate = 10.0
sigma = 0.01
units = "m"
gap_group = "logger"
"""


@pytest.fixture(scope="module")
def virtual(tmp_path_factory):
    out = tmp_path_factory.mktemp("virtual")
    suite = parse_sensors(loads_toml(SENSORS, "sensors.toml"))
    keep = ("gnss_pos", "gyro", "baro", "quant", "quant2")  # fewer compiles
    suite = dataclasses.replace(
        suite, sensors=tuple(s for s in suite.sensors if s.name in keep)
    )
    log, truth = make_virtual_log(
        SYSTEM, Y0, 0.0, 6.0, suite, seed=3, out_dir=out, keep_clean=True
    )
    return out, suite, log, truth


def test_sensor_suite_presets_and_override():
    suite = parse_sensors(loads_toml(SENSORS, "sensors.toml"))
    names = [s.name for s in suite.sensors]
    assert names == ["gnss_pos", "gnss_vel", "gyro", "accel", "baro", "quant", "quant2"]
    assert suite.sensors[2].rate == 200.0 and suite.sensors[2].bias_sigma == (0.0,) * 3
    default = load_sensors(None)
    assert [s.name for s in default.sensors] == [
        "gnss_pos",
        "gnss_vel",
        "gyro",
        "accel",
        "baro",
    ]
    gnss = SENSOR_PRESETS["gnss-10hz"][0]
    assert 0.5 <= gnss.sigma[0] <= 1.5 and gnss.latency > 0 and gnss.rate == 10.0


@pytest.mark.parametrize(
    "text, match",
    [
        ('presets = ["gps"]', r"unknown sensor preset 'gps'"),
        (
            '[sensors.a]\nkind = "altitude"\nrate = 10.0\nsigma = 1.0\nrte = 1',
            r"unknown key 'rte'",
        ),
        ('[sensors.a]\nkind = "altitude"\nrate = 10.0\nsigma = -1.0', r"must be >= 0"),
        (
            '[sensors.a]\nkind = "altitude"\nrate = 0.0\nsigma = 1.0',
            r"'sensors.a.rate': must be > 0",
        ),
        (
            '[sensors.a]\nkind = "altimeter"\nrate = 1.0\nsigma = 1.0',
            r"unknown channel kind",
        ),
        (
            '[sensors.a]\nkind = "position_ned"\nrate = 1.0\nsigma = [1.0, 1.0]',
            r"expected 3 numbers",
        ),
        ("", r"no sensors"),
    ],
)
def test_sensor_config_errors(text, match):
    with pytest.raises(ConfigError, match=match):
        parse_sensors(loads_toml(text, "s.toml"))


def test_files_written_and_read_back(virtual):
    out, suite, log, truth = virtual
    assert sorted(os.listdir(out)) == [
        ".kitejax-manifest.json", "README.md", "log.csv", "map.toml", "truth.json"
    ]  # fmt: skip
    again = load_log(out)
    assert again.meta["truth"] == os.path.join(out, "truth.json")
    assert again.names() == log.names()
    for name in log.names():
        np.testing.assert_array_equal(again[name].t, log[name].t)
        np.testing.assert_array_equal(again[name].values, log[name].values)
        assert again[name].latency == log[name].latency
    t = json.loads((out / "truth.json").read_text())
    assert t["seed"] == 3 and t["parameters"] == {"mass": 80.0}
    assert t["measurement_parameters"]["gyro.bias[0]"] == 0.02
    assert log["gyro"].sigma.tolist() == [0.01] * 3
    np.testing.assert_allclose(log["baro"].sensor.position, [0.9, -0.25, 0.4])
    readme = (out / "README.md").read_text()
    assert "| gyro | angular_rate | 200 |" in readme


@pytest.fixture(scope="module")
def clean(virtual):
    """The generator's noise-free measurements at the channels' model times (the
    measurement models and the simulation are tested on their own)."""
    out, suite, log, truth = virtual
    for name, (tm, _) in truth["clean"].items():
        # the returned log keeps only the non-gap samples
        assert set(np.round(log[name].model_times, 9)) <= set(np.round(tm, 9))
    return {
        name: v[np.searchsorted(np.round(tm, 9), np.round(log[name].model_times, 9))]
        for name, (tm, v) in truth["clean"].items()
    }


def test_white_noise_bias_latency(virtual, clean):
    out, suite, log, truth = virtual
    g = log["gyro"]
    assert g.t[1] - g.t[0] == pytest.approx(0.005)
    err = g.values - clean["gyro"]
    np.testing.assert_allclose(
        err.mean(0), [0.02, 0.0, -0.01], atol=3 * 0.01 / np.sqrt(1200)
    )
    np.testing.assert_allclose(err.std(0), 0.01, rtol=0.08)
    # GNSS: latency 0.1 s: the first stamp is 0.1 s, its value was true at t = 0
    p = log["gnss_pos"]
    assert p.latency == 0.1 and p.t[0] == pytest.approx(0.1)
    e = p.values - clean["gnss_pos"]
    assert np.nanstd(e[:, 0]) == pytest.approx(np.hypot(0.8, 0.3), rel=0.35)


def test_gauss_markov_correlation_and_quantisation_and_gaps(virtual, clean):
    out, suite, log, truth = virtual
    b = log["baro"]
    e = b.values[:, 0] - clean["baro"][:, 0]
    # first-order Gauss-Markov: lag-1 autocorrelation exp(-dt / tau) = exp(-0.04)
    r1 = np.corrcoef(e[:-1], e[1:])[0, 1]
    assert r1 == pytest.approx(np.exp(-0.02 / 0.5), abs=0.02)
    assert np.std(e) == pytest.approx(0.5, rel=0.5)  # 6 s = 12 correlation times
    q = log["quant"].values[:, 0]
    present = q[~np.isnan(q)]
    np.testing.assert_allclose(present / 0.25, np.round(present / 0.25), atol=1e-9)
    # gaps: rate 2/s of mean 0.3 s -> a large share of samples missing, in runs
    n_expected = int(round(6.0 * 20)) + 1
    n_kept = log["quant"].t.shape[0]
    assert n_kept < n_expected - 10
    assert truth["sensors"]["quant"]["n_gap_samples"] == n_expected - n_kept
    # the 10 Hz member of the group misses exactly the stamps inside the same outages
    t10 = np.round(0.1 * np.arange(61), 6)
    t20_kept = set(np.round(log["quant"].t, 6))
    t10_kept = set(np.round(log["quant2"].t, 6))
    assert t10_kept == {t for t in t10 if t in t20_kept}


class FallingBody(AbstractSystem):
    """Test double: vertical fall with linear drag, ground impact at h = 0."""

    c: jax.Array

    def state_names(self):
        return ("h", "v")

    def vector_field(self, t, y, controls):
        return jnp.stack([-y[1], 9.80665 - self.c * y[1]])

    def outputs(self, t, y, controls):
        return {"altitude": y[0], "sink": y[1]}

    def termination_height(self, t, y):
        return y[0]

    def parameter_refs(self):
        return {"c": ParamRef(lambda s: s.c)}


@pytest.mark.slow  # the diffrax event's root find costs ~10 s of compilation
def test_log_ends_at_ground_impact(tmp_path):
    sys_ = FallingBody(jnp.asarray(0.0))
    text = '[sensors.h]\nkind = "output:altitude"\nrate = 50.0\nsigma = 0.01\n'
    log, truth = make_virtual_log(
        sys_, jnp.array([20.0, 0.0]), 0.0, 10.0, parse_sensors(loads_toml(text)), seed=0
    )
    t_hit = np.sqrt(2 * 20.0 / 9.80665)
    assert truth["impacted"] and truth["t_end"] == pytest.approx(t_hit, rel=1e-8)
    assert log["h"].t[-1] <= t_hit and log["h"].t[-1] > t_hit - 0.021


def test_bad_inputs():
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        make_virtual_log(SYSTEM, Y0, 0.0, 1.0, None, seed=-1)
    with pytest.raises(ValueError, match="need t1 > t0"):
        make_virtual_log(SYSTEM, Y0, 1.0, 1.0, None)


def test_make_drop_cli_regenerates_bit_exactly(tmp_path, repo_root, capsys):
    sensors = repo_root / "data/virtual/sources/planar_sensors.toml"
    system = repo_root / "data/systems/planar_1964_si.toml"
    out = tmp_path / "drop"
    argv = ["make-drop", str(system), "--out", str(out), "--seed", "5", "--t1", "0.2",
            "--sensors", str(sensors)]  # fmt: skip
    assert main(argv) == 0
    first = {f: (out / f).read_bytes() for f in sorted(os.listdir(out))}
    assert set(first) == {".kitejax-manifest.json", "README.md", "log.csv", "map.toml",
                          "system.toml", "truth.json"}  # fmt: skip
    assert main(argv) == 0
    second = {f: (out / f).read_bytes() for f in sorted(os.listdir(out))}
    assert first == second
    assert b"--seed 5 --t1 0.2" in first["README.md"]
    # refuses to write over its inputs; bad seed
    assert main(["make-drop", str(sensors), "--out", str(sensors.parent)]) == 2
    assert main(argv[:5] + ["-1"] + argv[6:]) == 2
    err = capsys.readouterr().err
    assert "--seed must be >= 0" in err


def test_bundled_planar_record_matches_its_readme_command(repo_root):
    folder = repo_root / "data/virtual/planar_1964"
    readme = (folder / "README.md").read_text()
    assert "kitejax make-drop data/systems/planar_1964_si.toml" in readme
    log = load_log(folder)
    assert set(log.names()) == {"theta", "omega", "descent_rate", "horizontal_speed"}
    truth = json.loads((folder / "truth.json").read_text())
    assert truth["parameters"]["dCN_dalpha"] == -0.676
    assert sum(f.stat().st_size for f in folder.iterdir()) < 1.5e6


def _readme_command(folder):
    text = (folder / "README.md").read_text()
    block = text.split("```bash\n", 1)[1].split("\n```", 1)[0]
    return shlex.split(block)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["planar_1964", "canopy_drop_60s"])
def test_bundled_records_regenerate_bit_exactly(name, repo_root, tmp_path):
    """Each bundled record's README command, run again, writes identical files."""
    folder = repo_root / "data/virtual" / name
    argv = _readme_command(folder)
    assert argv[:2] == ["kitejax", "make-drop"]
    i = argv.index("--out")
    argv[i + 1] = str(tmp_path / name)
    # run it as the documented command runs: a fresh `kitejax` process (the package's
    # import-time constants then match the record's; see test_bundled_canopy_drop)
    import subprocess
    import sys

    code = "import sys; from kitejax.cli._main import main; sys.exit(main(sys.argv[1:]))"
    subprocess.run([sys.executable, "-c", code, *argv[1:]], cwd=repo_root, check=True)
    for f in ("log.csv", "map.toml", "system.toml", "truth.json"):
        want = (folder / f).read_bytes()
        got = (tmp_path / name / f).read_bytes()
        if f == "truth.json":  # the command line names the output folder
            want = json.loads(want)
            got = json.loads(got)
            want.pop("command")
            got.pop("command")
            want.pop("description")
            got.pop("description")
        assert got == want, f


def test_scenario_tables_replace_the_system_files():
    from kitejax.cli._virtual import _with_overrides

    text = (
        '# header\n[system]\nkind = "x"\n\n[initial]   # old\na = 1.0\n'
        '[controls]\nkind = "none"\n[controls.extra]\nb = 2\n[simulate]\nt1 = 5.0\n'
    )
    new = _with_overrides(
        text, "f.toml", {"controls": {"kind": "schedule", "ts": [0.0, 1]}}
    )
    import tomllib

    d = tomllib.loads(new)
    assert d["controls"] == {"kind": "schedule", "ts": [0.0, 1]}
    assert d["initial"] == {"a": 1.0} and d["simulate"] == {"t1": 5.0}
    assert "extra" not in d["controls"]


def test_bundled_canopy_drop(repo_root):
    folder = repo_root / "data/virtual/canopy_drop_60s"
    readme = (folder / "README.md").read_text()
    assert (
        "kitejax make-drop data/systems/canopy_payload.toml --out "
        "data/virtual/canopy_drop_60s --seed 1 --sensors "
        "data/virtual/sources/canopy_drop_60s.toml"
    ) in readme
    log = load_log(folder)
    assert log.names() == ("gnss_pos", "gnss_vel", "gyro", "accel", "baro")
    assert log.span()[1] == pytest.approx(60.1)
    truth = json.loads((folder / "truth.json").read_text())
    assert not truth["impacted"] and truth["t_end"] == 60.0
    assert "lambda_26" in truth["parameters"] and "C_x[a1]" in truth["parameters"]
    # the written system file carries the simulated scenario (the fit reads it)
    from kitejax._toml import load_toml
    from kitejax.config._canopy_io import load_case

    case = load_case(load_toml(folder / "system.toml"))
    np.testing.assert_allclose(np.asarray(case.y0), truth["y0"], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(case.controls(41.0), [0.0, 0.1])
    assert sum(f.stat().st_size for f in folder.iterdir()) < 1.5e6


def test_scenario_errors(tmp_path, repo_root, capsys):
    sensors = (repo_root / "data/virtual/sources/planar_sensors.toml").read_text()
    bad = tmp_path / "s.toml"
    bad.write_text(sensors + "\n[scenario]\nfoo = 1\n")
    system = str(repo_root / "data/systems/planar_1964_si.toml")
    out = str(tmp_path / "o")
    assert main(["make-drop", system, "--out", out, "--sensors", str(bad)]) == 2
    assert "[scenario] holds t1 and tables" in capsys.readouterr().err
    bad.write_text(sensors + "\n[scenario]\nt1 = -1.0\n")
    assert main(["make-drop", system, "--out", out, "--sensors", str(bad)]) == 2
    assert "'scenario.t1': must be > 0" in capsys.readouterr().err
    bad.write_text(sensors + "\n[scenario.initial]\nalpha_dg = 5.0\n")
    assert main(["make-drop", system, "--out", out, "--sensors", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "missing required key 'alpha_deg'" in err and "[scenario] tables of" in err
    assert not (tmp_path / "o").exists()
