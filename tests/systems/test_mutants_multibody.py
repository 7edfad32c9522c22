"""The tethered multi-body assembly against rigid-body kinematics and conservation laws.

Written to kill planted bugs the older tests missed (the velocity of a tether end
`v + w x r` reversed among them). Every expectation is computed here with numpy from
first principles: the velocity of a body point as the finite-difference rate of its
position under the body's rigid motion, and, for a free system of bodies and tethers
with no aerodynamic force, the rates of total momentum and angular momentum equal to
the gravity force and its moment.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj

G = 9.80665


def _dcm(q):
    """Body -> NED rotation of the scalar-first unit quaternion q."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _rodrigues(w, t):
    """exp(skew(w) t): the body's rotation over time t at constant body rate w."""
    a = np.linalg.norm(w) * t
    K = _skew(w / np.linalg.norm(w))
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _point_position(state, r, t):
    """Position (NED) at time t of body point r under the rigid motion with the
    state's constant body-axis velocity and rate: O moves along R0 v, R = R0 exp(W t)."""
    pos, q, v, w = state[:3], state[3:7], state[7:10], state[10:13]
    R0 = _dcm(q)
    return pos + R0 @ v * t + R0 @ _rodrigues(w, t) @ r


def _point_velocity_fd(state, r, h=1e-5):
    return (_point_position(state, r, h) - _point_position(state, r, -h)) / (2 * h)


def _body(m, r_c, inertia, prefix):
    return kj.Body(
        kj.MassProperties(m, r_c, inertia),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero(1.0, [0.0]),  # no aerodynamic force: a body in vacuum
        prefix=prefix,
        controlled=False,
    )


def _state(pos, quat, v, w):
    q = np.asarray(quat, float)
    return np.r_[pos, q / np.linalg.norm(q), v, w]


BODY_A = _state(
    [0.0, 0.0, -100.0], [0.9, 0.1, -0.3, 0.2], [3.0, -1.0, 2.0], [0.4, -0.7, 1.1]
)
BODY_B = _state(
    [6.0, 2.0, -97.0], [0.7, -0.2, 0.4, 0.5], [-1.0, 2.0, 0.5], [-0.6, 0.3, 0.8]
)
R_A = np.array([1.0, 0.5, -0.3])  # tether points on the bodies (body axes, m)
R_B = np.array([-0.4, 0.8, 0.6])
ANCHOR = np.array([2.0, -3.0, -90.0])


def test_tether_end_velocity_is_the_rate_of_the_end_position():
    """A damped elastic link from a ground point to a rotating body: its tension is
    EA eps + c_d eps' with eps' from the finite-difference rate of the distance as
    the body point moves rigidly. The damping is large, so the end velocity dominates."""
    EA, c_d, L0 = 2.0e4, 4.0e3, 9.0
    link = kj.Link(
        kj.ElasticLink(L0, EA, c_d), kj.GroundPoint(ANCHOR), kj.BodyPoint(0, R_A)
    )
    system = kj.TetheredBodies(
        [_body(5.0, [0.1, 0.0, 0.2], [2.0, 3.0, 4.0, 0.0, 0.0, 0.0], "")],
        [link],
        kj.ConstantDensity(1.2),
        None,
        G,
    )
    y = system.assemble_state([BODY_A])
    out = system.outputs(0.0, y, None)
    p_end = _point_position(BODY_A, R_A, 0.0)
    np.testing.assert_allclose(out["tether.end_b_ned"], p_end, rtol=1e-12)

    def dist(t):
        return np.linalg.norm(_point_position(BODY_A, R_A, t) - ANCHOR)

    h = 1e-5
    eps = dist(0.0) / L0 - 1.0
    eps_dot = (dist(h) - dist(-h)) / (2 * h) / L0
    assert abs(c_d * eps_dot) > 0.2 * EA * eps  # the velocity matters
    T = EA * eps + c_d * eps_dot
    assert T > 100.0  # far above the softplus width: T is the linear law
    np.testing.assert_allclose(out["tether.tension_a"], T, rtol=1e-7)


