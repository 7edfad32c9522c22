"""Model adequacy after a fit (kitejax.identify._adequacy): the statistics of one
channel component against closed forms and scipy, the verdict's criteria one at a
time, and the fit-level behaviour (status, verdict, message, warning, fit.json, the
table, joint fits, noise re-estimation that must not hide a misfit) on the linear
test double of test_identify."""

import json
import math
import warnings

import numpy as np
import pytest
from scipy import stats

from kitejax.identify._adequacy import (
    LAG1_MAX,
    RMS_FACTOR,
    SMALL_FRACTION,
    chi2_99,
    component_adequacy,
    noise_floor,
    stated_sigma,
    whiteness,
)
from kitejax.identify._fit import FitRecord, FitWarning, fit
from kitejax.identify._report import fit_summary, format_table, write_report
from kitejax.logs._flightlog import Channel, FlightLog

from .test_identify import FREE, SIG, TRUE, Y0, Forced, T, _log

LABELS = dict(record=0, channel="x", component="x", unit="m", sigma_source="channel")


def _component(z, y, *, stated, e=None, w=None, sigma_fit=1.0):
    e = z - y if e is None else e
    return component_adequacy(
        z, y, e, e if w is None else w, stated=stated, sigma_fit=sigma_fit, **LABELS
    )


