"""simulate_ensemble: vmap == loop, chunked lax.map == vmap, per-member success flags,
gradients through the ensemble == loop of gradients, and sharding over two (virtual) CPU
devices in a subprocess. The canopy-specific ensemble check is in test_canopy.py."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.analysis._ensemble import batch_parameters, simulate_ensemble

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class _DragFall(kj.AbstractSystem):
    k: jax.Array
    g: jax.Array

    def state_names(self):
        return ("h (m)", "vz_up (m/s)")

    def vector_field(self, t, y, controls):
        u = 0.0 if controls is None else controls(t)[0]
        return jnp.stack([y[1], -self.g - self.k * y[1] * jnp.abs(y[1]) + u])

    def outputs(self, t, y, controls):
        return {"h": y[0]}

    def termination_height(self, t, y):
        return y[0]

    def parameter_refs(self):
        return {
            "k": kj.ParamRef(lambda s: s.k, positive=True),
            "g": kj.ParamRef(lambda s: s.g),
        }


BASE = _DragFall(k=jnp.array(0.02), g=jnp.array(9.81))
TS = jnp.linspace(0.0, 20.0, 21)
KS = jnp.array([[0.01], [0.02], [0.05], [0.1], [0.3]])


def _loop(values, y0s):
    out = []
    for v, y0 in zip(values, y0s, strict=True):
        s = BASE.with_parameters(["k"], v)
        out.append(kj.simulate(s, y0, 0.0, 20.0, ts=TS))
    return out


@pytest.mark.slow
def test_vmap_equals_loop_and_chunks():
    y0s = jnp.stack([jnp.array([h, 0.0]) for h in (500.0, 100.0, 800.0, 50.0, 300.0)])
    sysb = batch_parameters(BASE, ["k"], KS)
    ens = simulate_ensemble(sysb, y0s, 0.0, 20.0, ts=TS, method="vmap")
    loop = _loop(KS, y0s)
    for b, tr in enumerate(loop):
        np.testing.assert_allclose(
            np.asarray(ens.ys[b]), np.asarray(tr.ys), rtol=1e-9, atol=1e-9
        )
        assert bool(ens.impacted[b]) == bool(tr.impacted)
        np.testing.assert_allclose(float(ens.t_end[b]), float(tr.t_end), rtol=1e-10)
    # Some members hit the ground, some do not: the flags are per member.
    assert set(np.asarray(ens.impacted).tolist()) == {True, False}
    assert np.all(np.asarray(ens.success))
    # Chunked (padded: 5 members in chunks of 2) gives the same answer.
    ch = simulate_ensemble(sysb, y0s, 0.0, 20.0, ts=TS, method="vmap", chunk_size=2)
    assert ch.ys.shape == ens.ys.shape
    np.testing.assert_allclose(
        np.asarray(ch.ys), np.asarray(ens.ys), rtol=1e-12, atol=1e-12
    )
    # One shared y0 broadcast to all members.
    one = simulate_ensemble(sysb, y0s[0], 0.0, 20.0, ts=TS, method="vmap")
    assert one.ys.shape[0] == 5


FAIL_KS = jnp.array([[0.01], [500.0], [0.03]])  # the middle one is too stiff
FAIL_Y0 = jnp.array([1000.0, 0.0])


def _check_failed_member(ens, singles):
    """Member 1 failed at max_steps; members 0 and 2 equal their single runs."""
    assert np.asarray(ens.success).tolist() == [True, False, True]
    assert int(ens.num_steps[1]) == 60
    # The failed member: its end time and state are where it stopped (finite, before
    # the first save time after t0), its unreached save times and states hold inf
    # (masked by `valid`), and nothing is NaN.
    t_end = float(ens.t_end[1])
    assert 0.0 < t_end < float(TS[1])
    assert np.all(np.isfinite(np.asarray(ens.y_end[1]))) and not bool(ens.impacted[1])
    ys1 = np.asarray(ens.ys[1])
    assert not np.any(np.isnan(ys1))
    np.testing.assert_array_equal(ys1[0], np.asarray(FAIL_Y0))
    assert np.all(np.isinf(ys1[1:])) and np.all(np.isinf(np.asarray(ens.ts[1, 1:])))
    assert np.asarray(ens.valid[1]).tolist() == [True] + [False] * (TS.size - 1)
    # A summary over the members that succeeded is finite.
    ok = np.asarray(ens.success)
    assert np.all(np.isfinite(np.asarray(ens.ys)[ok]))
    for b, tr in zip((0, 2), singles, strict=True):
        np.testing.assert_allclose(np.asarray(ens.ys[b]), np.asarray(tr.ys), rtol=1e-12)
        assert float(ens.t_end[b]) == float(tr.t_end) == 20.0


def _ens_loss(kv, **kwargs):
    """A loss over the members that succeeded (the failed one masked out)."""
    sysb = batch_parameters(BASE, ["k"], kv[:, None])
    tr = simulate_ensemble(sysb, FAIL_Y0, 0.0, 20.0, ts=TS, max_steps=60, **kwargs)
    y = jnp.where(tr.success[:, None], tr.ys[:, :, 0], 0.0)
    return jnp.sum(y**2) * 1e-6


def _one_loss(k):
    tr = kj.simulate(BASE.with_parameters(["k"], k[None]), FAIL_Y0, 0.0, 20.0, ts=TS,
                     max_steps=60)  # fmt: skip
    return jnp.sum(tr.ys[:, 0] ** 2) * 1e-6


def test_failed_member_is_flagged_not_raised():
    # max_steps too small for the stiffest member: it fails, the others succeed.
    sysb = batch_parameters(BASE, ["k"], FAIL_KS)
    singles = [
        kj.simulate(
            BASE.with_parameters(["k"], FAIL_KS[b]),
            FAIL_Y0,
            0.0,
            20.0,
            ts=TS,
            max_steps=60,
        )  # fmt: skip
        for b in (0, 2)
    ]
    ens = simulate_ensemble(sysb, FAIL_Y0, 0.0, 20.0, ts=TS, method="vmap", max_steps=60)
    _check_failed_member(ens, singles)
    # Chunked (3 members in chunks of 2: padded) gives the same.
    ch = simulate_ensemble(
        sysb, FAIL_Y0, 0.0, 20.0, ts=TS, method="vmap", max_steps=60, chunk_size=2
    )
    _check_failed_member(ch, singles)


@pytest.mark.slow
def test_gradient_through_batch_with_a_failed_member():
    # The good members' gradients equal their single-run gradients, the failed
    # (masked) one is zero, nothing is NaN.
    g = np.asarray(jax.grad(_ens_loss)(FAIL_KS[:, 0]))
    assert g[1] == 0.0
    for b in (0, 2):
        gb = float(jax.grad(_one_loss)(FAIL_KS[b, 0]))
        np.testing.assert_allclose(g[b], gb, rtol=1e-10)
        assert abs(g[b]) > 1.0


@pytest.mark.slow
def test_gradient_through_ensemble_equals_loop_of_gradients():
    y0 = jnp.array([2000.0, -5.0])

    def loss_ens(ks):
        sysb = batch_parameters(BASE, ["k"], ks[:, None])
        tr = simulate_ensemble(sysb, y0, 0.0, 20.0, ts=TS, method="vmap")
        return jnp.sum(tr.ys[:, -1, 0] ** 2) * 1e-6

    def loss_one(k):
        tr = kj.simulate(BASE.with_parameters(["k"], k[None]), y0, 0.0, 20.0, ts=TS)
        return tr.ys[-1, 0] ** 2 * 1e-6

    ks = jnp.array([0.01, 0.03, 0.2])
    g = jax.grad(loss_ens)(ks)
    g_loop = jnp.stack([jax.grad(loss_one)(k) for k in ks])
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_loop), rtol=1e-8)
    eps = 1e-7
    fd = (loss_one(ks[1] + eps) - loss_one(ks[1] - eps)) / (2 * eps)
    np.testing.assert_allclose(float(g[1]), float(fd), rtol=1e-5)


def test_bad_sizes():
    with pytest.raises(ValueError, match=r"values must have shape \(members, 1\)"):
        batch_parameters(BASE, ["k"], jnp.ones(3))
    sysb = batch_parameters(BASE, ["k"], KS)
    with pytest.raises(ValueError, match="inconsistent ensemble sizes"):
        simulate_ensemble(sysb, jnp.zeros((3, 2)), 0.0, 1.0)
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        simulate_ensemble(sysb, jnp.zeros((5, 2)), 0.0, 1.0, chunk_size=0)


@pytest.mark.slow
def test_sharded_over_two_cpu_devices_equals_single_device():
    code = textwrap.dedent(
        f"""
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        assert len(jax.devices()) == 2, jax.devices()
        import sys; sys.path.insert(0, {ROOT!r})  # the checkout: tests is a package
        from tests.analysis.test_ensemble import BASE, KS, TS
        from kitejax.analysis._ensemble import batch_parameters, simulate_ensemble
        sysb = batch_parameters(BASE, ["k"], KS)
        y0 = jnp.array([800.0, 0.0])
        a = simulate_ensemble(sysb, y0, 0.0, 20.0, ts=TS, method="vmap")
        b = simulate_ensemble(sysb, y0, 0.0, 20.0, ts=TS, method="vmap", shard=False)
        np.testing.assert_allclose(np.asarray(a.ys), np.asarray(b.ys), rtol=1e-12)
        assert a.ys.shape[0] == 5
        # A failed member under sharding (3 members over 2 devices: padded).
        from tests.analysis.test_ensemble import FAIL_KS, FAIL_Y0, _check_failed_member
        import kitejax as kj
        singles = [kj.simulate(BASE.with_parameters(["k"], FAIL_KS[b]), FAIL_Y0, 0.0,
                               20.0, ts=TS, max_steps=60) for b in (0, 2)]
        sysf = batch_parameters(BASE, ["k"], FAIL_KS)
        _check_failed_member(simulate_ensemble(sysf, FAIL_Y0, 0.0, 20.0, ts=TS,
                                               method="vmap", max_steps=60), singles)
        print("OK")
        """
    )
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        JAX_PLATFORMS="cpu",
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK" in out.stdout
