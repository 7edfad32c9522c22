"""simulate() on a minimal system with a closed form: a ball falling with linear drag."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj


class _LinearDragFall(kj.AbstractSystem):
    k: jax.Array  # drag per unit mass (1/s)
    g: jax.Array

    def state_names(self):
        return ("h (m)", "vz_up (m/s)")

    def vector_field(self, t, y, controls):
        return jnp.stack([y[1], -self.g - self.k * y[1]])

    def outputs(self, t, y, controls):
        return {"h": y[0]}

    def termination_height(self, t, y):
        return y[0]

    def parameter_refs(self):
        return {
            "k": kj.ParamRef(lambda s: s.k, positive=True),
            "g": kj.ParamRef(lambda s: s.g),
        }


def _closed_form_h(t, h0, k, g):
    vt = g / k
    return h0 - vt * t + vt / k * (1 - np.exp(-k * t))


def test_simulate_closed_form_and_impact():
    sysm = _LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81))
    y0 = jnp.array([100.0, 0.0])
    ts = jnp.linspace(0.0, 60.0, 61)
    traj = kj.simulate(sysm, y0, 0.0, 60.0, ts=ts)
    assert bool(traj.impacted) and bool(traj.success)
    ok = np.asarray(traj.valid)
    np.testing.assert_allclose(
        np.asarray(traj.ys[ok, 0]),
        _closed_form_h(np.asarray(ts[ok]), 100.0, 0.5, 9.81),
        rtol=1e-7,
        atol=1e-6,
    )
    # Impact time: root of the closed form (bisection reference).
    lo, hi = 0.0, 60.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _closed_form_h(mid, 100.0, 0.5, 9.81) > 0 else (lo, mid)
    np.testing.assert_allclose(float(traj.t_end), lo, rtol=1e-8)
    assert abs(float(traj.y_end[0])) < 1e-7


def test_impact_time_gradient_matches_finite_difference():
    y0 = jnp.array([100.0, 0.0])

    def t_impact(k):
        sysm = _LinearDragFall(k=k, g=jnp.array(9.81))
        return kj.simulate(sysm, y0, 0.0, 60.0, ts=jnp.array([0.0, 1.0])).t_end

    k = jnp.array(0.5)
    g = jax.grad(t_impact)(k)
    eps = 1e-5
    fd = (t_impact(k + eps) - t_impact(k - eps)) / (2 * eps)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


def test_named_parameters_roundtrip():
    sysm = _LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81))
    assert sysm.parameter_names() == ("k", "g")
    s2 = sysm.with_parameters(["g", "k"], jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(s2.get_parameters(["k", "g"]), [2.0, 1.0])
    assert sysm.positive_parameters() == frozenset({"k"})
    import pytest

    with pytest.raises(ValueError, match="unknown parameter name"):
        sysm.get_parameters(["nope"])
    assert isinstance(s2, eqx.Module)


def test_new_parameter_values_and_times_reuse_one_compilation():
    from kitejax.analysis._simulate import _simulate_jit

    y0 = jnp.array([100.0, 0.0])
    ts = jnp.linspace(0.0, 5.0, 11)
    kj.simulate(_LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81)), y0, 0.0, 5.0, ts=ts)
    before = _simulate_jit._cached._cache_size()
    for k, t1 in [(0.3, 5.0), (0.7, 4.0), (1.1, 3.5)]:
        sysm = _LinearDragFall(k=jnp.array(k), g=jnp.array(9.81))
        traj = kj.simulate(sysm, y0 * k, 0.0, t1, ts=ts * t1 / 5.0)
        assert bool(traj.success)
    assert _simulate_jit._cached._cache_size() == before


@pytest.mark.parametrize(
    "adjoint", ["recursive", pytest.param("discrete", marks=pytest.mark.slow)]
)
def test_new_tolerances_reuse_one_compilation(adjoint):
    """`rtol`/`atol` are traced: new values hit the compiled solve (diffrax's
    recursive and kitejax's discrete adjoint paths alike), and they still act."""
    from kitejax.analysis._simulate import _simulate_jit

    y0 = jnp.array([100.0, 0.0])
    sysm = _LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81))
    kj.simulate(sysm, y0, 0.0, 5.0, rtol=1e-4, atol=1e-6, adjoint=adjoint)
    before = _simulate_jit._cached._cache_size()
    steps = [
        int(kj.simulate(sysm, y0, 0.0, 5.0, rtol=r, atol=a, adjoint=adjoint).num_steps)
        for r, a in [(1e-6, 1e-8), (1e-10, 1e-12), (jnp.array(1e-8), 1e-10)]
    ]
    assert _simulate_jit._cached._cache_size() == before
    assert steps[0] < steps[2] < steps[1]  # tighter tolerances, more steps
    with pytest.raises(ValueError, match="rtol must be a scalar"):
        kj.simulate(sysm, y0, 0.0, 5.0, rtol=jnp.array([1e-6, 1e-6]))


