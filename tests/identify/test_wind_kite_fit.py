"""Identification on the wind-kite paper's wind kite: the bundled virtual record
`data/virtual/wind_kite/` and the yaw-excited `data/virtual/wind_kite_yaw/` fitted from
the design values of their `design.toml` (5-15 % off the truth), every estimate
compared with `truth.json` (3 standard errors; lambda_16 by its profile likelihood).
Runs `experiments/fit_wind_kite.py`. The slow cases free the main parachute's twelve
lambda_ij, five aerodynamic weights and the braking parachute's C_T. The quick one
checks the start: the design file is the truth but for the free
parameters, each 5-15 % off. (A quick fit was tried: two weights on the first 3 s with
finite-difference Jacobians did not converge and cost 90 s CPU, mostly compilation.)"""

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _experiment():
    spec = importlib.util.spec_from_file_location(
        "fit_wind_kite", ROOT / "experiments" / "fit_wind_kite.py"
    )
    exp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(exp)
    return exp


@pytest.mark.parametrize("record", ["wind_kite", "wind_kite_yaw"])
def test_design_file_differs_from_the_truth_only_in_the_fitted_parameters(record):
    """The fit's start is what the README says: `design.toml` loads to the true system
    of `truth.json` except the eighteen free parameters, each 5-15 % off, the same
    design values for both records, and the record's own initial state and controls."""
    import json

    import jax
    import numpy as np

    import kitejax as kj

    exp = _experiment()
    data = exp.DATA.parent / record
    truth = json.loads((data / "truth.json").read_text())["parameters"]
    system = kj.load_system(str(data / "design.toml"))
    bundled = kj.load_system(str(exp.DATA / "design.toml"))
    np.testing.assert_array_equal(
        system.get_parameters(exp.FREE), bundled.get_parameters(exp.FREE)
    )
    case = kj.load_tethered_case(str(data / "design.toml"))
    true_case = kj.load_tethered_case(str(data / "system.toml"))
    np.testing.assert_array_equal(case.y0, true_case.y0)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(case.controls), leaves(true_case.controls), strict=True):
        np.testing.assert_array_equal(a, b)
    names = sorted(truth)
    design = dict(zip(names, map(float, system.get_parameters(names)), strict=True))
    for n in names:
        off = abs(design[n] - truth[n]) / max(abs(truth[n]), 1e-12)
        if n in exp.FREE:
            assert 0.05 <= off <= 0.15 + 1e-9, (n, design[n], truth[n])
        else:
            assert design[n] == pytest.approx(truth[n], rel=1e-12, abs=1e-12), n


def _three_se_failures(s) -> list:
    """The parameters outside 3 standard errors of the truth in the criterion's honest
    form: the truth outside the delta chi-square = 9 profile interval for a profiled
    parameter (the three-sigma interval without the quadratic assumption), |z| > 3
    with the Cramer-Rao standard error for the others."""
    assert s["status"] == "converged", s
    # and all eighteen deviations together: (est - truth)^T C^-1 (est - truth) is
    # chi-square with 18 degrees of freedom; 0.0027 is the two-sided 3-sigma level
    assert s["joint_p"] > 0.0027, (s["joint_chi2"], s["joint_p"])
    return [r for r in s["parameters"] if not r["within_3se"]]


@pytest.mark.manual  # fit 511 s + profile 326 s CPU (4 refits), 37 min wall, load 6-15
def test_wind_kite_record_recovers_apparent_masses_and_weights(tmp_path):
    """The bundled record (seed 1). Measured: converged in 25 iterations; 17 of the 18
    within 2 standard errors of the truth; lambda_16 at z = +3.27 (66.98 +- 2.72 against
    58.10), and its profile likelihood (the other seventeen refitted with it held) is
    quadratic: delta chi-square = 1 at -1.00 / +1.00 standard errors (profile standard
    error 2.710 on both sides against the linearised 2.717), = 9 at -3.01 / +2.98, i.e.
    [58.79, 75.06], which excludes the truth (delta chi-square there about 10.7). So the
    miss is not an optimistic linearised standard error (nonlinearity or a flat direction
    would widen the profile): this record's draw of the noise puts lambda_16 3.27 standard
    errors off (the worst of eighteen beyond 3.27 has a chance of about 2 %), while the
    eighteen deviations together are typical: chi-square 18.4 with 18 degrees of freedom
    (p = 0.43). Not a model mismatch either: on a noise-free copy the fit stays at the
    truth (test below), and at the estimate the forward-mode Jacobian matches central
    differences (lambda_16 column to 1.3e-3). Seventeen are held to 3 standard errors and
    the profile of lambda_16 to its quadratic form; the 3-SE criterion of lambda_16 on
    this record is an expected failure (xfail, not a loosened tolerance);
    `test_yaw_excited_wind_kite_record_...` holds all eighteen on the record designed for
    lambda_16."""
    exp = _experiment()
    s = exp.run(tmp_path, progress=False)
    assert {r["name"] for r in s["parameters"]} == set(exp.FREE)
    bad = _three_se_failures(s)
    assert [r["name"] for r in bad if r["name"] != "lambda_16"] == [], bad
    prof = s["profile"]["lambda_16"]
    lo, hi = prof["profile_std"]
    assert abs(lo / prof["std"] - 1.0) < 0.05 and abs(hi / prof["std"] - 1.0) < 0.05
    if bad:
        pytest.xfail(
            f"lambda_16 outside its delta chi-square = 9 profile interval "
            f"{prof['levels']['9']} (truth {prof['truth']}): see the docstring"
        )


