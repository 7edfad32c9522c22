"""Profile-likelihood intervals (kitejax.identify._profile.profile_interval) against
the closed-form profile of a model nonlinear in the profiled parameter.

x' = -k x + b, x(0) = x0, observed with white noise: for a fixed decay rate k the
output x(t) = x0 e^{-kt} + b (1 - e^{-kt}) / k is linear in (x0, b), so the profile
cost in k is a weighted linear least-squares problem solved here with numpy, and its
delta_chi2 crossings are found with scipy's brentq, independently of the fit. The
record is short and noisy enough for the profile to be skewed (three-sigma interval
-3.11 / +3.64 Cramer-Rao standard errors), so a quadratic answer would fail."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq, minimize_scalar

from kitejax.identify._fit import FitRecord, fit
from kitejax.identify._profile import profile_interval
from kitejax.logs._flightlog import Channel, FlightLog
from kitejax.systems._base import AbstractSystem, ParamRef

T = np.linspace(0.0, 4.0, 41)
SIG = 0.15
K, B, X0 = 0.6, 0.3, 2.0


class Decay(AbstractSystem):
    """Test double: x' = -k x + b."""

    k: jax.Array
    b: jax.Array

    def __init__(self, k, b):
        self.k, self.b = jnp.asarray(float(k)), jnp.asarray(float(b))

    def state_names(self):
        return ("x (m)",)

    def vector_field(self, t, y, controls):
        return jnp.stack([-self.k * y[0] + self.b])

    def outputs(self, t, y, controls):
        return {"x": y[0]}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {
            "k": ParamRef(lambda s: s.k, positive=True),
            "b": ParamRef(lambda s: s.b),
        }


def _data():
    rng = np.random.default_rng(3)
    x = B / K + (X0 - B / K) * np.exp(-K * T)
    return x + SIG * rng.standard_normal(T.shape)


def _closed_form_profile(z):
    """`(J(k), k_hat, J_min)`: the profile cost by weighted linear least squares."""

    def cost(k):
        e = np.exp(-k * T)
        A = np.stack([e, (1.0 - e) / k], axis=1) / SIG
        p, *_ = np.linalg.lstsq(A, z / SIG, rcond=None)
        r = z / SIG - A @ p
        return 0.5 * float(r @ r)

    m = minimize_scalar(cost, bounds=(0.05, 5.0), method="bounded",
                        options=dict(xatol=1e-12))  # fmt: skip
    return cost, float(m.x), float(m.fun)


@pytest.fixture(scope="module")
def decay_fit():
    z = _data()
    log = FlightLog({"x": Channel("x", "output:x", T, z[:, None], sigma=np.array([SIG]))})
    free = ["k", "b", "y0[0]"]
    res = fit(Decay(0.8, 0.2), FitRecord(log, np.array([1.8])), free,
              reestimate_noise=False, decrement_tol=1e-6)  # fmt: skip
    assert res.converged, res.message
    return res, z


def test_profile_interval_matches_the_closed_form_profile(decay_fit):
    res, z = decay_fit
    cost, k_hat, j_min = _closed_form_profile(z)
    # decrement_tol=1e-6: the fit stops within 0.0014 standard errors of the optimum
    assert abs(res.value("k") - k_hat) < 2e-3 * res.uncertainty.std[0]
    assert res.cost == pytest.approx(j_min, abs=1e-5)
    prof = profile_interval(res, "k", levels=(1.0, 9.0), decrement_tol=1e-6)
    se = prof["std"]

    def crossing(level, lo, hi):
        return brentq(lambda k: 2.0 * (cost(k) - j_min) - level, lo, hi, xtol=1e-12)

    for level in (1.0, 9.0):
        lo, hi = prof["intervals"][level]
        ref = (crossing(level, 0.05, k_hat), crossing(level, k_hat, 5.0))
        # Measured: bounds within 0.003 standard errors of brentq's.
        assert abs(lo - ref[0]) < 0.01 * se and abs(hi - ref[1]) < 0.01 * se, (
            level, (lo, hi), ref, se)  # fmt: skip
    # The skew is real and found: the three-sigma interval is not +-3 std (measured
    # -3.11, +3.64 Cramer-Rao standard errors).
    z_lo, z_hi = prof["z_interval"][9.0]
    assert z_hi + z_lo > 0.4 and z_hi > 3.4, (z_lo, z_hi)
    # Every profile point agrees with the closed form.
    for p in prof["points"]:
        assert p["delta_chi2"] == pytest.approx(
            2.0 * (cost(p["value"]) - j_min), abs=1e-4
        ), p
    # A few refits per crossing, each warm-started from its neighbour.
    assert prof["refits"] <= 12, prof["refits"]
    lo1, hi1 = prof["intervals"][1.0]
    assert prof["profile_std"] == pytest.approx(
        (res.value("k") - lo1, hi1 - res.value("k"))
    )


