"""simulate_ensemble(method="lockstep"), the lock-step batched Dormand-Prince 5(4):
equal to per-member `kj.simulate` (diffrax) and to scipy's DOP853 within the tolerance,
per-member failure isolation (no NaN reaches the others, good members unchanged),
ground impact and its time derivative, jumps of the controls, chunks, forward-mode
derivatives against finite differences, and sharding over four (virtual) CPU devices in
a subprocess."""

import os
import subprocess
import sys
import textwrap

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import kitejax as kj
from kitejax.analysis._ensemble import batch_parameters, simulate_ensemble

# The drag-fall system of test_ensemble.py (a vertical fall with quadratic drag, an
# optional control force, ground impact at h = 0): BASE, and the drags KS.
from .test_ensemble import BASE, KS

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
SEED001 = os.path.join(HERE, "..", "..", "data", "systems", "planar_1964.toml")


TS = jnp.linspace(0.0, 20.0, 41)
Y0S = jnp.array([[500.0, 0.0], [100.0, 3.0], [800.0, -2.0], [50.0, 0.0], [300.0, 1.0]])
TIGHT = dict(rtol=1e-10, atol=1e-10)


def _planar_batch(n=6, seed=1):
    base = kj.load_system(SEED001).with_scales(0.762, 1.2256, 9.8054)
    rng = np.random.default_rng(seed)
    names = ["C_T", "dCN_dalpha"]
    vals = np.asarray(base.get_parameters(names)) * (1 + 0.05 * rng.normal(size=(n, 2)))
    sysb = batch_parameters(base, names, vals)
    alphas = jnp.asarray(rng.uniform(-0.5, 0.5, n))
    y0s = jax.vmap(lambda s, a: s.initial_state(a))(sysb, alphas)
    return sysb, y0s


def _member(sysb, b):
    return jax.tree_util.tree_map(lambda x: x[b], sysb)


def test_lockstep_equals_per_member_simulate_with_impacts():
    sysb = batch_parameters(BASE, ["k"], KS)
    fast = simulate_ensemble(sysb, Y0S, 0.0, 20.0, ts=TS, method="lockstep", **TIGHT)
    assert np.all(np.asarray(fast.success))
    assert set(np.asarray(fast.impacted).tolist()) == {True, False}
    for b in range(KS.shape[0]):
        ref = kj.simulate(_member(sysb, b), Y0S[b], 0.0, 20.0, ts=TS, **TIGHT)
        assert bool(fast.impacted[b]) == bool(ref.impacted)
        np.testing.assert_allclose(float(fast.t_end[b]), float(ref.t_end), rtol=1e-8)
        valid = np.asarray(ref.valid)
        np.testing.assert_array_equal(np.asarray(fast.valid[b]), valid)
        np.testing.assert_allclose(
            np.asarray(fast.ys[b])[valid], np.asarray(ref.ys)[valid], rtol=1e-7, atol=1e-6
        )
        # After the impact: inf, diffrax's convention.
        assert np.all(np.isinf(np.asarray(fast.ys[b])[~valid]))
        np.testing.assert_allclose(
            np.asarray(fast.y_end[b]), np.asarray(ref.y_end), rtol=1e-7, atol=1e-6
        )
    impacted = np.asarray(fast.impacted)
    codes = np.asarray(fast.result._value)
    assert np.all(codes[impacted] == diffrax.RESULTS.event_occurred._value)
    assert np.all(codes[~impacted] == diffrax.RESULTS.successful._value)


@pytest.mark.slow
def test_lockstep_planar_against_scipy_dop853():
    sysb, y0s = _planar_batch(n=6)
    ts = jnp.linspace(0.0, 10.0, 201)
    rtol, atol = 1e-8, 1e-10
    fast = simulate_ensemble(
        sysb, y0s, 0.0, 10.0, ts=ts, method="lockstep", rtol=rtol, atol=atol
    )
    for b in range(6):
        s = _member(sysb, b)
        f = jax.jit(lambda t, y, s=s: s.vector_field(t, y, None))
        sol = solve_ivp(
            lambda t, y, f=f: np.asarray(f(t, jnp.asarray(y))),
            (0.0, 10.0),
            np.asarray(y0s[b]),
            method="DOP853",
            t_eval=np.asarray(ts),
            rtol=1e-12,
            atol=1e-14,
        )
        err = np.abs(np.asarray(fast.ys[b]) - sol.y.T) / (atol + rtol * np.abs(sol.y.T))
        # A global error of a few hundred local tolerances over ~140 steps; a wrong
        # tableau or dense output would be orders of magnitude off.
        assert err.max() < 300, err.max()
        assert err.max() > 1e-3  # rtol 1e-8 is not exact: the check is not vacuous


