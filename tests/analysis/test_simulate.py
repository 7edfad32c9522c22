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
