"""`simulate(..., adjoint="interpolated")`: the continuous adjoint against the closed
form of a linear ODE (matrix exponential and its Frechet derivative, scipy), converging
as its tolerance tightens; against the discrete adjoint and central differences on the
6-DOF canopy at purely axial flow (the singular point of the flow angles) and through
the ground event; bad input refused or flagged."""

import pathlib

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import kitejax as kj

from .test_adjoint import _central, _fall_loss
from .test_simulate import _LinearDragFall

ROOT = pathlib.Path(__file__).resolve().parents[2]


class _Affine(kj.AbstractSystem):
    """`y' = A(p) y + b`, a damped oscillator with a constant forcing."""

    damping: jax.Array
    omega: jax.Array
    force: jax.Array

    def matrix(self):
        return jnp.array(
            [[-self.damping, self.omega], [-self.omega, -0.5 * self.damping]]
        )

    def state_names(self):
        return ("x", "v")

    def vector_field(self, t, y, controls):
        return self.matrix() @ y + jnp.stack([self.force, 0.0 * self.force])

    def outputs(self, t, y, controls):
        return {"x": y[0]}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {
            "damping": kj.ParamRef(lambda s: s.damping),
            "omega": kj.ParamRef(lambda s: s.omega),
            "force": kj.ParamRef(lambda s: s.force),
        }


TS = np.linspace(0.0, 5.0, 11)  # includes t0: a save at the start


def _affine_closed_form(p, y0):
    """Loss `sum_j |y(t_j)|^2` and its gradient in `(p, y0)` from the augmented
    matrix exponential `y(t) = expm(t [[A, b], [0, 0]]) [y0; 1]` and its Frechet
    derivative (scipy), independent of any ODE solver."""
    d, w, f = p

    def aug(d, w, f):
        m = np.zeros((3, 3))
        m[:2, :2] = [[-d, w], [-w, -0.5 * d]]
        m[0, 2] = f
        return m

    m = aug(d, w, f)
    dirs = [aug(1, 0, 0) - aug(0, 0, 0), aug(0, 1, 0) - aug(0, 0, 0), aug(0, 0, 1)]
    x0 = np.array([*y0, 1.0])
    loss, g_p, g_y0 = 0.0, np.zeros(3), np.zeros(2)
    for t in TS:
        e = scipy.linalg.expm(t * m)
        y = (e @ x0)[:2]
        loss += y @ y
        for i, dm in enumerate(dirs):
            de = scipy.linalg.expm_frechet(t * m, t * dm, compute_expm=False)
            g_p[i] += 2 * y @ (de @ x0)[:2]
        g_y0 += 2 * e[:2, :2].T @ y
    return loss, g_p, g_y0


def _affine_loss(p, y0, adjoint):
    system = _Affine(damping=p[0], omega=p[1], force=p[2])
    tr = kj.simulate(system, y0, 0.0, 5.0, ts=jnp.asarray(TS), adjoint=adjoint,
                     rtol=1e-10, atol=1e-10)  # fmt: skip
    return jnp.sum(tr.ys**2)