def test_failing_members_are_isolated():
    # Member 1: NaN drag (non-finite from the start); member 3: its (batched) control
    # turns NaN at 5 s (non-finite mid-way); member 4: too few steps (below).
    ks = jnp.array([[0.02], [jnp.nan], [0.05], [0.02], [0.01]])
    y0s = jnp.array([[500.0, 0.0], [500.0, 0.0], [800.0, 0.0], [500.0, -1.0], [5e3, 0]])
    bad = jnp.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, jnp.nan], [0.0, 0.0]])
    ctrls = eqx.filter_vmap(
        lambda d: kj.ControlSchedule([0.0, 5.0], d, interpolation="previous")
    )(bad)
    sysb = batch_parameters(BASE, ["k"], ks)
    kw = dict(ts=TS, method="lockstep", controls=ctrls, controls_batched=True, **TIGHT)
    out = simulate_ensemble(sysb, y0s, 0.0, 20.0, **kw)
    assert np.asarray(out.success).tolist() == [True, False, True, False, True]
    nonfinite = diffrax.RESULTS.nonfinite._value
    assert int(out.result._value[1]) == nonfinite
    assert int(out.result._value[3]) == nonfinite
    # Member 3 stopped at the NaN (within the step size floor), kept its last state.
    np.testing.assert_allclose(float(out.t_end[3]), 5.0, atol=1e-9)
    assert np.all(np.isfinite(np.asarray(out.y_end[3])))
    assert int(np.max(np.asarray(out.num_steps))) < 400  # failures stop early
    good = jnp.array([0, 2, 4])
    alone = simulate_ensemble(
        batch_parameters(BASE, ["k"], ks[good]),
        y0s[good],
        0.0,
        20.0,
        **{**kw, "controls": jax.tree_util.tree_map(lambda x: x[good], ctrls)},
    )
    for i, b in enumerate(good.tolist()):
        ys = np.asarray(out.ys[b])
        assert not np.any(np.isnan(ys))
        np.testing.assert_allclose(ys, np.asarray(alone.ys[i]), rtol=1e-13, atol=1e-12)
    # max_steps one short of member 2's count: it runs out, members needing fewer
    # steps finish exactly as before.
    steps = np.asarray(out.num_steps)
    short = simulate_ensemble(sysb, y0s, 0.0, 20.0, max_steps=int(steps[2]) - 1, **kw)
    assert not bool(short.success[2])
    assert int(short.result._value[2]) == diffrax.RESULTS.max_steps_reached._value
    for b in good.tolist():
        if steps[b] < steps[2]:
            assert bool(short.success[b])
            np.testing.assert_array_equal(np.asarray(short.ys[b]), np.asarray(out.ys[b]))


@pytest.mark.slow
def test_jumps_of_the_controls_and_chunks():
    ctrl = kj.ControlSchedule([0.0, 3.0, 7.0], [0.0, 4.0, -2.0], interpolation="previous")
    jumps = ctrl.jump_times()
    sysb = batch_parameters(BASE, ["k"], KS)
    kw = dict(ts=TS, controls=ctrl, jump_ts=jumps, **TIGHT)
    fast = simulate_ensemble(sysb, Y0S, 0.0, 20.0, method="lockstep", chunk_size=2, **kw)
    one = simulate_ensemble(sysb, Y0S, 0.0, 20.0, method="lockstep", **kw)
    np.testing.assert_allclose(np.asarray(fast.ys), np.asarray(one.ys), rtol=1e-13)
    for b in (0, 2):
        ref = kj.simulate(_member(sysb, b), Y0S[b], 0.0, 20.0, **kw)
        valid = np.asarray(ref.valid)
        np.testing.assert_allclose(
            np.asarray(fast.ys[b])[valid], np.asarray(ref.ys)[valid], rtol=1e-7, atol=1e-6
        )


