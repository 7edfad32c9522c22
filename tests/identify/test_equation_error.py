"""Equation-error start values (kitejax.identify._equation_error): the Savitzky-Golay
smoother against polynomials, the state reconstruction against the true simulated states
of a virtual drop with an AHRS, the linear-parameter detection, the estimates against
the truth, and the error without an attitude channel."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax import scenario_from_doc
from kitejax._toml import load_toml
from kitejax.config._system_file import load_system
from kitejax.identify._equation_error import (
    canopy_states_from_log,
    equation_error_values,
    linear_parameters,
    savgol,
)
from kitejax.identify._fit import FitRecord, fit
from kitejax.identify._virtual import make_virtual_log
from kitejax.physics._frames import quat_to_dcm

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SYSTEM_FILE = os.path.join(ROOT, "data", "virtual", "canopy_drop_60s", "system.toml")
T1 = 45.0


@pytest.fixture(scope="module")
def drop():
    system = load_system(SYSTEM_FILE)
    y0, _, _, controls = scenario_from_doc(system, load_toml(SYSTEM_FILE))
    log, truth = make_virtual_log(
        system,
        y0,
        0.0,
        T1,
        ["gnss-10hz", "imu-100hz", "ahrs-50hz"],
        controls=controls,
        seed=5,
    )
    return system, y0, controls, log, truth


def aero_names(system, truth):
    return [
        n
        for n in system.parameter_refs()
        if n[:2] in ("C_", "m_") and abs(truth["parameters"][n]) > 0
    ]


def poor_start(drop):
    """(system, aero weight names, their truth, a start 50 % off, the record)."""
    system, y0, controls, log, truth = drop
    names = aero_names(system, truth)
    true = np.array([truth["parameters"][n] for n in names])
    start = system.with_parameters(names, true * 1.5)
    return (
        system,
        names,
        true,
        start,
        FitRecord(log, y0, t0=0.0, t1=T1, controls=controls),
    )


def test_savgol_is_exact_on_quadratics_and_smooths_noise():
    t = np.arange(0.0, 3.0, 0.01)
    x = np.stack([1.0 - 2.0 * t + 0.5 * t**2, 3.0 * t], axis=1)
    xs, dx = savgol(t, x, 0.3)
    np.testing.assert_allclose(xs, x, atol=1e-10)  # ends included
    np.testing.assert_allclose(dx[:, 0], -2.0 + t, atol=1e-9)
    np.testing.assert_allclose(dx[:, 1], 3.0, atol=1e-9)
    noise = np.random.default_rng(0).standard_normal((t.size, 1))
    xs, _ = savgol(t, noise, 0.3)
    # 31-point quadratic fit: the centre value's variance is ~ 0.07 of white noise
    assert np.std(xs[20:-20]) < 0.35


def test_reconstructed_states_match_the_simulation(drop):
    system, y0, controls, log, _ = drop
    ts, ys, yd = canopy_states_from_log(system, log, t0=0.0, t1=T1)
    sol = kj.simulate(
        system, y0, 0.0, T1, ts=ts, controls=controls, rtol=1e-9, atol=1e-11
    )
    yt = np.asarray(sol.ys)
    f = np.asarray(jax.vmap(lambda t, y: system.vector_field(t, y, controls))(ts, yt))
    R = np.asarray(jax.vmap(quat_to_dcm)(ys[:, 3:7]))
    Rt = np.asarray(
        jax.vmap(quat_to_dcm)(yt[:, 3:7] / np.linalg.norm(yt[:, 3:7], axis=1)[:, None])
    )
    ang = np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", R, Rt) - 1) / 2, -1, 1)))
    rms = lambda a, b: np.sqrt(np.mean((a - b) ** 2, axis=0))  # noqa: E731
    # AHRS: 1 deg / 0.3 deg white + Gauss-Markov per angle, at pitch ~ -70 deg
    assert ang.mean() < 2.5
    assert np.all(rms(ys[:, 10:13], yt[:, 10:13]) < 0.006)  # gyro 0.5 deg/s, smoothed
    assert np.all(rms(ys[:, 7:10], yt[:, 7:10]) < 0.8)  # attitude error x 18 m/s
    assert np.all(rms(ys[:, :3], yt[:, :3]) < 2.0)
    assert np.all(rms(yd[:, 7:10], f[:, 7:10]) < 0.15)
    assert np.all(rms(yd[:, 10:13], f[:, 10:13]) < 0.12)
    assert np.all(np.isnan(yd[:, :7]))


def test_linear_parameter_detection(drop):
    system, y0, controls, log, truth = drop
    ts, ys, _ = canopy_states_from_log(system, log, t0=0.0, t1=T1)
    pick = np.linspace(0, ts.size - 1, 16).astype(int)
    names = ["C_x[const]", "m_z[a1]", "C_x[d1]", "lambda_11", "lambda_26"]
    lin = linear_parameters(system, names, ts[pick], ys[pick], controls)
    # aerodynamic weights (control derivatives included) enter linearly, apparent
    # masses through the inverse of the mass matrix do not
    assert lin == ["C_x[const]", "m_z[a1]", "C_x[d1]"]


class _Shared(kj.AbstractSystem):
    """Test double: y' = [c0 y0 + c1^2 y1, k sin(y0) + c0 c1], with names that share
    the leaf `c` and aliases of `c[0]` and `c[1]`."""

    c: jax.Array
    k: jax.Array

    def state_names(self):
        return ("y0", "y1")

    def vector_field(self, t, y, controls):
        c0, c1 = self.c[0], self.c[1]
        return jnp.stack([c0 * y[0] + c1**2 * y[1], self.k * jnp.sin(y[0]) + c0 * c1])

    def outputs(self, t, y, controls):
        return {}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        from kitejax.systems._base import ParamRef

        return {
            "c0": ParamRef(lambda s: s.c, (0,)),
            "c0_alias": ParamRef(lambda s: s.c, (0,)),
            "c1": ParamRef(lambda s: s.c, (1,)),
            "c1_alias": ParamRef(lambda s: s.c, (1,)),
            "k": ParamRef(lambda s: s.k),
        }


def test_linear_parameters_with_names_sharing_a_leaf():
    # Each name is set alone: c0 and its alias enter affinely (c0 y0 + c0 c1), c1
    # and its alias do not (names set together, an alias written last would hide
    # c1's perturbation: a zero derivative, wrongly affine), k does.
    system = _Shared(jnp.array([0.7, -1.3]), jnp.asarray(2.0))
    t = jnp.linspace(0.0, 1.0, 4)
    y = jnp.stack([jnp.linspace(0.1, 1.0, 4), jnp.linspace(-1.0, 2.0, 4)], axis=1)
    names = ["c0", "c1", "k", "c0_alias", "c1_alias"]
    assert linear_parameters(system, names, t, y) == ["c0", "k", "c0_alias"]
    assert linear_parameters(system, ["c1"], t, y) == []


@pytest.mark.slow  # ~30 s; state reconstruction and linearity stay in the default run
def test_equation_error_estimates_from_a_poor_start(drop):
    system, names, true, start, rec = poor_start(drop)
    ee = equation_error_values(start, [rec], names + ["lambda_11"])
    assert set(ee) == set(names)  # lambda_11 is not linear: keeps its start
    est = np.array([ee[n] for n in names])
    rel = np.abs(est / true - 1)
    good = dict(zip(names, rel, strict=True))
    # the well-excited moment and axial-force weights; errors-in-variables (attitude
    # noise in the flow angles) biases the weakly excited side-force ones
    for n in ("m_z[const]", "m_z[a1]"):
        assert good[n] < 0.1, (n, good[n])
    for n in ("C_x[const]", "C_x[a1]", "C_x[d1]", "m_x[b1]", "m_z[d1]", "C_y[const]"):
        assert good[n] < 0.3, (n, good[n])
    # independent of the start values (linear least squares)
    ee2 = equation_error_values(system, [rec], names)
    np.testing.assert_allclose([ee2[n] for n in names], est, rtol=1e-6, atol=1e-9)


def test_missing_attitude_is_a_clear_error(drop):
    system, y0, controls, log, truth = drop
    no_att = log.select([c.name for c in log if c.kind != "euler321"])
    rec = FitRecord(no_att, y0, t0=0.0, t1=T1, controls=controls)
    with pytest.raises(ValueError, match=r"lacks channels on the canopy for attitude"):
        equation_error_values(system, [rec], ["C_x[const]"])


@pytest.mark.slow
def test_fit_from_the_equation_error_start_recovers_the_truth(drop):
    system, names, true, start, rec = poor_start(drop)
    free = names + ["gyro.bias[0]", "gyro.bias[1]", "gyro.bias[2]"]
    # The weakly excited side-force weights of the start are poor, and this canopy
    # is spirally unstable: the 45 s simulation from the start alone diverges, so the
    # equation-error start is combined with the growing-horizon continuation.
    res = fit(
        start,
        rec,
        free,
        start="equation-error",
        horizons=[10.0, 20.0, 30.0],
        max_sim_steps=10_000,
    )
    assert res.converged, res.message
    m = len(names)
    z = (res.values[:m] - true) / res.uncertainty.std_coloured[:m]
    assert np.all(np.abs(z) < 4), dict(zip(names, z, strict=True))


# --------------------------------------------------- a KiteAero on the ground-kite


KITE_FILE = os.path.join(ROOT, "data", "systems", "ground_kite_kitepower.toml")
KITE_WEIGHTS = ["C_L[const]", "C_L[a1]", "C_L[d1]", "C_D[const]", "C_D[a2]", "C_D[d1]",
                "C_z[b1]", "C_z[dd1]", "m_x[b1]", "m_x[dd1]"]  # fmt: skip
KITE_EXTRA = ["m_p", "m_q", "m_r", "kcu.CdA"]  # the KiteAero's extra_wrench


@pytest.fixture(scope="module")
def kite_record():
    """A noise-free virtual record of the ground kite (one tether segment): states
    scattered about the bundled file's start (flow angles, rates and both controls
    varied), their derivatives from the true system (rate damping and KCU drag on)."""
    from kitejax._toml import loads_toml

    with open(KITE_FILE) as f:
        text = f.read().replace("n_segments = 10", "n_segments = 1")
    case = kj.load_ground_kite_case(loads_toml(text, "ground_kite.toml"))
    s, y0 = case.system, np.asarray(case.y0)
    rng = np.random.default_rng(11)
    n = 24
    ts = 0.1 * np.arange(n)
    ctl = kj.ControlSchedule(ts, 0.22 + 0.08 * np.sin(2.1 * ts), 0.2 * np.cos(1.3 * ts))
    ys = np.tile(y0, (n, 1))
    rot = jax.vmap(kj.quat_from_rotation_vector)(0.05 * rng.normal(size=(n, 3)))
    ys[:, 3:7] = np.asarray(jax.vmap(kj.quat_multiply, (None, 0))(y0[3:7], rot))
    ys[:, 7:10] += 2.0 * rng.normal(size=(n, 3))
    ys[:, 10:13] += 0.2 * rng.normal(size=(n, 3))
    yd = np.asarray(jax.jit(jax.vmap(lambda t, y: s.vector_field(t, y, ctl)))(ts, ys))
    assert np.all(np.asarray(s.get_parameters(KITE_EXTRA)) != 0.0)
    return s, ts, ys, yd, ctl


@pytest.mark.slow  # ~35 s wall at load 7 (~17 s CPU): the ground kite's Jacobian compile
def test_equation_error_start_on_a_kite_subtracts_damping_and_kcu_drag(kite_record):
    # Rate damping and the KCU's drag are not feature-matrix columns but are in the
    # vector field: with their values known, the weights come out exact (noise-free),
    # from a start 30 % off; with them dropped (zero), the estimates are biased.
    s, ts, ys, yd, ctl = kite_record
    true = np.asarray(s.get_parameters(KITE_WEIGHTS))
    start = s.with_parameters(KITE_WEIGHTS, jnp.asarray(1.3 * true + 0.1))
    est = kj.equation_error_start(start, KITE_WEIGHTS, ts, ys, yd, controls=ctl)
    np.testing.assert_allclose(est, true, rtol=1e-8, atol=1e-8)
    no_extra = start.with_parameters(KITE_EXTRA, jnp.zeros(4))
    biased = kj.equation_error_start(no_extra, KITE_WEIGHTS, ts, ys, yd, controls=ctl)
    assert np.max(np.abs(biased - true)) > 1e-3


@pytest.mark.slow  # ~17 s more (a second compilation, with the four extra parameters)
def test_equation_error_start_on_a_kite_fits_damping_and_kcu_drag_too(kite_record):
    s, ts, ys, yd, ctl = kite_record
    names = KITE_WEIGHTS + KITE_EXTRA
    true = np.asarray(s.get_parameters(names))
    start = s.with_parameters(names, jnp.asarray(1.3 * true + 0.1))
    est = kj.equation_error_start(start, names, ts, ys, yd, controls=ctl)
    np.testing.assert_allclose(est, true, rtol=1e-8, atol=1e-8)
