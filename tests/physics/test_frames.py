"""Frames: quaternions, DCMs, Euler and seed angles (property tests with hypothesis)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kitejax.physics._frames import (
    dcm_to_euler321,
    dcm_to_quat,
    dcm_to_seed_angles,
    euler321_from_quat,
    euler321_to_dcm,
    quat_conjugate,
    quat_from_euler321,
    quat_from_seed_angles,
    quat_kinematics,
    quat_multiply,
    quat_normalise,
    quat_rotate,
    quat_rotate_inverse,
    quat_to_dcm,
    seed_angle_rates,
    seed_angles_from_quat,
    seed_angles_to_dcm,
    skew,
)

SETTINGS = settings(max_examples=30, deadline=None)

# Compiled once per module: hypothesis calls them many times.
j_quat_to_dcm = jax.jit(quat_to_dcm)
j_dcm_to_quat = jax.jit(dcm_to_quat)
j_mul = jax.jit(quat_multiply)
j_e2d = jax.jit(euler321_to_dcm)
j_d2e = jax.jit(dcm_to_euler321)
j_qfe = jax.jit(quat_from_euler321)
j_efq = jax.jit(euler321_from_quat)
j_s2d = jax.jit(seed_angles_to_dcm)
j_d2s = jax.jit(dcm_to_seed_angles)
j_qfs = jax.jit(quat_from_seed_angles)
j_sfq = jax.jit(seed_angles_from_quat)
j_kin = jax.jit(quat_kinematics)
j_skew = jax.jit(skew)
j_jac_d2q = jax.jit(jax.jacfwd(dcm_to_quat))
j_dcm_rate = jax.jit(lambda q, qd: jax.jvp(quat_to_dcm, (q,), (qd,))[1])
j_seed_rates_from_quat = jax.jit(
    lambda q, qd: jax.jvp(lambda qq: jnp.stack(seed_angles_from_quat(qq)), (q,), (qd,))[1]
)
j_seed_rates = jax.jit(seed_angle_rates)
j_rot = jax.jit(quat_rotate)
j_rot_inv = jax.jit(quat_rotate_inverse)
j_conj = jax.jit(quat_conjugate)

finite = st.floats(-1.0, 1.0, allow_nan=False)
quats = st.tuples(finite, finite, finite, finite).filter(
    lambda t: np.linalg.norm(t) > 1e-2
)
vec3 = st.tuples(
    st.floats(-5.0, 5.0, allow_nan=False),
    st.floats(-5.0, 5.0, allow_nan=False),
    st.floats(-5.0, 5.0, allow_nan=False),
)
yaw_s = st.floats(-3.1, 3.1)
roll_s = st.floats(-3.1, 3.1)
pitch_s = st.floats(-1.55, 1.55)


def unit(t):
    q = np.asarray(t, dtype=float)
    return q / np.linalg.norm(q)


def same_rotation(q1, q2, tol=1e-10):
    q1, q2 = np.asarray(q1), np.asarray(q2)
    return min(np.linalg.norm(q1 - q2), np.linalg.norm(q1 + q2)) < tol


@given(vec3, vec3)
@SETTINGS
def test_skew_is_cross(a, b):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(j_skew(a) @ b, np.cross(a, b), atol=1e-12)


@given(quats)
@SETTINGS
def test_dcm_orthonormal_det_one_and_matches_scipy(t):
    q = unit(t)
    R = np.asarray(j_quat_to_dcm(q))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    # scipy uses scalar-last [x, y, z, w] with the same active (body -> NED) meaning.
    R_ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


@given(quats)
@SETTINGS
def test_dcm_of_nonunit_quaternion_is_that_of_normalised(t):
    q = np.asarray(t, dtype=float) * 1.3
    np.testing.assert_allclose(j_quat_to_dcm(q), j_quat_to_dcm(unit(t)), atol=1e-12)


@given(quats, quats)
@SETTINGS
def test_composition(t1, t2):
    q1, q2 = unit(t1), unit(t2)
    np.testing.assert_allclose(
        j_quat_to_dcm(j_mul(q1, q2)),
        np.asarray(j_quat_to_dcm(q1)) @ np.asarray(j_quat_to_dcm(q2)),
        atol=1e-12,
    )


@given(quats, vec3)
@SETTINGS
def test_rotate_conjugate_and_inverse(t, v):
    q = unit(t)
    v = np.asarray(v)
    w = j_rot(q, v)
    np.testing.assert_allclose(j_rot_inv(q, w), v, atol=1e-12)
    np.testing.assert_allclose(j_rot(j_conj(q), w), v, atol=1e-12)
    qv = np.concatenate([[0.0], v])
    # q ⊗ [0, v] ⊗ q* = [0, R v]
    np.testing.assert_allclose(
        j_mul(j_mul(q, qv), j_conj(q)), np.concatenate([[0.0], w]), atol=1e-12
    )


@given(quats)
@SETTINGS
def test_dcm_to_quat_round_trip(t):
    q = unit(t)
    q_back = np.asarray(j_dcm_to_quat(j_quat_to_dcm(q)))
    assert q_back[0] >= 0.0
    assert same_rotation(q_back, q)
    assert abs(np.linalg.norm(q_back) - 1.0) < 1e-12


@pytest.mark.parametrize(
    "q",
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],  # 180 deg turns: trace = -1, Shepperd picks x, y or z
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.6, 0.0, 0.8],
        [1e-9, 0.0, np.sqrt(0.5), np.sqrt(0.5)],
    ],
)
def test_dcm_to_quat_near_half_turns(q):
    q = unit(q)
    q_back = np.asarray(j_dcm_to_quat(j_quat_to_dcm(q)))
    assert same_rotation(q_back, q)
    assert np.all(np.isfinite(j_jac_d2q(j_quat_to_dcm(q))))


@given(yaw_s, pitch_s, roll_s)
@SETTINGS
def test_euler321_matches_scipy_and_round_trips(yaw, pitch, roll):
    R = np.asarray(j_e2d(yaw, pitch, roll))
    R_ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    np.testing.assert_allclose(j_d2e(R), [yaw, pitch, roll], atol=1e-9)
    q = np.asarray(j_qfe(yaw, pitch, roll))
    np.testing.assert_allclose(j_quat_to_dcm(q), R, atol=1e-12)
    np.testing.assert_allclose(j_efq(q), [yaw, pitch, roll], atol=1e-9)


@given(quats)
@SETTINGS
def test_quat_to_euler_to_quat(t):
    q = unit(t)
    angles = j_efq(q)
    # near gimbal lock the angles are ill-conditioned: rounding in them grows as
    # eps / cos(pitch) (exact lock: test_euler_gimbal_lock_reconstructs_rotation)
    tol = max(1e-10, 1e-14 / max(abs(float(np.cos(angles[1]))), 1e-300))
    assert same_rotation(j_qfe(*angles), q, tol)


@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_euler_gimbal_lock_reconstructs_rotation(pitch):
    R = j_e2d(0.7, pitch, -0.4)
    angles = j_d2e(R)
    assert np.all(np.isfinite(np.asarray(angles)))
    assert float(angles[2]) == 0.0
    np.testing.assert_allclose(j_e2d(*angles), R, atol=1e-7)


def test_hanging_canopy_points_down():
    R = np.asarray(j_s2d(0.0, 0.0, 0.0))
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-15)
    q = j_qfs(0.0, 0.0, 0.0)
    np.testing.assert_allclose(j_rot(q, jnp.array([1.0, 0, 0])), [0, 0, 1], atol=1e-15)
    # Heading phi yaws the glide-plane axis y_body (A's y axis, East at phi = 0).
    phi = 0.6
    R = np.asarray(j_s2d(0.0, 0.0, phi))
    np.testing.assert_allclose(
        R @ [0, 1.0, 0], [-np.sin(phi), np.cos(phi), 0], atol=1e-15
    )
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 0, 1.0], atol=1e-15)


def test_theta_swings_axis_in_glide_plane():
    # theta (roll of A about its x = -z_body axis) tilts the canopy axis within the
    # body's x-y plane: the glide plane's normal z_body stays horizontal.
    theta = 0.3
    R = np.asarray(j_s2d(theta, 0.0, 0.0))
    np.testing.assert_allclose(R @ [0, 0, 1.0], [-1.0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(
        R @ [1.0, 0, 0], [0, -np.sin(theta), np.cos(theta)], atol=1e-15
    )


def seed_direction_cosines(theta, gamma, phi):
    """The paper's a_ij as printed, with its misprints corrected
    (docs/model/frames.md)."""
    ct, stt = np.cos(theta), np.sin(theta)
    cg, sg = np.cos(gamma), np.sin(gamma)
    cp, sp = np.cos(phi), np.sin(phi)
    a11 = cg * cp  # printed as "a_12"
    a12 = stt * sg * cp - ct * sp
    a13 = ct * sg * cp + stt * sp
    a21 = cg * sp  # missing from the print
    a22 = stt * sg * sp + ct * cp
    a23 = ct * sg * sp - stt * cp
    a31, a32, a33 = -sg, stt * cg, ct * cg
    return np.array([[a11, a12, a13], [a21, a22, a23], [a31, a32, a33]])


@given(roll_s, pitch_s, yaw_s)
@SETTINGS
def test_seed_direction_cosines(theta, gamma, phi):
    R = np.asarray(j_s2d(theta, gamma, phi))
    # Columns of a_ij are the auxiliary axes (-z, y, x) of the body in NED.
    A = seed_direction_cosines(theta, gamma, phi)
    np.testing.assert_allclose(R[:, 0], A[:, 2], atol=1e-12)  # x_body = A's z
    np.testing.assert_allclose(R[:, 1], A[:, 1], atol=1e-12)
    np.testing.assert_allclose(R[:, 2], -A[:, 0], atol=1e-12)
    assert abs(np.linalg.det(R) - 1.0) < 1e-12


@given(roll_s, pitch_s, yaw_s)
@SETTINGS
def test_seed_angles_round_trips(theta, gamma, phi):
    R = np.asarray(j_s2d(theta, gamma, phi))
    np.testing.assert_allclose(j_d2s(R), [theta, gamma, phi], atol=1e-9)
    q = np.asarray(j_qfs(theta, gamma, phi))
    assert q[0] >= 0.0
    np.testing.assert_allclose(j_quat_to_dcm(q), R, atol=1e-12)
    np.testing.assert_allclose(j_sfq(q), [theta, gamma, phi], atol=1e-9)


@given(quats, vec3)
@SETTINGS
def test_kinematics_matches_finite_rotation(t, w):
    # Over a step h with constant body rate, q(t + h) = q ⊗ exp(0.5 h [0, w]).
    q = unit(t)
    w = np.asarray(w)
    h = 1e-6
    rot = Rotation.from_rotvec(w * h).as_quat()  # [x, y, z, w]
    dq = np.array([rot[3], rot[0], rot[1], rot[2]])
    fwd = np.asarray(j_mul(q, dq))
    rot = Rotation.from_rotvec(-w * h).as_quat()
    bwd = np.asarray(j_mul(q, np.array([rot[3], rot[0], rot[1], rot[2]])))
    fd = (fwd - bwd) / (2 * h)
    np.testing.assert_allclose(j_kin(q, w), fd, atol=1e-7)
    # And R' = R S(w) for the DCM.
    R = np.asarray(j_quat_to_dcm(q))
    Rdot = j_dcm_rate(jnp.asarray(q), j_kin(q, w))
    np.testing.assert_allclose(Rdot, R @ np.asarray(skew(w)), atol=1e-10)


def test_kinematics_norm_stabilisation():
    q = np.array([1.2, 0.0, 0.0, 0.0])
    w = np.array([0.3, -0.2, 0.5])
    # d|q|^2/dt = 2 q . q' = -2 k (|q|^2 - 1) |q|^2 (the rotation part is orthogonal to q)
    qd = np.asarray(quat_kinematics(q, w, k_stab=2.0))
    n2 = q @ q
    np.testing.assert_allclose(2 * q @ qd, -2 * 2.0 * (n2 - 1) * n2, rtol=1e-12)
    assert abs(q @ np.asarray(quat_kinematics(q, w))) < 1e-14


@given(roll_s, st.floats(-1.4, 1.4), yaw_s, vec3)
@SETTINGS
def test_seed_angle_rates_vs_quaternion_kinematics(theta, gamma, phi, w):
    q = j_qfs(theta, gamma, phi)
    qd = j_kin(q, jnp.asarray(w))
    rates = j_seed_rates_from_quat(q, qd)
    np.testing.assert_allclose(
        j_seed_rates(theta, gamma, jnp.asarray(w)), rates, atol=1e-8
    )


def test_normalise_and_conjugate():
    q = jnp.array([2.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(quat_normalise(q), [1.0, 0, 0, 0])
    np.testing.assert_allclose(
        quat_conjugate(jnp.array([1.0, 2, 3, 4])), [1.0, -2, -3, -4]
    )


_COMPILED = {}


def compiled(f):
    """(jit f, jit jacfwd f, jit jacrev f), compiled once per function."""
    if f not in _COMPILED:
        _COMPILED[f] = (jax.jit(f), jax.jit(jax.jacfwd(f)), jax.jit(jax.jacrev(f)))
    return _COMPILED[f]


def fd_jacobian(f, x, h=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def seed_quat(a):
    return quat_from_seed_angles(a[0], a[1], a[2])


def seed_round_trip(a):
    return jnp.stack(dcm_to_seed_angles(seed_angles_to_dcm(a[0], a[1], a[2])))


def dcm_to_quat_flat(r):
    return dcm_to_quat(r.reshape(3, 3))


@pytest.mark.parametrize(
    "f, x",
    [
        (seed_quat, np.array([0.2, -0.3, 1.1])),
        (seed_round_trip, np.array([0.2, -0.3, 1.1])),
        (dcm_to_quat_flat, np.asarray(euler321_to_dcm(0.4, 0.2, -2.9)).ravel()),
        (dcm_to_quat_flat, np.asarray(euler321_to_dcm(0.4, 0.2, 0.3)).ravel()),
    ],
)
def test_gradients_of_conversions_vs_finite_differences(f, x):
    jf, jfwd, jrev = compiled(f)
    fd = fd_jacobian(jf, x)
    np.testing.assert_allclose(jfwd(x), fd, atol=1e-8)
    if f is not dcm_to_quat_flat:  # its reverse mode (slow to compile): slow test
        np.testing.assert_allclose(jrev(x), fd, atol=1e-8)


@pytest.mark.slow
def test_dcm_to_quat_reverse_mode():
    jf, _, jrev = compiled(dcm_to_quat_flat)
    for x in (
        np.asarray(euler321_to_dcm(0.4, 0.2, -2.9)).ravel(),
        np.asarray(euler321_to_dcm(0.4, 0.2, 0.3)).ravel(),
    ):
        np.testing.assert_allclose(jrev(x), fd_jacobian(jf, x), atol=1e-8)