def test_thread_starts_with_the_velocities_of_its_end_points():
    """`assemble_state` lays a thread straight between its ends with node velocities
    interpolated between the end velocities: the last interior node of a thread from a
    ground point (at rest) to a rotating body point moves at (N - 1) / N of the
    point's velocity."""
    n = 4
    thread = kj.LumpedThread(9.0, 1.0e4, 0.02, n_segments=n)
    link = kj.Link(thread, kj.GroundPoint(ANCHOR), kj.BodyPoint(0, R_A))
    system = kj.TetheredBodies(
        [_body(5.0, [0.0, 0.0, 0.0], [2.0, 3.0, 4.0, 0.0, 0.0, 0.0], "")],
        [link],
        kj.ConstantDensity(1.2),
        None,
        G,
    )
    y = np.asarray(system.assemble_state([BODY_A]))
    nodes = y[13:]
    k = n - 1  # interior nodes
    P = nodes[: 3 * k].reshape(k, 3)
    V = nodes[3 * k :].reshape(k, 3)
    p_end = _point_position(BODY_A, R_A, 0.0)
    v_end = _point_velocity_fd(BODY_A, R_A)
    np.testing.assert_allclose(P[-1], ANCHOR + (n - 1) / n * (p_end - ANCHOR), rtol=1e-12)
    np.testing.assert_allclose(V[-1], (n - 1) / n * v_end, rtol=1e-8, atol=1e-9)


def _free_system():
    """Two bodies joined by a damped elastic link, a damped lumped thread with mass and
    a rigid link; no aerodynamic force, no wind: only gravity acts from outside."""
    bodies = [
        _body(5.0, [0.3, -0.1, 0.2], [2.0, 3.0, 4.0, 0.2, -0.1, 0.3], ""),
        _body(2.0, [-0.2, 0.1, 0.0], [0.5, 0.8, 0.6, 0.0, 0.05, 0.0], "b."),
    ]
    d0 = np.linalg.norm(
        _point_position(BODY_B, R_B, 0.0) - _point_position(BODY_A, R_A, 0.0)
    )
    links = [
        kj.Link(
            kj.ElasticLink(0.8 * d0, 3.0e3, 200.0),
            kj.BodyPoint(0, R_A),
            kj.BodyPoint(1, R_B),
            prefix="elastic.",
        ),
        kj.Link(
            kj.LumpedThread(0.9 * d0, 5.0e3, 0.05, c_d=150.0, n_segments=3),
            kj.BodyPoint(0, -R_A),
            kj.BodyPoint(1, -R_B),
            prefix="thread.",
        ),
        kj.Link(
            kj.RigidLink(d0),
            kj.BodyPoint(0, [0.0, 0.0, 0.0]),
            kj.BodyPoint(1, [0.0, 0.0, 0.0]),
            prefix="rigid.",
        ),
    ]
    return kj.TetheredBodies(bodies, links, kj.ConstantDensity(1.2), None, G), bodies


def _inertia_matrix(j):
    return np.array(
        [[j[0], -j[3], -j[4]], [-j[3], j[1], -j[5]], [-j[4], -j[5], j[2]]], dtype=float
    )


def _momentum_rates(system, bodies, y, rate):
    """Total linear and angular momentum rates (about the NED origin) of the bodies,
    the thread's nodes and its end masses, and the gravity force and moment, all from
    the state and its rate with numpy."""
    gvec = np.array([0.0, 0.0, G])
    dP = np.zeros(3)
    dH = np.zeros(3)
    F = np.zeros(3)
    Mo = np.zeros(3)
    acc_point = []
    for k, b in enumerate(bodies):
        s, ds = y[13 * k : 13 * k + 13], rate[13 * k : 13 * k + 13]
        pos, R = s[:3], _dcm(s[3:7])
        v, w = s[7:10], s[10:13]
        v_dot, w_dot = ds[7:10], ds[10:13]
        m = float(b.body.mass)
        rc = np.asarray(b.body.r_c)
        Jo = _inertia_matrix(np.asarray(b.body.inertia))
        Jc = Jo - m * (rc @ rc * np.eye(3) - np.outer(rc, rc))

        def acc(r, v=v, w=w, v_dot=v_dot, w_dot=w_dot, R=R):
            return R @ (
                v_dot + np.cross(w, v) + np.cross(w_dot, r) + np.cross(w, np.cross(w, r))
            )

        r_cm = pos + R @ rc
        a_cm = acc(rc)
        dP += m * a_cm
        dH += m * np.cross(r_cm, a_cm) + R @ (Jc @ w_dot + np.cross(w, Jc @ w))
        F += m * gvec
        Mo += m * np.cross(r_cm, gvec)
        acc_point.append((pos, R, acc))
    # the thread: interior nodes in the state, half-segment masses at the body ends
    lk = system.links[1]
    th = lk.tether
    n = th.n_segments
    l0 = float(th.L0) / n
    m_node = float(th.m_T0) * l0
    start = 13 * len(bodies) + system.links[0].tether.state_size()
    k = n - 1
    ys = y[start : start + 6 * k]
    rs = rate[start : start + 6 * k]
    X = ys[: 3 * k].reshape(k, 3)
    A = rs[3 * k :].reshape(k, 3)
    for x, a in zip(X, A, strict=True):
        dP += m_node * a
        dH += m_node * np.cross(x, a)
        F += m_node * gvec
        Mo += m_node * np.cross(x, gvec)
    for end in (lk.end_a, lk.end_b):
        pos, R, acc = acc_point[end.body]
        r = np.asarray(end.r)
        x, a = pos + R @ r, acc(r)
        dP += 0.5 * m_node * a
        dH += 0.5 * m_node * np.cross(x, a)
        F += 0.5 * m_node * gvec
        Mo += 0.5 * m_node * np.cross(x, gvec)
    return dP, dH, F, Mo


