"""The lock-step batched W-method ROS34PW2 (`simulate_ensemble(method="lockstep_w")`,
`kitejax/analysis/_lockstep_w.py`): order 3 on a stiff linear problem with a closed
form, per member of a batch with different stiffness, with the exact and with a wrong
matrix (a W-method); the embedded error control reaching the tolerance; batch equal to
single-member runs; per-member failure isolation; bad options refused; forward-mode
derivatives against finite differences; slow: agreement with Tsit5 on a tethered
body (positions and tension)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.analysis._ensemble import batch_parameters, simulate_ensemble
from kitejax.analysis._lockstep_w import _block_inverse, lockstep_w

from .test_ensemble import BASE, KS
from .test_ensemble_fast import forward_mode_check

T1 = 2.0


def _relaxation(ks, scale=1.0):
    """y' = -k (y - cos t), one member per k of `ks`; the matrix of the W-method is
    `-scale k` and the time derivative `-scale k sin t` (scale 1: exact)."""

    def field(t, y):
        return -ks[None, :] * (y - jnp.cos(t)[None, :])

    def jac(t, y):
        return (-scale * ks)[:, None, None] * jnp.ones((1, 1, 1))

    def dfdt(t, y):
        return -scale * ks[None, :] * jnp.sin(t)[None, :]

    return field, jac, dfdt


def _exact(ks, t, y0):
    """The closed form of y' = -k (y - cos t), y(0) = y0, for each k of `ks`."""
    k = ks[:, None]
    y0 = jnp.broadcast_to(jnp.asarray(y0, float), ks.shape)[:, None]
    a, b = k**2 / (1 + k**2), k / (1 + k**2)
    t = t[None, :]
    return (y0 - a) * jnp.exp(-k * t) + a * jnp.cos(t) + b * jnp.sin(t)


def _fixed_step_orders(ks, scale, hs):
    """Observed orders between successive fixed steps `hs` (rows) per member
    (columns), from the smooth solution's initial value; and the errors."""
    field, jac, dfdt = _relaxation(ks, scale)
    ts = jnp.array([T1])
    y0 = ks**2 / (1 + ks**2)
    run = jax.jit(
        lambda h: lockstep_w(field, jac, None, y0[:, None], 0.0, T1, ts, rtol=1.0,
                             atol=1.0, dt0=h, max_steps=10_000, dfdt=dfdt,
                             adaptive=False)
    )  # fmt: skip
    errs = []
    for h in hs:
        tr = run(h)
        assert np.all(np.asarray(tr.success))
        assert np.all(np.asarray(tr.num_steps) == round(T1 / h))
        errs.append(np.abs(np.asarray(tr.ys[:, 0, 0] - _exact(ks, ts, y0)[:, 0])))
    errs = np.array(errs)
    return np.log2(errs[:-1] / errs[1:]), errs


@pytest.mark.parametrize("scale", [1.0, 0.0])
def test_order_three_per_member_with_the_jacobian_and_with_none(scale):
    # Members k = 10, 50, 100 (k h up to 2), fixed steps 1/50 ... 1/800 s: the
    # global error at t = 2 falls as h^3 for every member, with the exact matrix
    # and with a zero one (a W-method keeps its order with any matrix; with half
    # or twice the Jacobian the steps measured here are still pre-asymptotic).
    orders, _ = _fixed_step_orders(jnp.array([10.0, 50.0, 100.0]), scale,
                                   [0.02, 0.01, 0.005, 0.0025, 0.00125])  # fmt: skip
    assert np.all((orders[-1] > 2.8) & (orders[-1] < 3.3)), orders


def test_stiff_regime_order_two_and_stable():
    # k = 1e3 ... 1e5 with k h = 12.5 ... 1e4: far outside any explicit stability
    # region. The error stays small and falls at order 2, not 3: the order reduction
    # of Rosenbrock/W-methods on this Prothero-Robinson problem in the stiff limit
    # (with the exact Jacobian and time derivative).
    orders, errs = _fixed_step_orders(jnp.array([1e3, 1e4, 1e5]), 1.0,
                                      [0.1, 0.05, 0.025, 0.0125])  # fmt: skip
    assert np.all((orders > 1.8) & (orders < 2.6)), orders
    assert np.all(errs[-1] < 1e-6), errs