def test_profile_interval_rejects_bad_levels_and_names(decay_fit):
    res, _ = decay_fit
    with pytest.raises(ValueError, match="ascending"):
        profile_interval(res, "k", levels=(9.0, 1.0))
    with pytest.raises(ValueError, match="positive"):
        profile_interval(res, "k", levels=(0.0,))
    with pytest.raises(ValueError, match="only system parameters"):
        profile_interval(res, "y0[0]")


def test_fit_profile_option_adds_intervals_to_fit_json(decay_fit, tmp_path, capsys):
    """`kitejax fit --profile NAME --profile-levels L...` parsed, and its stage after
    the fit on the decay fit (refits share the compilation of the test above): the
    intervals printed and added to the report's fit.json, with the truth test."""
    import argparse

    from kitejax.cli._fit import _profile_after_fit
    from kitejax.cli._main import _build_parser
    from kitejax.identify._report import write_report

    args = _build_parser().parse_args(
        ["fit", "log.csv", "--system", "s.toml", "--profile", "k",
         "--profile-levels", "9", "1"]
    )  # fmt: skip
    assert args.profile == ["k"] and args.profile_levels == [9.0, 1.0]
    from kitejax.cli._fit import _check_profile_names
    from kitejax.identify._fit import ParameterSpec

    with pytest.raises(ValueError, match="--profile k: not free in this fit"):
        _check_profile_names(args, [ParameterSpec("b")])
    res, _ = decay_fit
    paths = write_report(res, str(tmp_path), plots=False)
    truths = [{"parameters": {"k": K, "b": B}}]
    args = argparse.Namespace(profile=["k"], profile_levels=[9.0, 1.0], quiet=True)
    _profile_after_fit(res, args, truths, paths["fit.json"], None,
                       {"max_steps": 30})  # fmt: skip
    assert "k: delta_chi2 < 9:" in capsys.readouterr().out
    d = json.loads((tmp_path / "fit.json").read_text())
    assert {p["name"] for p in d["parameters"]} == {"k", "b", "y0[0]"}  # kept
    prof = d["profile"]["k"]
    assert set(prof["levels"]) == {"1", "9"} and prof["truth"] == K
    nine = prof["levels"]["9"]
    # measured: -3.11 / +3.64 standard errors (the closed-form test above)
    assert nine["z_lower"] == pytest.approx(-3.11, abs=0.02), nine
    assert nine["z_upper"] == pytest.approx(3.64, abs=0.02), nine
    assert nine["holds_truth"] is (nine["lower"] <= K <= nine["upper"])
    assert prof["profile_std"][0] < prof["profile_std"][1]


@pytest.mark.slow  # 30 s CPU: the planar fit and its refits, compiled from cold
def test_cli_fit_profile_writes_intervals_into_fit_json(tmp_path, capsys):
    """`kitejax fit --profile C_T` on the bundled planar record: the one-sigma profile
    interval of the drag coefficient is in fit.json, close to +-1 linearised standard
    error (a short record on which the cost is nearly quadratic in C_T) and printed."""
    from kitejax.cli._main import main

    from .test_report_cli import PLANAR, _planar_case

    sysfile = _planar_case(
        tmp_path,
        '[fit]\nfree = ["C_T", "omega.bias[0]"]\nt1 = 0.6\nmax_steps = 30\n',
    )
    out = tmp_path / "out"
    code = main(["fit", PLANAR, "--system", sysfile, "--out", str(out), "--quiet",
                 "--no-plot", "--profile", "C_T", "--profile-levels", "1"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "C_T: delta_chi2 < 1:" in captured.out
    d = json.loads((out / "fit.json").read_text())
    prof = d["profile"]["C_T"]
    est = {p["name"]: p for p in d["parameters"]}["C_T"]["value"]
    assert prof["estimate"] == pytest.approx(est)
    row = prof["levels"]["1"]
    assert row["lower"] < est < row["upper"]
    assert row["z_lower"] == pytest.approx(-1.0, abs=0.1), row
    assert row["z_upper"] == pytest.approx(1.0, abs=0.1), row
    assert isinstance(row["holds_truth"], bool) and "truth" in prof
    for p in prof["points"]:
        assert p["status"] == "converged", p


def test_fit_result_pickles_and_profiles_after_loading(decay_fit):
    """A FitResult survives pickle (without its compiled problem) and a profile from
    the loaded result equals one from the original."""
    import pickle

    res, _ = decay_fit
    assert "problem" in res.extra
    back = pickle.loads(pickle.dumps(res))
    assert "problem" not in back.extra and "problem" in res.extra
    assert back.names == res.names and back.status == res.status
    np.testing.assert_array_equal(back.values, res.values)
    np.testing.assert_array_equal(back.uncertainty.covariance, res.uncertainty.covariance)
    np.testing.assert_array_equal(back.jacobian, res.jacobian)
    a = profile_interval(res, "k", levels=(1.0,), decrement_tol=1e-6)
    b = profile_interval(back, "k", levels=(1.0,), decrement_tol=1e-6)
    assert b["intervals"][1.0] == pytest.approx(a["intervals"][1.0], rel=1e-10)