def forward_mode_check(method, solve_tols, rtol, atol):
    """jacfwd of a drag-fall ensemble's outputs (one member lands) against central
    finite differences; returns the outputs' function (also used for the W-method,
    test_lockstep_w.py)."""
    y0s = jnp.array([[2000.0, -5.0], [60.0, 0.0]])  # member 1 lands within 20 s

    def outputs(ks):
        sysb = batch_parameters(BASE, ["k"], ks[:, None])
        tr = simulate_ensemble(sysb, y0s, 0.0, 20.0, ts=TS, method=method, **solve_tols)
        return jnp.stack([tr.ys[0, -1, 0], tr.ys[0, 20, 1], tr.t_end[1]])

    ks = jnp.array([0.03, 0.02])
    jac = jax.jacfwd(outputs)(ks)
    eps = 1e-6
    for i in range(2):
        e = jnp.zeros(2).at[i].set(eps)
        fd = (outputs(ks + e) - outputs(ks - e)) / (2 * eps)
        np.testing.assert_allclose(
            np.asarray(jac[:, i]), np.asarray(fd), rtol=rtol, atol=atol
        )
    assert abs(float(jac[2, 1])) > 0.1  # d t_impact / dk is not zero
    return outputs, ks


@pytest.mark.slow
def test_forward_mode_derivatives_against_finite_differences():
    outputs, ks = forward_mode_check("lockstep", TIGHT, rtol=2e-5, atol=1e-6)
    # Reverse mode is not available (lax.while_loop): JAX says so.
    with pytest.raises(ValueError, match="Reverse-mode differentiation"):
        jax.grad(lambda ks: outputs(ks)[0])(ks)


def test_lockstep_bad_options():
    sysb = batch_parameters(BASE, ["k"], KS)
    with pytest.raises(ValueError, match=r"does not take \['solver'\]"):
        simulate_ensemble(sysb, Y0S, 0.0, 1.0, method="lockstep", solver=diffrax.Tsit5())
    with pytest.raises(ValueError, match="ts must be sorted and inside"):
        simulate_ensemble(
            sysb, Y0S, 0.0, 1.0, ts=jnp.array([0.0, 2.0]), method="lockstep"
        )
    with pytest.raises(ValueError, match="method must be 'auto', 'vmap', 'lockstep'"):
        simulate_ensemble(sysb, Y0S, 0.0, 1.0, method="rk4")


@pytest.mark.slow
def test_sharded_over_four_cpu_devices_equals_unsharded():
    code = textwrap.dedent(
        f"""
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        assert len(jax.devices()) == 4, jax.devices()
        import sys; sys.path.insert(0, {ROOT!r})  # the checkout: tests is a package
        from tests.analysis.test_ensemble_fast import _planar_batch, BASE, KS, Y0S, TS
        import kitejax.analysis._ensemble as ens
        from kitejax.analysis._ensemble import batch_parameters, simulate_ensemble
        ens._LOCKSTEP_SHARD_MIN = 1  # shard even these small batches
        # 7 members over 4 devices (padded), with and without chunks.
        sysb, y0s = _planar_batch(n=7)
        kw = dict(ts=jnp.linspace(0.0, 10.0, 51), method="lockstep", rtol=1e-8,
                  atol=1e-10)
        a = simulate_ensemble(sysb, y0s, 0.0, 10.0, **kw)
        b = simulate_ensemble(sysb, y0s, 0.0, 10.0, shard=False, **kw)
        c = simulate_ensemble(sysb, y0s, 0.0, 10.0, chunk_size=1, **kw)
        assert a.ys.shape == b.ys.shape == (7, 51, 4)
        # Equal to rounding (other batch shapes vectorise differently in the last bit).
        tol = dict(rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(a.ys), np.asarray(b.ys), **tol)
        np.testing.assert_allclose(np.asarray(c.ys), np.asarray(b.ys), **tol)
        # Ground impacts and a failing member, sharded.
        ks = KS.at[2, 0].set(jnp.nan)
        sb = batch_parameters(BASE, ["k"], ks)
        d = simulate_ensemble(sb, Y0S, 0.0, 20.0, ts=TS, method="lockstep")
        e = simulate_ensemble(sb, Y0S, 0.0, 20.0, ts=TS, method="lockstep", shard=False)
        assert np.asarray(d.success).tolist() == [True, True, False, True, True]
        np.testing.assert_array_equal(np.asarray(d.impacted), np.asarray(e.impacted))
        np.testing.assert_allclose(np.asarray(d.ys), np.asarray(e.ys), **tol)
        print("OK")
        """
    )
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=4",
        JAX_PLATFORMS="cpu",
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK" in out.stdout


