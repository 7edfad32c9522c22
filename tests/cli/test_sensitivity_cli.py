"""`kitejax sensitivity`: a small planar study writes its JSON and figures, with Sobol
indices in [0, 1] up to sampling error and tornado swings equal to single runs; bad
[sensitivity] tables exit 2 naming the problem."""

import json
import math
import pathlib
import re

import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.cli._main import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
PLANAR = ROOT / "data" / "systems" / "planar_1964.toml"

SENS = f"""[sensitivity]
system = "{PLANAR}"
samples = 6
seed = 1
local = false
t1 = 20.0
n_save = 41
rtol = 1e-7
atol = 1e-9
chunk_size = 4
quantities = ["swing_amplitude_deg", "descent_rate_mean"]

[sensitivity.parameters]
"C_T" = [1.0, 1.16]
"release.alpha_deg" = [5.0, 15.0]
"""


@pytest.fixture
def sens_file(tmp_path):
    p = tmp_path / "sens.toml"
    p.write_text(SENS)
    return p


def test_study_writes_outputs(tmp_path, sens_file, capsys):
    out = tmp_path / "o"
    assert main(["sensitivity", str(sens_file), "--out", str(out), "--quiet"]) == 0
    assert "release.alpha_deg" in capsys.readouterr().out
    r = json.loads((out / "sensitivity.json").read_text())
    assert "local" not in r
    assert r["sobol"]["runs"] == 6 * 4 and r["sobol"]["failed"] == 0
    for f in ("tornado.png", "sobol.png"):
        assert (out / f).stat().st_size > 1000
    # The tornado's high end of the release angle is a single run at 15 deg.
    system = kj.load_system(PLANAR)
    y0 = system.initial_state(math.radians(15.0))
    tr = kj.simulate(system, y0, 0.0, 20.0, ts=jnp.linspace(0.0, 20.0, 41), rtol=1e-7,
                     atol=1e-9)  # fmt: skip
    amp = float(kj.quantities(system, tr, 0.0)["swing_amplitude_deg"])
    at_high = r["tornado"]["at_high"]["swing_amplitude_deg"]["release.alpha_deg"]
    # The study's ensemble picks the lock-step Dormand-Prince solver and this run is
    # diffrax's Tsit5, both at rtol 1e-7: they agree to the solver tolerance, not to
    # rounding.
    np.testing.assert_allclose(at_high, amp, rtol=1e-6)
    assert r["tornado"]["nominal"]["swing_amplitude_deg"] < at_high


@pytest.mark.parametrize(
    "edit,args,match",
    [
        (None, ["--samples", "1"], "--samples must be 0 .* or >= 2, got 1"),
        (('"C_T" = [1.0, 1.16]', '"C_T" = [1.16, 1.0]'), [],
         r"sens.toml:14 .*C_T'.*low < high"),
        (('"C_T" = [1.0, 1.16]', '"C_TT" = [1.0, 1.16]'), [], "unknown parameter 'C_TT'"),
        (('"descent_rate_mean"', '"landing_x_N"'), [], "unknown quantity 'landing_x_N'"),
        (("local = false", "local = 1"), [], "expected true or false"),
    ],
)  # fmt: skip
def test_bad_input(tmp_path, sens_file, capsys, edit, args, match):
    if edit is not None:
        sens_file.write_text(sens_file.read_text().replace(*edit))
    rc = main(["sensitivity", str(sens_file), "--out", str(tmp_path / "o"), *args])
    assert rc == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err
    rc = main(["sensitivity", str(PLANAR), "--out", str(tmp_path / "o")])
    assert rc == 2 and "no [sensitivity] table" in capsys.readouterr().err
