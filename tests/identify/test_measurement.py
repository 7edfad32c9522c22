"""Measurement models against independent computations, and their Jacobians.

The rigid-body sensors are checked on a test double (a free rigid body under gravity
with a constant body-axis force and moment, tumbling), whose outputs follow the canopy
system's contract: the GNSS velocity against finite differences of the simulated
antenna position, the kinematic and specific acceleration at a lever arm against second
differences of the simulated IMU position, the gyro and attitude against a closed-form
rotation, the static pressure against the ISA closed form, and every model's Jacobian
with respect to the state against central finite differences.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax.analysis._simulate import simulate
from kitejax.identify._measurement import measurement_for, wrap_angle
from kitejax.logs._flightlog import KINDS, Channel, SensorPlacement
from kitejax.physics._frames import (
    euler321_to_dcm,
    quat_from_euler321,
    quat_multiply,
    quat_to_dcm,
)
from kitejax.systems._base import AbstractSystem, ParamRef

G = 9.80665


class RigidBodyDouble(AbstractSystem):
    """Test double: free rigid body about its centre of mass O, gravity along NED z,
    constant body-axis force F and moment M; state layout of the canopy contract."""

    mass: jax.Array
    J: jax.Array
    F: jax.Array
    M: jax.Array

    def state_names(self):
        return tuple("x_N y_E z_D q0 q1 q2 q3 u v w p q r".split())

    def _dyn(self, y):
        R = quat_to_dcm(y[3:7])
        w = y[10:13]
        a = self.F / self.mass + R.T @ jnp.array([0.0, 0.0, G])
        wd = jnp.linalg.solve(self.J, self.M - jnp.cross(w, self.J @ w))
        return R, a, wd

    def vector_field(self, t, y, controls):
        R, a, wd = self._dyn(y)
        v, w = y[7:10], y[10:13]
        qd = 0.5 * quat_multiply(y[3:7], jnp.concatenate([jnp.zeros(1), w]))
        return jnp.concatenate([R @ v, qd, a - jnp.cross(w, v), wd])

    def outputs(self, t, y, controls):
        R, a, wd = self._dyn(y)
        return {
            "position_ned": y[:3],
            "altitude": -y[2],
            "velocity_ned": R @ y[7:10],
            "quat": y[3:7],
            "omega_body": y[10:13],
            "accel_body": a,
            "specific_force_body": self.F / self.mass,
            "omega_dot_body": wd,
        }

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {"mass": ParamRef(lambda s: s.mass, positive=True)}


SYSTEM = RigidBodyDouble(
    jnp.array(80.0),
    jnp.array([[12.0, 0.3, -0.2], [0.3, 20.0, 0.1], [-0.2, 0.1, 25.0]]),
    jnp.array([-300.0, 40.0, -600.0]),
    jnp.array([4.0, -3.0, 2.0]),
)
Y0 = jnp.concatenate(
    [
        jnp.array([10.0, -5.0, -800.0]),
        quat_from_euler321(0.4, -0.3, 0.2),
        jnp.array([3.0, -1.0, 6.0]),
        jnp.array([0.6, -0.8, 1.1]),
    ]
)
R_LEVER = np.array([0.9, -0.25, 0.4])
C_SENSOR = np.asarray(euler321_to_dcm(0.3, 0.2, -0.5))
PLACE = SensorPlacement(position=R_LEVER, orientation=C_SENSOR)


N_TS = 45


@eqx.filter_jit
def _sim(system, y0, ts):
    """One compiled accurate run for every test here (same shapes, same structure)."""
    return simulate(system, y0, 0.0, 3.0, ts=ts, rtol=1e-12, atol=1e-12)


def _channel(kind, d=None, sensor=PLACE, name=None, **kw):
    d = KINDS.get(kind, d)
    return Channel(
        name or kind, kind, np.array([0.0, 1.0]), np.zeros((2, d)), sensor=sensor, **kw
    )


def _model(kind, **kw):
    return measurement_for(_channel(kind), SYSTEM, **kw)


@eqx.filter_jit
def _at(m, system, t, y):
    return m(system, t, y, None)


@eqx.filter_jit
def _along(m, ts, ys):
    return jax.vmap(lambda t, y: m(SYSTEM, t, y, None))(ts, ys)


@pytest.fixture(scope="module")
def trajectory():
    """Dense, very accurate trajectory for finite differences in time."""
    h = 1e-3
    # 9 five-point stencils (spacing h) 0.25 s apart: sorting keeps their layout
    ts = np.sort((np.linspace(0.0, 2.0, 9)[:, None] + h * np.arange(-2, 3)).ravel() + 0.5)
    assert ts.shape == (N_TS,)
    traj = _sim(SYSTEM, Y0, jnp.asarray(ts))
    return h, traj.ts.reshape(9, 5), traj.ys.reshape(9, 5, 13)


def _fd(f_vals, h):
    """First and second central differences at the centre of 5-point stencils."""
    d1 = (f_vals[:, 1] * -8 + f_vals[:, 3] * 8 + f_vals[:, 0] - f_vals[:, 4]) / (12 * h)
    d2 = (-f_vals[:, 0] + 16 * f_vals[:, 1] - 30 * f_vals[:, 2] + 16 * f_vals[:, 3]
          - f_vals[:, 4]) / (12 * h * h)  # fmt: skip
    return d1, d2


def _antenna_positions(ys):
    p = ys[..., :3]
    R = jax.vmap(jax.vmap(quat_to_dcm))(ys[..., 3:7])
    return np.asarray(p + R @ R_LEVER)


def test_gnss_position_is_reference_point_plus_lever_arm(trajectory):
    _, ts, ys = trajectory
    m = _model("position_ned")
    got = np.asarray(_along(m, ts[:, 2], ys[:, 2]))
    np.testing.assert_allclose(got, _antenna_positions(ys)[:, 2], rtol=1e-13)


def test_gnss_velocity_vs_finite_differences_of_antenna_position(trajectory):
    h, ts, ys = trajectory
    d1, _ = _fd(_antenna_positions(ys), h)
    got = np.asarray(_along(_model("velocity_ned"), ts[:, 2], ys[:, 2]))
    np.testing.assert_allclose(got, d1, atol=1e-8)


def test_lever_arm_accelerations_vs_second_differences(trajectory):
    """Kinematic acceleration (NED) and accelerometer specific force (sensor axes) at
    the lever arm against the second derivative of the simulated IMU position."""
    h, ts, ys = trajectory
    _, d2 = _fd(_antenna_positions(ys), h)
    acc = np.asarray(_along(_model("acceleration_ned"), ts[:, 2], ys[:, 2]))
    np.testing.assert_allclose(acc, d2, atol=2e-5)
    R = np.asarray(jax.vmap(quat_to_dcm)(ys[:, 2, 3:7]))
    f_expected = np.einsum("ji,nkj,nk->ni", C_SENSOR, R, d2 - np.array([0.0, 0.0, G]))
    f = np.asarray(_along(_model("specific_force"), ts[:, 2], ys[:, 2]))
    np.testing.assert_allclose(f, f_expected, atol=2e-5)
    # the lever arm matters here: without it the error is large
    f0 = measurement_for(_channel("specific_force", sensor=None), SYSTEM)
    assert np.max(np.abs(np.asarray(_along(f0, ts[:, 2], ys[:, 2])) - f_expected)) > 0.1


def test_rotating_body_gyro_and_attitude_closed_form():
    """Torque-free spin about a principal axis: omega constant, attitude
    q(t) = q0 (x) [cos(|w| t / 2), sin(|w| t / 2) w / |w|]."""
    sym = RigidBodyDouble(
        jnp.array(10.0), jnp.diag(jnp.array([2.0, 3.0, 4.0])), jnp.zeros(3), jnp.zeros(3)
    )
    w = np.array([0.0, 0.0, 1.3])
    q0 = np.asarray(quat_from_euler321(0.2, 0.1, -0.4))
    y0 = jnp.concatenate([jnp.zeros(3), q0, jnp.zeros(3), w])
    t = 2.1
    y = _sim(sym, y0, jnp.linspace(0.1, t, N_TS)).ys[-1]
    half = np.linalg.norm(w) * t / 2
    q_exact = np.asarray(quat_multiply(q0, np.r_[np.cos(half), np.sin(half) * w / 1.3]))
    gyro = measurement_for(_channel("angular_rate"), sym)
    np.testing.assert_allclose(_at(gyro, sym, t, y), C_SENSOR.T @ w, atol=1e-12)
    # attitude of the sensor frame: R(q) C
    Rs = np.asarray(quat_to_dcm(q_exact)) @ C_SENSOR
    eul = _at(measurement_for(_channel("euler321"), sym), sym, t, y)
    np.testing.assert_allclose(np.asarray(euler321_to_dcm(*eul)), Rs, atol=1e-9)
    qm = _at(measurement_for(_channel("attitude_quat"), sym), sym, t, y)
    assert qm[0] >= 0
    np.testing.assert_allclose(np.asarray(quat_to_dcm(qm)), Rs, atol=1e-9)


def _isa_closed_form(h_msl):
    """ISA troposphere with geopotential altitude (US 1976 radius)."""
    r0 = 6356766.0
    H = r0 * h_msl / (r0 + h_msl)
    return 101325.0 * (1 - 0.0065 * H / 288.15) ** (G / (287.05287 * 0.0065))


def test_baro_altitude_and_pressure_closed_form_and_round_trip():
    h0 = 1394.0
    alt = _model("altitude")
    ch = _channel("pressure", meta={"ground_altitude_msl": h0})
    pres = measurement_for(ch, SYSTEM)
    y = Y0
    R = np.asarray(quat_to_dcm(y[3:7]))
    h_sensor = 800.0 - (R @ R_LEVER)[2]
    assert float(alt(SYSTEM, 0.0, y, None)[0]) == pytest.approx(h_sensor, rel=1e-14)
    p = float(pres(SYSTEM, 0.0, y, None)[0])
    assert p == pytest.approx(_isa_closed_form(h0 + h_sensor), rel=1e-10)
    # inverse: the atmosphere's altitude(p) returns the sensor altitude
    assert float(pres.atmosphere.altitude(p)) == pytest.approx(h_sensor, abs=1e-6)
    # explicit ground altitude overrides the channel's meta
    p2 = measurement_for(ch, SYSTEM, ground_altitude_msl=0.0)(SYSTEM, 0.0, y, None)
    assert float(p2[0]) == pytest.approx(_isa_closed_form(h_sensor), rel=1e-10)


RIGID_KINDS = [k for k in KINDS if k not in ("tether_force", "reel_speed", "control")]


@pytest.mark.parametrize("kind", RIGID_KINDS)
def test_jacobian_wrt_state_vs_finite_differences(kind):
    ch = _channel(kind, meta={"ground_altitude_msl": 100.0})
    m = measurement_for(ch, SYSTEM)
    f = jax.jit(lambda y: m(SYSTEM, 0.3, y, None))
    J = np.asarray(jax.jacfwd(f)(Y0))
    eps = 1e-6
    y0 = np.asarray(Y0)
    f_max = float(np.max(np.abs(np.asarray(f(y0)))))
    J_fd = np.stack(
        [
            (np.asarray(f(y0 + eps * e)) - np.asarray(f(y0 - eps * e))) / (2 * eps)
            for e in np.eye(13)
        ],
        axis=1,
    )
    scale = max(1.0, np.max(np.abs(J)))
    # truncation O(eps^2) plus round-off ~ 1e-16 |f| / eps (pressure: |f| ~ 1e5 Pa)
    np.testing.assert_allclose(J, J_fd, atol=1e-6 * scale + 1e-15 * f_max / eps)
    assert np.any(J != 0)


def test_time_offset_first_order_vs_shifted_simulation():
    """`dt` shifts the prediction by dt * dm/dt along the vector field: against the
    measurement at the simulated state at t + dt, error O(dt^2)."""
    ch = _channel("velocity_ned")
    m = measurement_for(ch, SYSTEM, free=["velocity_ned.dt"])
    assert "velocity_ned.dt" in m.parameter_refs(lambda r: r)
    m0 = measurement_for(ch, SYSTEM)
    t, dt = 0.7, 2e-3
    ts = jnp.concatenate([jnp.linspace(0.1, 0.6, N_TS - 2), jnp.array([t, t + dt])])
    ys = _sim(SYSTEM, Y0, ts).ys[-2:]
    exact = np.asarray(m0(SYSTEM, t + dt, ys[1], None))
    base = np.asarray(m0(SYSTEM, t, ys[0], None))
    shifted = eqx.tree_at(lambda x: x.dt, m, jnp.asarray(dt))
    approx = np.asarray(shifted(SYSTEM, t, ys[0], None))
    assert np.linalg.norm(exact - base) > 1e-3
    assert np.linalg.norm(approx - exact) < 0.02 * np.linalg.norm(exact - base)


def test_bias_scale_parameters_by_name():
    ch = _channel("angular_rate", name="gyro")
    m = measurement_for(ch, SYSTEM, scale_factor=True)
    refs = m.parameter_refs(lambda root: root["gyro"])
    assert list(refs) == ["gyro.bias[0]", "gyro.bias[1]", "gyro.bias[2]", "gyro.scale"]
    root = {"gyro": m}
    root = eqx.tree_at(refs["gyro.bias[1]"].where, root, jnp.array([0.0, 0.25, 0.0]))
    root = eqx.tree_at(refs["gyro.scale"].where, root, jnp.asarray(1.1))
    ideal = C_SENSOR.T @ np.asarray(Y0[10:13])
    np.testing.assert_allclose(
        root["gyro"](SYSTEM, 0.0, Y0, None), 1.1 * ideal + [0.0, 0.25, 0.0], rtol=1e-13
    )
    assert "gyro.dt" not in refs  # off unless asked for


def test_residuals_wrap_angles_and_quaternion_sign():
    eul = _model("euler321")
    r = eul.residual(
        jnp.array([np.pi - 0.01, 0.0, 0.0]), jnp.array([-np.pi + 0.01, 0, 0])
    )
    np.testing.assert_allclose(r, [-0.02, 0, 0], atol=1e-12)
    q = _model("attitude_quat")
    z = jnp.array([0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(q.residual(z, -z), 0.0, atol=1e-15)
    np.testing.assert_allclose(wrap_angle(jnp.array([3 * np.pi / 2])), [-np.pi / 2])
    pos = _model("position_ned")
    np.testing.assert_allclose(pos.residual(jnp.ones(3), jnp.zeros(3)), jnp.ones(3))


def test_control_and_output_measurements():
    from kitejax.physics._controls import ControlSchedule

    ctl = ControlSchedule(jnp.array([0.0, 1.0, 2.0]), jnp.array([0.0, 0.5, 0.5]),
                          jnp.array([0.0, 0.0, -0.2]))  # fmt: skip
    m = measurement_for(_channel("control", sensor=None), SYSTEM)
    np.testing.assert_allclose(m(SYSTEM, 1.5, Y0, ctl), ctl(1.5))
    np.testing.assert_allclose(m(SYSTEM, 1.5, Y0, None), [0.0, 0.0])
    out = measurement_for(_channel("output:omega_dot_body", d=3, sensor=None), SYSTEM)
    np.testing.assert_allclose(
        out(SYSTEM, 0.0, Y0, None), SYSTEM.outputs(0.0, Y0, None)["omega_dot_body"]
    )


def test_planar_system_outputs_and_errors():
    from kitejax.systems._planar import PlanarParachuteLoad

    planar = PlanarParachuteLoad(
        0.475, 0.1257, 0.1257, 93.204, 4.36, 2.13, 2.94, 2.94, -0.676, 1.08,
        r=0.762, rho=1.2256, g=G,
    )  # fmt: skip
    y = planar.initial_state(0.17)
    ch = Channel(
        "theta", "output:alpha_plus_beta", [0.0, 1.0], [0.0, 0.1], units=("rad",)
    )
    m = measurement_for(ch, planar)
    assert float(m(planar, 0.0, y, None)[0]) == pytest.approx(0.17)
    assert m.residual_kind() == "angles"
    with pytest.raises(
        ValueError, match=r"has no output\(s\) \['position_ned', 'quat'\]"
    ):
        measurement_for(_channel("position_ned"), planar)
    with pytest.raises(
        ValueError, match="output 'alpha' has 1 components, the channel has 2"
    ):
        measurement_for(_channel("output:alpha", d=2, sensor=None), planar)
    with pytest.raises(ValueError, match=r"no output\(s\) \['payload.omega_body'\]"):
        measurement_for(
            _channel("angular_rate", sensor=SensorPlacement(body="payload")), SYSTEM
        )


@pytest.fixture(scope="module")
def canopy(repo_root_module):
    from kitejax.config._system_file import load_system

    path = repo_root_module / "data/systems/canopy_payload.toml"
    if not path.is_file():
        pytest.skip("data/systems/canopy_payload.toml not present")
    return load_system(path)


@pytest.fixture(scope="module")
def repo_root_module():
    import pathlib

    return pathlib.Path(__file__).resolve().parents[2]


def test_canopy_system_provides_every_rigid_sensor(canopy):
    """Every rigid-body kind on the canopy-with-payload system equals its closed form
    from the state and the system's accelerations (lever arm and sensor rotation
    included)."""
    from kitejax.physics._frames import dcm_to_quat, dcm_to_seed_angles

    y = canopy.initial_state(
        (5.0, -3.0, -900.0),
        seed_angles=np.radians([20.0, 8.0, 30.0]),
        v_body=(6.0, 1.0, 0.5),
        omega_body=(0.1, -0.2, 0.3),
    )
    kinds = list(RIGID_KINDS)
    ms = [measurement_for(_channel(k, meta={"ground_altitude_msl": 100.0}), canopy)
          for k in kinds]  # fmt: skip
    # One compilation for the outputs and all the models.
    f, gots = eqx.filter_jit(
        lambda s, y: (s.vector_field(0.0, y, None), [m(s, 0.0, y, None) for m in ms])
    )(canopy, y)
    R = np.asarray(quat_to_dcm(y[3:7]))
    v, w, wd = np.asarray(y[7:10]), np.asarray(y[10:13]), np.asarray(f[10:13])
    # Acceleration of the lever-arm point from the state derivative (not from the
    # system's outputs), body axes: v' + w x v + w' x r + w x (w x r).
    a_P = (np.asarray(f[7:10]) + np.cross(w, v) + np.cross(wd, R_LEVER)
           + np.cross(w, np.cross(w, R_LEVER)))  # fmt: skip
    g_b = R.T @ np.array([0.0, 0.0, float(canopy.g)])
    h_s = 900.0 - (R @ R_LEVER)[2]
    Rs = R @ C_SENSOR
    expected = {
        "position_ned": np.asarray(y[:3]) + R @ R_LEVER,
        "velocity_ned": R @ (np.asarray(y[7:10]) + np.cross(w, R_LEVER)),
        "acceleration_ned": R @ a_P,
        "altitude": [h_s],
        "pressure": [_isa_closed_form(100.0 + h_s)],
        "angular_rate": C_SENSOR.T @ w,
        "specific_force": C_SENSOR.T @ (a_P - g_b),
        "attitude_quat": np.asarray(dcm_to_quat(Rs)),
        "seed_angles": np.asarray(jnp.stack(dcm_to_seed_angles(Rs))),
    }
    for kind, got in zip(kinds, gots, strict=True):
        got = np.asarray(got)
        if kind == "euler321":
            np.testing.assert_allclose(np.asarray(euler321_to_dcm(*got)), Rs, atol=1e-12)
            continue
        if kind == "attitude_quat":
            got = got * np.sign(got[0] * expected[kind][0])
        np.testing.assert_allclose(got, expected[kind], rtol=1e-12, atol=1e-10,
                                   err_msg=kind)  # fmt: skip


@pytest.mark.slow
def test_canopy_imu_specific_force_vs_second_differences(canopy):
    """On the real canopy system (apparent masses, aerodynamics): the accelerometer
    model at a lever arm against the second derivative of the simulated IMU position,
    which checks the system's `accel_body`/`omega_dot_body` outputs too."""
    y0 = canopy.initial_state(
        (0.0, 0.0, -1000.0),
        seed_angles=np.radians([20.0, 8.0, 0.0]),
        v_body=(6.0, 1.0, 0.5),
        omega_body=(0.1, -0.2, 0.3),
    )
    h = 1e-3
    ts = np.sort((np.linspace(0.5, 8.0, 9)[:, None] + h * np.arange(-2, 3)).ravel())
    traj = simulate(canopy, y0, 0.0, 9.0, ts=jnp.asarray(ts), rtol=1e-12, atol=1e-12)
    ys = traj.ys.reshape(9, 5, 13)
    R = jax.vmap(jax.vmap(quat_to_dcm))(ys[..., 3:7])
    p = np.asarray(ys[..., :3] + R @ R_LEVER)
    _, d2 = _fd(p, h)
    Rc = np.asarray(R[:, 2])
    g = float(canopy.g)
    f_expected = np.einsum("ji,nkj,nk->ni", C_SENSOR, Rc, d2 - np.array([0.0, 0.0, g]))
    m = measurement_for(_channel("specific_force"), canopy)
    f = jax.vmap(lambda t, y: m(canopy, t, y, None))(
        traj.ts.reshape(9, 5)[:, 2], ys[:, 2]
    )
    np.testing.assert_allclose(np.asarray(f), f_expected, atol=1e-4)
