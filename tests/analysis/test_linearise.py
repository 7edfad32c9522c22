"""Trim, linearisation and modes.

Generic parts are checked on test doubles with closed forms (a damped oscillator, a
rigid pendulum with quaternion attitude: no spurious zero mode, the heading mode exactly
zero, swing roots from the characteristic polynomial, a steady spin). The 6-DOF canopy
restricted to its glide plane is compared with a hand-derived 3-DOF Kirchhoff model in
tests/test_canopy.py::test_planar_restriction_modes.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import kitejax as kj
from kitejax.analysis._linearise import (
    StateLayout,
    linearise,
    mode_table,
    modes,
    state_layout,
    trim,
)
from kitejax.physics._controls import ConstantControl
from kitejax.physics._frames import quat_from_seed_angles, quat_kinematics, quat_to_dcm


class _Oscillator(kj.AbstractSystem):
    wn: jax.Array
    zeta: jax.Array

    def state_names(self):
        return ("x (m)", "xdot (m/s)")

    def vector_field(self, t, y, controls):
        u = 0.0 if controls is None else controls(t)[0]
        return jnp.stack([y[1], -2 * self.zeta * self.wn * y[1] - self.wn**2 * y[0] + u])

    def outputs(self, t, y, controls):
        return {}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {}


class _Pendulum(kj.AbstractSystem):
    """Rigid body on a spherical hinge at O (cm at L on body x), viscous damping c,
    optional constant body torque."""

    m: jax.Array
    L: jax.Array
    J: jax.Array  # (3,) principal inertia about O
    c: jax.Array
    torque: jax.Array  # (3,) in NED (constant)

    def state_names(self):
        return ("q0", "q1", "q2", "q3", "p (rad/s)", "q (rad/s)", "r (rad/s)")

    def vector_field(self, t, y, controls):
        q, w = y[:4], y[4:]
        R = quat_to_dcm(q / jnp.linalg.norm(q))
        gb = R.T @ jnp.array([0.0, 0.0, 9.81])
        M = jnp.cross(jnp.array([self.L, 0.0, 0.0]), self.m * gb) - self.c * w
        M = M + R.T @ self.torque
        wd = (M - jnp.cross(w, self.J * w)) / self.J
        return jnp.concatenate([quat_kinematics(q, w, 1.0), wd])

    def outputs(self, t, y, controls):
        return {}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {}


def _pendulum(torque=(0.0, 0.0, 0.0)):
    return _Pendulum(
        m=jnp.array(2.0),
        L=jnp.array(1.5),
        J=jnp.array([0.4, 5.0, 6.0]),
        c=jnp.array(0.8),
        torque=jnp.asarray(torque, float),
    )


def test_layout_from_names():
    lay = state_layout(_pendulum())
    assert lay == StateLayout(quaternions=(0,), ignorable=())
    sysm = _Oscillator(jnp.array(2.0), jnp.array(0.1))
    assert state_layout(sysm) == StateLayout((), ())


def test_oscillator_modes_closed_form():
    wn, zeta = 2.0, 0.1
    sysm = _Oscillator(jnp.array(wn), jnp.array(zeta))
    eq = trim(sysm, jnp.array([0.3, -0.2]))
    assert bool(eq.success)
    np.testing.assert_allclose(np.asarray(eq.y), 0.0, atol=1e-10)
    lin = linearise(sysm, eq.y, controls=ConstantControl(0.0, 0.0))
    np.testing.assert_allclose(np.asarray(lin.B), [[0.0, 0.0], [1.0, 0.0]], atol=1e-14)
    (m,) = modes(lin)
    wd = wn * math.sqrt(1 - zeta**2)
    np.testing.assert_allclose(m.eigenvalue, complex(-zeta * wn, wd), rtol=1e-12)
    np.testing.assert_allclose(m.damping_ratio, zeta, rtol=1e-12)
    np.testing.assert_allclose(m.natural_frequency, wn, rtol=1e-12)
    np.testing.assert_allclose(m.period, 2 * math.pi / wd, rtol=1e-12)
    np.testing.assert_allclose(m.time_to_half, math.log(2) / (zeta * wn), rtol=1e-12)
    assert math.isinf(m.time_to_double) and m.oscillatory
    assert len(modes(lin, pairs=True)) == 2
    # Unstable: negative damping doubles.
    lin2 = linearise(_Oscillator(jnp.array(wn), jnp.array(-0.1)), eq.y)
    (m2,) = modes(lin2)
    np.testing.assert_allclose(m2.time_to_double, math.log(2) / (0.1 * wn), rtol=1e-12)
    table = mode_table(modes(lin))
    assert "omega_n" in table and "-0.2 ± 1.99" in table


def test_pendulum_modes_no_spurious_zero_mode():
    p = _pendulum()
    y_hang = jnp.concatenate([quat_from_seed_angles(0.0, 0.0, 0.3), jnp.zeros(3)])
    # Start the trim from a swung guess: it must come back to hanging, heading kept.
    y_guess = jnp.concatenate([quat_from_seed_angles(0.2, -0.1, 0.3), jnp.zeros(3)])
    eq = trim(p, y_guess)
    assert bool(eq.success)
    # Hanging: body x along NED down (the heading about the vertical is arbitrary).
    np.testing.assert_allclose(
        np.asarray(quat_to_dcm(eq.y[:4]))[:, 0], [0, 0, 1], atol=1e-9
    )
    assert np.asarray(y_hang).shape == (7,)
    lin = linearise(p, eq.y)
    assert lin.A.shape == (6, 6)  # 3 attitude + 3 rates: no quaternion-norm mode
    lam = np.sort_complex(np.linalg.eigvals(np.asarray(lin.A)))
    m, L, c = 2.0, 1.5, 0.8
    expected = [0.0, -c / 0.4]
    for J in (5.0, 6.0):
        expected += list(np.roots([J, c, m * 9.81 * L]))
    np.testing.assert_allclose(lam, np.sort_complex(np.array(expected)), atol=1e-9)
    ms = modes(lin)
    zeros = [mm for mm in ms if mm.eigenvalue == 0]
    assert len(zeros) == 1  # heading only


def test_trim_with_constant_torque_and_steady_spin_linearisation():
    # A constant torque about NED north tilts the pendulum: m g L sin(theta) = T.
    T = 6.0
    p = _pendulum(torque=(T, 0.0, 0.0))
    y_guess = jnp.concatenate([quat_from_seed_angles(0.0, 0.0, 0.0), jnp.zeros(3)])
    eq = trim(p, y_guess)
    assert bool(eq.success)
    R = np.asarray(quat_to_dcm(eq.y[:4]))
    tilt = math.acos(R[2, 0])  # body x from NED down
    np.testing.assert_allclose(math.sin(tilt), T / (2.0 * 9.81 * 1.5), rtol=1e-9)
    # A torque about the vertical spins the pendulum steadily: r = T / c, a trim with
    # q' != 0. Its linearisation must predict small perturbations of the nonlinear
    # motion (reference: the nonlinear solution itself, integrated by scipy).
    Tz = 0.4
    ps = _pendulum(torque=(0.0, 0.0, Tz))
    eq = trim(ps, y_guess.at[4].set(0.3))
    assert bool(eq.success)
    np.testing.assert_allclose(
        float(eq.y[4]), Tz / 0.8, rtol=1e-9
    )  # spin about body x (vertical)
    lin = linearise(ps, eq.y)
    # Reduced state: [p, q, r, dtheta_x, dtheta_y, dtheta_z] (plain states first).
    assert lin.names[0].startswith("p") and lin.names[3].startswith("dtheta_x")
    dx0 = np.array([0.0, 2e-4, 0.0, 0.0, 1e-4, -0.5e-4])
    from kitejax.analysis._linearise import _exp_quat
    from kitejax.physics._frames import quat_conjugate, quat_multiply

    y0 = np.asarray(eq.y).copy()
    y0[:4] = np.asarray(quat_multiply(eq.y[:4], _exp_quat(jnp.asarray(dx0[3:]))))
    y0[4:] += dx0[:3]
    f = jax.jit(lambda y: ps.vector_field(0.0, y, None))
    sol = __import__("scipy.integrate").integrate.solve_ivp(
        lambda t, y: np.asarray(f(jnp.asarray(y))),
        (0, 3.0),
        y0,
        rtol=1e-11,
        atol=1e-13,
        dense_output=True,
        method="DOP853",
    )
    fref = jax.jit(lambda y: ps.vector_field(0.0, y, None))(eq.y)
    for t in (1.0, 3.0):
        yt = sol.sol(t)
        # Reference trajectory: steady spin q*(t) = q* ⊗ exp(omega* t).
        qs = quat_multiply(eq.y[:4], _exp_quat(eq.y[4:] * t))
        dq = quat_multiply(quat_conjugate(qs), jnp.asarray(yt[:4]))
        dx = np.concatenate(
            [
                yt[4:] - np.asarray(eq.y[4:]),
                2 * np.asarray(dq[1:]) * np.sign(float(dq[0])),
            ]
        )
        pred = scipy.linalg.expm(np.asarray(lin.A) * t) @ dx0
        np.testing.assert_allclose(dx, pred, atol=2e-7)
    assert np.all(np.isfinite(np.asarray(fref)))


def test_trim_failure_is_reported():
    # An oscillator with a constant forcing has its equilibrium at u / wn^2; a system
    # with no equilibrium (constant acceleration) must report success = False.
    class _Drift(_Oscillator):
        def vector_field(self, t, y, controls):
            return jnp.stack([y[1], jnp.ones_like(y[0])])

    eq = trim(_Drift(jnp.array(1.0), jnp.array(0.1)), jnp.array([0.0, 0.0]))
    assert not bool(eq.success)
    assert float(eq.residual_norm) > 0.5


@pytest.mark.parametrize("zeta", [0.0, 1.5])
def test_real_and_undamped_roots(zeta):
    lin = linearise(_Oscillator(jnp.array(3.0), jnp.array(zeta)), jnp.zeros(2))
    ms = modes(lin)
    if zeta == 0.0:
        (m,) = ms
        assert m.damping_ratio == 0 and math.isinf(m.time_to_half)
        np.testing.assert_allclose(m.period, 2 * math.pi / 3.0)
    else:
        assert len(ms) == 2 and all(not mm.oscillatory for mm in ms)
        np.testing.assert_allclose(
            sorted(mm.eigenvalue.real for mm in ms),
            sorted(np.roots([1, 2 * zeta * 3.0, 9.0]).real),
        )
        assert all(mm.damping_ratio == 1.0 for mm in ms)