def test_linear_ode_against_matrix_exponential_and_converging():
    """Tsit5 backward at tightening tolerances: the error falls; the default (Dopri8)
    close to the forward's own accuracy."""
    p, y0 = jnp.array([0.3, 2.0, 0.7]), jnp.array([1.0, -0.5])
    loss_ref, gp_ref, gy_ref = _affine_closed_form(np.asarray(p), np.asarray(y0))
    ref = np.concatenate([gp_ref, gy_ref])

    # One compilation for the Tsit5 tolerances (traced leaves of the adjoint).
    vg = eqx.filter_jit(jax.value_and_grad(_affine_loss, argnums=(0, 1)))

    def error(adjoint):
        val, (g_p, g_y) = vg(p, y0, adjoint)
        np.testing.assert_allclose(float(val), loss_ref, rtol=1e-8)
        g = np.concatenate([np.asarray(g_p), np.asarray(g_y)])
        return np.max(np.abs(g - ref) / np.abs(ref))

    errors = [
        error(kj.InterpolatedAdjoint(rtol=r, atol=r, solver=diffrax.Tsit5()))
        for r in (1e-2, 1e-4, 1e-6, 1e-8)
    ]
    # The error falls as the adjoint's tolerance tightens (measured 3.5e-3, 4.5e-4,
    # 1.8e-6, ...: >= 5x per two decades), to the forward's accuracy.
    assert all(b < a / 5 for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 1e-7, errors
    assert error(kj.InterpolatedAdjoint()) < 2e-6, errors


def test_ground_event_gradient():
    """Landing time and state (the loss has t_end and y_end) through the event."""
    p = jnp.array([0.5, 9.81, 1.0])
    vg_i = jax.jit(jax.value_and_grad(lambda q: _fall_loss(q, "interpolated")))
    vg_d = jax.jit(jax.value_and_grad(lambda q: _fall_loss(q, "discrete")))
    (v_i, g_i), (v_d, g_d) = vg_i(p), vg_d(p)
    assert float(v_i) == float(v_d)  # the same forward solve
    np.testing.assert_allclose(np.asarray(g_i), np.asarray(g_d), rtol=1e-6)
    fd = _central(lambda q: vg_d(q)[0], p)
    np.testing.assert_allclose(np.asarray(g_i), fd, rtol=1e-5)


def _axial_loss(system, names, p, adjoint, t1):
    y0 = kj.canopy_initial_state(
        (0.0, 0.0, -500.0), seed_angles=(0.0, 0.0, 0.0), v_body=(6.0, 0.0, 0.0)
    )
    ts = jnp.linspace(0.0, t1, 21)
    tr = kj.simulate(system.with_parameters(names, p), y0, 0.0, t1, ts=ts,
                     adjoint=adjoint, rtol=1e-10, atol=1e-12)  # fmt: skip
    return jnp.sum(tr.ys[:, :3] ** 2) * 1e-4 + jnp.sum(tr.ys[:, 7:] ** 2)


@pytest.mark.slow  # ~13 s, mostly compiling the canopy's VJP
def test_canopy_axial_descent_against_fd():
    """Purely axial flow (hanging vertically, velocity along the axis): the nominal
    descent, where the flow angles are singular."""
    system = kj.load_system(ROOT / "data" / "systems" / "axisym_canopy_48kg.toml")
    names = ["lambda_11", "mass"]
    p = system.get_parameters(names)
    vg = jax.jit(jax.value_and_grad(
        lambda q: _axial_loss(system, names, q, "interpolated", 2.0)))  # fmt: skip
    g_i = vg(p)[1]
    assert np.all(np.isfinite(np.asarray(g_i)))
    fd = _central(lambda q: vg(q)[0], p, rel=1e-5)
    np.testing.assert_allclose(np.asarray(g_i), fd, rtol=1e-5)


@pytest.mark.slow
def test_canopy_axial_descent_against_discrete():
    system = kj.load_system(ROOT / "data" / "systems" / "axisym_canopy_48kg.toml")
    names = ["lambda_11", "lambda_22", "mass"]
    p = system.get_parameters(names)
    g_i = jax.jit(jax.grad(lambda q: _axial_loss(system, names, q, "interpolated", 4.0)))(
        p
    )
    g_d = jax.jit(jax.grad(lambda q: _axial_loss(system, names, q, "discrete", 4.0)))(p)
    np.testing.assert_allclose(np.asarray(g_i), np.asarray(g_d), rtol=1e-6)


@pytest.mark.slow
def test_interpolated_under_vmap_equals_per_member_loop():
    ks = jnp.array([0.3, 0.5, 0.9])

    def loss(k):
        return _fall_loss(jnp.stack([k, jnp.array(9.81), jnp.array(1.0)]), "interpolated")

    batched = jax.vmap(jax.grad(loss))(ks)
    looped = [float(jax.grad(loss)(k)) for k in ks]
    np.testing.assert_allclose(np.asarray(batched), looped, rtol=1e-10)


def test_bad_input_refused():
    system = _LinearDragFall(k=jnp.array(0.5), g=jnp.array(9.81))
    y0 = jnp.array([100.0, 0.0])
    with pytest.raises(ValueError, match='adjoint="interpolated" needs an explicit'):
        kj.simulate(
            system, y0, 0.0, 1.0, solver=diffrax.Kvaerno5(), adjoint="interpolated"
        )
    with pytest.raises(ValueError, match="rtol must be positive and finite, got -1.0"):
        kj.InterpolatedAdjoint(rtol=-1.0)
    with pytest.raises(ValueError, match="atol must be positive and finite, got nan"):
        kj.InterpolatedAdjoint(atol=float("nan"))
    with pytest.raises(ValueError, match="rtol must be a scalar"):
        kj.InterpolatedAdjoint(rtol=[1e-6, 1e-6])
    with pytest.raises(ValueError, match="solver must be an explicit Runge-Kutta"):
        kj.InterpolatedAdjoint(solver=diffrax.Kvaerno5())
    with pytest.raises(ValueError, match="max_steps must be a positive int, got 0"):
        kj.InterpolatedAdjoint(max_steps=0)
    with pytest.raises(ValueError, match="'interpolated'"):
        kj.simulate(system, y0, 0.0, 1.0, adjoint="interpolate")


def _end_loss(k, adjoint, weight):
    system = _LinearDragFall(k=k, g=jnp.array(9.81))
    tr = kj.simulate(system, jnp.array([1e4, 0.0]), 0.0, 5.0, adjoint=adjoint)
    return jnp.sum(tr.y_end * weight)


def test_non_finite_backward_is_an_error_not_nan():
    """A non-finite adjoint (NaN cotangent of the end state) is raised at run time
    with the reason, never returned as a NaN gradient."""
    with pytest.raises(Exception, match="backward solve failed"):
        jax.grad(_end_loss)(jnp.array(0.5), "interpolated", jnp.array([jnp.nan, 1.0]))


@pytest.mark.slow
def test_backward_max_steps_is_an_error():
    with pytest.raises(Exception, match="max_steps reached"):
        jax.grad(_end_loss)(jnp.array(0.5), kj.InterpolatedAdjoint(max_steps=2),
                            jnp.array([1.0, 1.0]))  # fmt: skip


@pytest.mark.slow
def test_linear_ode_with_jump_times():
    """Backward steps that land on `jump_ts` (between and on save times) as well."""
    p, y0 = jnp.array([0.3, 2.0, 0.7]), jnp.array([1.0, -0.5])
    _, gp_ref, gy_ref = _affine_closed_form(np.asarray(p), np.asarray(y0))

    def loss(q, y):
        tr = kj.simulate(_Affine(damping=q[0], omega=q[1], force=q[2]), y, 0.0, 5.0,
                         ts=jnp.asarray(TS), adjoint="interpolated", rtol=1e-10,
                         atol=1e-10, jump_ts=jnp.array([1.25, 2.0, 3.3]))  # fmt: skip
        return jnp.sum(tr.ys**2)

    g_p, g_y = jax.jit(jax.grad(loss, argnums=(0, 1)))(p, y0)
    np.testing.assert_allclose(np.asarray(g_p), gp_ref, rtol=2e-6)
    np.testing.assert_allclose(np.asarray(g_y), gy_ref, rtol=2e-6)
