"""A slack cable carries no load: neither its stiffness nor its Kelvin-Voigt damping
acts until it is taut (the taut gate of `kitejax.physics._tether`).

References written here, independently of kitejax: free fall of a slack end, the
closed form of a mass snapping a spring-damper taut (coast, damped half-cycle, coast),
a piecewise `scipy.integrate.solve_ivp` of a bouncing mass with switching events,
energy conservation, central finite differences; and the stability-bound step count of
an explicit solver on a stiff chain.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import kitejax as kj
from kitejax.physics._tether import cable_tension, smooth_tension, taut_gate
from kitejax.systems._multibody import explicit_steps_needed

G = 9.80665


def _mass_on_thread(L, EA, m, c_d, *, g, width):
    """A point mass `m` on a weightless-looking spring: a single-segment thread from a
    ground point at the origin to its free end (the free node carries the half mass
    `m_T0 L / 2 = m`)."""
    th = kj.LumpedThread(L, EA, 2.0 * m / L, c_d=c_d, n_segments=1, free_b=True,
                         tension_width=width)  # fmt: skip
    return kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint([0.0, 0.0, 0.0]), kj.FreeEnd())], g=g
    )


@eqx.filter_jit
def _outputs(system, y):
    return system.outputs(0.0, y, None)


def _point_body(m):
    return kj.Body(
        kj.MassProperties(m, [0.0, 0.0, 0.0], [1e-2, 1e-2, 1e-2, 0.0, 0.0, 0.0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero(1e-9, [0.0]),
        prefix="",
    )


# ------------------------------------------------------------- a slack end falls freely
def test_slack_lengthening_segment_leaves_its_free_end_in_free_fall():
    # strain -1e-4, c_d = 1000 N s, the free end moving out at 1 m/s: a linear
    # Kelvin-Voigt law would pull with EA eps + c_d eps' = -10 + 1000 N
    L, EA, m = 1.0, 1e5, 0.5
    system = _mass_on_thread(L, EA, m, 1000.0, g=G, width=0.1)
    y = jnp.array([L * (1 - 1e-4), 0.0, 0.0, 1.0, 0.0, 0.0])
    rate = eqx.filter_jit(lambda sy, y: sy.vector_field(0.0, y, None))(system, y)
    np.testing.assert_array_equal(rate[:3], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(rate[3:], [0.0, 0.0, G], rtol=0, atol=1e-12)
    out = _outputs(system, y)
    assert float(out["tether.tension_a"]) == 0.0


def test_slack_elastic_link_transmits_nothing_to_its_body():
    L, EA, m = 10.0, 2e5, 5.0
    link = kj.ElasticLink(L, EA, 1000.0)
    system = kj.TetheredBodies(
        [_point_body(m)],
        [kj.Link(link, kj.GroundPoint([0.0, 0.0, 0.0]), kj.BodyPoint(0))],
    )
    y = kj.canopy_initial_state(
        [0.0, 0.0, L * (1 - 1e-4)], seed_angles=[0.0, 0.0, 0.0],
        velocity_ned=[0.0, 0.0, 1.0],
    )  # fmt: skip
    out = _outputs(system, y)
    assert float(out["tether.tension_a"]) == 0.0
    # free fall: no specific force, an acceleration of g
    np.testing.assert_allclose(out["specific_force_body"], 0.0, atol=1e-8)
    np.testing.assert_allclose(jnp.linalg.norm(out["accel_body"]), G, rtol=1e-12)


def test_taut_contracting_cable_does_not_push():
    T = cable_tension(1e-3, -50.0, 1e5, 10.0, 0.1)  # EA eps = 100 N, c_d eps' = -500 N
    assert 0.0 <= float(T) < 1e-12


# ------------------------------------------------------------------- the switch itself
def test_taut_regime_is_the_softplus_law_to_the_last_bit():
    EA, c_d, s = 2e5, 200.0, 0.1
    eps = jnp.array([1.001 * s / EA, 1e-5, 1e-3, 5e-3, 2e-2])
    eps_dot = jnp.array([0.0, 1.0, -0.5, 3.0, 0.1])
    T = cable_tension(eps, eps_dot, EA, c_d, s)
    raw = EA * eps + c_d * eps_dot
    np.testing.assert_array_equal(T, s * jax.nn.softplus(raw / s))
    far = raw > 40 * s
    np.testing.assert_array_equal(T[far], raw[far])  # the linear law exactly


def test_gate_is_a_c2_step_between_slack_and_taut():
    s = 0.1
    x = jnp.linspace(-0.05, 0.15, 2001)
    G_ = taut_gate(x, s)
    assert float(jnp.min(G_)) == 0.0 and float(jnp.max(G_)) == 1.0
    np.testing.assert_array_equal(G_[x <= 0], 0.0)
    np.testing.assert_array_equal(G_[x >= s], 1.0)
    assert bool(jnp.all(jnp.diff(G_) >= 0))
    d1 = jax.vmap(jax.grad(taut_gate), (0, None))(jnp.array([0.0, s]), s)
    d2 = jax.vmap(jax.grad(jax.grad(taut_gate)), (0, None))(jnp.array([0.0, s]), s)
    np.testing.assert_allclose(d1, 0.0, atol=1e-12)
    np.testing.assert_allclose(d2, 0.0, atol=1e-9)
    np.testing.assert_allclose(taut_gate(s / 2, s), 0.5, rtol=1e-15)


@pytest.mark.parametrize(
    "eps",
    [-1e-4, 0.0, 2.5e-8, 5e-7, 9.9e-7, 1e-6, 3e-6, 5e-3],  # slack, switch, gate, taut
)
def test_tension_gradient_matches_finite_differences_at_and_near_the_switch(eps):
    # EA = 1e5, s = 0.1: the gate opens over 0 <= eps <= 1e-6
    p0 = jnp.array([eps, 0.02, 1e5, 300.0])

    def f(p):
        return cable_tension(p[0], p[1], p[2], p[3], 0.1)

    g = jax.grad(f)(p0)
    assert bool(jnp.all(jnp.isfinite(g)))
    # steps: 1e-4 of the gate's width in strain, 1e-6 relative otherwise; in the gate
    # the strain derivative is up to 1.9 T EA / s ~ 1e7 (T = c_d eps' = 6 N): its
    # absolute tolerance is 1e-6 of that scale
    steps = [1e-10, 1e-8, 1e-1, 3e-4]
    atols = [6.0, 1e-9, 1e-12, 1e-9]
    for i, (h, atol) in enumerate(zip(steps, atols, strict=True)):
        e = jnp.zeros(4).at[i].set(h)
        fd = (f(p0 + e) - f(p0 - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=atol)


def test_thread_state_gradient_is_finite_and_matches_fd_inside_the_gate():
    L, EA, m = 1.0, 1e5, 0.5
    system = _mass_on_thread(L, EA, m, 1000.0, g=G, width=0.1)

    def acc(x):  # free-end acceleration along the thread at stretch x (m)
        y = jnp.array([L + x, 0.0, 0.0, 0.3, 0.0, 0.0])
        return system.vector_field(0.0, y, None)[3]

    # the gate opens over 1e-6 m of stretch; there the derivative is ~1e9 1/s^2
    for x in [-1e-8, 0.0, 3e-7, 7e-7, 1e-3]:
        g = float(jax.grad(acc)(x))
        h = 1e-11
        fd = float((acc(x + h) - acc(x - h)) / (2 * h))
        assert np.isfinite(g)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1.0)


def test_smooth_tension_is_the_taut_limit():
    raw = jnp.linspace(-5.0, 5.0, 11)
    np.testing.assert_allclose(cable_tension(1.0, raw / 10.0, 1e3, 10.0, 0.1),
                               smooth_tension(1e3 + raw, 0.1), rtol=1e-15)  # fmt: skip


# ------------------------------------------------------------------- snap from slack
def _snap_closed_form(t, gap, v0, k, c, m):
    """A mass `m` coasting at `v0` across `gap` of slack, then on a spring-damper
    (`k`, `c`) that pulls only while `k x + c x' > 0` (x the stretch), then coasting
    back. Returns the stretch x(t) and the tension T(t)."""
    t_c = gap / v0
    w0, z = np.sqrt(k / m), c / (2 * np.sqrt(k * m))
    wd = w0 * np.sqrt(1 - z**2)

    def taut(tau):
        e = np.exp(-z * w0 * tau)
        x = v0 / wd * e * np.sin(wd * tau)
        xd = v0 * e * (np.cos(wd * tau) - z * w0 / wd * np.sin(wd * tau))
        return x, xd

    # release: k x + c x' = 0 within the first half-cycle
    tau = np.linspace(0, np.pi / wd, 200001)
    x, xd = taut(tau)
    Tk = k * x + c * xd
    i = int(np.flatnonzero(Tk[1:] <= 0)[0]) + 1
    tau_r = tau[i - 1] - Tk[i - 1] * (tau[i] - tau[i - 1]) / (Tk[i] - Tk[i - 1])
    x_r, xd_r = taut(tau_r)
    t = np.asarray(t)
    tt = t - t_c
    xs, xds = taut(np.clip(tt, 0, tau_r))
    x = np.where(tt < 0, v0 * tt, np.where(tt > tau_r, x_r + xd_r * (tt - tau_r), xs))
    T = np.where((tt >= 0) & (tt <= tau_r), k * xs + c * xds, 0.0)
    peak = float(np.max(Tk[: i + 1]))
    return x, T, peak, xd_r


def test_snap_from_one_centimetre_of_slack_matches_the_closed_form():
    L, EA, m, c_d, v0, gap = 10.0, 1e5, 10.0, 1000.0, 1.0, 0.01
    k, c = EA / L, c_d / L
    system = _mass_on_thread(L, EA, m, c_d, g=0.0, width=1e-3)
    y0 = jnp.array([L - gap, 0.0, 0.0, v0, 0.0, 0.0])
    ts = jnp.linspace(0.0, 0.12, 4001)  # contact (0.01 s) between samples
    sol = kj.simulate(system, y0, 0.0, 0.12, ts=ts, rtol=1e-10, atol=1e-12,
                      max_steps=200000, stop_at_ground=False)  # fmt: skip
    assert bool(sol.success)
    x_ref, T_ref, peak, v_release = _snap_closed_form(np.asarray(ts), gap, v0, k, c, m)
    T = np.asarray(sol.outputs(system)["tether.tension_a"])
    x = np.asarray(sol.ys[:, 0]) - L
    np.testing.assert_allclose(x, x_ref, atol=2e-6)
    np.testing.assert_allclose(np.max(T), peak, rtol=2e-4)
    np.testing.assert_allclose(T, T_ref, atol=5e-3 * peak)  # the steps at contact
    np.testing.assert_allclose(sol.ys[-1, 3], v_release, rtol=1e-4)
    # the contact jump c v0 is damping of a taut rope; nothing before contact
    assert float(np.max(T[np.asarray(ts) < 0.999 * gap / v0])) == 0.0
    assert float(T[np.asarray(ts) > gap / v0][0]) > 0.9 * c * v0  # the jump c v0


# --------------------------------------------------------------- bounce and energy
def _bounce_reference(L, k, c, m, z0, w0, t1, ts):
    """A mass hanging on a spring-damper of rest length `L` below the origin (z down),
    pulled only while stretched and `k x + c x' > 0`, starting taut; piecewise
    solve_ivp, taut and slack phases alternating, each ending at its switching event
    (the pull reaching zero; the stretch reaching zero on the way down)."""

    def taut(t, y):
        return [y[1], G - (k * (y[0] - L) + c * y[1]) / m]

    def slack(t, y):
        return [y[1], G]

    def ev_release(t, y):
        return k * (y[0] - L) + c * y[1]

    def ev_contact(t, y):
        return y[0] - L

    ev_release.terminal = ev_contact.terminal = True
    ev_release.direction, ev_contact.direction = -1, 1
    t, y, is_taut, out_t, out_y = 0.0, np.array([z0, w0]), True, [], []
    while t < t1:
        keep = ts[(ts >= t) & (ts <= t1)]
        r = solve_ivp(taut if is_taut else slack, (t, t1), y, t_eval=keep,
                      events=ev_release if is_taut else ev_contact, rtol=1e-12,
                      atol=1e-14, method="DOP853")  # fmt: skip
        out_t.append(r.t)
        out_y.append(r.y.T)
        if r.status != 1:
            break
        t, y, is_taut = r.t_events[0][0], r.y_events[0][0], not is_taut
    tt, yy = np.concatenate(out_t), np.concatenate(out_y)
    _, idx = np.unique(tt, return_index=True)
    return tt[idx], yy[idx]


@pytest.mark.parametrize("c_d", [0.0, 3.0])
def test_bounce_taut_slack_taut_energy_and_trajectory(c_d):
    L, EA, m = 1.0, 1e3, 1.0
    k, c = EA / L, c_d / L
    system = _mass_on_thread(L, EA, m, c_d, g=G, width=1e-6)
    z0 = L + m * G / k  # at rest in equilibrium, thrown up at 1 m/s
    y0 = jnp.array([0.0, 0.0, z0, 0.0, 0.0, -1.0])
    t1 = 1.0
    ts = np.linspace(0.0, t1, 2001)
    sol = kj.simulate(system, y0, 0.0, t1, ts=jnp.asarray(ts), rtol=1e-11,
                      atol=1e-13, max_steps=400000, stop_at_ground=False)  # fmt: skip
    assert bool(sol.success)
    z, w = np.asarray(sol.ys[:, 2]), np.asarray(sol.ys[:, 5])
    x = z - L
    slack = x < -1e-6
    assert slack.any() and (x > 1e-3).any()  # it went slack and came back taut
    E = 0.5 * m * w**2 - m * G * z + 0.5 * k * np.maximum(x, 0.0) ** 2
    tr, yr = _bounce_reference(L, k, c, m, z0, -1.0, t1, ts)
    np.testing.assert_allclose(tr, ts)
    np.testing.assert_allclose(z, yr[:, 0], atol=1e-7)
    if c_d == 0.0:
        np.testing.assert_allclose(E, E[0], atol=1e-9 * abs(E[0]) + 1e-9)
        return
    # damped: constant along every slack stretch, lost while taut
    runs = np.split(np.arange(ts.size), np.flatnonzero(np.diff(slack.astype(int))) + 1)
    slack_runs = [r for r in runs if slack[r[0]] and r.size > 2]
    assert len(slack_runs) >= 2
    for r in slack_runs:
        np.testing.assert_allclose(E[r], E[r[0]], atol=1e-9)
    taut_runs = [r for r in runs if not slack[r[0]] and r.size > 2]
    for r in taut_runs[1:]:
        assert E[r[-1]] < E[r[0]] - 1e-4
    assert E[-1] < E[0] - 1e-2


# ----------------------------------------------------------- the explicit step budget
def test_step_estimate_matches_explicit_solver_on_a_stiff_chain():
    # a stiff chain swinging slowly: the axial modes, not accuracy, hold Tsit5's step
    L, EA, m_T0, N = 12.0, 5e4, 0.04, 6
    th = kj.LumpedThread(L, EA, m_T0, n_segments=N, free_b=True, tension_width=1e-3)
    system = kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint([0.0, 0.0, 0.0]), kj.FreeEnd())]
    )
    l0 = L / N
    T = m_T0 * G * (L - (np.arange(N) + 0.5) * l0)  # hanging: near its static stretch
    arc = np.cumsum(l0 * (1 + T / EA))
    ang = np.deg2rad(30.0)
    P = np.stack([arc * np.sin(ang), 0 * arc, arc * np.cos(ang)], 1)
    y0 = jnp.concatenate([jnp.asarray(P).reshape(-1), jnp.zeros(3 * N)])
    t1 = 1.0
    est = explicit_steps_needed(system, 0.0, t1)
    # the long-chain bound 2 sqrt(EA / m_T0) / l0, approached from below
    bound = 2 * np.sqrt(EA / m_T0) / l0
    assert 0.9 * bound < est.rate <= bound
    for rtol in (1e-4, 1e-7):
        sol = kj.simulate(system, y0, 0.0, t1, ts=jnp.linspace(0, t1, 3), rtol=rtol,
                          atol=1e-2 * rtol, max_steps=100000,
                          stop_at_ground=False)  # fmt: skip
        assert bool(sol.success)
        n = int(sol.num_steps)
        assert 0.7 * n < est.steps < 1.4 * n, (rtol, n, est.steps)
    assert f"{est.steps:,}" in est.message and "max_steps" in est.message
    assert "imex_solver" in est.message
    # a winch reeling in shortens the segments: more steps
    reel = kj.ReelSchedule([0.0, t1], [-5.0, -5.0])
    reeled = kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint([0.0, 0.0, 0.0], reel), kj.FreeEnd())]
    )
    np.testing.assert_allclose(
        explicit_steps_needed(reeled, 0.0, t1).rate,
        est.rate * L / (L - 5.0 * t1),
        rtol=1e-12,
    )


def test_step_estimate_is_none_without_a_thread():
    link = kj.ElasticLink(10.0, 2e5)
    system = kj.TetheredBodies(
        [_point_body(5.0)],
        [kj.Link(link, kj.GroundPoint([0.0, 0.0, 0.0]), kj.BodyPoint(0))],
    )
    assert explicit_steps_needed(system, 0.0, 10.0) is None
    assert explicit_steps_needed(object(), 0.0, 10.0) is None