def test_error_control_reaches_the_tolerance():
    # Adaptive steps from a stiff initial layer (y0 = 0, k up to 1e4): at every save
    # time (dense output) the global error is within 30 tolerances (measured 1-19),
    # and the steps grow as the tolerance is relaxed.
    ks = jnp.array([1e2, 1e3, 1e4])
    field, jac, dfdt = _relaxation(ks)
    ts = jnp.linspace(0.0, T1, 21)
    y0 = jnp.zeros((3, 1))
    exact = np.asarray(_exact(ks, ts, 0.0))
    run = jax.jit(
        lambda tol: lockstep_w(field, jac, None, y0, 0.0, T1, ts, rtol=tol, atol=tol,
                               dt0=None, max_steps=100_000, dfdt=dfdt)
    )  # fmt: skip
    steps = []
    for tol in (1e-4, 1e-6, 1e-8):
        tr = run(tol)
        assert np.all(np.asarray(tr.success))
        err = np.max(np.abs(np.asarray(tr.ys[:, :, 0]) - exact), axis=1)
        assert np.all(err < 30 * tol), (tol, err / tol)
        steps.append(np.asarray(tr.num_steps))
    assert np.all(np.diff(np.array(steps), axis=0) > 0)


TS = jnp.linspace(0.0, 20.0, 41)
Y0S = jnp.array([[500.0, 0.0], [100.0, 3.0], [800.0, -2.0], [50.0, 0.0], [300.0, 1.0]])
OPTS = dict(method="lockstep_w", rtol=1e-9, atol=1e-9, max_ratio=float("inf"))


def _member(sysb, b):
    return jax.tree_util.tree_map(lambda x: x[b], sysb)


def test_batch_equals_single_member_runs_and_failures_are_isolated():
    # With max_ratio = inf the Jacobian schedule is the same for every member (every
    # `refresh` iterations), so a member's result does not depend on the others: the
    # batch equals runs of one member, and a NaN parameter only fails its own member.
    ks = KS.at[2, 0].set(jnp.nan)
    sysb = batch_parameters(BASE, ["k"], ks)
    tr = simulate_ensemble(sysb, Y0S, 0.0, 20.0, ts=TS, **OPTS)
    assert np.asarray(tr.success).tolist() == [True, True, False, True, True]
    assert set(np.asarray(tr.impacted)[[0, 1, 3, 4]].tolist()) == {True, False}
    assert not np.any(np.isnan(np.asarray(tr.ys)))  # never NaN: inf like diffrax
    assert np.all(np.isinf(np.asarray(tr.ys[2, 1:])))  # after the saved start
    for b in (0, 1, 3, 4):
        one = batch_parameters(BASE, ["k"], KS[b : b + 1])
        ref = simulate_ensemble(one, Y0S[b : b + 1], 0.0, 20.0, ts=TS, **OPTS)
        assert bool(tr.impacted[b]) == bool(ref.impacted[0])
        assert int(tr.num_steps[b]) == int(ref.num_steps[0])
        np.testing.assert_allclose(float(tr.t_end[b]), float(ref.t_end[0]), rtol=1e-12)
        np.testing.assert_allclose(
            np.asarray(tr.ys[b]), np.asarray(ref.ys[0]), rtol=1e-12, atol=1e-12
        )
        # and with diffrax's Tsit5 to the tolerance
        ode = kj.simulate(
            _member(sysb, b), Y0S[b], 0.0, 20.0, ts=TS,
            rtol=1e-11, atol=1e-11,
        )  # fmt: skip
        valid = np.asarray(ode.valid)
        np.testing.assert_allclose(
            np.asarray(tr.ys[b])[valid], np.asarray(ode.ys)[valid], rtol=1e-6, atol=1e-5
        )


