"""Frames and attitude: quaternions, direction cosine matrices, Euler angles and the
paper's angles.

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

Conventions (docs/model/frames.md):

- The inertial frame E is North-East-Down (NED).
- Quaternions are scalar-first `[w, x, y, z]`, Hamilton product. The attitude
  quaternion `q` of a body rotates body components into NED components:
  `v_ned = R(q) @ v_body` with `R = quat_to_dcm(q)`, and `q1 ⊗ q2` composes as
  `R(q1 ⊗ q2) = R(q1) @ R(q2)`.
- Standard 3-2-1 (yaw-pitch-roll) Euler angles: `R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`.
- The paper's angles theta (swing in the glide plane), gamma (lateral swing), phi
  (heading) are the 3-2-1 Euler angles of the auxiliary frame `A = (-z, y, x)` of the
  body relative to NED, with phi = yaw, gamma = pitch, theta = roll. With
  `P = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]` (body components -> A components),
  `R_body = R_A @ P` where `R_A = euler321_to_dcm(phi, gamma, theta)` is the paper's
  matrix of direction cosines `a_ij` (its printed first row `a_12 = cos(gamma) cos(phi)`
  is `a_11`, and `a_21 = cos(gamma) sin(phi)` is missing from the print). All angles
  zero is a canopy hanging straight above its koush: body `x` along NED down.
  (The paper's position equations (5) pair `V_oz` with `+a_i1`; with the right-handed
  body frame of docs/model/frames.md the auxiliary `x` axis is `-z`, so NED components are
  `a_i1 (-v_z) + a_i2 v_y + a_i3 v_x`: we follow the model pages, the paper's sign of `z`
  there is another of its print slips or a left-handed convention.)

Every function handles one example (use `jax.vmap` for batches) and is differentiable.
"""

import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, ArrayLike, Float, Mat3, Quat, Scalar, Vec3
from ._vec import components, cross3

__all__ = [
    "dcm_to_euler321",
    "dcm_to_quat",
    "dcm_to_seed_angles",
    "euler321_from_quat",
    "euler321_to_dcm",
    "quat_conjugate",
    "quat_from_euler321",
    "quat_from_rotation_vector",
    "quat_from_seed_angles",
    "quat_kinematics",
    "quat_multiply",
    "quat_normalise",
    "quat_rotate",
    "quat_rotate_inverse",
    "quat_to_dcm",
    "seed_angle_rates",
    "seed_angles_from_quat",
    "seed_angles_to_dcm",
    "skew",
]

# Module-level constants are numpy float64, not jnp arrays: a jnp constant made at
# import time takes the precision in force *then* (float32 if the caller switches on
# x64 after importing kitejax, as the CLI does), and would carry float32 rounding into
# every float64 computation afterwards.
# Body components -> components in the paper's auxiliary frame A = (-z, y, x).
_P_BODY_TO_AUX = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
# The same rotation as a quaternion: -90 deg about body y.
_Q_BODY_TO_AUX = np.array([np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0])


def skew(v: Float[ArrayLike, "3"]) -> Mat3:
    """Cross-product matrix.

    **Arguments:**

    - `v`: a 3-vector.

    **Returns:** the (3, 3) matrix `S(v)` with `S(v) @ b == cross(v, b)`.
    """
    v = jnp.asarray(v)
    z = jnp.zeros_like(v[0])
    return jnp.stack(
        [
            jnp.stack([z, -v[2], v[1]]),
            jnp.stack([v[2], z, -v[0]]),
            jnp.stack([-v[1], v[0], z]),
        ]
    )


def _scalar_vector(q):
    # `q[0], q[1:]` as one split (one concatenation in reverse mode).
    w, v = jnp.split(q, [1])
    return jnp.squeeze(w, 0), v


def quat_multiply(p: Float[ArrayLike, "4"], q: Float[ArrayLike, "4"]) -> Quat:
    """Hamilton product `p ⊗ q` of scalar-first quaternions.

    **Arguments:**

    - `p`, `q`: quaternions `[w, x, y, z]`.

    **Returns:** `p ⊗ q`, such that `quat_to_dcm(p ⊗ q) == quat_to_dcm(p) @
    quat_to_dcm(q)`.
    """
    p = jnp.asarray(p)
    q = jnp.asarray(q)
    pw, pv = _scalar_vector(p)
    qw, qv = _scalar_vector(q)
    w = pw * qw - jnp.dot(pv, qv)
    v = pw * qv + qw * pv + cross3(pv, qv)
    return jnp.concatenate([w[None], v])


