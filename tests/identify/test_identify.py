"""Output-error fitting engine (kitejax.identify._fit and its stages): Jacobians vs
finite differences, exact recovery and covariance on a model whose outputs are linear
in the parameters, joint fits, multiple shooting, transforms, priors, equation error,
bad inputs and divergence handling."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax.identify._equation_error import equation_error_start
from kitejax.identify._fit import FitError, FitRecord, ParameterSpec, fit
from kitejax.identify._problem import _LSQFn
from kitejax.identify._solver import _jacobian_jit, _residual_jit
from kitejax.logs._flightlog import Channel, FlightLog
from kitejax.systems._base import AbstractSystem, ParamRef


class Forced(AbstractSystem):
    """Test double: x' = v, v' = c0 + c1 t - k v (k = 0: outputs linear in
    (x0, v0, c0, c1): x = x0 + v0 t + c0 t^2/2 + c1 t^3/6). The vector field is NaN
    where c0 > c0_max (a leaf, so that the divergence test shares the compilation)."""

    c0: jax.Array
    c1: jax.Array
    k: jax.Array
    c0_max: jax.Array

    def __init__(self, c0=1.0, c1=-0.2, k=0.0, c0_max=np.inf):
        self.c0, self.c1, self.k, self.c0_max = (
            jnp.asarray(float(v)) for v in (c0, c1, k, c0_max)
        )

    def state_names(self):
        return ("x (m)", "v (m/s)")

    def vector_field(self, t, y, controls):
        bad = jnp.where(self.c0 > self.c0_max, jnp.nan, 0.0)
        return jnp.stack([y[1], self.c0 + self.c1 * t - self.k * y[1] + bad])

    def outputs(self, t, y, controls):
        return {"x": y[0], "v": y[1]}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {
            "c0": ParamRef(lambda s: s.c0),
            "c1": ParamRef(lambda s: s.c1),
            "k": ParamRef(lambda s: s.k, positive=True),
        }


T = np.linspace(0.0, 4.0, 81)
SIG = 0.05
TRUE = Forced(1.0, -0.2, 0.0)
Y0 = np.array([0.5, 2.0])


def _x(t, x0=0.5, v0=2.0, c0=1.0, c1=-0.2):
    return x0 + v0 * t + c0 * t**2 / 2 + c1 * t**3 / 6


def _log(seed=0, gaps=False, sigma=SIG, t=T):
    rng = np.random.default_rng(seed)
    x = _x(t) + sigma * rng.standard_normal(t.shape)
    if gaps:
        x[10:15] = np.nan
    v = 2.0 + 1.0 * t - 0.1 * t**2 + 0.02 * rng.standard_normal(t.shape)
    return FlightLog(
        {
            "x": Channel("x", "output:x", t, x[:, None], sigma=np.array([sigma])),
            "v": Channel("v", "output:v", t[::2], v[::2, None], sigma=np.array([0.02])),
        }
    )


FREE = ["c0", "c1", "y0[0]", "y0.v"]


def _fit_from_poor_start(**kw):
    start = TRUE.with_parameters(["c0", "c1"], jnp.array([1.3, -0.14]))
    return fit(start, FitRecord(_log(0), Y0 * 0.7), FREE, reestimate_noise=False, **kw)


@pytest.fixture(scope="module")
def base_fit():
    # decrement_tol=0: iterate to the exact optimum (the tests compare digits)
    return _fit_from_poor_start(decrement_tol=0.0)


def _exact_design():
    A = np.stack([np.ones_like(T), T, T**2 / 2, T**3 / 6], axis=1)  # d x / d(x0,v0,..)
    Tv = T[::2]
    # v = v0 + c0 t + c1 t^2/2
    Av = np.stack([0 * Tv, np.ones_like(Tv), Tv, Tv**2 / 2], axis=1)
    # parameter order of FREE: c0, c1, x0, v0
    perm = [2, 3, 0, 1]
    return np.concatenate([A[:, perm] / SIG, Av[:, perm] / 0.02])


def test_recovery_and_exact_crb(base_fit):
    res = base_fit
    assert res.converged, res.message
    # Outputs are linear in the parameters: the fit equals the weighted linear LS.
    D = _exact_design()
    log = _log(0)
    z = np.concatenate([log["x"].values[:, 0] / SIG, log["v"].values[:, 0] / 0.02])
    # remove the known-free part: the model is exactly D @ p
    p_ls, *_ = np.linalg.lstsq(D, z, rcond=None)
    # Measured: 1e-11 relative (values), 5e-13 (covariance), 1.2e-12 absolute on
    # Jacobian entries up to 400.
    np.testing.assert_allclose(res.values, p_ls, rtol=1e-9, atol=0)
    cov_exact = np.linalg.inv(D.T @ D)
    np.testing.assert_allclose(res.uncertainty.covariance, cov_exact, rtol=1e-11)
    # The residual Jacobian is minus the design matrix.
    np.testing.assert_allclose(res.jacobian, -D, rtol=0, atol=1e-10)


def test_statistical_convergence_test_stops_within_its_fraction_of_a_std(base_fit):
    # The default decrement test (1e-3) stops once the remaining Gauss-Newton step is
    # below sqrt(2e-3) = 0.045 standard errors; a looser one proportionally earlier.
    for tol, bound in [(1e-3, 0.045), (0.5, 1.0)]:
        res = _fit_from_poor_start(decrement_tol=tol)
        assert res.converged, res.message
        se = res.uncertainty.std
        dist = np.abs(res.values - base_fit.values) / se
        assert np.all(dist <= bound), (tol, dist)


def test_jacobian_matches_central_differences(base_fit):
    # At a point away from the optimum and with k != 0 the model is nonlinear in the
    # parameters; exact forward-mode Jacobian vs central differences of the residual.
    problem = base_fit.extra["problem"]
    w = base_fit.extra["weights"]
    problem = eqx.tree_at(
        lambda p: p.root.system.k, problem, jnp.asarray(np.float64(0.4))
    )
    lsq = _LSQFn(problem)
    theta = jnp.asarray(base_fit.extra["theta"]) * jnp.array([1.2, 0.7, 1.1, 0.9])
    J = np.asarray(_jacobian_jit(lsq, theta, w))
    h = 1e-6
    fd = np.stack(
        [
            (
                np.asarray(_residual_jit(lsq, theta + h * e, w))
                - np.asarray(_residual_jit(lsq, theta - h * e, w))
            )
            / (2 * h)
            for e in np.eye(4)
        ],
        axis=1,
    )
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6 * np.abs(J).max())


def test_finite_difference_jacobian_fit_matches_the_exact_one(base_fit):
    res = _fit_from_poor_start(jac="fd", decrement_tol=0.0)
    assert res.converged, res.message
    np.testing.assert_allclose(res.values, base_fit.values, rtol=1e-6, atol=1e-8)
    # central differences of the (linear-in-parameters) outputs: exact to round-off
    np.testing.assert_allclose(res.jacobian, base_fit.jacobian, rtol=1e-5, atol=1e-6)


def test_monte_carlo_scatter_matches_crb():
    start = TRUE
    est = []
    for seed in range(40):
        r = fit(
            start,
            FitRecord(_log(100 + seed), Y0),
            FREE,
            reestimate_noise=False,
            uncertainty=False,
        )
        assert r.converged
        est.append(r.values)
    est = np.array(est)
    crb = np.sqrt(np.diag(np.linalg.inv(_exact_design().T @ _exact_design())))
    ratio = est.std(axis=0, ddof=1) / crb
    # 40 samples: the sample std has ~11% relative scatter; allow 35%.
    assert np.all(np.abs(ratio - 1) < 0.35), ratio
    truth = np.array([1.0, -0.2, 0.5, 2.0])
    assert np.all(np.abs(est.mean(axis=0) - truth) < 3 * crb / np.sqrt(40))


def test_diverging_fit_stops_and_keeps_best(base_fit):
    # Undamped Gauss-Newton jumps straight to the least-squares optimum (c0 ~ 1),
    # which lies where this system's vector field is NaN (c0 > 0.8): the fit must
    # stop with a clear message and keep the best (start) iterate.
    start = Forced(0.5, -0.2, 0.0, c0_max=0.8)
    res = fit(start, FitRecord(_log(0), Y0), FREE, method="gn", reestimate_noise=False)
    assert res.status == "diverged"
    assert "non-finite" in res.message and "kept the best iterate" in res.message
    np.testing.assert_allclose(res.values, [0.5, -0.2, 0.5, 2.0])
    assert np.isfinite(res.cost)
    with pytest.raises(FitError, match="diverged") as info:
        fit(
            start,
            FitRecord(_log(0), Y0),
            FREE,
            method="gn",
            reestimate_noise=False,
            throw=True,
        )
    assert info.value.result is not None
    np.testing.assert_allclose(info.value.result.values[0], 0.5)


def test_noise_reestimation_recovers_sigma(base_fit):
    # Start with a wrong nominal sigma: the re-estimated one must approach the truth
    # (0.05 for x) and the covariance scale with it.
    log = _log(3)
    rec = FitRecord(log, Y0, sigma={"x": [0.2], "v": [0.1]})
    res = fit(TRUE, rec, FREE, outer_iterations=3)
    assert res.converged, res.message
    s = res.sigma[0]
    assert abs(s["x"][0] / SIG - 1) < 0.25
    assert abs(s["v"][0] / 0.02 - 1) < 0.3
    assert res.history[-1]["event"] == "noise"


def test_bad_inputs_give_intended_errors():
    rec = FitRecord(_log(0), Y0)
    with pytest.raises(ValueError, match="unknown free parameter 'c9'.*c0"):
        fit(TRUE, rec, ["c9"])
    with pytest.raises(ValueError, match="given twice"):
        fit(TRUE, rec, ["c0", "c0"])
    with pytest.raises(ValueError, match=r"y0\[5\].*2 entries"):
        fit(TRUE, rec, ["y0[5]"])
    with pytest.raises(ValueError, match="unknown initial-state name 'y0.w'"):
        fit(TRUE, rec, ["y0.w"])
    with pytest.raises(ValueError, match=r"y0 must have shape \(2,\)"):
        fit(TRUE, FitRecord(_log(0), np.zeros(3)), ["c0"])
    with pytest.raises(ValueError, match="outside the simulated span.*'x'"):
        fit(TRUE, FitRecord(_log(0), Y0, t1=2.0), ["c0"])
    with pytest.raises(ValueError, match="method must be"):
        fit(TRUE, rec, ["c0"], method="bfgs")
    with pytest.raises(ValueError, match="not strictly inside its bounds"):
        fit(TRUE, rec, [ParameterSpec("c0", lower=2.0, upper=3.0)])
    with pytest.raises(ValueError, match="both prior_mean and prior_sigma"):
        ParameterSpec("c0", prior_mean=1.0)
    with pytest.raises(ValueError, match="lower < upper"):
        ParameterSpec("c0", lower=1.0, upper=1.0)
    with pytest.raises(ValueError, match="system parameters are shared"):
        fit(TRUE, [rec, rec], ["c0#1"])
    with pytest.raises(KeyError, match="no channel 'gyro'"):
        fit(TRUE, FitRecord(_log(0), Y0, channels=["gyro"]), ["c0"])
    with pytest.raises(ValueError, match="no free parameters"):
        fit(TRUE, rec, [])


def test_equation_error_start_linear_weights():
    # v' = c0 + c1 t - k v is linear in (c0, c1, k): from states and exact derivatives
    # the linear least-squares estimate is exact.
    rng = np.random.default_rng(5)
    sysm = Forced(0.7, 0.3, 0.25)
    ts = np.linspace(0, 3, 50)
    ys = rng.standard_normal((50, 2))
    ydots = np.asarray(jax.vmap(lambda t, y: sysm.vector_field(t, y, None))(ts, ys))
    est = equation_error_start(Forced(0.0, 0.0, 1.0), ["c0", "c1", "k"], ts, ys, ydots)
    np.testing.assert_allclose(est, [0.7, 0.3, 0.25], rtol=1e-10)


def test_equation_error_rejects_nonlinear_parameters():
    from kitejax.systems._planar import PlanarParachuteLoad

    p = PlanarParachuteLoad(
        0.475, 0.1257, 0.1257, 93.2, 4.36, 2.13, 2.94, 2.94, -0.676, 1.08
    )
    ys = np.tile(np.asarray(p.initial_state(0.2)), (6, 1))
    with pytest.raises(ValueError, match="not linear"):
        equation_error_start(p, ["I_a"], np.arange(6.0), ys, ys)


@pytest.mark.slow
def test_joint_fit_with_multiple_shooting_and_prior():
    # Two records share (c0, c1); each has its own initial state; the second is cut
    # into 3 shooting segments. A weak prior on c1 is included.
    rec0 = FitRecord(_log(11), Y0 * 0.8)
    rec1 = FitRecord(_log(12), Y0 * 1.2, segments=3)
    free = [
        "c0",
        ParameterSpec("c1", prior_mean=-0.2, prior_sigma=10.0),
        "y0[0]",
        "y0[1]",
    ]
    res = fit(TRUE.with_parameters(["c0"], jnp.array([1.4])), [rec0, rec1], free)
    assert res.converged, res.message
    assert res.names[:6] == ["c0", "c1", "y0[0]#0", "y0[0]#1", "y0[1]#0", "y0[1]#1"]
    u = res.uncertainty
    z = (res.values[:6] - np.array([1.0, -0.2, 0.5, 0.5, 2.0, 2.0])) / u.std
    assert np.all(np.abs(z) < 4), z
    # Continuity residuals: the segments join up.
    assert any(name == "#continuity" for _, name, *_ in res.residual_layout)


@pytest.mark.slow
def test_profile_likelihood_matches_crb_on_linear_model(base_fit):
    from kitejax.identify._profile import profile_likelihood

    res = base_fit
    i = res.names.index("c1")
    v, s = res.values[i], res.uncertainty.std[i]
    prof = profile_likelihood(res, "c1", v + s * np.array([-2.5, -1.0, 0.0, 1.0, 2.5]))
    # Linear model: the profile is exactly quadratic, delta chi2 = ((c - c_hat)/s)^2.
    np.testing.assert_allclose(prof["delta_chi2"], [6.25, 1.0, 0.0, 1.0, 6.25], atol=2e-3)
    lo, hi = prof["interval95"]
    assert lo == pytest.approx(v - s) and hi == pytest.approx(v + s)


def test_growing_horizon_continuation_reaches_the_same_optimum(base_fit):
    # Fitting the first 1.5 s, then 3 s, then the whole record shares the compilation
    # of the full problem (shapes unchanged) and ends at the same optimum.
    res = _fit_from_poor_start(horizons=[1.5, 3.0], decrement_tol=0.0)
    assert res.converged, res.message
    events = [h for h in res.history if h.get("event") == "horizon"]
    assert [e["horizon"] for e in events] == [1.5, 3.0]
    np.testing.assert_allclose(res.values, base_fit.values, rtol=1e-6, atol=1e-8)