def test_bad_options_refused():
    sysb = batch_parameters(BASE, ["k"], KS)
    run = lambda **kw: simulate_ensemble(sysb, Y0S, 0.0, 1.0, **kw)  # noqa: E731
    with pytest.raises(ValueError, match=r"'lockstep_w' does not take \['solver'\]"):
        run(method="lockstep_w", solver=None)
    with pytest.raises(ValueError, match="refresh must be an integer >= 1, got 0"):
        run(method="lockstep_w", refresh=0)
    with pytest.raises(ValueError, match="refresh must be an integer >= 1, got 2.5"):
        run(method="lockstep_w", refresh=2.5)
    with pytest.raises(ValueError, match=r"max_ratio must be a number > 0 .*-1.0"):
        run(method="lockstep_w", max_ratio=-1.0)
    with pytest.raises(ValueError, match="'lockstep' does not take"):
        run(method="lockstep", refresh=3)  # a W-method option for the explicit one
    with pytest.raises(ValueError, match="ts must be sorted and inside"):
        run(method="lockstep_w", ts=jnp.array([0.0, 2.0]))


def test_block_inverse_against_numpy():
    rng = np.random.default_rng(3)
    for m in (5, 13, 40):
        A = np.eye(m)[None] + 0.3 * rng.normal(size=(4, m, m)) / np.sqrt(m)
        np.testing.assert_allclose(
            np.asarray(jax.jit(_block_inverse)(jnp.asarray(A))),
            np.linalg.inv(A),
            atol=1e-11,
        )


@pytest.mark.slow
def test_forward_mode_derivatives_against_finite_differences():
    # The step sizes, J and W^-1 held constant: the tangents are the W-method's on
    # the variational equation (test_ensemble_fast's check, here at order 3).
    tols = dict(rtol=1e-11, atol=1e-11)
    forward_mode_check("lockstep_w", tols, rtol=1e-4, atol=1e-5)