def test_free_system_momentum_and_angular_momentum_rates_are_those_of_gravity():
    """Tensions are internal forces: whatever the links do, the total momentum of the
    bodies and the thread changes only by gravity, and so does the total angular
    momentum (by the moment of gravity)."""
    system, bodies = _free_system()
    y = system.assemble_state([BODY_A, BODY_B])
    rate = np.asarray(system.vector_field(0.0, y, None))
    y = np.asarray(y)
    dP, dH, F, Mo = _momentum_rates(system, bodies, y, rate)
    out = system.outputs(0.0, jnp.asarray(y), None)
    # the links are working: internal forces far above the gravity of the system
    assert min(abs(float(out[p + "tension_a"])) for p in ("elastic.", "thread.")) > 50
    scale = float(np.linalg.norm(F))
    np.testing.assert_allclose(dP, F, atol=1e-8 * scale * 100)
    np.testing.assert_allclose(dH, Mo, atol=1e-8 * scale * 1000)


def test_imex_parts_sum_to_the_vector_field_with_a_moving_thread_end():
    """`vector_field_explicit + vector_field_implicit == vector_field`: the implicit
    part computes the thread's end velocities on its own, and with Kelvin-Voigt
    damping a wrong end velocity changes the tension."""
    thread = kj.LumpedThread(9.0, 1.0e4, 0.02, c_d=300.0, n_segments=3)
    link = kj.Link(thread, kj.GroundPoint(ANCHOR), kj.BodyPoint(0, R_A))
    system = kj.TetheredBodies(
        [_body(5.0, [0.1, 0.0, 0.2], [2.0, 3.0, 4.0, 0.0, 0.0, 0.0], "")],
        [link],
        kj.ConstantDensity(1.2),
        None,
        G,
    )
    y = system.assemble_state([BODY_A])
    # stretch the thread so that it is taut: move the interior nodes off the line
    y = y.at[13:16].add(jnp.array([0.3, -0.2, 0.1]))
    full = system.vector_field(0.0, y, None)
    split = system.vector_field_explicit(0.0, y, None) + system.vector_field_implicit(
        0.0, y, None
    )
    np.testing.assert_allclose(
        split, full, rtol=1e-10, atol=1e-9 * float(jnp.abs(full).max())
    )


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_mirror_rotation_reverses_the_end_velocity_term(sign):
    """Reversing the body rate about O reverses `w x r` only: the damping part of the
    tension of a link to a point on the axis of the velocity-free body changes sign."""
    EA, c_d, L0 = 2.0e4, 4.0e3, 9.0
    state = BODY_A.copy()
    state[7:10] = 0.0  # O at rest: the end velocity is R (w x r) alone
    state[10:13] = sign * BODY_A[10:13]
    link = kj.Link(
        kj.ElasticLink(L0, EA, c_d), kj.GroundPoint(ANCHOR), kj.BodyPoint(0, R_A)
    )
    system = kj.TetheredBodies(
        [_body(5.0, [0.0, 0.0, 0.0], [2.0, 3.0, 4.0, 0.0, 0.0, 0.0], "")],
        [link],
        kj.ConstantDensity(1.2),
        None,
        G,
    )
    y = system.assemble_state([state])
    T = float(system.outputs(0.0, y, None)["tether.tension_a"])
    p = _point_position(state, R_A, 0.0)
    e = (p - ANCHOR) / np.linalg.norm(p - ANCHOR)
    v_end = _dcm(state[3:7]) @ np.cross(state[10:13], R_A)
    eps = np.linalg.norm(p - ANCHOR) / L0 - 1.0
    np.testing.assert_allclose(T, EA * eps + c_d * (e @ v_end) / L0, rtol=1e-7)


