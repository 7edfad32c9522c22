"""System files and CLI of the planar parachute-load system."""

import json

import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import loads_toml
from kitejax.cli._main import main
from kitejax.config._planar_io import read_planar_file

GOOD = """\
[system]
kind = "planar-parachute-load"
[parameters]
m_p = 0.475
m_ax = 0.1257
m_ay = 0.1257
m_L = 93.204
I_cm = 4.36
I_a = 2.13
L1 = 2.94
L2 = 2.94
dCN_dalpha = -0.676
C_T = 1.08
"""


def _load(text, path="sys.toml"):
    return kj.load_system(loads_toml(text, path))


def test_bundled_files_load_and_agree(repo_root):
    a = kj.load_system(repo_root / "data/systems/planar_1964.toml")
    b = kj.load_system(repo_root / "data/systems/planar_1964_si.toml")
    assert isinstance(a, kj.PlanarParachuteLoad) and not a.is_dimensional
    assert b.is_dimensional
    for name in kj.PLANAR_PARAMETER_NAMES:
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=1e-7)
    assert float(a.dCN_dalpha) == -0.676 and float(a.m_L) == 93.204
    pf = read_planar_file(kj.load_toml(repo_root / "data/systems/planar_1964.toml"))
    np.testing.assert_allclose(pf.initial, (np.radians(10.0), 0.0, 0.0, 1.0))
    assert pf.t1 == 60.0 and pf.n_save == 301


def test_reference_table_and_fit_table():
    sysm = _load(GOOD + "[reference]\nr = 0.762\nrho = 1.225\ng = 9.81\n[fit]\nx = 1\n")
    assert sysm.is_dimensional
    assert (float(sysm.r), float(sysm.rho), float(sysm.g)) == (0.762, 1.225, 9.81)
    # v0 = sqrt(2 (m_p + m_L) g r / C_T) from the file's numbers (eq 36).
    v0 = np.sqrt(2 * (0.475 + 93.204) * 9.81 * 0.762 / 1.08)
    np.testing.assert_allclose(float(sysm.v0()), v0, rtol=1e-14)
    np.testing.assert_allclose(float(sysm.time_scale()), 0.762 / v0, rtol=1e-14)
    # The [fit] table is the CLI's: it changes nothing in the system.
    plain = _load(GOOD + "[reference]\nr = 0.762\nrho = 1.225\ng = 9.81\n")
    for name in kj.PLANAR_PARAMETER_NAMES:
        assert float(getattr(sysm, name)) == float(getattr(plain, name)), name


@pytest.mark.parametrize(
    "text, match",
    [
        (GOOD + "m_q = 1.0\n", r"sys\.toml:14 key 'parameters\.m_q'.*unknown key"),
        (GOOD.replace("C_T = 1.08\n", ""), r"sys\.toml:3 .*missing required key 'C_T'"),
        (
            GOOD.replace("I_a = 2.13", 'I_a = "2.13"'),
            r"sys\.toml:9 key 'parameters\.I_a'",
        ),
        (GOOD.replace("m_L = 93.204", "m_L = -93.204"), r":7 key 'parameters\.m_L'.*> 0"),
        (
            GOOD.replace("m_ay = 0.1257", "m_ay = -0.1"),
            r":6 key 'parameters\.m_ay'.*>= 0",
        ),
        (GOOD.replace("I_cm = 4.36", "I_cm = 0.0"), r"'parameters\.I_cm'.*> 0"),
        (GOOD.replace("C_T = 1.08", "C_T = 0.0"), r":13 key 'parameters\.C_T'.*> 0"),
        (GOOD.replace("C_T = 1.08", "C_T = -1.0"), r"'parameters\.C_T'.*> 0"),
        (GOOD.replace("L1 = 2.94", "L1 = nan"), r"'parameters\.L1'.*finite"),
        (GOOD + "[extras]\na = 1\n", r"sys\.toml:14 \[extras\].*unknown table"),
        (GOOD + "[reference]\nr = 0.7\nrho = 1.2\n", r"missing required key 'g'"),
        (GOOD + "[reference]\nr = -0.7\nrho = 1.2\ng = 9.8\n", r"'reference\.r'.*> 0"),
        (GOOD + "[initial]\nbeta_deg = 1.0\n", r"missing required key 'alpha_deg'"),
        (GOOD + "[initial]\nalpha_deg = 10\nalfa = 2\n", r"'initial\.alfa'.*unknown"),
        (GOOD + "[simulation]\nt1 = 2.0\n", r"'simulation\.t1'.*needs SI scales"),
        (GOOD + "[simulation]\ntau1 = 2.0\nn_save = 1\n", r"'simulation\.n_save'.*>= 2"),
        (
            GOOD.replace("[parameters]", "[dimensional]"),
            r"sys\.toml:3 .*missing required key 'r'",
        ),
        (GOOD.replace('kind = "planar-parachute-load"', 'kind = "kite"'), r"kind"),
    ],
    ids=[
        "unknown-key",
        "missing-key",
        "wrong-type",
        "negative-mass",
        "negative-apparent-mass",
        "zero-inertia",
        "zero-CT",
        "negative-CT",
        "nan",
        "unknown-table",
        "missing-scale",
        "negative-radius",
        "initial-missing-alpha",
        "initial-unknown",
        "t1-without-scales",
        "n_save",
        "dimensional-missing-r",
        "bad-kind",
    ],
)
def test_bad_files_are_rejected(text, match):
    with pytest.raises(kj.ConfigError, match=match):
        _load(text)