def _ar1(phi, n, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = w[0] / math.sqrt(1 - phi**2)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + w[i]
    return x * math.sqrt(1 - phi**2)  # unit variance


# ----------------------------------------------------------------------------------------
# Statistics of one component
# ----------------------------------------------------------------------------------------


def test_whiteness_lag1_and_ljung_box_against_direct_sums():
    e = _ar1(0.6, 4000, seed=1) + 0.3
    lag1, q, h = whiteness(e, lags=10)
    d = e - e.mean()
    r = [np.sum(d[:-k] * d[k:]) / np.sum(d * d) for k in range(1, 11)]
    n = e.size
    q_direct = n * (n + 2) * sum(rk**2 / (n - k) for k, rk in enumerate(r, start=1))
    assert h == 10
    assert lag1 == pytest.approx(r[0], rel=1e-12)
    assert q == pytest.approx(q_direct, rel=1e-12)
    assert lag1 == pytest.approx(0.6, abs=0.05)  # AR(1): r_1 = phi
    # white noise: q follows chi-square with h degrees of freedom (mean h)
    qs = [
        whiteness(np.random.default_rng(s).standard_normal(500), 10)[1]
        for s in range(200)
    ]
    assert np.mean(qs) == pytest.approx(10.0, rel=0.15)
    assert np.mean(np.array(qs) > chi2_99(10)) < 0.04


@pytest.mark.parametrize("h", [3, 10, 20, 60])
def test_chi2_99_matches_scipy(h):
    assert chi2_99(h) == pytest.approx(stats.chi2.ppf(0.99, h), rel=0.01)


def test_noise_floor_of_white_noise_on_a_smooth_signal():
    t = np.linspace(0, 10, 5001)
    z = (
        50 * np.sin(0.3 * t)
        + 2 * t
        + 0.2 * np.random.default_rng(2).standard_normal(t.size)
    )
    assert noise_floor(z) == pytest.approx(0.2, rel=0.05)


def test_correct_model_white_noise_is_explained():
    rng = np.random.default_rng(3)
    y = 10 * np.sin(np.linspace(0, 6, 2000))
    z = y + 0.5 * rng.standard_normal(y.size)
    r = _component(z, y, stated=0.5)
    assert r.explained and not r.reasons and not r.coloured
    assert r.ratio == pytest.approx(1.0, abs=0.05)
    assert r.r2 == pytest.approx(1 - 0.25 / np.var(z), rel=0.02)
    assert abs(r.lag1) < 4 / math.sqrt(y.size)


def test_rms_above_three_stated_sigma_is_not_explained_and_worded():
    rng = np.random.default_rng(4)
    y = np.sin(np.linspace(0, 6, 500))  # signal std 0.7
    z = y + 0.1 * rng.standard_normal(500) + 0.4  # an offset of 4 stated sigma
    r = _component(z, y, stated=0.1)
    assert not r.explained
    assert r.ratio == pytest.approx(math.hypot(0.4, 0.1) / 0.1, rel=0.05)
    assert any("against the stated 0.1 m" in s for s in r.reasons), r.reasons
    # 2.9 sigma: explained
    z = y + 0.1 * rng.standard_normal(500) + 0.27
    assert _component(z, y, stated=0.1).explained


def test_a_model_error_under_five_percent_of_a_large_signal_is_explained():
    # a 3000 m descent: 10 m RMS model error, 20 times the stated 0.5 m, R^2 0.9999
    t = np.linspace(0, 300, 3000)
    y = 3000 - 10 * t
    z = y + 10 * np.sin(t / 7)
    r = _component(z, y, stated=0.5)
    assert r.ratio > RMS_FACTOR and r.rms < SMALL_FRACTION * r.signal
    assert r.explained
    # the same error on a 100 m signal: not explained
    y2 = 100 + 50 * np.sin(t / 40)
    assert not _component(y2 + 10 * np.sin(t / 7), y2, stated=0.5).explained


def test_negative_r2_on_a_channel_with_signal_without_stated_sigma():
    rng = np.random.default_rng(5)
    t = np.linspace(0, 20, 2000)
    z = np.sin(t) + 0.01 * rng.standard_normal(t.size)
    y = -0.3 * np.sin(t)  # wrong sign: R^2 = 1 - 1.69 < 0
    r = _component(z, y, stated=None)
    assert r.sigma_stated is None and r.r2 < 0
    assert any("R^2" in s and "less than the mean" in s for s in r.reasons)
    # no signal (pure noise, R^2 slightly below 0 by chance): no verdict
    z0 = 0.01 * rng.standard_normal(t.size)
    r0 = _component(z0, np.full_like(z0, 0.002), stated=None)
    assert r0.r2 < 0 and not any("R^2" in s for s in r0.reasons)


def test_colour_is_a_verdict_only_without_a_stated_sigma():
    rng = np.random.default_rng(6)
    n = 3000
    y = np.zeros(n) + 5.0
    z = y + 0.05 * _ar1(0.995, n, seed=7) + 1e-3 * rng.standard_normal(n)
    unstated = _component(z, y, stated=None)
    assert unstated.lag1 > LAG1_MAX and unstated.coloured
    assert any("strongly coloured" in s for s in unstated.reasons), unstated.reasons
    # with a stated sigma the RMS is within 3 sigma: coloured, but explained
    stated = _component(z, y, stated=0.05)
    assert stated.coloured and stated.explained


def test_whiteness_uses_the_weighted_residual():
    # a Gauss-Markov channel: raw residuals coloured, whitened ones white
    rng = np.random.default_rng(8)
    raw = _ar1(0.99, 2000, seed=9)
    white = rng.standard_normal(2000)
    y = np.zeros(2000)
    r = component_adequacy(raw, y, raw, white, stated=1.0, sigma_fit=1.0, **LABELS)
    assert abs(r.lag1) < 0.1 and not r.coloured


def test_stated_sigma_adds_the_gauss_markov_part_and_prefers_the_record_override():
    t = np.arange(10.0)
    ch = Channel("p", "output:x", t, np.zeros((10, 2)), sigma=np.array([0.8, 1.5]),
                 markov_sigma=np.array([0.3, 0.5]), markov_tau=20.0)  # fmt: skip
    log = FlightLog({"p": ch})
    s, src = stated_sigma(FitRecord(log, Y0), ch)
    np.testing.assert_allclose(s, [math.hypot(0.8, 0.3), math.hypot(1.5, 0.5)])
    assert src == "channel"
    s, src = stated_sigma(FitRecord(log, Y0, sigma={"p": 2.0}), ch)
    np.testing.assert_allclose(s, [math.hypot(2.0, 0.3), math.hypot(2.0, 0.5)])
    assert src == "record"
    bare = Channel("q", "output:x", t, np.zeros((10, 1)))
    assert stated_sigma(FitRecord(FlightLog({"q": bare}), Y0), bare) == (None, "none")


# ----------------------------------------------------------------------------------------
# Fits of the linear test double
# ----------------------------------------------------------------------------------------


def _damped_log(k=1.0, seed=0):
    """The test double's log, but generated with damping k (the fitted model has k=0
    fixed: a missing term)."""
    import jax.numpy as jnp

    from kitejax.analysis._simulate import simulate

    sol = simulate(Forced(1.0, -0.2, k), jnp.asarray(Y0), 0.0, 4.0, ts=jnp.asarray(T))
    ys = np.asarray(sol.ys)
    rng = np.random.default_rng(seed)
    x = ys[:, 0] + SIG * rng.standard_normal(T.size)
    v = ys[::2, 1] + 0.02 * rng.standard_normal(T[::2].size)
    return FlightLog({
        "x": Channel("x", "output:x", T, x[:, None], sigma=np.array([SIG])),
        "v": Channel("v", "output:v", T[::2], v[:, None], sigma=np.array([0.02])),
    })  # fmt: skip


@pytest.fixture(scope="module")
def good_fit():
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        return fit(TRUE, FitRecord(_log(0), Y0), FREE)


@pytest.fixture(scope="module")
def misfit():
    with pytest.warns(FitWarning, match="converged, but the model does not explain"):
        return fit(TRUE, FitRecord(_damped_log(), Y0), ["c0", "y0[0]", "y0.v"])


def test_a_correct_model_is_adequate(good_fit):
    a = good_fit.adequacy
    assert good_fit.converged and not good_fit.misfit and good_fit.verdict == "converged"
    assert a.summary == "" and all(r.explained for r in a.rows)
    assert [(r.channel, r.component) for r in a.rows] == [("x", "x"), ("v", "v")]
    x, v = a.rows
    assert x.sigma_stated == SIG and v.sigma_stated == 0.02
    assert x.ratio == pytest.approx(1.0, abs=0.2) and v.ratio == pytest.approx(
        1.0, abs=0.2
    )
    assert "does not explain" not in good_fit.message


def test_the_parameters_held_fixed_are_named(good_fit):
    # Forced has c0, c1, k; c0 and c1 are free: k is held at its given value
    assert good_fit.fixed == ["k"]
    assert fit_summary(good_fit)["fixed_parameters"] == ["k"]
    assert "not in the standard errors: 1 system parameter (k;" in format_table(good_fit)


def test_a_missing_term_is_a_misfit_that_noise_reestimation_does_not_hide(misfit):
    assert misfit.status == "converged" and misfit.converged  # the optimiser did converge
    assert misfit.misfit and misfit.verdict == "misfit"
    v = misfit.adequacy.rows[1]
    # the re-estimated noise has absorbed the misfit; the stated one has not
    assert v.sigma_fit == pytest.approx(v.rms, rel=0.05)
    assert v.ratio > RMS_FACTOR and v.rms > RMS_FACTOR * 0.02 and not v.explained
    assert "but the model does not explain v: RMS" in misfit.message
    assert "against the stated 0.02" in misfit.message
    assert misfit.adequacy.summary in misfit.warnings


def test_misfit_with_throw_warns_and_returns():
    with pytest.warns(FitWarning, match="does not explain"):
        res = fit(TRUE, FitRecord(_damped_log(), Y0), ["c0", "y0[0]", "y0.v"],
                  throw=True)  # fmt: skip
    assert res.misfit


def test_fit_json_and_table_carry_the_verdict(misfit, good_fit, tmp_path):
    d = fit_summary(misfit)
    assert d["status"] == "converged" and d["verdict"] == "misfit" and d["misfit"] is True
    adq = d["adequacy"]
    assert adq["misfit"] is True and "does not explain v" in adq["summary"]
    assert adq["criteria"]["rms_factor"] == RMS_FACTOR
    rows = {(r["channel"], r["component"]): r for r in adq["channels"]}
    assert rows[("v", "v")]["explained"] is False and rows[("v", "v")]["reasons"]
    assert rows[("v", "v")]["sigma_stated"] == 0.02 and rows[("x", "x")]["explained"]
    table = format_table(misfit)
    assert "NOT EXPLAINED" in table and "RMS/stated" in table
    assert "misfit: converged, but the model does not explain v" in table
    assert table.count("does not explain") == 2  # status line and the misfit line
    paths = write_report(misfit, tmp_path, plots=False)
    with open(paths["fit.json"]) as f:
        on_disk = json.load(f)
    assert on_disk["misfit"] is True and on_disk["adequacy"]["channels"]
    g = fit_summary(good_fit)
    assert g["verdict"] == "converged" and g["misfit"] is False
    assert "misfit:" not in format_table(good_fit)


def test_joint_fit_names_the_record_that_is_not_explained():
    # two records share c0: the second was flown with damping the model lacks
    recs = [FitRecord(_log(1), Y0), FitRecord(_damped_log(1.0, seed=2), Y0)]
    free = ["c0", "c1", "y0[0]", "y0.v", "y0[0]#1", "y0.v#1"]
    with pytest.warns(FitWarning, match=r"\(record 1\)"):
        res = fit(TRUE, recs, free)
    bad = res.adequacy.unexplained()
    assert bad and all(r.record == 1 for r in bad)
    assert {r.record for r in res.adequacy.rows} == {0, 1}


def test_a_channel_without_stated_sigma_is_judged_against_its_own_scatter():
    log = _log(4)
    x = log["x"]
    bare = FlightLog({"x": Channel("x", "output:x", x.t, x.values)})
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        res = fit(TRUE, FitRecord(bare, Y0), FREE)
    (row,) = res.adequacy.rows
    assert row.sigma_stated is None and row.sigma_source == "none" and row.explained
    assert row.ratio == pytest.approx(row.rms / row.noise_floor)
    assert "* no stated sigma" in format_table(res)


def test_a_fit_that_did_not_converge_keeps_its_status_and_is_not_also_a_misfit():
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        res = fit(TRUE, FitRecord(_damped_log(), Y0), ["c0"], max_steps=1,
                  outer_iterations=1, reestimate_noise=False)  # fmt: skip
    assert not res.converged and res.verdict == res.status
    assert "does not explain" not in res.message