def _hanging_body(EA):
    """A 5 kg body with plain drag on a 3-segment thread from an anchor, in wind (the
    scaling case of experiments/bench_tether_scaling.py, shorter)."""
    body = kj.Body(
        kj.MassProperties(5.0, [0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0, 0, 0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero.plain_drag(0.2, 1.0),
    )
    th = kj.LumpedThread(20.0, EA, 0.01, 0.003, 1.1, 0.01, 0.01 * np.sqrt(EA),
                         n_segments=3)  # fmt: skip
    link = kj.Link(th, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))
    system = kj.TetheredBodies([body], [link], wind=kj.ConstantWind(6.0, 180.0))
    b = kj.canopy_initial_state([12.0, 0.0, -84.0], seed_angles=[0, 0, 0])
    return system, system.assemble_state([b])


@pytest.mark.slow
def test_thread_agrees_with_tsit5_positions_and_tension():
    # Two stiffnesses in one batch (EA 2e4 and 2e5 N: axial modes |lambda| ~ 400 and
    # 1300 1/s), 0.5 s: body and node positions and the tension at the anchor agree
    # with Tsit5 at rtol 1e-10.
    system, y0 = _hanging_body(2e4)
    sysb = batch_parameters(system, ["tether.EA"], jnp.array([[2e4], [2e5]]))
    ts = jnp.linspace(0.0, 0.5, 11)
    tr = simulate_ensemble(sysb, jnp.stack([y0, y0]), 0.0, 0.5, ts=ts,
                           method="lockstep_w", rtol=1e-8, atol=1e-8)  # fmt: skip
    assert np.all(np.asarray(tr.success))
    for b in range(2):
        s = _member(sysb, b)
        ref = kj.simulate(s, y0, 0.0, 0.5, ts=ts, rtol=1e-10, atol=1e-10,
                          max_steps=1_000_000)  # fmt: skip
        one = jax.tree_util.tree_map(lambda x, b=b: x[b], tr)
        np.testing.assert_allclose(
            np.asarray(one.ys), np.asarray(ref.ys), rtol=1e-6, atol=1e-5
        )
        T = np.asarray(one.outputs(s)["tether.tension_a"])
        T_ref = np.asarray(ref.outputs(s)["tether.tension_a"])
        assert np.max(np.abs(T - T_ref)) < 1e-4 * np.mean(np.abs(T_ref))
    # the dense linear algebra (sparse=False): the same W-method, its matrix equal
    # to rounding, so the same solution to the tolerance (steps may differ)
    dense = simulate_ensemble(sysb, jnp.stack([y0, y0]), 0.0, 0.5, ts=ts,
                              method="lockstep_w", rtol=1e-8, atol=1e-8,
                              sparse=False)  # fmt: skip
    np.testing.assert_allclose(
        np.asarray(dense.ys), np.asarray(tr.ys), rtol=1e-6, atol=1e-5
    )


@pytest.mark.slow  # ~10 s (compiles the tethered system's Jacobian)
def test_structure_of_a_thread_jacobian_and_the_reduced_solve():
    # The probed pattern of the hanging body's stiff part: its quaternion rows are
    # empty and its node positions' rows hold one entry (the velocity), so those are
    # eliminated; the coloured Jacobian equals jacfwd and the reduced solve the dense
    # one, at small and at large steps.
    from kitejax.analysis import _lockstep_w_sparse as sp
    from kitejax.analysis._lockstep_w import _W_GAMMA

    system, y0 = _hanging_body(2e5)
    f = jax.jit(lambda y: system.vector_field_implicit(0.0, y, None))
    st = sp.structure_of_pattern(sp.probe_pattern(jax.jit(jax.jacfwd(f)), y0))
    n = y0.shape[0]
    assert st is not None and st.n_colours < n and st.rest.size < n
    assert {3, 4, 5, 6} <= set(st.simple.tolist())  # the quaternion
    J = jax.jit(jax.jacfwd(f))(y0)
    Jc = jax.jit(lambda y: sp.compressed_jacobian(f, y, st))(y0)
    np.testing.assert_allclose(np.asarray(Jc), np.asarray(J), rtol=1e-14, atol=1e-16)
    r = jnp.asarray(np.random.default_rng(0).normal(size=(n, 3)))
    gh = _W_GAMMA * jnp.array([1e-5, 1e-3, 1e-1])
    Js = jnp.broadcast_to(J, (3, n, n))
    reduced = jax.jit(
        lambda J, g, r: sp.solve(sp.factor(J, g, st, _block_inverse), r, st)
    )
    x = reduced(Js, gh, r)
    W = jnp.eye(n)[None] - gh[:, None, None] * Js
    np.testing.assert_allclose(
        np.asarray(jnp.einsum("bij,jb->ib", W, x)), np.asarray(r), atol=1e-9
    )
    # a dense pattern gives no structure (dense path)
    assert sp.structure_of_pattern(np.ones((10, 10), bool)) is None


def test_shard_choice_keeps_the_w_method_on_one_cpu_device():
    """`simulate_ensemble`'s device count: the W-method is not sharded over CPU host
    devices (a sharded 1000-member batch hung there), the others are, lock-step
    batches only from `_LOCKSTEP_SHARD_MIN` members per device."""
    from types import SimpleNamespace

    from kitejax.analysis._ensemble import _LOCKSTEP_SHARD_MIN, _n_devices

    cpu2 = [SimpleNamespace(platform="cpu")] * 2
    gpu2 = [SimpleNamespace(platform="gpu")] * 2
    big, small = 2 * _LOCKSTEP_SHARD_MIN, 2 * _LOCKSTEP_SHARD_MIN - 1
    assert _n_devices("lockstep_w", big, True, cpu2) == 1
    assert _n_devices("lockstep_w", big, True, gpu2) == 2
    assert _n_devices("lockstep", big, True, cpu2) == 2
    assert _n_devices("lockstep", small, True, cpu2) == 1
    assert _n_devices("vmap", 3, True, cpu2) == 2
    assert _n_devices("vmap", 3, False, cpu2) == 1
    assert _n_devices("lockstep", big, True, cpu2[:1]) == 1
