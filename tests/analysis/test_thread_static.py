"""Static equilibrium of bare threads against references written here: the exact
statics of a lumped catenary (node weights, constant horizontal tension), the critical
angle of a towed cable, and a long damped simulation settling to rest."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import kitejax as kj
from kitejax.analysis._thread_static import thread_equilibrium

G = 9.80665


def _lumped_catenary(L0, EA, m_T0, span, N):
    """Node positions (x, z down) of N elastic segments between anchors at equal height
    with a weight `m_T0 l0 g` at each interior node: the horizontal tension H is the
    same in every segment, the vertical one drops by a node weight at each node."""
    l0 = L0 / N
    W = m_T0 * l0 * G

    def segments(H, V):
        v = V - W * np.arange(N)  # vertical tension of segment j (+: going down)
        T = np.hypot(H, v)
        return (l0 * (1 + T / EA))[:, None] * np.stack([H / T, v / T], 1), T

    # anchors at equal height: by symmetry the first segment carries half the
    # interior weight, V = (N - 1) W / 2; H sets the span
    V = 0.5 * (N - 1) * W

    def span_error(lH):
        return segments(np.exp(lH), V)[0][:, 0].sum() - span

    lH = brentq(span_error, np.log(W) - 10, np.log(W) + 10, xtol=1e-15, rtol=1e-15)
    D, T = segments(np.exp(lH), V)
    np.testing.assert_allclose(D[:, 1].sum(), 0.0, atol=1e-13)
    return np.vstack([[0.0, 0.0], np.cumsum(D, axis=0)]), T


def _catenary_system(L0, EA, m_T0, span, N):
    th = kj.LumpedThread(L0, EA, m_T0, n_segments=N, tension_width=1e-4)
    return kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.GroundPoint([span, 0, 0]))]
    )


def test_catenary_is_the_exact_lumped_statics():
    L0, EA, m_T0, span, N = 12.0, 2e3, 0.5, 10.0, 16
    system = _catenary_system(L0, EA, m_T0, span, N)
    r = thread_equilibrium(system)
    assert r.converged and r.residual < 1e-9
    X_ref, T_ref = _lumped_catenary(L0, EA, m_T0, span, N)
    X = np.asarray(r.nodes["tether."])
    np.testing.assert_allclose(X[:, 0], X_ref[:, 0], atol=1e-10)
    np.testing.assert_allclose(X[:, 2], X_ref[:, 1], atol=1e-10)
    np.testing.assert_allclose(X[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(r.tensions["tether."], T_ref, rtol=1e-10)
    # a start state: the simulation stays at rest
    sol = kj.simulate(system, r.y, 0.0, 0.5, ts=jnp.linspace(0, 0.5, 3), rtol=1e-10,
                      atol=1e-12, stop_at_ground=False)  # fmt: skip
    assert bool(sol.success)
    np.testing.assert_allclose(sol.ys[-1], r.y, atol=1e-8)


def test_towed_cable_lies_at_the_critical_angle():
    # a cable without tangential drag towed at U (the anchor at rest in a wind U)
    U, rho, d, C_N, m_T0, N, L = 10.0, 1.225, 0.004, 1.2, 0.02, 6, 30.0
    kappa = 0.5 * rho * d * C_N * U**2 / (m_T0 * G)
    cos_c = (-1 + np.sqrt(1 + 4 * kappa**2)) / (2 * kappa)
    th = kj.LumpedThread(L, 1e8, m_T0, d, C_N, 0.0, n_segments=N, free_b=True,
                         tension_width=1e-6)  # fmt: skip
    anchor = jnp.array([0.0, 0.0, -200.0])
    system = kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint(anchor), kj.FreeEnd())],
        wind=kj.ConstantWind(U, 180.0), atmosphere=kj.ConstantDensity(rho),
    )  # fmt: skip
    r = thread_equilibrium(system)
    assert r.converged
    rel = np.asarray(r.nodes["tether."][1:] - anchor[None, :])
    np.testing.assert_allclose(rel[:, 0] / np.linalg.norm(rel, axis=1), cos_c, rtol=1e-6)
    # no tangential drag: the anchor's tension is the weight's component along the
    # cable (the nodes beyond the anchor's half node)
    sin_c = np.sqrt(1 - cos_c**2)
    T0 = m_T0 * G * (L - 0.5 * L / N) * sin_c
    np.testing.assert_allclose(r.tensions["tether."][0], T0, rtol=1e-6)


def test_catenary_in_a_steady_wind_is_where_a_damped_simulation_settles():
    # a thick, light rope (drag damps its swing at ~0.1 1/s), Kelvin-Voigt damped
    L0, EA, m_T0, span, N, d, C_N = 6.0, 500.0, 0.3, 5.0, 4, 0.1, 1.2
    wind = kj.ConstantWind(5.0, 270.0)  # from the west: blows towards +y (east)
    th = kj.LumpedThread(L0, EA, m_T0, d, C_N, 0.3, c_d=20.0, n_segments=N,
                         tension_width=1e-4)  # fmt: skip
    link = kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.GroundPoint([span, 0, 0]))
    blown = kj.TetheredBodies([], [link], wind=wind)
    still = kj.TetheredBodies([], [link])
    r = thread_equilibrium(blown)
    assert r.converged
    X = np.asarray(r.nodes["tether."])
    assert float(np.min(X[1:-1, 1])) > 0.1  # blown east, out of the vertical plane
    start = thread_equilibrium(still).y  # hanging in still air, then the wind rises
    t1 = 80.0
    sol = kj.simulate(blown, start, 0.0, t1, ts=jnp.linspace(0, t1, 3), rtol=1e-9,
                      atol=1e-11, max_steps=200000, stop_at_ground=False)  # fmt: skip
    assert bool(sol.success)
    n = 3 * (N - 1)
    assert float(jnp.max(jnp.abs(start[:n] - r.y[:n]))) > 0.5  # it had far to go
    np.testing.assert_allclose(sol.ys[-1, :n], r.y[:n], atol=2e-5)
    np.testing.assert_allclose(sol.ys[-1, n:], 0.0, atol=1e-4)


def test_bad_systems_are_refused():
    body = kj.Body(
        kj.MassProperties(1.0, [0.0, 0.0, 0.0], [1e-2, 1e-2, 1e-2, 0.0, 0.0, 0.0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero(1e-9, [0.0]),
    )
    th = kj.LumpedThread(2.0, 1e3, 0.1, n_segments=3)
    with_body = kj.TetheredBodies(
        [body], [kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.BodyPoint(0))]
    )
    with pytest.raises(ValueError, match="bodies"):
        thread_equilibrium(with_body)
    no_thread = kj.TetheredBodies(
        [], [kj.Link(kj.ElasticLink(1.0, 1e3), kj.GroundPoint([0, 0, 0.0]),
                     kj.GroundPoint([1.0, 0, 0]))],
    )  # fmt: skip
    with pytest.raises(ValueError, match="no LumpedThread"):
        thread_equilibrium(no_thread)
    bare = _catenary_system(2.0, 1e3, 0.1, 1.5, 3)
    with pytest.raises(ValueError, match="guess"):
        thread_equilibrium(bare, guess=jnp.zeros(5))
    with pytest.raises(ValueError, match="atol"):
        thread_equilibrium(bare, atol=-1.0)
    with pytest.raises(TypeError, match="TetheredBodies"):
        thread_equilibrium(object())
