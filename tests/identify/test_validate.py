"""Validation of fitted models (kitejax.identify._validate): metrics against a hand
computation on the closed-form test system, held-out splits, rebuilding a fit from
fit.json, recovery against a truth, bad input."""

import json
import pathlib

import numpy as np
import pytest

from kitejax.identify._fit import FitRecord, fit
from kitejax.identify._report import write_report
from kitejax.identify._validate import (
    fitted_from_summary,
    format_recovery,
    holdout_split,
    truth_comparison,
    validate,
    write_validation,
)
from kitejax.logs._flightlog import Channel, FlightLog

from .test_identify import FREE, TRUE, Y0, T, _log, _x


def _v(t):  # closed form of the test system's velocity (c0 = 1, c1 = -0.2, v0 = 2)
    return 2.0 + t - 0.1 * t**2


def test_metrics_against_hand_computation(tmp_path):
    rng = np.random.default_rng(3)
    e = 0.1 * rng.standard_normal(T.shape) + 0.05  # residual with a bias
    z = _x(T) + e
    z[30] = np.nan  # t = 1.5, inside the span
    log = FlightLog({"x": Channel("x", "output:x", T, z[:, None])}, source="mem")
    val = validate(TRUE, log, y0=Y0, t0=0.0, span=(1.0, 3.0))
    keep = (T >= 1.0) & (T <= 3.0)
    y = _x(T[keep])  # the closed form, not a simulation
    np.testing.assert_allclose(val.predictions["x"][:, 0], y, rtol=1e-6, atol=1e-7)
    zz = z[keep]
    ok = np.isfinite(zz)
    ee = zz[ok] - y[ok]
    rms = np.sqrt(np.mean(ee**2))
    r2 = 1 - np.sum(ee**2) / np.sum((zz[ok] - zz[ok].mean()) ** 2)
    tic = rms / (np.sqrt(np.mean(zz[ok] ** 2)) + np.sqrt(np.mean(y[ok] ** 2)))
    (m,) = val.metrics
    assert m["n"] == int(ok.sum()) == int(keep.sum()) - 1  # the NaN sample is ignored
    assert m["rms"] == pytest.approx(rms, rel=1e-6)
    assert m["r2"] == pytest.approx(r2, rel=1e-6)
    assert m["tic"] == pytest.approx(tic, rel=1e-6)
    assert val.success and val.span == (1.0, 3.0) and val.t_start == 0.0
    paths = write_validation(val, tmp_path / "v", inputs={"log": "mem.csv"})
    d = json.loads(pathlib.Path(paths["json"]).read_text())
    assert d["channels"][0]["rms"] == pytest.approx(rms, rel=1e-6)
    assert d["span"] == [1.0, 3.0] and d["inputs"] == {"log": "mem.csv"}
    assert pathlib.Path(paths["figure"]).read_bytes()[:4] == b"\x89PNG"
    assert "x.x" in val.table() and "TIC" in val.table()


def _valid_pairs(log):
    return {
        (n, float(t)): float(v)
        for n, ch in log.channels.items()
        for t, v in zip(ch.t, ch.values[:, 0], strict=True)
        if np.isfinite(v)
    }


def test_holdout_split_partitions_the_samples():
    log = _log(0, gaps=True)
    every = _valid_pairs(log)
    for t0, t1 in ((1.0, 2.0), (3.0, 4.0), (0.0, 0.5)):
        fit_log, held = holdout_split(log, t0, t1)
        a, b = _valid_pairs(fit_log), _valid_pairs(held)
        assert set(a) | set(b) == set(every) and not set(a) & set(b)
        assert all(every[k] == v for k, v in {**a, **b}.items())
        assert all(t0 <= t <= t1 for _, t in b)
        assert all(not t0 <= t <= t1 for _, t in a)
    # A span at the end is cut off (not simulated), one inside is a gap.
    fit_log, _ = holdout_split(log, 3.0, 4.0)
    assert fit_log.span()[1] < 3.0
    fit_log, _ = holdout_split(log, 1.0, 2.0)
    assert fit_log.span() == log.span()
    x = fit_log["x"]
    assert np.all(np.isnan(x.values[(x.t >= 1.0) & (x.t <= 2.0)]))


@pytest.mark.parametrize(
    "span, msg",
    [
        ((2.0, 2.0), "need T0 < T1"),
        ((3.0, 1.0), "need T0 < T1"),
        ((5.0, 9.0), "lies outside the log"),
        ((-1.0, 5.0), "nothing left to fit"),
    ],
)
def test_holdout_split_bad_spans(span, msg):
    with pytest.raises(ValueError, match=msg):
        holdout_split(_log(0), *span)


