"""Tether models against independent references (closed forms, analytic catenary,
Bessel-function chain modes, critical towing angle, invariants, finite differences).

The models are exercised through `TetheredBodies` (bodies optional), which supplies
their end kinematics; the references are written here independently of kitejax.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

import kitejax as kj

G = 9.80665


def _statics(system, P0, n, max_iter=40):
    """Newton on the node accelerations with zero velocities (a static equilibrium of
    the state nodes); `P0` is the initial guess of the positions."""

    def res(P):
        return system.vector_field(0.0, jnp.concatenate([P, jnp.zeros(3 * n)]), None)[
            3 * n :
        ]

    J, r = jax.jit(jax.jacfwd(res)), jax.jit(res)
    P = jnp.asarray(P0)
    for _ in range(max_iter):
        dP = jnp.linalg.solve(J(P), -r(P))
        P = P + dP
        if float(jnp.max(jnp.abs(dP))) < 1e-11:
            break
    assert float(jnp.max(jnp.abs(r(P)))) < 1e-5
    return P.reshape(n, 3)


def _point_body(m, prefix, J=1e-2):
    """A rigid body whose centre of mass is its reference point (a point mass for
    forces applied there), with negligible aerodynamics."""
    return kj.Body(
        kj.MassProperties(m, [0.0, 0.0, 0.0], [J, J, J, 0.0, 0.0, 0.0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero(1e-9, [0.0]),
        prefix=prefix,
    )


def _hanging_state(z):
    return kj.canopy_initial_state([0.0, 0.0, z], seed_angles=[0.0, 0.0, 0.0])


def _oscillation_frequencies(A, tol=1e-6):
    ev = np.linalg.eigvals(np.asarray(A))
    om = ev.imag[(np.abs(ev.real) < tol * max(1.0, np.abs(ev).max())) & (ev.imag > 1e-9)]
    return np.unique(np.round(np.sort(om), 8))


# ----------------------------------------------------------------- elastic catenary
def _elastic_catenary(L0, EA, w, span):
    """Irvine's elastic catenary between two points at equal height: (x, z_up)(s) with
    s the unstretched arc length, for the horizontal force H and the vertical reaction
    V. By symmetry V carries half the weight, V = w L0 / 2; H solves x(L0) = span
    (a bracketed root, to rounding)."""

    def xz(s, H, V):
        x = H * s / EA + H / w * (np.arcsinh((w * s - V) / H) - np.arcsinh(-V / H))
        z = (w * s**2 / 2 - V * s) / EA + (
            np.sqrt(H**2 + (w * s - V) ** 2) - np.sqrt(H**2 + V**2)
        ) / w
        return x, z

    V = w * L0 / 2
    H = brentq(lambda H: xz(L0, H, V)[0] - span, 1e-6 * w * L0, 1e6 * w * L0,
               xtol=1e-300, rtol=4 * np.finfo(float).eps)  # fmt: skip
    assert abs(xz(L0, H, V)[1]) < 1e-12  # the far end at the anchors' height
    return lambda s: xz(s, H, V)


@pytest.mark.slow
def test_static_catenary_converges_to_elastic_catenary():
    L0, EA, m_T0, span = 12.0, 2e3, 0.5, 10.0
    xz = _elastic_catenary(L0, EA, m_T0 * G, span)
    sag = -xz(L0 / 2)[1]
    errors = {}
    for N in (10, 20, 40):
        th = kj.LumpedThread(L0, EA, m_T0, n_segments=N)
        system = kj.TetheredBodies(
            [], [kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.GroundPoint([span, 0, 0]))]
        )
        x, z = xz(np.arange(1, N) * L0 / N)
        P = _statics(system, np.stack([x, 0 * x, -z], 1).reshape(-1), N - 1)
        errors[N] = abs(float(P[N // 2 - 1, 2]) - sag) / sag
    assert errors[20] < 5e-3
    # second order in 1/N
    assert 3.5 < errors[10] / errors[20] < 4.5 and 3.5 < errors[20] / errors[40] < 4.5


# -------------------------------------------------------------------- hanging chain
def _hanging_chain(N, L=3.0, m_T0=0.2, EA=1e7):
    th = kj.LumpedThread(L, EA, m_T0, n_segments=N, free_b=True, tension_width=1e-5)
    system = kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.FreeEnd())]
    )
    l0 = L / N
    m = np.full(N + 1, m_T0 * l0)
    m[-1] *= 0.5
    T = np.array([G * m[j:].sum() for j in range(1, N + 1)])
    z = np.cumsum(l0 * (1 + T / EA))
    P = np.stack([0 * z, 0 * z, z], 1).reshape(-1)
    return system, jnp.concatenate([jnp.asarray(P), jnp.zeros(3 * N)])


@pytest.mark.slow
def test_hanging_chain_frequencies_converge_to_bessel_zeros():
    L = 3.0
    exact = np.array([2.4048, 5.5201, 8.6537]) / 2 * np.sqrt(G / L)
    errs = []
    for N in (10, 20, 40):
        system, y = _hanging_chain(N, L)
        f = lambda y, system=system: system.vector_field(0.0, y, None)  # noqa: E731
        assert float(jnp.max(jnp.abs(jax.jit(f)(y)))) < 1e-4  # the static state
        om = _oscillation_frequencies(jax.jit(jax.jacfwd(f))(y))[:3]
        errs.append(np.abs(om / exact - 1))
    errs = np.array(errs)
    assert np.all(errs[1:] < errs[:-1])  # converging with N, every mode
    assert errs[-1, 0] < 5e-4 and errs[-1, 1] < 5e-3 and errs[-1, 2] < 1.5e-2


def test_two_masses_on_two_rigid_links():
    l = 2.0
    system = kj.TetheredBodies(
        [_point_body(1.0, "m1."), _point_body(1.0, "m2.")],
        [
            kj.Link(
                kj.RigidLink(l),
                kj.GroundPoint([0, 0, -10.0]),
                kj.BodyPoint(0),
                prefix="l1.",
            ),
            kj.Link(kj.RigidLink(l), kj.BodyPoint(0), kj.BodyPoint(1), prefix="l2."),
        ],
    )
    y0 = system.assemble_state([_hanging_state(-10 + l), _hanging_state(-10 + 2 * l)])
    f = lambda y: system.vector_field(0.0, y, None)  # noqa: E731
    assert float(jnp.max(jnp.abs(jax.jit(f)(y0)))) < 1e-12
    om2 = _oscillation_frequencies(jax.jit(jax.jacfwd(f))(y0)) ** 2
    expected = G / l * np.array([2 - np.sqrt(2), 2 + np.sqrt(2)])
    np.testing.assert_allclose(om2, expected, rtol=1e-8)
    out = jax.jit(lambda y: system.outputs(0.0, y, None))(y0)
    np.testing.assert_allclose([out["l1.tension_a"], out["l2.tension_b"]], [2 * G, G])


# ---------------------------------------------------------------- towed thread
def test_towed_thread_settles_at_critical_angle():
    U, rho, d, C_N, m_T0, N, L = 10.0, 1.225, 0.004, 1.2, 0.02, 6, 30.0
    kappa = 0.5 * rho * d * C_N * U**2 / (m_T0 * G)
    cos_c = (-1 + np.sqrt(1 + 4 * kappa**2)) / (2 * kappa)
    th = kj.LumpedThread(
        L, 1e8, m_T0, d, C_N, 0.0, n_segments=N, free_b=True, tension_width=1e-6
    )
    wind = kj.ConstantWind(U, 180.0)  # from the south: blows towards +x (north)
    anchor = jnp.array([0.0, 0.0, -200.0])
    system = kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint(anchor), kj.FreeEnd())], wind=wind
    )
    phi = np.arccos(cos_c) + 0.1  # start off the answer
    s = np.arange(1, N + 1)[:, None] * L / N
    P0 = anchor[None, :] + s * np.array([np.cos(phi), 0.0, np.sin(phi)])
    P = _statics(system, P0.reshape(-1), N)
    rel = P - anchor[None, :]
    angles = np.arccos(np.asarray(rel[:, 0] / jnp.linalg.norm(rel, axis=1)))
    # the stretch (1e-7) makes the drag length differ from the weight's: negligible
    np.testing.assert_allclose(np.cos(angles), cos_c, rtol=1e-6)


# ----------------------------------------------------------- longitudinal waves
def test_longitudinal_wave_speed():
    L0, EA, m_T0, N = 10.0, 5e4, 0.1, 40
    th = kj.LumpedThread(L0, EA, m_T0, n_segments=N, tension_width=1e-3)
    span = L0 * 1.01
    system = kj.TetheredBodies(
        [],
        [kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.GroundPoint([span, 0, 0]))],
        g=0.0,
    )
    y = th.initial_state(jnp.zeros(3), jnp.array([span, 0, 0]))
    A = np.asarray(jax.jit(jax.jacfwd(lambda y: system.vector_field(0.0, y, None)))(y))
    n = N - 1
    # longitudinal modes move the x components only
    ev, vec = np.linalg.eig(A)
    xs = np.r_[np.arange(0, 3 * n, 3), 3 * n + np.arange(0, 3 * n, 3)]
    along = np.linalg.norm(vec[xs], axis=0) / np.linalg.norm(vec, axis=0) > 0.99
    om = np.sort(ev.imag[along & (ev.imag > 0)])[:3]
    c = np.sqrt(EA / m_T0)
    # discrete string: omega_n = 2 sqrt(k/m) sin(n pi / 2N) -> n pi c / L0
    discrete = (
        2
        * np.sqrt(EA / (L0 / N) / (m_T0 * L0 / N))
        * np.sin(np.arange(1, 4) * np.pi / (2 * N))
    )
    np.testing.assert_allclose(om, discrete, rtol=1e-9)
    np.testing.assert_allclose(om / (np.arange(1, 4) * np.pi / L0), c, rtol=3e-3)


# ---------------------------------------------------------------- pendulum
def test_pendulum_of_heavy_end_mass_on_light_stiff_thread():
    M, L, EA, m_T0 = 10.0, 5.0, 1e6, 1e-4
    th = kj.LumpedThread(L, EA, m_T0, n_segments=4, tension_width=1e-3)
    system = kj.TetheredBodies(
        [_point_body(M, "m.")],
        [kj.Link(th, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))],
    )
    stretch = L * (1 + M * G / EA)
    # statics of the nodes with the body hanging at the static stretch
    y0 = system.assemble_state([_hanging_state(-100 + stretch)])
    f = lambda y: system.vector_field(0.0, y, None)  # noqa: E731
    om = _oscillation_frequencies(jax.jit(jax.jacfwd(f))(y0), tol=1e-5)
    # lowest: the pendulum; the thread's mass is 5e-5 of M
    np.testing.assert_allclose(om[0], np.sqrt(G / stretch), rtol=1e-4)


# --------------------------------------------------- limits and invariants
SWING_M, SWING_L, SWING_ANGLE, SWING_V = 5.0, 4.0, 0.5, 1.0
# The rigid link's tension at the start: weight along the link plus centripetal force.
SWING_T0 = SWING_M * (G * np.cos(SWING_ANGLE) + SWING_V**2 / SWING_L)


def _swing(tether, stretch=0.0, t1=1.5, n=31):
    """A 5 kg point mass on a 4 m tether from a fixed point, started 0.5 rad off the
    vertical with 1 m/s sideways (a spherical pendulum), at the distance
    `L (1 + stretch)` from the anchor."""
    M, L = SWING_M, SWING_L
    r = L * (1.0 + stretch)
    system = kj.TetheredBodies(
        [_point_body(M, "m.")],
        [kj.Link(tether, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))],
    )
    b = kj.canopy_initial_state(
        [r * np.sin(SWING_ANGLE), 0.0, -100 + r * np.cos(SWING_ANGLE)],
        seed_angles=[0.0, 0.0, 0.0],
        velocity_ned=[0.0, SWING_V, 0.0],
    )
    y0 = system.assemble_state([b])
    ts = jnp.linspace(0.0, t1, n)
    sol = kj.simulate(system, y0, 0.0, t1, ts=ts, rtol=1e-8, atol=1e-8, max_steps=50000)
    return sol.outputs(system)


def _errors(out, rigid):
    """(max position error (m), max tension error / T0) against the rigid link."""
    dp = jnp.max(jnp.abs(out["m.position_ned"] - rigid["m.position_ned"]))
    dT = jnp.max(jnp.abs(out["tether.tension_b"] - rigid["tether.tension_b"]))
    return float(dp), float(dT) / SWING_T0


@pytest.mark.slow
def test_thread_and_elastic_link_tend_to_rigid_link():
    """As EA grows, the elastic link and the thread (its mass shrinking with 1/EA)
    follow the rigid link: positions and tensions to O(1/EA).

    The flexible tethers start at the static stretch of the rigid link's initial
    tension T0. Started unstretched, they would start with zero tension and ring in
    their axial mode (damping ratio c_d / (2 sqrt(EA L M)) = 0.002-0.006 here, the
    same for every EA), the tension swinging between about 0 and 2 T0 at any
    stiffness: the positions still converge (that stretch is T0 L / EA), the tension
    does not, not even its mean over the 20 Hz samples (the mode aliases)."""
    rigid = _swing(kj.RigidLink(4.0))
    np.testing.assert_allclose(rigid["tether.tension_b"][0], SWING_T0, rtol=1e-9)
    EAs = (1e4, 1e5, 1e6)  # one compilation per kind: the parameters are leaves
    # unstretched start: positions converge (the tension would not, see above)
    dp = [
        _errors(_swing(kj.ElasticLink(4.0, EA, 0.02 * np.sqrt(EA))), rigid)[0]
        for EA in EAs
    ]
    assert dp[2] < dp[1] < dp[0] and dp[2] < 2e-3
    links = [kj.ElasticLink(4.0, EA, 0.02 * np.sqrt(EA)) for EA in EAs]
    threads = [
        kj.LumpedThread(4.0, EA, 1e3 / EA, n_segments=3, c_d=0.05 * np.sqrt(EA))
        for EA in EAs
    ]
    for tethers, last in ((links, (5e-4, 2e-4)), (threads, (5e-4, 2e-3))):
        err = np.array(
            [
                _errors(_swing(t, SWING_T0 / EA), rigid)
                for t, EA in zip(tethers, EAs, strict=True)
            ]
        )
        # first order in 1/EA: ten times stiffer, about ten times closer
        assert np.all(err[1:] < err[:-1] / 5), err
        assert err[2, 0] < last[0] and err[2, 1] < last[1], err


def _thrown(tether):
    """A 1 kg body released above its anchor with a small sideways speed: the
    tension it needs to stay on the circle is negative (m v^2 / L < m g)."""
    L = 2.0
    system = kj.TetheredBodies(
        [_point_body(1.0, "m.")],
        [kj.Link(tether, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))],
    )
    b = kj.canopy_initial_state(
        [0.0, 0.0, -100 - L], seed_angles=[0, 0, 0], velocity_ned=[1.0, 0.0, 0.0]
    )
    ts = jnp.linspace(0, 0.5, 26)
    sol = kj.simulate(
        system, system.assemble_state([b]), 0.0, 0.5, ts=ts, max_steps=50000
    )
    assert bool(sol.success)
    return sol.outputs(system)


@pytest.mark.slow  # ~25 s (two stiff slack simulations compile)
def test_tension_never_negative_and_rigid_slack_is_reported():
    out = _thrown(kj.LumpedThread(2.0, 1e4, 0.05, n_segments=5, c_d=5.0))
    assert float(jnp.min(out["tether.tension"])) >= 0.0
    assert float(jnp.min(out["tether.tension"])) < 1e-3  # it did go slack
    rig = _thrown(kj.RigidLink(2.0))
    np.testing.assert_array_equal(rig["tether.slack"], rig["tether.tension_a"] < 0)
    assert bool(rig["tether.slack"][0])
    # the slack impulse is the integral of max(0, -T)
    neg = np.maximum(-np.asarray(rig["tether.tension_a"]), 0.0)
    from scipy.integrate import trapezoid

    np.testing.assert_allclose(
        rig["tether.slack_impulse"][-1], trapezoid(neg, dx=0.02), rtol=1e-2
    )


def test_energy_balance_with_drag_and_damping():
    L0, span, EA, m_T0, N, c_d, d, C_N, C_f = 9.8, 10.0, 1e3, 0.1, 8, 1.0, 0.02, 1.2, 0.01
    th = kj.LumpedThread(L0, EA, m_T0, d, C_N, C_f, c_d, n_segments=N)
    rho = 1.225
    system = kj.TetheredBodies(
        [],
        [kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.GroundPoint([span, 0, 0]))],
        atmosphere=kj.ConstantDensity(rho),
    )
    y0 = th.initial_state(jnp.zeros(3), jnp.array([span, 0, 0]))
    n = N - 1
    s = np.arange(1, N) / N
    y0 = y0.at[1 : 3 * n : 3].set(0.5 * np.sin(np.pi * s))
    ts = jnp.linspace(0.0, 2.0, 2001)
    sol = kj.simulate(
        system, y0, 0.0, 2.0, ts=ts, rtol=1e-10, atol=1e-10, max_steps=200000
    )
    assert bool(sol.success)
    ends = (np.zeros(3), np.array([span, 0, 0]))
    l0 = L0 / N
    E, P_loss = [], []
    for y in np.asarray(sol.ys):
        X = np.vstack([ends[0], y[: 3 * n].reshape(n, 3), ends[1]])
        V = np.vstack([np.zeros(3), y[3 * n :].reshape(n, 3), np.zeros(3)])
        D = np.diff(X, axis=0)
        dist = np.linalg.norm(D, axis=1)
        e = D / dist[:, None]
        eps = dist / l0 - 1
        eps_dot = np.sum(e * np.diff(V, axis=0), axis=1) / l0
        assert eps.min() > 1e-3  # taut throughout: the softplus is the linear law
        m = m_T0 * l0
        kin = 0.5 * m * np.sum(V[1:-1] ** 2)
        pot = -m * G * np.sum(X[1:-1, 2])
        ela = np.sum(0.5 * EA * eps**2 * l0)
        u = 0.5 * (V[1:] + V[:-1])
        ut = np.sum(u * e, axis=1)[:, None] * e
        un = u - ut
        cube_n = np.linalg.norm(un, axis=1) ** 3
        cube_t = np.linalg.norm(ut, axis=1) ** 3
        drag = 0.5 * rho * d * dist * (C_N * cube_n + np.pi * C_f * cube_t)
        E.append(kin + pot + ela)
        P_loss.append(np.sum(c_d * eps_dot**2 * l0) + np.sum(drag))
    E, P_loss = np.array(E), np.array(P_loss)
    from scipy.integrate import cumulative_trapezoid

    lost = cumulative_trapezoid(P_loss, np.asarray(ts), initial=0.0)
    assert lost[-1] > 0.3 * (E[0] - E.min())  # both mechanisms matter
    np.testing.assert_allclose(E + lost, E[0], atol=1e-5 * abs(E[0] - E[-1]) + 1e-9)


# ------------------------------------------------------------------ winch
def test_reel_schedule_payout_is_the_integral_of_the_speed():
    ts, vs = [0.0, 1.0, 3.0, 4.0], [0.0, 2.0, -1.0, 0.5]
    reel = kj.ReelSchedule(ts, vs)
    for t in (-0.5, 0.3, 1.0, 2.2, 3.9, 5.0):
        expected = quad(lambda s: np.interp(s, ts, vs), 0.0, t, limit=200, points=ts)[0]
        dl, v, a = reel.payout(t)
        np.testing.assert_allclose(dl, expected, atol=1e-12)
        np.testing.assert_allclose(v, np.interp(t, ts, vs), atol=1e-12)
    dv = jax.jacfwd(lambda t: reel.payout(t)[1])(2.2)
    np.testing.assert_allclose(reel.payout(2.2)[2], dv)
    with pytest.raises(ValueError, match="increase"):
        kj.ReelSchedule([0.0, 0.0], [1.0, 1.0])


def test_winch_reel_out_lengthens_every_segment_uniformly():
    th = kj.LumpedThread(10.0, 1e4, 0.1, n_segments=5)
    reel = kj.ReelSchedule([0.0, 10.0], [1.0, 1.0])
    link = kj.Link(th, kj.GroundPoint([0, 0, 0.0], reel), kj.GroundPoint([11.0, 0, 0]))
    L = link.length(2.0)
    np.testing.assert_allclose([L.L, L.L_dot, L.L_ddot], [12.0, 1.0, 0.0])
    system = kj.TetheredBodies([], [link], g=0.0)
    y = th.initial_state(jnp.zeros(3), jnp.array([11.0, 0, 0]))
    # 11 m over 10 m unstretched: taut at t = 0, slack at t = 2 (12 m)
    outs = jax.jit(lambda t, y: system.outputs(t, y, None))
    out0, out2 = outs(0.0, y), outs(2.0, y)
    np.testing.assert_allclose(
        out0["tether.tension"], 1e4 * 0.1 - 1e4 * 0.1 / 11 * 0, rtol=1e-2
    )
    assert float(jnp.max(out2["tether.tension"])) < 1e-6


# --------------------------------------------------------------- gradients
def _tension_at_state(params):
    EA, c_d, C_N, m_T0, v_reel = params
    th = kj.LumpedThread(10.0, EA, m_T0, 0.01, C_N, 0.01, c_d, n_segments=4)
    reel = kj.ReelSchedule([0.0, 1.0], [v_reel, v_reel])
    system = kj.TetheredBodies(
        [],
        [kj.Link(th, kj.GroundPoint([0, 0, 0.0], reel), kj.GroundPoint([10.5, 0, 0]))],
        wind=kj.ConstantWind(5.0, 90.0),
    )
    y = th.initial_state(jnp.zeros(3), jnp.array([10.5, 0, 0]))
    y = y.at[10].set(0.3).at[12:].set(0.7)  # a moving, bent shape
    ydot = system.vector_field(0.3, y, None)
    out = system.outputs(0.3, y, None)
    return jnp.sum(out["tether.tension"]) + jnp.sum(ydot[9:] ** 2) * 1e-3


def test_tension_gradients_match_finite_differences():
    p = jnp.array([2e3, 5.0, 1.1, 0.05, 0.4])
    g = jax.grad(_tension_at_state)(p)
    for i in range(p.shape[0]):
        h = 1e-6 * abs(float(p[i]))
        e = jnp.zeros(5).at[i].set(h)
        fd = (_tension_at_state(p + e) - _tension_at_state(p - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-6, atol=1e-9)


def test_smooth_tension_is_positive_and_linear_far_from_zero():
    raw = jnp.linspace(-10.0, 10.0, 201)
    T = kj.smooth_tension(raw, 0.1)
    assert float(jnp.min(T)) > 0.0
    np.testing.assert_allclose(T[raw > 1.0], raw[raw > 1.0], atol=5e-5 * 0.1 + 1e-12)
    assert float(jnp.max(T[raw < -1.0])) < 5e-5 * 0.1


def test_bad_tether_input_is_rejected():
    with pytest.raises(ValueError, match="EA"):
        kj.LumpedThread(10.0, -1.0, 0.1)
    with pytest.raises(ValueError, match="n_segments"):
        kj.LumpedThread(10.0, 1.0, 0.1, n_segments=0)
    with pytest.raises(ValueError, match="free_b"):
        kj.Link(kj.LumpedThread(1.0, 1.0, 1.0), kj.GroundPoint([0, 0, 0.0]), kj.FreeEnd())
    with pytest.raises(ValueError, match="body"):
        kj.Link(
            kj.RigidLink(1.0), kj.GroundPoint([0, 0, 0.0]), kj.GroundPoint([1, 0, 0.0])
        )


# ------------------------------- closed forms and energy (no other tether as the judge)
def _hanging_body(tether, M):
    return kj.TetheredBodies(
        [_point_body(M, "m.")],
        [kj.Link(tether, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))],
    )


def test_hanging_thread_statics_carry_the_weight_of_thread_and_end_mass():
    """A thread of N segments hanging from an anchor with a body at its lower end, in
    its static state built here from the closed form (segment j carries the body, the
    lower end's half-mass and the N - j interior nodes below it). Every acceleration
    vanishes, the lower tension is g (M + m_T0 l0 / 2) and the upper one plus the
    anchor's own half-mass is the weight of thread and body, g (M + m_T0 L0)."""
    M, L0, m_T0, EA, N = 2.0, 3.0, 0.4, 1e4, 5  # a heavy thread: 1.2 kg on 2 kg
    th = kj.LumpedThread(L0, EA, m_T0, n_segments=N, tension_width=1e-9)
    system = _hanging_body(th, M)
    l0 = L0 / N
    T = G * (M + m_T0 * l0 / 2 + m_T0 * l0 * np.arange(N - 1, -1, -1))  # top first
    z = -100.0 + np.cumsum(l0 * (1 + T / EA))  # nodes 1..N (N: the body)
    body = _hanging_state(z[-1])
    nodes = np.stack([0 * z[:-1], 0 * z[:-1], z[:-1]], 1).reshape(-1)
    y = jnp.concatenate([jnp.asarray(body), jnp.asarray(nodes), jnp.zeros(3 * (N - 1))])
    assert y.size == system.assemble_state([body]).size
    rate = np.asarray(system.vector_field(0.0, y, None))
    assert np.max(np.abs(rate)) < 1e-9, rate
    out = system.outputs(0.0, y, None)
    np.testing.assert_allclose(
        out["tether.tension_b"], G * (M + m_T0 * l0 / 2), rtol=1e-10
    )
    np.testing.assert_allclose(
        out["tether.tension_a"] + G * m_T0 * l0 / 2, G * (M + m_T0 * L0), rtol=1e-10
    )


def test_mass_on_elastic_link_oscillates_at_the_axial_and_pendulum_frequencies():
    """A mass M hanging on an elastic link (no damping) at its static stretch: the
    linearised motion has the axial frequency sqrt(EA / (L0 M)) and the pendulum's
    sqrt(g / d) (twice), d = L0 (1 + M g / EA) the stretched length."""
    M, L0, EA = 5.0, 4.0, 2e3
    system = _hanging_body(kj.ElasticLink(L0, EA, 0.0, tension_width=1e-9), M)
    d = L0 * (1 + M * G / EA)
    y = system.assemble_state([_hanging_state(-100.0 + d)])
    f = lambda y: system.vector_field(0.0, y, None)  # noqa: E731
    assert np.max(np.abs(np.asarray(f(y)))) < 1e-9  # the static state
    om = _oscillation_frequencies(jax.jacfwd(f)(y), tol=1e-7)
    np.testing.assert_allclose(om, np.sort([np.sqrt(G / d), np.sqrt(EA / (L0 * M))]),
                               rtol=1e-7)  # fmt: skip


def _energy_run(c_d):
    """A 5 kg mass swinging and bouncing on a 4 m elastic link (EA = 2 kN, axial
    period 0.63 s) for 3 s: (mechanical energy (J), strain rate (1/s)) at 3001 times."""
    M, L0, EA = 5.0, 4.0, 2e3
    system = _hanging_body(kj.ElasticLink(L0, EA, c_d, tension_width=1e-6), M)
    r = L0 * (1 + M * G / EA + 0.01)  # 4 cm past the static stretch: taut throughout
    b = kj.canopy_initial_state(
        [r * np.sin(0.4), 0.0, -100 + r * np.cos(0.4)],
        seed_angles=[0.0, 0.0, 0.0],
        velocity_ned=[0.0, 1.5, 0.3],
    )
    ts = jnp.linspace(0.0, 3.0, 3001)
    tr = kj.simulate(system, system.assemble_state([b]), 0.0, 3.0, ts=ts,
                     rtol=1e-11, atol=1e-11)  # fmt: skip
    out = tr.outputs(system)
    rel = np.asarray(out["m.position_ned"]) - np.array([0.0, 0.0, -100.0])
    v = np.asarray(out["m.velocity_ned"])
    dist = np.linalg.norm(rel, axis=1)
    eps = dist / L0 - 1
    assert np.min(np.asarray(out["tether.tension_b"])) > 1.0  # never slack
    E = 0.5 * M * np.sum(v**2, 1) + M * G * (-rel[:, 2]) + 0.5 * EA * L0 * eps**2
    eps_dot = np.sum(rel * v, 1) / dist / L0
    return np.asarray(ts), E, eps_dot


@pytest.mark.parametrize("c_d", [0.0, 40.0])  # damping ratio 0 and 0.1
def test_elastic_link_energy_balance(c_d):
    """Mechanical energy (kinetic, gravity, elastic 0.5 EA L0 eps^2) is conserved
    without damping and is lost at the Kelvin-Voigt rate c_d L0 eps'^2 with it."""
    from scipy.integrate import cumulative_trapezoid

    t, E, eps_dot = _energy_run(c_d)
    lost = cumulative_trapezoid(c_d * 4.0 * eps_dot**2, t, initial=0.0)
    if c_d == 0.0:
        np.testing.assert_allclose(E, E[0], rtol=0, atol=1e-7 * abs(E[0]))
    else:
        assert lost[-1] > 0.5  # a real loss (J)
        np.testing.assert_allclose(E[0] - E, lost, rtol=0, atol=1e-3 * lost[-1])
