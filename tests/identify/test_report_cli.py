"""Fit reports (kitejax.identify._report) and `kitejax fit` (kitejax.cli._fit)."""

import json
import os
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

from kitejax.cli._main import main
from kitejax.identify._fit import FitRecord, fit
from kitejax.identify._report import channel_metrics, format_table, write_report

from .test_identify import FREE, TRUE, Y0, _log


def test_channel_metrics_closed_form():
    z = np.array([[1.0, 0.0], [2.0, 1.0], [3.0, np.nan], [4.0, 1.0]])
    y = np.array([[1.5, 0.0], [2.0, 1.0], [2.5, 5.0], [4.0, 0.0]])
    m = channel_metrics(z, y)
    e = np.array([-0.5, 0.0, 0.5, 0.0])
    assert m[0]["n"] == 4 and m[1]["n"] == 3
    assert m[0]["rms"] == pytest.approx(np.sqrt(np.mean(e**2)))
    assert m[0]["r2"] == pytest.approx(1 - np.sum(e**2) / np.sum((z[:, 0] - 2.5) ** 2))
    tic = np.sqrt(np.mean(e**2)) / (
        np.sqrt(np.mean(z[:, 0] ** 2)) + np.sqrt(np.mean(y[:, 0] ** 2))
    )
    assert m[0]["tic"] == pytest.approx(tic)
    # The NaN sample of component 1 is ignored (residuals 0, 0, 1).
    assert m[1]["rms"] == pytest.approx(np.sqrt(1 / 3))
    perfect = channel_metrics(z[:, :1], z[:, :1])[0]
    assert perfect["rms"] == 0 and perfect["r2"] == 1 and perfect["tic"] == 0


@pytest.fixture(scope="module")
def small_fit():
    start = TRUE.with_parameters(["c0", "c1"], jnp.array([1.3, -0.14]))
    return fit(start, FitRecord(_log(0, gaps=True), Y0 * 0.7), FREE)


def test_write_report_contents(small_fit, tmp_path):
    res = small_fit
    assert res.converged, res.message
    paths = write_report(res, tmp_path / "rep", inputs={"log": "x.csv"})
    for key in ("fit.json", "fit", "residuals", "autocorr", "correlation"):
        assert os.path.getsize(paths[key]) > 1000 or key == "fit.json"
    d = json.loads((tmp_path / "rep" / "fit.json").read_text())
    assert d["status"] == "converged" and d["converged"] is True
    names = [p["name"] for p in d["parameters"]]
    assert names == ["c0", "c1", "y0[0]", "y0.v"]
    for p, v, s in zip(d["parameters"], res.values, res.uncertainty.std, strict=True):
        assert p["value"] == pytest.approx(v)
        assert p["std"] == pytest.approx(s)
        lo, hi = p["ci95"]
        assert lo < p["value"] < hi
        # 95 % normal interval from the corrected standard error, centred.
        assert (lo + hi) / 2 == pytest.approx(p["value"], rel=1e-12)
        assert (hi - lo) / 2 == pytest.approx(1.959964 * p["std_coloured"], rel=1e-6)
    ch = {c["channel"]: c for c in d["channels"]}
    assert ch["x"]["n"] == 81 - 5  # the gap is excluded
    assert ch["x"]["rms"] == pytest.approx(0.05, rel=0.25)
    assert 0.99 < ch["x"]["r2"] <= 1 and 0 <= ch["x"]["tic"] < 0.01
    assert len(d["correlation"]["matrix"]) == 4
    assert d["convergence_log"] and "cost" in d["convergence_log"][0]
    assert d["identifiability"]["condition_number"] > 1
    table = format_table(res)
    assert "c0" in table and "95% interval" in table and "status: converged" in table


def test_report_never_overwrites_inputs(small_fit, tmp_path):
    inp = tmp_path / "fit.json"
    inp.write_text("precious")
    with pytest.raises(ValueError, match="refusing to overwrite input"):
        write_report(small_fit, tmp_path, inputs={"map": str(inp)}, plots=False)
    assert inp.read_text() == "precious"


