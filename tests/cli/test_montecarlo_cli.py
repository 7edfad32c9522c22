"""`kitejax montecarlo`: a small planar run writes its table, JSON and figure; the
seed reproduces it; bad input exits 2 with a message naming the problem."""

import csv
import json
import pathlib
import re

import numpy as np
import pytest

from kitejax.cli._main import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
PLANAR = ROOT / "data" / "systems" / "planar_1964.toml"

MC = f"""[montecarlo]
system = "{PLANAR}"
samples = 5
seed = 2
chunk_size = 4
t1 = 20.0
n_save = 41
rtol = 1e-7
atol = 1e-9

[montecarlo.variables]
"C_T" = {{ distribution = "normal", mean = 1.08, sigma = 0.05 }}
"release.alpha_deg" = {{ distribution = "uniform", low = 5.0, high = 15.0 }}
"""


@pytest.fixture
def mc_file(tmp_path):
    p = tmp_path / "mc.toml"
    p.write_text(MC)
    return p


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_run_writes_outputs_and_is_reproducible(tmp_path, mc_file, capsys):
    out1, out2, out3 = (tmp_path / n for n in ("a", "b", "c"))
    assert main(["montecarlo", str(mc_file), "--samples", "6", "--out", str(out1)]) == 0
    std = capsys.readouterr()
    assert "members 6, succeeded 6, failed 0" in std.out
    assert "6/6 members" in std.err
    rows = _rows(out1 / "members.csv")
    assert len(rows) == 6 and rows[0]["success"] == "1"
    assert {"C_T", "release.alpha_deg", "swing_amplitude_deg"} <= set(rows[0])
    s = json.loads((out1 / "summary.json").read_text())
    assert s["members"] == 6 and s["seed"] == 2 and s["failed"] == 0
    assert (out1 / "histograms.png").stat().st_size > 1000
    assert not (out1 / "footprint.png").exists()  # the planar system has no ground
    main(["montecarlo", str(mc_file), "--samples", "6", "--out", str(out2), "--quiet",
          "--no-plot"])  # fmt: skip
    assert _rows(out2 / "members.csv") == rows
    main(["montecarlo", str(mc_file), "--samples", "6", "--out", str(out3), "--quiet",
          "--no-plot", "--seed", "9"])  # fmt: skip
    other = _rows(out3 / "members.csv")
    assert not np.isclose(float(other[0]["C_T"]), float(rows[0]["C_T"]))


@pytest.mark.parametrize(
    "edit,args,match",
    [
        (None, ["--samples", "0"], "--samples must be a positive integer, got 0"),
        (None, ["--samples", "-3"], "--samples must be a positive integer, got -3"),
        (("normal", "lognormal"), [], r"mc.toml:12 .*'distribution'.*'lognormal'"),
        (("sigma = 0.05", "sigma = 0"), [], r"variable 'C_T': sigma must be > 0"),
        (('"C_T" =', '"C_t" ='), [], r"unknown variable 'C_t'"),
    ],
)
def test_bad_input(tmp_path, mc_file, capsys, edit, args, match):
    if edit is not None:
        mc_file.write_text(mc_file.read_text().replace(*edit))
    rc = main(["montecarlo", str(mc_file), "--out", str(tmp_path / "o"), *args])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("kitejax: error:")
    assert re.search(match, err), err
    assert not (tmp_path / "o").exists()


def test_missing_file(tmp_path, capsys):
    rc = main(["montecarlo", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "nope.toml: cannot read file" in err
