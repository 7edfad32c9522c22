"""`simulate(..., adjoint="discrete")`: the hand-written discrete adjoint gives the
gradient of autodiff through diffrax (`adjoint="recursive"`) to rounding, and central
finite differences to their truncation error: with and without the ground event, for
saved points, the end state and the impact time, and for the 6-DOF canopy at purely
axial flow (the nominal vertical descent, where the flow angles are singular)."""

import pathlib

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj

from .test_simulate import _LinearDragFall

ROOT = pathlib.Path(__file__).resolve().parents[2]
Y0 = jnp.array([100.0, 0.0])
TS = jnp.linspace(0.0, 60.0, 61)


def _fall_loss(p, adjoint, scale=1.0):
    """A loss of saved heights, the end state and the end time; `scale` lifts the
    start so that the ground is (1.0: at 7 s) or is not (100.0) reached."""
    system = _LinearDragFall(k=p[0], g=p[1])
    tr = kj.simulate(
        system, Y0 * p[2] * scale, 0.0, 60.0, ts=TS, adjoint=adjoint, rtol=1e-10,
        atol=1e-10,
    )  # fmt: skip
    ys = jnp.where(tr.valid[:, None], tr.ys, 0.0)
    return jnp.sum(ys**2) * 1e-3 + tr.t_end**2 + jnp.sum(tr.y_end**2) * 1e-2


def _central(fn, p, rel=1e-6):
    cols = []
    for i in range(p.shape[0]):
        e = jnp.zeros_like(p).at[i].set(rel * abs(float(p[i])))
        cols.append((fn(p + e) - fn(p - e)) / (2 * rel * abs(float(p[i]))))
    return np.asarray(cols)


def test_discrete_matches_recursive_and_finite_differences():
    """With the impact (start at 100 m: ground at 7 s) and without (10 km)."""
    vg_d = jax.jit(jax.value_and_grad(lambda q, s: _fall_loss(q, "discrete", s)))
    vg_r = jax.jit(jax.value_and_grad(lambda q, s: _fall_loss(q, "recursive", s)))
    p = jnp.array([0.5, 9.81, 1.0])
    for scale in (jnp.array(1.0), jnp.array(100.0)):
        (v_d, g_d), (v_r, g_r) = vg_d(p, scale), vg_r(p, scale)
        assert float(v_d) == float(v_r)  # the same forward solve
        np.testing.assert_allclose(np.asarray(g_d), np.asarray(g_r), rtol=1e-10)
        fd = _central(lambda q, s=scale: vg_d(q, s)[0], p)
        np.testing.assert_allclose(np.asarray(g_d), fd, rtol=1e-5)


def test_discrete_rejects_implicit_solvers():
    system = _LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81))
    with pytest.raises(ValueError, match="explicit Runge-Kutta"):
        kj.simulate(system, Y0, 0.0, 1.0, solver=diffrax.Kvaerno5(), adjoint="discrete")


@pytest.mark.slow
def test_discrete_under_vmap_equals_per_member_loop():
    ks = jnp.array([0.3, 0.5, 0.9])

    def loss(k):
        return _fall_loss(jnp.stack([k, jnp.array(9.81), jnp.array(1.0)]), "discrete")

    batched = jax.vmap(jax.grad(loss))(ks)
    looped = [float(jax.grad(loss)(k)) for k in ks]
    np.testing.assert_allclose(np.asarray(batched), looped, rtol=1e-12)


@pytest.mark.slow
def test_canopy_axial_descent_gradient():
    """Purely axial flow (hanging vertically, velocity along the axis): the nominal
    descent, the singular point of the flow angles."""
    system = kj.load_system(ROOT / "data" / "systems" / "axisym_canopy_48kg.toml")
    names = ["lambda_11", "lambda_22", "mass"]
    y0 = kj.canopy_initial_state(
        (0.0, 0.0, -500.0), seed_angles=(0.0, 0.0, 0.0), v_body=(6.0, 0.0, 0.0)
    )
    ts = jnp.linspace(0.0, 4.0, 41)

    def loss(p, adjoint):
        tr = kj.simulate(system.with_parameters(names, p), y0, 0.0, 4.0, ts=ts,
                         adjoint=adjoint, rtol=1e-10, atol=1e-12)  # fmt: skip
        return jnp.sum(tr.ys[:, :3] ** 2) * 1e-4 + jnp.sum(tr.ys[:, 7:] ** 2)

    p = system.get_parameters(names)
    g_d = jax.jit(jax.grad(lambda q: loss(q, "discrete")))(p)
    g_r = jax.jit(jax.grad(lambda q: loss(q, "recursive")))(p)
    np.testing.assert_allclose(np.asarray(g_d), np.asarray(g_r), rtol=1e-9)
    fd = _central(jax.jit(lambda q: loss(q, "discrete")), p, rel=1e-5)
    np.testing.assert_allclose(np.asarray(g_d), fd, rtol=1e-5)
