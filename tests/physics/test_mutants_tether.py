"""Tethers and reels against closed forms written out here.

Written to kill planted bugs the older tests missed: the logged reel outside its log in
length mode, the straight start of a lumped thread, and the Kelvin-Voigt tension of a
link whose ends move and whose winch pays out (the strain rate
`d/dt (|d| / L(t))` by finite differences).
"""

import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.physics._tether import TetherEnds, TetherLength


def test_length_mode_reel_goes_on_linearly_outside_its_log():
    ts = np.array([0.0, 0.4, 1.0, 1.5, 2.5])
    lengths = np.array([3.0, 3.5, 3.9, 4.6, 5.0])
    reel = kj.LoggedReel(ts, lengths, mode="length")
    v0 = (lengths[1] - lengths[0]) / (ts[1] - ts[0])  # one-sided end slopes
    v1 = (lengths[-1] - lengths[-2]) / (ts[-1] - ts[-2])
    for t, want in (
        (ts[0], (0.0, v0)),
        (ts[-1], (lengths[-1] - lengths[0], v1)),
        (ts[0] - 2.0, (-2.0 * v0, v0)),
        (ts[-1] + 3.0, (lengths[-1] - lengths[0] + 3.0 * v1, v1)),
    ):
        L, Ld, Ldd = (float(x) for x in reel.payout(t))
        assert (L, Ld) == pytest.approx(want, rel=1e-12, abs=1e-12), t
        if t < ts[0] or t > ts[-1]:
            assert Ldd == 0.0
    # the knots are reproduced
    for t, l in zip(ts, lengths, strict=True):
        assert float(reel.payout(t)[0]) == pytest.approx(l - lengths[0], abs=1e-12)


def test_reel_schedule_outside_and_inside_its_table():
    reel = kj.ReelSchedule([1.0, 3.0], [2.0, 4.0])  # speeding up at 1 m/s^2
    L, Ld, Ldd = (float(x) for x in reel.payout(2.0))
    assert (L, Ld, Ldd) == pytest.approx((2.0 + 0.5, 3.0, 1.0))
    L, Ld, Ldd = (float(x) for x in reel.payout(5.0))  # held at 4 m/s after the table
    assert (L, Ld, Ldd) == pytest.approx((6.0 + 8.0, 4.0, 0.0))
    L, Ld, Ldd = (float(x) for x in reel.payout(0.0))  # and at 2 m/s before it
    assert (L, Ld, Ldd) == pytest.approx((-2.0, 2.0, 0.0))


def test_lumped_thread_starts_straight_with_interpolated_velocities():
    n = 5
    thread = kj.LumpedThread(10.0, 1.0e4, 0.02, n_segments=n)
    p_a, p_b = np.array([1.0, -2.0, -50.0]), np.array([7.0, 1.0, -42.0])
    v_a, v_b = np.array([0.5, 0.0, 1.0]), np.array([-1.0, 2.0, 3.0])
    y = np.asarray(thread.initial_state(p_a, p_b, v_a, v_b))
    k = n - 1
    X, V = y[: 3 * k].reshape(k, 3), y[3 * k :].reshape(k, 3)
    s = np.arange(1, n)[:, None] / n
    np.testing.assert_allclose(X, p_a + s * (p_b - p_a), rtol=1e-14)
    np.testing.assert_allclose(V, v_a + s * (v_b - v_a), rtol=1e-14)
    # with all N + 1 nodes: equal segments
    nodes, _ = thread.nodes(jnp.asarray(y), TetherEnds(p_a, v_a, p_b, v_b))
    seg = np.linalg.norm(np.diff(np.asarray(nodes), axis=0), axis=1)
    np.testing.assert_allclose(seg, np.linalg.norm(p_b - p_a) / n, rtol=1e-12)


def _strain(p_a, v_a, p_b, v_b, L, L_dot, t):
    d = (p_b + v_b * t) - (p_a + v_a * t)
    return np.linalg.norm(d) / (L + L_dot * t) - 1.0


@pytest.mark.parametrize("L_dot", [0.0, 1.5, -2.0])
def test_elastic_link_tension_is_kelvin_voigt_in_the_strain_rate(L_dot):
    EA, c_d, L = 5.0e3, 800.0, 7.0
    p_a, v_a = np.array([0.0, 0.0, -30.0]), np.array([1.0, -0.5, 0.2])
    p_b, v_b = np.array([6.0, 4.0, -25.0]), np.array([-2.0, 1.0, 3.0])
    link = kj.ElasticLink(L, EA, c_d)
    ends = TetherEnds(*(jnp.asarray(x) for x in (p_a, v_a, p_b, v_b)))
    f = link.evaluate(
        jnp.zeros(0), ends, TetherLength(jnp.asarray(L), jnp.asarray(L_dot), 0.0),
        kj.NoWind(), kj.ConstantDensity(1.2), 9.81,
    )  # fmt: skip
    h = 1e-6
    eps = _strain(p_a, v_a, p_b, v_b, L, L_dot, 0.0)
    eps_dot = (
        _strain(p_a, v_a, p_b, v_b, L, L_dot, h)
        - _strain(p_a, v_a, p_b, v_b, L, L_dot, -h)
    ) / (2 * h)
    T = EA * eps + c_d * eps_dot
    assert T > 100.0
    assert float(f.tension_a) == pytest.approx(T, rel=1e-7)
    e = (p_b - p_a) / np.linalg.norm(p_b - p_a)
    np.testing.assert_allclose(f.F_a, T * e, rtol=1e-7)  # pulls a towards b
    np.testing.assert_allclose(f.F_b, -T * e, rtol=1e-7)


def test_lumped_thread_segment_tensions_of_a_uniform_stretch():
    """A straight thread stretched uniformly by 2 % with its far end moving away at
    speed u: every segment has the strain 0.02 and the strain rate u / L."""
    n, L, EA, c_d, u = 4, 10.0, 2.0e4, 300.0, 0.8
    thread = kj.LumpedThread(L, EA, 0.01, c_d=c_d, n_segments=n)
    e = np.array([0.6, 0.0, 0.8])
    p_a, p_b = np.zeros(3), 1.02 * L * e
    v_a, v_b = np.zeros(3), u * e
    y = thread.initial_state(p_a, p_b, v_a, v_b)
    f = thread.evaluate(
        y, TetherEnds(*(jnp.asarray(x) for x in (p_a, v_a, p_b, v_b))),
        TetherLength(jnp.asarray(L), jnp.asarray(0.0), 0.0),
        kj.NoWind(), kj.ConstantDensity(1.2), 0.0,
    )  # fmt: skip
    T = EA * 0.02 + c_d * u / L
    np.testing.assert_allclose(f.extra["tension"], T, rtol=1e-9)
    assert float(f.tension_a) == pytest.approx(T) and float(f.tension_b) == pytest.approx(
        T
    )
    np.testing.assert_allclose(f.F_a, T * e, rtol=1e-9)
    # interior nodes: equal and opposite pulls, no net force, no acceleration (g = 0)
    acc = np.asarray(f.rate)[3 * (n - 1) :]
    np.testing.assert_allclose(acc, 0.0, atol=1e-8 * T)
    # the end half-masses: m_T0 L / N / 2 each
    assert float(f.mass_a) == pytest.approx(0.01 * L / n / 2)