def test_closed_form_inverse_of_a_dense_spd_matrix():
    from kitejax.systems._multibody import inv_spd6

    rng = np.random.default_rng(3)
    for _ in range(3):
        A = rng.standard_normal((6, 6))
        M = A @ A.T + 0.5 * np.eye(6)  # dense SPD, no zero entry
        Mi = np.asarray(inv_spd6(jnp.asarray(M)))
        np.testing.assert_allclose(Mi @ M, np.eye(6), atol=1e-10)
        np.testing.assert_allclose(Mi, Mi.T, atol=1e-10)


def _dcm_from_euler321(yaw, pitch, roll):
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


@pytest.mark.parametrize(
    "direction, hint",
    [
        ([1.0, 2.0, -0.5], [0.0, 0.0, -1.0]),
        ([0.3, -0.4, 0.8], [0.0, 0.0, -1.0]),
        ([0.2, 0.1, -3.0], [0.0, 0.0, -1.0]),  # nearly along the hint: fallback hint
        ([-1.0, 0.5, 0.2], [0.0, 1.0, 0.0]),
    ],
)
def test_euler321_along_points_the_body_x_axis_along_the_direction(direction, hint):
    angles = np.asarray(kj.euler321_along(direction, hint))
    R = _dcm_from_euler321(*angles)  # columns: the body axes in NED
    d = np.asarray(direction) / np.linalg.norm(direction)
    np.testing.assert_allclose(R[:, 0], d, atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    h = np.asarray(hint, float)
    if abs(d @ h) < 0.99:  # y in the plane of x and the hint, on the hint's side
        assert abs(R[:, 2] @ np.cross(d, h)) == pytest.approx(
            np.linalg.norm(np.cross(d, h))
        )
        assert R[:, 1] @ h > 0


def test_link_length_adds_the_payout_of_every_winch_end():
    thread = kj.ElasticLink(10.0, 1.0e3)
    fixed = kj.Link(thread, kj.GroundPoint([0.0, 0.0, 0.0]), kj.BodyPoint(0))
    L = fixed.length(3.0)
    assert (float(L.L), float(L.L_dot), float(L.L_ddot)) == (10.0, 0.0, 0.0)
    reel_a = kj.ReelSchedule([0.0, 10.0], [2.0, 2.0])  # 2 m/s throughout
    reel_b = kj.ReelSchedule([0.0, 10.0], [0.0, 1.0])  # speeding up at 0.1 m/s^2
    both = kj.Link(
        thread,
        kj.GroundPoint([0.0, 0.0, 0.0], reel_a),
        kj.GroundPoint([5.0, 0, 0], reel_b),
    )
    L = both.length(4.0)
    assert float(L.L) == pytest.approx(10.0 + 2.0 * 4.0 + 0.5 * 0.1 * 4.0**2)
    assert float(L.L_dot) == pytest.approx(2.0 + 0.4)
    assert float(L.L_ddot) == pytest.approx(0.1)


def test_euler321_along_default_hint_is_up_and_the_fallback_is_north():
    """Without a hint, body y lies in the plane of x and up, on the up side. For a
    direction within about 8 degrees of the hint, the hint becomes north instead."""
    d = np.array([2.0, -1.0, 0.5]) / np.linalg.norm([2.0, -1.0, 0.5])
    R = _dcm_from_euler321(*np.asarray(kj.euler321_along(d)))
    up = np.array([0.0, 0.0, -1.0])
    assert R[:, 1] @ up > 0
    assert abs(R[:, 2] @ np.cross(d, up)) == pytest.approx(
        np.linalg.norm(np.cross(d, up))
    )
    d = np.array([0.05, 0.02, -1.0]) / np.linalg.norm([0.05, 0.02, -1.0])  # almost up
    R = _dcm_from_euler321(*np.asarray(kj.euler321_along(d)))
    north = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(R[:, 0], d, atol=1e-12)
    assert R[:, 1] @ north > 0
    assert abs(R[:, 2] @ np.cross(d, north)) == pytest.approx(
        np.linalg.norm(np.cross(d, north))
    )
