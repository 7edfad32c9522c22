"""The initial state in a fit: the attitude as a rotation from the start attitude
(`y0.attitude[i]`), raw quaternion entries refused, the whole initial state freed at
once, and the start compared with the log's first GNSS samples."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kitejax.cli._fit import _y0_from_log
from kitejax.config._system_file import load_system
from kitejax.identify._fit import FitRecord, FitWarning, fit
from kitejax.identify._measurement import measurement_for
from kitejax.identify._parameters import initial_state_names, resolve_parameters
from kitejax.identify._records import initial_state_warnings, prepare_records
from kitejax.identify._report import fit_summary, format_table
from kitejax.logs._channel_map import load_log
from kitejax.physics._frames import quat_from_rotation_vector, quat_multiply

ROOT = pathlib.Path(__file__).resolve().parents[2]
DROP = ROOT / "data" / "virtual" / "axisym_drop"
SYSTEM = load_system(DROP / "system.toml")
TRUTH_Y0 = np.array(
    [0.0, 0.0, -600.0, 0.6984011233337104, 0.11061587104123716, -0.6984011233337104,
     -0.11061587104123716, 3.200595396332906, 5.035492936046341, -1.4, 0.0, 0.0, 0.0]
)  # fmt: skip


@pytest.mark.parametrize(
    "phi", [[0.0, 0.0, 0.0], [1e-6, -2e-6, 5e-7], [0.3, -0.2, 0.1], [2.0, 1.0, -2.5]]
)
def test_rotation_vector_quaternion_against_scipy_and_its_gradient(phi):
    phi = np.array(phi)
    q = np.asarray(quat_from_rotation_vector(jnp.asarray(phi)))
    x, y, z, w = Rotation.from_rotvec(phi).as_quat()  # scalar last
    np.testing.assert_allclose(q, [w, x, y, z], rtol=1e-14, atol=1e-15)
    J = np.asarray(jax.jacfwd(quat_from_rotation_vector)(jnp.asarray(phi)))
    assert np.all(np.isfinite(J))
    h = 1e-6
    fd = np.stack(
        [
            (
                np.asarray(quat_from_rotation_vector(jnp.asarray(phi + h * e)))
                - np.asarray(quat_from_rotation_vector(jnp.asarray(phi - h * e)))
            )
            / (2 * h)
            for e in np.eye(3)
        ],
        axis=1,
    )
    np.testing.assert_allclose(J, fd, atol=1e-9)


def test_raw_quaternion_entries_are_refused_with_a_pointer_to_the_attitude():
    rec = [None]
    for name in ("y0.q1", "y0[3]", "y0.q0"):
        with pytest.raises(
            ValueError, match=r"free the initial attitude as 'y0.attitude"
        ):
            resolve_parameters(SYSTEM, rec, [name])
    with pytest.raises(ValueError, match=r"the axes are y0.attitude\[0..2\]"):
        resolve_parameters(SYSTEM, rec, ["y0.attitude[3]"])
    out = resolve_parameters(SYSTEM, rec, ["y0.attitude[2]", "y0.q"])
    assert [(kind, ref) for _, kind, _, ref, _ in out] == [("attitude", 2), ("y0", 11)]
    assert initial_state_names(SYSTEM) == [
        "y0.x_N", "y0.y_E", "y0.z_D", "y0.attitude[0]", "y0.attitude[1]",
        "y0.attitude[2]", "y0.u", "y0.v", "y0.w", "y0.p", "y0.q", "y0.r",
    ]  # fmt: skip


def test_start_from_the_first_gnss_samples_and_a_warning_when_far_from_them():
    log = load_log(DROP)
    y0 = _y0_from_log(SYSTEM, log)  # the CLI's start when the file gives none
    pos = log["gnss_pos"]
    first = pos.values[np.flatnonzero(pos.valid.all(axis=1))[0]]
    np.testing.assert_allclose(y0[:3], first)
    rs = prepare_records(SYSTEM, [FitRecord(log, TRUTH_Y0)])
    assert initial_state_warnings(SYSTEM, rs) == []
    far = TRUTH_Y0.copy()
    far[:3] += [6.0, -4.0, 2.0]
    rs = prepare_records(SYSTEM, [FitRecord(log, far)])
    (msg,) = initial_state_warnings(SYSTEM, rs)
    assert msg.startswith("record 0: the initial position is 7.") and "'gnss_pos'" in msg
    assert msg.endswith("check y0 or free_initial=True")
    meas = measurement_for(pos, SYSTEM)  # the check uses the channel's own model
    assert np.asarray(meas(SYSTEM, 0.0, jnp.asarray(far), None)).shape == (3,)


@pytest.fixture(scope="module")
def attitude_fit():
    """The first 8 s of the axisymmetric drop, the start attitude 10 deg off about
    body y and z; free: the initial attitude and the IMU biases (an accelerometer bias
    along the axis would otherwise pass for a swing angle)."""
    log = load_log(DROP).restrict(0.0, 8.0)
    offset = np.radians(10.0) * np.array([0.0, 0.6, 0.8])
    y0 = TRUTH_Y0.copy()
    y0[3:7] = np.asarray(quat_multiply(y0[3:7], quat_from_rotation_vector(offset)))
    free = ["y0.attitude[0]", "y0.attitude[1]", "y0.attitude[2]"]
    free += [f"{s}.bias[{i}]" for s in ("gyro", "accel") for i in range(3)]
    # the body velocity is the true one, so the start's NED velocity is off too
    with pytest.warns(FitWarning, match="the initial velocity is 1.0"):
        res = fit(SYSTEM, FitRecord(log, y0), free)
    return res, offset


@pytest.mark.slow
def test_attitude_parameter_gradient_and_recovery_of_a_10_degree_offset(attitude_fit):
    from kitejax.identify._problem import _LSQFn
    from kitejax.identify._solver import _jacobian_jit, _residual_jit

    res, offset = attitude_fit
    # Jacobian columns of the attitude against central differences at the start
    # (rotation 0: the exponential map's special point).
    lsq, w = _LSQFn(res.extra["problem"]), res.extra["weights"]
    theta = jnp.zeros(len(res.names))
    J = np.asarray(_jacobian_jit(lsq, theta, w))
    h = 1e-6
    for i in range(3):
        e = h * np.eye(theta.shape[0])[i]
        fd = (
            np.asarray(_residual_jit(lsq, theta + e, w))
            - np.asarray(_residual_jit(lsq, theta - e, w))
        ) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, atol=1e-4 * np.max(np.abs(fd)))
    assert res.converged, res.message
    err_deg = np.degrees(res.values[:3] + offset)
    assert np.all(np.abs(err_deg) < 0.75), err_deg
    table = format_table(res)
    assert "y0.attitude[1] deg" in table
    p = fit_summary(res)["parameters"][1]
    assert p["value_deg"] == pytest.approx(np.degrees(res.values[1]))


def test_cli_free_initial_flag():
    from kitejax.cli._main import _build_parser

    args = _build_parser().parse_args(
        ["fit", str(DROP), "--system", "s.toml", "--free-initial"]
    )
    assert args.free_initial is True and args.free is None