# ----------------------------------------------------------- failures: raise or flag
class _BlowUp(kj.AbstractSystem):
    """dh/dt = -1 / (2 sqrt(h - h_min)): from h0 = h_min + 1,
    h = h_min + (1 - 3 t / 4)^(2/3), which reaches h_min at t = 4/3 with an infinite
    rate; below it the rate is NaN, so the solve cannot reach a later t1."""

    h_min: jax.Array

    def state_names(self):
        return ("h (m)",)

    def vector_field(self, t, y, controls):
        return -0.5 / jnp.sqrt(y - self.h_min)

    def outputs(self, t, y, controls):
        return {"h": y[0]}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {"h_min": kj.ParamRef(lambda s: s.h_min)}


FALL = _LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81))
Y_FALL = jnp.array([100.0, 0.0])


def _short(y0=Y_FALL, **kw):
    # 60 s with at most 5 steps: the solver stops early (max_steps_reached)
    return kj.simulate(FALL, y0, 0.0, 60.0, max_steps=5, stop_at_ground=False, **kw)


def test_failed_simulation_raises_naming_the_reason_or_flags_it():
    with pytest.raises(kj.SimulationError, match="max_steps_reached") as info:
        _short()
    err = info.value
    assert err.reason == "max_steps_reached" and err.num_steps == 5
    assert 0.0 < err.t_end < 60.0
    assert "t1 = 60 s" in str(err) and "throw=False" in str(err)
    # throw=False: the partial trajectory, flagged
    tr = _short(throw=False)
    assert not bool(tr.success) and not bool(tr.impacted)
    assert tr.result == kj.analysis._simulate.diffrax.RESULTS.max_steps_reached
    assert float(tr.t_end) == err.t_end
    # the samples after the stop are masked (inf), not a silently shortened array
    valid = np.asarray(tr.valid)
    assert valid[0] and not valid[-1]
    assert np.all(np.asarray(tr.ts)[valid] <= err.t_end)


def test_non_finite_rates_raise():
    s = _BlowUp(h_min=jnp.array(99.0))
    with pytest.raises(kj.SimulationError, match="simulate failed at t = ") as info:
        kj.simulate(s, jnp.array([100.0]), 0.0, 2.0, max_steps=2000)
    assert info.value.t_end < 4 / 3
    tr = kj.simulate(s, jnp.array([100.0]), 0.0, 2.0, max_steps=2000, throw=False)
    assert not bool(tr.success) and float(tr.t_end) == info.value.t_end
    # reaching t1 before the rate fails is a success (the same system)
    ok = kj.simulate(s, jnp.array([100.0]), 0.0, 1.0)
    np.testing.assert_allclose(float(ok.y_end[0]), 99.0 + 0.25 ** (2 / 3), rtol=1e-9)


def test_failure_under_jit_and_vmap_raises_by_default_and_flags_with_throw_false():
    f = eqx.filter_jit(lambda y: _short(y).ys)
    with pytest.raises(Exception, match="max_steps_reached"):
        jax.block_until_ready(f(Y_FALL))
    # vmap: one failing member makes the batch raise (as diffrax's throw=True) ...
    k = jnp.array([0.5, 1e4])  # the stiff drag needs ~1e4 explicit steps over 1 s

    def one(k, **kw):
        s = FALL.with_parameters(["k"], k[None])
        return kj.simulate(s, Y_FALL, 0.0, 1.0, max_steps=200, **kw)

    with pytest.raises(Exception, match="max_steps_reached"):
        jax.block_until_ready(jax.vmap(one)(k).ys)
    # ... and with throw=False each member is flagged on its own
    tr = jax.vmap(lambda k: one(k, throw=False))(k)
    assert np.asarray(tr.success).tolist() == [True, False]
    np.testing.assert_allclose(np.asarray(tr.ys[0]), np.asarray(one(k[0]).ys), rtol=1e-12)


def test_gradient_through_a_successful_simulation_is_unchanged_by_throw():
    def loss(k, throw):
        s = FALL.with_parameters(["k"], k[None])
        return kj.simulate(s, Y_FALL, 0.0, 2.0, throw=throw).y_end[0]

    g = jax.grad(loss)(jnp.array(0.5), True)
    np.testing.assert_array_equal(g, jax.grad(loss)(jnp.array(0.5), False))
    # d h(2) / dk of the closed form
    h = 1e-6
    fd = (_closed_form_h(2.0, 100.0, 0.5 + h, 9.81)
          - _closed_form_h(2.0, 100.0, 0.5 - h, 9.81)) / (2 * h)  # fmt: skip
    np.testing.assert_allclose(float(g), fd, rtol=1e-6)


def test_batches_flag_failures_and_refuse_throw():
    sysb = kj.batch_parameters(FALL, ["k"], jnp.array([[0.5], [1e4]]))
    ens = kj.simulate_ensemble(sysb, Y_FALL, 0.0, 1.0, max_steps=200)
    assert np.asarray(ens.success).tolist() == [True, False]
    with pytest.raises(ValueError, match="simulate_ensemble does not take throw"):
        kj.simulate_ensemble(sysb, Y_FALL, 0.0, 1.0, throw=True)
    with pytest.raises(ValueError, match="local_sensitivities does not take throw"):
        kj.local_sensitivities(FALL, Y_FALL, 0.0, 1.0, ["k"], quantities=["t_end"],
                               throw=False)  # fmt: skip