def quat_from_rotation_vector(phi: Float[ArrayLike, "3"]) -> Quat:
    """Unit quaternion of the rotation by the angle `|phi|` about the axis `phi/|phi|`
    (the exponential map `[cos(|phi|/2), sin(|phi|/2) phi/|phi|]`).

    Smooth at `phi = 0` (derivatives included): below `|phi| = 1e-4` the series to
    fourth order is used, whose truncation error (< 1e-20) is below rounding.

    **Arguments:**

    - `phi`: rotation vector (rad).

    **Returns:** the quaternion `[w, x, y, z]`.
    """
    phi = jnp.asarray(phi)
    t2 = jnp.dot(phi, phi)
    small = t2 < 1e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))  # the double-where: no NaN tangent at 0
    w = jnp.where(small, 1.0 - t2 / 8.0 + t2**2 / 384.0, jnp.cos(0.5 * t))
    s = jnp.where(small, 0.5 - t2 / 48.0 + t2**2 / 3840.0, jnp.sin(0.5 * t) / t)
    return jnp.concatenate([w[None], s * phi])


def quat_conjugate(q: Float[ArrayLike, "4"]) -> Quat:
    """Conjugate `[w, -x, -y, -z]` (the inverse rotation for a unit quaternion).

    **Arguments:**

    - `q`: quaternion `[w, x, y, z]`.

    **Returns:** the conjugate quaternion.
    """
    q = jnp.asarray(q)
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalise(q: Float[ArrayLike, "4"]) -> Quat:
    """Unit quaternion in the direction of `q`.

    **Arguments:**

    - `q`: a nonzero quaternion.

    **Returns:** `q / |q|`.
    """
    q = jnp.asarray(q)
    return q / jnp.linalg.norm(q)


def quat_to_dcm(q: Float[ArrayLike, "4"]) -> Mat3:
    """Direction cosine matrix of a quaternion: `v_ned = R @ v_body`.

    The homogeneous form `R = I + 2 (w S(v) + S(v)^2) / |q|^2` is used, so that `R` is
    exactly orthonormal even when an integrated quaternion has drifted slightly off unit
    norm (it then represents the rotation of `q / |q|`).

    **Arguments:**

    - `q`: attitude quaternion `[w, x, y, z]` (body -> NED).

    **Returns:** the (3, 3) rotation matrix mapping body components to NED components.
    """
    q = jnp.asarray(q)
    w, x, y, z = components(q)
    s = 2.0 / jnp.dot(q, q)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return jnp.stack(
        [
            jnp.stack([1.0 - s * (yy + zz), s * (xy - wz), s * (xz + wy)]),
            jnp.stack([s * (xy + wz), 1.0 - s * (xx + zz), s * (yz - wx)]),
            jnp.stack([s * (xz - wy), s * (yz + wx), 1.0 - s * (xx + yy)]),
        ]
    )


def quat_rotate(q: Float[ArrayLike, "4"], v: Float[ArrayLike, "3"]) -> Vec3:
    """Body components -> NED components: `quat_to_dcm(q) @ v`.

    **Arguments:**

    - `q`: attitude quaternion (body -> NED).
    - `v`: a vector in body components.

    **Returns:** the same vector in NED components.
    """
    return quat_to_dcm(q) @ jnp.asarray(v)


def quat_rotate_inverse(q: Float[ArrayLike, "4"], v: Float[ArrayLike, "3"]) -> Vec3:
    """NED components -> body components: `quat_to_dcm(q).T @ v`.

    **Arguments:**

    - `q`: attitude quaternion (body -> NED).
    - `v`: a vector in NED components.

    **Returns:** the same vector in body components.
    """
    return quat_to_dcm(q).T @ jnp.asarray(v)