PLANAR = os.path.join(
    os.path.dirname(__file__), "..", "..", "data", "virtual", "planar_1964"
)


def _planar_case(tmp_path, fit_table: str):
    if not os.path.isdir(PLANAR):
        pytest.skip("bundled planar virtual record not present")
    sysfile = tmp_path / "system.toml"
    with open(os.path.join(PLANAR, "system.toml")) as f:
        text = f.read()
    sysfile.write_text(text + "\n" + fit_table)
    return str(sysfile)


def test_cli_fit_planar_record(tmp_path, capsys):
    sysfile = _planar_case(
        tmp_path,
        '[fit]\nfree = ["C_T", "omega.bias[0]"]\nt1 = 0.6\nmax_steps = 30\n'
        '[fit.bounds]\n"C_T" = [0.5, 2.0]\n',
    )
    out = tmp_path / "out"
    code = main(["fit", PLANAR, "--system", sysfile, "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "C_T" in captured.out and "omega.bias[0]" in captured.out
    d = json.loads((out / "fit.json").read_text())
    with open(os.path.join(PLANAR, "truth.json")) as f:
        truth = json.load(f)
    p = {q["name"]: q for q in d["parameters"]}
    for name, true in (
        ("C_T", truth["parameters"]["C_T"]),
        ("omega.bias[0]", truth["measurement_parameters"]["omega.bias[0]"]),
    ):
        assert abs(p[name]["value"] - true) < 4 * p[name]["std_coloured"], (name, p[name])
    assert (out / "fit.png").exists() and (out / "correlation.png").exists()
    assert d["inputs"]["system"] == sysfile


def test_cli_bad_fit_tables(tmp_path, capsys):
    cases = [
        ('[fit]\nfree = ["C_T"]\nspeling = 1\n', "unknown key 'speling'"),
        ('[fit]\nfree = "C_T"\n', "expected a non-empty list of parameter names"),
        ('[fit]\nfree = ["C_T"]\n[fit.bounds]\n"C_T" = [2.0, 1.0]\n', "lower < upper"),
        ('[fit]\nfree = ["C_T"]\n[fit.priors]\n"m_ay" = [1.0, 0.1]\n', "not free"),
        ('[fit]\nfree = ["C_Q"]\n', "unknown free parameter 'C_Q'"),
        ('[fit]\nfree = ["C_T"]\nmethod = "newton"\n', "must be one of"),
        ('[fit]\nfree = ["C_T"]\nstart = "guess"\n', "must be one of"),
        ('[fit]\nfree = ["C_T"]\nhorizons = [-1.0]\n', "expected positive times"),
    ]
    for i, (table, msg) in enumerate(cases):
        d = tmp_path / f"c{i}"
        d.mkdir()
        sysfile = _planar_case(d, table)
        code = main(
            ["fit", PLANAR, "--system", sysfile, "--out", str(d / "o"), "--quiet"]
        )
        err = capsys.readouterr().err
        assert code == 2, (table, err)
        assert msg in err, (msg, err)
        if "speling" in table:
            assert "system.toml:" in err  # file:line
    # A missing map next to a CSV log is a clear error too.
    lone = tmp_path / "lone.csv"
    shutil.copy(os.path.join(PLANAR, "log.csv"), lone)
    code = main(["fit", str(lone), "--system", sysfile, "--quiet"])
    assert code == 2 and "no channel map" in capsys.readouterr().err


def test_cli_equation_error_start_needs_attitude(capsys):
    canopy = os.path.join(os.path.dirname(PLANAR), "canopy_drop_60s")
    code = main(
        [
            "fit",
            canopy,
            "--system",
            os.path.join(canopy, "system.toml"),
            "--free",
            "C_x[const]",
            "--start",
            "equation-error",
            "--quiet",
            "--no-plot",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "lacks channels on the canopy for attitude" in err, err
