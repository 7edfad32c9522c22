"""Misfit corpus: records made with one model and fitted with a deliberately wrong
one whose residuals cannot reach the stated noise. Each must end with a misfit
verdict (`status` "converged" from the optimiser, `verdict` "misfit", a FitWarning
naming the channel), never a clean convergence. And the converse: the bundled
virtual records fitted with the right model raise no alarm.

The fast cases use the first 0.6 s of the bundled planar record
(`data/virtual/planar_1964`, four channels with stated sigmas) and share one
compilation per free set; the canopy cases (`data/virtual/canopy_drop_60s`) are
slow."""

import dataclasses
import json
import pathlib
import shutil
import warnings

import numpy as np
import pytest

from kitejax._toml import load_toml
from kitejax.cli._fit import record_start
from kitejax.cli._main import main
from kitejax.config._system_file import load_system
from kitejax.identify._fit import FitRecord, FitWarning, fit
from kitejax.logs._channel_map import load_log

ROOT = pathlib.Path(__file__).resolve().parents[2]
PLANAR = ROOT / "data" / "virtual" / "planar_1964"
CANOPY = ROOT / "data" / "virtual" / "canopy_drop_60s"
WINDOW = 0.6  # s of the planar record (its first swing)
FREE = ["C_T", "omega.bias[0]"]
FT = 0.3048  # m per ft


def _load(folder, system_file="system.toml"):
    doc = load_toml(str(folder / system_file))
    system = load_system(doc)
    log = load_log(str(folder))
    y0, t0, _, controls = record_start(system, doc, {}, log, str(folder))
    if t0 is not None:  # as `kitejax fit` does
        log = log.restrict(t0, log.span()[1])
    return system, log, y0, t0, controls


@pytest.fixture(scope="module")
def planar():
    system, log, y0, _, controls = _load(PLANAR)
    return system, log.restrict(0.0, WINDOW), y0, controls


def _scaled(log, *, channel=None, factor=1.0, time_factor=1.0):
    """The log with one channel's values multiplied by `factor` and every time stamp
    by `time_factor` (what a wrong unit in the channel map does)."""
    chans = {
        n: dataclasses.replace(
            c, t=c.t * time_factor, values=c.values * (factor if n == channel else 1.0)
        )
        for n, c in log.channels.items()
    }
    return dataclasses.replace(log, channels=chans)