@pytest.fixture(scope="module")
def heldout_fit():
    log = _log(1)
    fit_log, held = holdout_split(log, 3.0, 4.0)
    res = fit(TRUE, FitRecord(fit_log, Y0 * 0.8), FREE)
    return res, held


def test_validate_on_held_out_span(heldout_fit):
    res, held = heldout_fit
    assert res.converged, res.message
    assert max(res.records[0].log.span()) < 3.0
    val = validate(res, held)
    assert val.t_start == 0.0 and val.span[0] >= 3.0
    m = {x["channel"]: x for x in val.metrics}
    # A free-run prediction 1 s beyond the fitted span: errors at the noise level
    # (extrapolation adds a little), and a near-perfect R^2 and TIC.
    assert 0.7 * 0.05 < m["x"]["rms"] < 2.0 * 0.05
    assert m["x"]["r2"] > 0.98 and m["x"]["tic"] < 0.01
    # The predictions are the fitted model's: its closed form at the estimates.
    c0, c1, x0, v0 = res.values
    np.testing.assert_allclose(
        val.predictions["x"][:, 0], _x(held["x"].t, x0, v0, c0, c1), rtol=1e-6
    )


def test_predict_from_fit_json_reproduces_the_fit(heldout_fit, tmp_path):
    res, _ = heldout_fit
    write_report(res, tmp_path, plots=False)
    summary = json.loads((tmp_path / "fit.json").read_text())
    assert set(summary["fitted"]["system"]) == {"c0", "c1", "k"}
    log = res.records[0].log
    system, y0, t0, meas = fitted_from_summary(summary, TRUE, log)
    assert t0 == 0.0
    np.testing.assert_allclose(y0, res.y0s[0], rtol=1e-14)
    val = validate(system, log, y0=y0, t0=t0, measurements=meas)
    for name in ("x", "v"):
        ok = log[name].valid[:, 0]
        np.testing.assert_allclose(
            val.predictions[name][ok], res.predictions[0][name][ok], rtol=1e-9
        )
    # And the same from the FitResult directly.
    direct = validate(res)
    np.testing.assert_allclose(direct.predictions["x"], val.predictions["x"], rtol=1e-12)


def test_fitted_from_summary_bad_content(heldout_fit, tmp_path):
    res, _ = heldout_fit
    write_report(res, tmp_path, plots=False)
    good = json.loads((tmp_path / "fit.json").read_text())
    log = res.records[0].log
    with pytest.raises(ValueError, match="no 'fitted' block"):
        fitted_from_summary({"parameters": []}, TRUE, log, where="old.json")
    bad = json.loads(json.dumps(good))
    bad["fitted"]["system"]["lambda_11"] = 3.0
    with pytest.raises(ValueError, match=r"fitted.system names parameters \['lambda_11'"):
        fitted_from_summary(bad, TRUE, log)
    bad = json.loads(json.dumps(good))
    bad["fitted"]["records"][0]["y0"] = [1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="has 3 values, the system has 2 states"):
        fitted_from_summary(bad, TRUE, log)
    with pytest.raises(ValueError, match="no record 4"):
        fitted_from_summary(good, TRUE, log, record=4)


def test_validate_bad_input(heldout_fit):
    res, held = heldout_fit
    with pytest.raises(ValueError, match="give a log, y0 and t0"):
        validate(TRUE, held)
    with pytest.raises(ValueError, match="precede the initial state"):
        validate(TRUE, held, y0=Y0, t0=3.5)
    with pytest.raises(ValueError, match="lies outside the log"):
        validate(res, held, span=(10.0, 11.0))


def test_truth_comparison(heldout_fit):
    res, _ = heldout_fit
    truth = {"parameters": {"c0": 1.0, "c1": -0.2}, "y0": [0.5, 2.0]}
    rows = {r["name"]: r for r in truth_comparison(res, [truth])}
    for i, (name, true) in enumerate(
        (("c0", 1.0), ("c1", -0.2), ("y0[0]", 0.5), ("y0.v", 2.0))
    ):
        r = rows[name]
        assert r["truth"] == true and r["estimate"] == res.values[i]
        std = res.uncertainty.std_coloured[i]
        assert r["z"] == pytest.approx((res.values[i] - true) / std)
        assert abs(r["z"]) < 4
    rows = truth_comparison(res, [{"parameters": {"c0": 1.0}}])
    assert [r["truth"] is None for r in rows] == [False, True, True, True]
    text = format_recovery(rows)
    assert "c0" in text and "over 1 parameters" in text