@pytest.mark.manual  # fit 438 s CPU + profile 321 s CPU, 33 min wall at load 6-15
def test_yaw_excited_wind_kite_record_recovers_all_eighteen_within_three_se(tmp_path):
    """The yaw-excited record `data/virtual/wind_kite_yaw/` (the same kite, sensors,
    30 s and noise seed 1, the seed fixed before the record was made; five sharp
    steering reversals and a brake pulse across two of them, to excite the surge-yaw
    coupling lambda_16) fitted from the same design values: every one of the
    eighteen within 3 standard errors of the truth, lambda_16 by its delta chi-square
    = 9 profile interval, the others by |z| <= 3. Measured: converged in 17 iterations,
    worst |z| 0.74 (bp.C_T[const]); lambda_16 58.02 +- 1.09 (z = -0.07), profile
    interval [54.76, 61.32] (-2.98 / +3.01 standard errors)."""
    exp = _experiment()
    s = exp.run(tmp_path, progress=False, record="wind_kite_yaw")
    assert {r["name"] for r in s["parameters"]} == set(exp.FREE)
    assert _three_se_failures(s) == []


@pytest.mark.slow  # 200 s on 2 loaded cores, mostly the compilation of the fit
def test_noise_free_wind_kite_record_is_fitted_at_the_truth():
    """make-drop and the fit simulate and measure the same model: on a noise-free copy
    of the record (the same sensors, every sigma scaled by 1e-6, so the fit's relative
    weights are the real record's) the residuals at the truth are a few 1e-5 of the real
    sigmas (integration tolerance, the CSV's ten digits) and a Levenberg-Marquardt step
    from the truth moves no estimate by as much as 1 % of its real standard error. A
    mismatch (sensor lever arms, load-cell end, controls, tolerances) would bias the
    fit of the noisy record by this step. Measured: rms residual <= 1.7e-5 sigma per
    channel, largest move < 1e-3 standard errors."""
    import dataclasses
    import json

    import numpy as np

    import kitejax as kj

    exp = _experiment()
    truth = json.loads((exp.DATA / "truth.json").read_text())["parameters"]
    case = kj.load_tethered_case(str(exp.DATA / "system.toml"))
    suite = kj.load_sensors(str(ROOT / "data/virtual/sources/wind_kite.toml"))
    scale = 1e-6
    quiet = dataclasses.replace(
        suite,
        sensors=tuple(
            dataclasses.replace(s, sigma=tuple(scale * v for v in s.sigma))
            for s in suite.sensors
        ),
    )
    log, _ = kj.make_virtual_log(
        case.system, case.y0, 0.0, 30.0, quiet, controls=case.controls, seed=1
    )
    rec = kj.FitRecord(log=log, y0=case.y0, controls=case.controls)
    res = kj.fit(case.system, rec, list(exp.FREE), max_steps=2, outer_iterations=1,
                 reestimate_noise=False)  # fmt: skip
    real_sigma = {s.name: np.asarray(s.sigma) for s in suite.sensors}
    for name, r in res.residuals[0].items():
        rms = float(np.sqrt(np.nanmean((r / real_sigma[name]) ** 2)))
        assert rms < 1e-3, (name, rms)
    real_se = np.asarray(res.uncertainty.std[: res.n_physical]) / scale
    for n, v, se in zip(res.names, res.values, real_se, strict=False):
        assert abs(float(v) - truth[n]) < 0.01 * se, (n, float(v), truth[n], se)