def test_default_chunks_are_equal_and_bounded():
    from kitejax.analysis._ensemble import _LOCKSTEP_CHUNK, _auto_chunk

    assert _auto_chunk(999, 1) is None and _auto_chunk(2000, 2) is None
    for n, n_dev in [(10_000, 1), (10_000, 2), (10_001, 2), (2_500, 1), (100_000, 3)]:
        chunk = _auto_chunk(n, n_dev)
        per_dev = -(-n // n_dev)
        count = -(-per_dev // chunk)
        assert chunk <= _LOCKSTEP_CHUNK
        assert count * chunk - per_dev < count  # padding below one member per chunk


def _canopy_batch():
    base = kj.load_system(os.path.join(ROOT, "data", "systems", "canopy_payload.toml"))
    names = ["lambda_11", "C_x[const]", "mass"]
    scale = np.array([[1.0, 1.0, 1.0], [1.2, 0.9, 1.1], [0.8, 1.1, 0.9]])
    sysb = batch_parameters(base, names, np.asarray(base.get_parameters(names)) * scale)
    y0s = jnp.stack([
        kj.canopy_initial_state((0.0, 0.0, -1000.0), seed_angles=(th, 0.0, 0.0),
                                velocity_ned=(-1.4, 17.9, 4.5))
        for th in (0.0, 0.1, 0.25)
    ])  # fmt: skip
    return sysb, y0s


def test_lockstep_field_runs_on_prepared_members():
    # The lock-step field runs on each member's `prepare()` (mass matrices
    # and their Cholesky factor once per solve, before the time loop), with the
    # system's values exactly.
    from kitejax.analysis._ensemble import _batched_functions, _prepared

    sysb, y0s = _canopy_batch()
    prep = _prepared(sysb)
    assert isinstance(prep, kj.PreparedCanopyPayload)
    assert prep.chol.shape == (3, 6, 6)
    field, height = _batched_functions(sysb, None, False, True, 0.0, y0s)
    t = jnp.zeros(3)
    f = jax.jit(field)(t, y0s.T)
    # the unprepared systems' own field, vmapped (each member's mass matrix solve)
    ref = eqx.filter_jit(eqx.filter_vmap(lambda s, y: s.vector_field(0.0, y, None)))(
        sysb, y0s
    )
    np.testing.assert_allclose(np.asarray(f).T, np.asarray(ref), rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(np.asarray(jax.jit(height)(t, y0s.T)), 1000.0)


@pytest.mark.slow  # ~22 s (compiles the canopy lock-step loop and a diffrax solve)
def test_canopy_lockstep_equals_per_member_simulate():
    sysb, y0s = _canopy_batch()
    ts = jnp.linspace(0.0, 3.0, 7)
    fast = simulate_ensemble(sysb, y0s, 0.0, 3.0, ts=ts, method="lockstep", **TIGHT)
    assert np.all(np.asarray(fast.success))
    for b in range(3):
        ref = kj.simulate(_member(sysb, b), y0s[b], 0.0, 3.0, ts=ts, **TIGHT)
        np.testing.assert_allclose(
            np.asarray(fast.ys[b]), np.asarray(ref.ys), rtol=1e-7, atol=1e-6
        )
