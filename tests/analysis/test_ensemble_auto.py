"""simulate_ensemble's default `method="auto"`: the lock-step solver where it is valid
(same results as `method="lockstep"`), vmapped diffrax solves otherwise (same results
as `method="vmap"`), and reverse-mode derivatives through the default."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax.analysis._ensemble import (
    batch_parameters,
    choose_method,
    simulate_ensemble,
)

from .test_ensemble import BASE

TS = jnp.linspace(0.0, 10.0, 11)
Y0S = jnp.array([[500.0, 0.0], [100.0, 3.0], [800.0, -2.0]])
KS = jnp.array([[0.01], [0.05], [0.3]])
TOL = dict(rtol=1e-9, atol=1e-9)


def _run(method=None, **kw):
    sysb = batch_parameters(BASE, ["k"], KS)
    extra = {} if method is None else {"method": method}
    return simulate_ensemble(sysb, Y0S, 0.0, 10.0, **extra, **kw)


def test_default_is_the_lockstep_solver_where_valid():
    auto = _run(ts=TS, **TOL)
    lock = _run("lockstep", ts=TS, **TOL)
    vmap = _run("vmap", ts=TS, **TOL)
    np.testing.assert_allclose(np.asarray(auto.ys), np.asarray(lock.ys), rtol=1e-13)
    np.testing.assert_array_equal(np.asarray(auto.num_steps), np.asarray(lock.num_steps))
    # and the same trajectories as the vmapped diffrax solves, within the tolerance
    np.testing.assert_allclose(np.asarray(auto.ys), np.asarray(vmap.ys), rtol=1e-6)
    assert not np.array_equal(np.asarray(auto.num_steps), np.asarray(vmap.num_steps))


def test_a_diffrax_option_or_no_save_times_take_vmap():
    with_solver = _run(ts=TS, solver=diffrax.Tsit5(), **TOL)
    vmap = _run("vmap", ts=TS, solver=diffrax.Tsit5(), **TOL)
    np.testing.assert_allclose(
        np.asarray(with_solver.ys), np.asarray(vmap.ys), rtol=1e-13
    )
    no_ts = _run(**TOL)
    assert no_ts.ys.shape == _run("vmap", **TOL).ys.shape  # end state only


def test_the_rule():
    leaves = (jnp.ones(2),)
    assert choose_method("auto", {"rtol": 1e-6}, TS, leaves) == "lockstep"
    assert choose_method("auto", {"adjoint": None}, TS, leaves) == "vmap"
    assert choose_method("auto", {}, None, leaves) == "vmap"
    assert choose_method("vmap", {}, TS, leaves) == "vmap"
    seen = []

    def f(x):
        seen.append(choose_method("auto", {}, TS, (x,)))
        return x

    jax.grad(f)(1.0)
    jax.vjp(f, 1.0)
    jax.grad(lambda x: jnp.sum(jax.vmap(f)(x)))(jnp.ones(2))
    assert seen == ["vmap"] * 3
    seen.clear()
    jax.jvp(f, (1.0,), (1.0,))
    jax.jacfwd(f)(1.0)
    jax.jit(f)(1.0)
    jax.vmap(f)(jnp.ones(2))
    assert seen == ["lockstep"] * 4


def test_reverse_mode_through_the_default_equals_vmap():
    def loss(k, method):
        sysb = batch_parameters(BASE, ["k"], k[:, None])
        extra = {} if method is None else {"method": method}
        tr = simulate_ensemble(sysb, Y0S, 0.0, 10.0, ts=TS, **extra, **TOL)
        return jnp.sum(tr.ys[:, -1, 1])

    k = KS[:, 0]
    g_auto = jax.grad(loss)(k, None)
    g_vmap = jax.grad(loss)(k, "vmap")
    assert np.all(np.isfinite(np.asarray(g_auto)))
    np.testing.assert_allclose(np.asarray(g_auto), np.asarray(g_vmap), rtol=1e-12)
    # forward mode: the lock-step solver's (vmapped diffrax solves have none)
    j_auto = jax.jacfwd(loss)(k, None)
    j_lock = jax.jacfwd(loss)(k, "lockstep")
    np.testing.assert_allclose(np.asarray(j_auto), np.asarray(j_lock), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(j_auto), np.asarray(g_vmap), rtol=1e-5)


def test_reverse_mode_through_a_jitted_lockstep_call_is_refused_by_jax():
    def loss(k):
        sysb = batch_parameters(BASE, ["k"], k[:, None])
        tr = simulate_ensemble(sysb, Y0S, 0.0, 10.0, ts=TS, **TOL)
        return jnp.sum(tr.ys[:, -1, 1])

    with pytest.raises(Exception, match="[Rr]everse-mode|while_loop"):
        jax.grad(jax.jit(loss))(KS[:, 0])