def _safe_sqrt(x):
    # sqrt with a finite derivative everywhere: where x is ~0 the branch's value is
    # replaced (double-where) so that the unused branch's infinite slope never reaches
    # the gradient.
    ok = x > 1e-300
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def dcm_to_quat(R: Float[ArrayLike, "3 3"]) -> Quat:
    """Quaternion of a rotation matrix (Shepperd's method), with `w >= 0`.

    Shepperd's method computes the quaternion from whichever of `w^2, x^2, y^2, z^2`
    is largest, so no division by a small number occurs for any rotation.

    **Arguments:**

    - `R`: a rotation matrix (body -> NED).

    **Returns:** the unit quaternion `q` with `quat_to_dcm(q) == R` and `q[0] >= 0`.
    """
    R = jnp.asarray(R)
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    tr = r00 + r11 + r22
    a = R[2, 1] - R[1, 2]
    b = R[0, 2] - R[2, 0]
    c = R[1, 0] - R[0, 1]
    e = R[0, 1] + R[1, 0]
    f = R[0, 2] + R[2, 0]
    g = R[1, 2] + R[2, 1]

    def pivot(d):
        # 4 |component| of the pivot component; >= 1 when it is the largest one, so
        # the clamp only guards the branches that are not selected.
        return 2.0 * jnp.sqrt(jnp.maximum(1.0 + 2.0 * d - tr, 0.25))

    s0, s1, s2, s3 = pivot(tr), pivot(r00), pivot(r11), pivot(r22)
    q0 = jnp.stack([0.25 * s0, a / s0, b / s0, c / s0])
    q1 = jnp.stack([a / s1, 0.25 * s1, e / s1, f / s1])
    q2 = jnp.stack([b / s2, e / s2, 0.25 * s2, g / s2])
    q3 = jnp.stack([c / s3, f / s3, g / s3, 0.25 * s3])
    use0 = (tr >= r00) & (tr >= r11) & (tr >= r22)
    use1 = (r00 >= r11) & (r00 >= r22)
    use2 = r11 >= r22
    q = jnp.where(use0, q0, jnp.where(use1, q1, jnp.where(use2, q2, q3)))
    q = jnp.where(q[0] < 0.0, -q, q)
    return q / jnp.linalg.norm(q)


def quat_kinematics(
    q: Float[ArrayLike, "4"], omega_body: Float[ArrayLike, "3"], k_stab: float = 0.0
) -> Quat:
    """Time derivative of the attitude quaternion.

    `q' = 0.5 q ⊗ [0, omega] - k_stab (|q|^2 - 1) q`. The second term (Baumgarte-style)
    drives `|q|` back to 1 under numerical integration without changing the exact
    solution (on which `|q| = 1`); `k_stab` is a rate (1/s), e.g. of the order of the
    fastest angular rate of the system.

    **Arguments:**

    - `q`: attitude quaternion (body -> NED).
    - `omega_body`: angular velocity in body components (rad/s).
    - `k_stab`: norm-stabilisation gain (1/s), default 0.

    **Returns:** `dq/dt`.
    """
    q = jnp.asarray(q)
    omega_body = jnp.asarray(omega_body)
    zero = jnp.zeros((1,), dtype=omega_body.dtype)
    qdot = 0.5 * quat_multiply(q, jnp.concatenate([zero, omega_body]))
    return qdot - k_stab * (jnp.dot(q, q) - 1.0) * q


def euler321_to_dcm(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> Mat3:
    """Rotation matrix `Rz(yaw) @ Ry(pitch) @ Rx(roll)` (body -> NED).

    **Arguments:**

    - `yaw`, `pitch`, `roll`: 3-2-1 Euler angles (rad).

    **Returns:** the (3, 3) matrix mapping body components to NED components.
    """
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    return jnp.stack(
        [
            jnp.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy]),
            jnp.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy]),
            jnp.stack([-sp, sr * cp, cr * cp]),
        ]
    )


def dcm_to_euler321(R: Float[ArrayLike, "3 3"]) -> tuple[Scalar, Scalar, Scalar]:
    """3-2-1 Euler angles of a rotation matrix.

    Pitch is in `[-pi/2, pi/2]`, yaw and roll in `(-pi, pi]`. At gimbal lock
    (`|pitch| = pi/2`, where only yaw -/+ roll is defined) roll is set to 0 and the
    whole rotation about the vertical is returned as yaw.

    **Arguments:**

    - `R`: a rotation matrix (body -> NED).

    **Returns:** `(yaw, pitch, roll)` in rad.
    """
    R = jnp.asarray(R)
    cp = _safe_sqrt(R[2, 1] ** 2 + R[2, 2] ** 2)
    pitch = jnp.arctan2(-R[2, 0], cp)
    locked = cp < 1e-10
    yaw_reg = jnp.arctan2(R[1, 0], R[0, 0])
    roll_reg = jnp.arctan2(R[2, 1], R[2, 2])
    # Gimbal lock, roll = 0: R = [[0, -sy, +-cy], [0, cy, +-sy], [-+1, 0, 0]].
    yaw_lock = jnp.arctan2(-R[0, 1], R[1, 1])
    yaw = jnp.where(locked, yaw_lock, yaw_reg)
    roll = jnp.where(locked, jnp.zeros_like(roll_reg), roll_reg)
    return yaw, pitch, roll