def test_both_or_neither_parameter_tables():
    dim = GOOD.replace("[parameters]", "[dimensional]") + "r = 0.76\nrho = 1.2\ng = 9.8\n"
    both = dim + GOOD.split("\n", 2)[2]
    with pytest.raises(kj.ConfigError, match="exactly one of"):
        _load(both)
    with pytest.raises(kj.ConfigError, match="exactly one of"):
        _load('[system]\nkind = "planar-parachute-load"\n')


def test_cli_stability_json(repo_root, capsys):
    path = str(repo_root / "data/systems/planar_1964.toml")
    assert main(["stability", path, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    system = kj.load_system(path)
    np.testing.assert_allclose(out["coefficients"], kj.frequency_coefficients(system))
    assert len(out["coefficients"]) == 4 and out["routh_stable"] is True
    roots = np.array([complex(re, im) for re, im in out["roots"]])
    np.testing.assert_allclose(np.polyval(out["coefficients"], roots), 0, atol=1e-9)
    assert len(out["eigenvalues"]) == 4 and out["routh_margin"] > 0
    # Text form: coefficients, roots, eigenvalues and the verdict.
    assert main(["stability", path]) == 0
    text = capsys.readouterr().out
    assert "a = 608.793" in text and "STABLE" in text and "-0.223651" in text
    assert main(["trim", str(repo_root / "data/systems/planar_1964_si.toml")]) == 0
    assert "36.00267" in capsys.readouterr().out


def test_cli_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("C_T = 1.08", "C_T = 0"))
    assert main(["stability", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml:13" in err and "C_T" in err
    no_initial = tmp_path / "plain.toml"
    no_initial.write_text(GOOD)
    assert main(["simulate", str(no_initial), "--out", str(tmp_path)]) == 2
    assert "[initial]" in capsys.readouterr().err


def test_cli_simulate_writes_csv_and_png(tmp_path, capsys):
    src = tmp_path / "case.toml"
    src.write_text(GOOD + "[initial]\nalpha_deg = 10.0\n[simulation]\ntau1 = 30.0\n")
    out_dir = tmp_path / "out"
    assert main(["simulate", str(src), "--out", str(out_dir)]) == 0
    csv = out_dir / "case_history.csv"
    png = out_dir / "case_history.png"
    assert png.stat().st_size > 10_000
    data = np.genfromtxt(csv, delimiter=",", names=True, skip_header=1)
    assert len(data) == 301 and data["tau"][-1] == pytest.approx(30.0)
    assert data["alpha_plus_beta_deg"][0] == pytest.approx(10.0)
    # Nonlinear and linear closed form agree to 0.03 deg at 10 deg amplitude.
    diff = np.abs(data["alpha_plus_beta_deg"] - data["alpha_plus_beta_linear_deg"])
    assert diff.max() < 0.05
    # Table 1 at tau = 8: -0.884 deg (linear theory; the nonlinear run is 0.016 deg off).
    i8 = int(np.argmin(np.abs(data["tau"] - 8.0)))
    assert data["alpha_plus_beta_deg"][i8] == pytest.approx(-0.884, abs=0.03)
    # Refuses to overwrite its input: here the output name is a link to the input.
    (out_dir / "case_history.csv").unlink()
    (out_dir / "case_history.csv").symlink_to(src)
    assert main(["simulate", str(src), "--out", str(out_dir), "--no-plot"]) == 2
    assert "case_history.csv, which kitejax did not write" in capsys.readouterr().err
    # --force replaces the user's files, never an input.
    argv = ["simulate", str(src), "--out", str(out_dir), "--no-plot", "--force"]
    assert main(argv) == 2
    assert "refusing to overwrite input file" in capsys.readouterr().err
    assert src.read_text().startswith("[system]")


def test_cli_unstable_system_and_trim_json(tmp_path, capsys):
    # A statically unstable canopy (dC_N/dalpha > 0): b < 0 and c < 0.
    src = tmp_path / "unstable.toml"
    src.write_text(GOOD.replace("dCN_dalpha = -0.676", "dCN_dalpha = 0.2"))
    assert main(["stability", str(src), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["routh_stable"] is False
    assert max(re for re, _ in out["roots"]) > 0
    assert main(["stability", str(src)]) == 0
    assert "UNSTABLE" in capsys.readouterr().out
    assert main(["trim", str(src), "--json"]) == 0
    trim = json.loads(capsys.readouterr().out)
    assert trim["state"] == [1.0, -0.0, 0.0, 0.0] and trim["residual"] == 0.0