def _fit_quietly(system, rec, free, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        return fit(system, rec, free, uncertainty=False, **kw)


def _misfit(system, rec, free, **kw):
    with pytest.warns(FitWarning, match="converged, but the model does not explain"):
        res = fit(system, rec, free, uncertainty=False, **kw)
    assert res.status == "converged" and res.misfit and res.verdict == "misfit"
    assert "but the model does not explain" in res.message
    return res


def _worst(res):
    return res.adequacy.unexplained()[0]


# ----------------------------------------------------------------------------------------
# The converse: right model, right free set
# ----------------------------------------------------------------------------------------


def test_planar_record_with_the_right_model_is_explained(planar):
    system, log, y0, controls = planar
    res = _fit_quietly(system, FitRecord(log, y0, controls=controls), FREE)
    assert res.converged and not res.misfit and res.verdict == "converged"
    for r in res.adequacy.rows:
        assert 0.7 < r.ratio < 1.3, r  # RMS at the stated noise
        assert abs(r.lag1) < 0.3, r  # white


# ----------------------------------------------------------------------------------------
# Wrong models
# ----------------------------------------------------------------------------------------


def test_missing_normal_force_term(planar):
    # No normal-force slope (dCN_dalpha = 0, held): nothing restores the swing.
    system, log, y0, controls = planar
    wrong = system.with_parameters(["dCN_dalpha"], np.array([0.0]))
    res = _misfit(wrong, FitRecord(log, y0, controls=controls), FREE)
    names = {r.channel for r in res.adequacy.unexplained()}
    assert {"theta", "omega"} <= names, names
    assert _worst(res).ratio > 10


def test_wrong_payload_mass(planar):
    # The load at half its mass, the drag coefficient held at its (known) value and
    # the normal-force slope free: the descent is too slow and nothing free restores
    # it.
    system, log, y0, controls = planar
    wrong = system.with_parameters(["m_L"], np.array([0.5 * 158.77706]))
    res = _misfit(wrong, FitRecord(log, y0, controls=controls),
                  ["dCN_dalpha", "omega.bias[0]"])  # fmt: skip
    assert "descent_rate" in {r.channel for r in res.adequacy.unexplained()}


def test_a_wrong_payload_mass_the_free_drag_coefficient_absorbs_is_no_misfit(planar):
    # With C_T free the same wrong mass is absorbed over this 0.6 s swing (the
    # fitted C_T moves to about 0.93, the residuals stay at the stated noise): the
    # data cannot tell, and the check must not pretend otherwise.
    system, log, y0, controls = planar
    wrong = system.with_parameters(["m_L"], np.array([0.5 * 158.77706]))
    res = _fit_quietly(wrong, FitRecord(log, y0, controls=controls), FREE)
    assert not res.misfit
    assert all(r.ratio < 1.3 for r in res.adequacy.rows)
    assert not res.value("C_T") == pytest.approx(1.08, rel=0.05)  # but biased


def test_unit_off_by_3_28(planar):
    # The descent rate logged in ft/s but declared m/s.
    system, log, y0, controls = planar
    bad = _scaled(log, channel="descent_rate", factor=1 / FT)
    res = _misfit(system, FitRecord(bad, y0, controls=controls), FREE)
    assert "descent_rate" in {r.channel for r in res.adequacy.unexplained()}


@pytest.mark.parametrize("factor", [1e-3, 1e3])
def test_time_scale_off_by_1000(planar, factor):
    # Time stamps in seconds read as milliseconds (1e-3: the whole swing in 0.6 ms)
    # or in milliseconds read as seconds (1e3: one swing in 600 s).
    system, log, y0, controls = planar
    bad = _scaled(log, time_factor=factor)
    res = _misfit(system, FitRecord(bad, y0, controls=controls), FREE)
    assert {"theta", "omega"} <= {r.channel for r in res.adequacy.unexplained()}


def test_too_few_free_parameters(planar):
    # Only C_T and the gyro bias free, the normal-force slope and the apparent
    # inertia left at values 40 % and 50 % off (the planar analogue of the canopy
    # fit with three free).
    system, log, y0, controls = planar
    wrong = system.with_parameters(
        ["dCN_dalpha", "I_a"], np.array([-0.676 * 0.6, 2.1068943 * 1.5])
    )
    res = _misfit(wrong, FitRecord(log, y0, controls=controls), FREE)
    assert _worst(res).channel in ("theta", "omega")


# ----------------------------------------------------------------------------------------
# The command line: exit code 3, one line, --allow-misfit
# ----------------------------------------------------------------------------------------


def _planar_folder(tmp_path, system_edit: str):
    folder = tmp_path / "planar"
    shutil.copytree(PLANAR, folder)
    text = (folder / "system.toml").read_text()
    old, new = system_edit.split("->")
    assert old.strip() in text
    text = text.replace(old.strip(), new.strip())
    text += f'\n[fit]\nfree = ["C_T", "omega.bias[0]"]\nt1 = {WINDOW}\n'
    (folder / "system.toml").write_text(text)
    return folder


def test_cli_exit_code_3_on_a_misfit_and_0_with_allow_misfit(tmp_path, capsys):
    folder = _planar_folder(tmp_path, "dCN_dalpha = -0.676 -> dCN_dalpha = 0.0")
    args = ["fit", str(folder), "--system", str(folder / "system.toml"), "--quiet",
            "--no-plot"]  # fmt: skip
    # the CLI prints each warning once (`warning: ...`) instead of re-raising it
    code = main([*args, "--out", str(tmp_path / "o1")])
    cap = capsys.readouterr()
    assert code == 3, cap.err
    lines = [ln for ln in cap.err.splitlines() if "does not explain" in ln]
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("kitejax fit: converged, but the model does not explain")
    assert "against the stated" in lines[0] and "--allow-misfit" in lines[0]
    assert "misfit: converged, but" in cap.out and "NOT EXPLAINED" in cap.out
    d = json.loads((tmp_path / "o1" / "fit.json").read_text())
    assert d["status"] == "converged" and d["verdict"] == "misfit" and d["misfit"]
    code = main([*args, "--out", str(tmp_path / "o2"), "--allow-misfit"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "accepted (--allow-misfit)" in cap.err
    assert json.loads((tmp_path / "o2" / "fit.json").read_text())["misfit"] is True


# ----------------------------------------------------------------------------------------
# The canopy drop (slow: one compilation of the canopy fit each)
# ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def canopy_design():
    return _load(CANOPY, "design.toml")


@pytest.mark.slow  # 8 min wall on 2 cores at load 15 (one canopy compilation)
def test_canopy_with_three_free_and_the_rest_at_design_values(canopy_design):
    # Three parameters free, the other two aerodynamic/apparent-mass values and the
    # IMU biases left at their design values: lambda_11 comes out 31 standard errors
    # from the truth and the GNSS north position is 100 times its stated noise.
    system, log, y0, t0, controls = canopy_design
    free = ["C_x[const]", "C_y[const]", "lambda_11"]
    res = _misfit(system, FitRecord(log, y0, t0=t0, controls=controls), free)
    worst = _worst(res)
    assert (worst.channel, worst.component) == ("gnss_pos", "N")
    assert worst.rms > 50 and worst.sigma_stated == pytest.approx(np.hypot(0.8, 0.3))
    assert worst.r2 < 0
    # the re-estimated noise would have hidden it
    assert worst.sigma_fit < 0.3 * worst.rms
    assert (
        "gnss_pos N: RMS" in res.message and "against the stated 0.854 m" in res.message
    )


README_FREE = ["C_x[const]", "C_y[const]", "m_z[const]", "lambda_11", "lambda_26",
               "gyro.bias[0]", "gyro.bias[1]", "gyro.bias[2]",
               "accel.bias[0]", "accel.bias[1]", "accel.bias[2]"]  # fmt: skip


@pytest.mark.slow  # 17 min wall on 2 cores at load 17 (one canopy compilation)
def test_canopy_duplicated_gyro_column(canopy_design):
    # The channel map names the roll-rate column twice (columns = ["gyro_p",
    # "gyro_p", "gyro_r"]): the q channel holds p.
    system, log, y0, t0, controls = canopy_design
    gyro = log["gyro"]
    v = gyro.values.copy()
    v[:, 1] = v[:, 0]
    bad = dataclasses.replace(
        log, channels={**log.channels, "gyro": dataclasses.replace(gyro, values=v)}
    )
    res = _misfit(system, FitRecord(bad, y0, t0=t0, controls=controls), README_FREE)
    assert ("gyro", "q") in {(r.channel, r.component) for r in res.adequacy.unexplained()}


# ----------------------------------------------------------------------------------------
# The converse on the bundled records' documented fits (slow: whole records)
# ----------------------------------------------------------------------------------------


def _cli_fit_is_adequate(tmp_path, capsys, folder, system_file, free=()):
    args = ["fit", str(folder), "--system", str(folder / system_file), "--out",
            str(tmp_path / "out"), "--quiet", "--no-plot"]  # fmt: skip
    if free:
        args += ["--free", *free]
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        warnings.filterwarnings("ignore", "record 0: the initial", FitWarning)
        code = main(args)
    err = capsys.readouterr().err
    d = json.loads((tmp_path / "out" / "fit.json").read_text())
    assert code == 0 and d["verdict"] == "converged" and not d["misfit"], err
    ratios = [r["ratio"] for r in d["adequacy"]["channels"]]
    assert all(0.7 < q < 1.3 for q in ratios), ratios
    return d


@pytest.mark.slow  # the main README's fit: 2.5 min wall on 2 cores at load 8
def test_canopy_readme_fit_is_adequate(tmp_path, capsys):
    _cli_fit_is_adequate(tmp_path, capsys, CANOPY, "design.toml", README_FREE)


@pytest.mark.slow  # ~30 s CPU
def test_descent_drop_design_fit_is_adequate(tmp_path, capsys):
    _cli_fit_is_adequate(tmp_path, capsys, ROOT / "data/virtual/descent_drop",
                         "design.toml")  # fmt: skip