def quat_from_euler321(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> Quat:
    """Quaternion of 3-2-1 Euler angles, `qz(yaw) ⊗ qy(pitch) ⊗ qx(roll)`.

    **Arguments:**

    - `yaw`, `pitch`, `roll`: 3-2-1 Euler angles (rad).

    **Returns:** the unit quaternion (body -> NED); `w >= 0` for angles in the
    principal ranges.
    """
    cy, sy = jnp.cos(0.5 * jnp.asarray(yaw)), jnp.sin(0.5 * jnp.asarray(yaw))
    cp, sp = jnp.cos(0.5 * jnp.asarray(pitch)), jnp.sin(0.5 * jnp.asarray(pitch))
    cr, sr = jnp.cos(0.5 * jnp.asarray(roll)), jnp.sin(0.5 * jnp.asarray(roll))
    return jnp.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ]
    )


def euler321_from_quat(q: Float[ArrayLike, "4"]) -> tuple[Scalar, Scalar, Scalar]:
    """3-2-1 Euler angles of a quaternion (see [`dcm_to_euler321`][] for ranges).

    **Arguments:**

    - `q`: attitude quaternion (body -> NED).

    **Returns:** `(yaw, pitch, roll)` in rad.
    """
    return dcm_to_euler321(quat_to_dcm(q))


def seed_angles_to_dcm(theta: ArrayLike, gamma: ArrayLike, phi: ArrayLike) -> Mat3:
    """Body -> NED rotation matrix from the paper's angles.

    **Arguments:**

    - `theta`: swing in the glide plane (rad), the roll of the auxiliary frame.
    - `gamma`: lateral swing (rad), its pitch.
    - `phi`: heading (rad), its yaw.

    **Returns:** `R` with `v_ned = R @ v_body`; all angles zero gives body `x` along
    NED down.
    """
    return euler321_to_dcm(phi, gamma, theta) @ _P_BODY_TO_AUX


def dcm_to_seed_angles(R: Float[ArrayLike, "3 3"]) -> tuple[Scalar, Scalar, Scalar]:
    """The paper's angles of a body -> NED rotation matrix.

    Singular at `gamma = +-pi/2` (canopy axis horizontal, pointing along the glide
    plane's normal); there theta is set to 0 (see [`dcm_to_euler321`][]).

    **Arguments:**

    - `R`: body -> NED rotation matrix.

    **Returns:** `(theta, gamma, phi)` in rad; gamma in `[-pi/2, pi/2]`.
    """
    yaw, pitch, roll = dcm_to_euler321(jnp.asarray(R) @ _P_BODY_TO_AUX.T)
    return roll, pitch, yaw


def quat_from_seed_angles(theta: ArrayLike, gamma: ArrayLike, phi: ArrayLike) -> Quat:
    """Attitude quaternion (body -> NED) from the paper's angles.

    **Arguments:**

    - `theta`, `gamma`, `phi`: the paper's angles (rad), see [`seed_angles_to_dcm`][].

    **Returns:** the unit quaternion, sign chosen with `w >= 0`.
    """
    q = quat_multiply(quat_from_euler321(phi, gamma, theta), _Q_BODY_TO_AUX)
    return jnp.where(q[0] < 0.0, -q, q)


def seed_angles_from_quat(q: Float[ArrayLike, "4"]) -> tuple[Scalar, Scalar, Scalar]:
    """The paper's angles of an attitude quaternion.

    **Arguments:**

    - `q`: attitude quaternion (body -> NED).

    **Returns:** `(theta, gamma, phi)` in rad.
    """
    return dcm_to_seed_angles(quat_to_dcm(q))


def seed_angle_rates(
    theta: ArrayLike, gamma: ArrayLike, omega_body: Float[ArrayLike, "3"]
) -> Float[Array, "3"]:
    """Rates of the paper's angles from the body angular velocity.

    Derived here from the 3-2-1 kinematics of the auxiliary frame, whose angular
    velocity components are `(p, q, r) = (-omega_z, omega_y, omega_x)`:
    `theta' = p + (q sin(theta) + r cos(theta)) tan(gamma)`,
    `gamma' = q cos(theta) - r sin(theta)`,
    `phi' = (q sin(theta) + r cos(theta)) / cos(gamma)`.
    (The paper's printed eq. 3 differs in signs and drops the `omega_x` terms; the
    quaternion state never uses these rates, which are for output and checks.)

    **Arguments:**

    - `theta`, `gamma`: the paper's swing angles (rad); singular at `cos(gamma) = 0`.
    - `omega_body`: body angular velocity (rad/s).

    **Returns:** `[theta', gamma', phi']` (rad/s).
    """
    w = jnp.asarray(omega_body)
    p, q, r = -w[2], w[1], w[0]
    st, ct = jnp.sin(theta), jnp.cos(theta)
    u = q * st + r * ct
    return jnp.stack([p + u * jnp.tan(gamma), q * ct - r * st, u / jnp.cos(gamma)])
