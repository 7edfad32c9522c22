"""Control schedules: interpolation (vs numpy/scipy), holds, gaps, jumps, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import interp1d

from kitejax.physics._controls import (
    AbstractControl,
    ConstantControl,
    ControlSchedule,
    NoControl,
)

TS = np.array([0.0, 1.0, 2.5, 4.0, 7.0])
D = np.array([0.0, 0.2, 0.2, 0.6, 0.1])
DD = np.array([0.0, 0.0, -0.3, 0.3, 0.0])
QUERY = np.array([-1.0, 0.0, 0.4, 1.0, 1.7, 2.5, 3.99, 4.0, 5.5, 7.0, 9.0])


def eval_many(ctrl, ts):
    return np.asarray(jax.jit(jax.vmap(ctrl))(jnp.asarray(ts)))


def test_no_and_constant_control():
    assert isinstance(NoControl(), AbstractControl)
    np.testing.assert_array_equal(NoControl()(3.0), [0.0, 0.0])
    np.testing.assert_array_equal(ConstantControl(0.4, -0.1)(3.0), [0.4, -0.1])
    assert NoControl().jump_times() is None
    assert ConstantControl(0.4).jump_times() is None


def test_linear_matches_scipy():
    ctrl = ControlSchedule(TS, D, DD)
    out = eval_many(ctrl, QUERY)
    for k, v in enumerate((D, DD)):
        ref = interp1d(TS, v, kind="linear", bounds_error=False, fill_value=(v[0], v[-1]))
        np.testing.assert_allclose(out[:, k], ref(QUERY), atol=1e-14)
    assert ctrl.jump_times() is None
    np.testing.assert_array_equal(ControlSchedule(TS, D, jumps=True).jump_times(), TS)


def test_previous_matches_scipy_and_reports_jumps():
    ctrl = ControlSchedule(TS, D, DD, interpolation="previous")
    out = eval_many(ctrl, QUERY)
    for k, v in enumerate((D, DD)):
        ref = interp1d(
            TS, v, kind="previous", bounds_error=False, fill_value=(v[0], v[-1])
        )
        np.testing.assert_allclose(out[:, k], ref(QUERY), atol=1e-14)
    np.testing.assert_array_equal(ctrl.jump_times(), TS[1:])


def test_single_breakpoint_is_constant():
    ctrl = ControlSchedule([2.0], [0.3], [0.1], interpolation="previous")
    np.testing.assert_allclose(eval_many(ctrl, [-5.0, 2.0, 9.0]), [[0.3, 0.1]] * 3)
    assert ctrl.jump_times() is None
    ctrl = ControlSchedule([2.0], [0.3])
    np.testing.assert_allclose(ctrl(7.0), [0.3, 0.0])


@pytest.mark.parametrize("interpolation", ["linear", "previous"])
def test_gradients_in_values_vs_finite_differences(interpolation):
    # A loss that is not quadratic in the controls, so that a wrong interpolation
    # weight cannot hide in a constant second derivative.
    def f(u):
        return jnp.sin(2.0 * u[0]) * jnp.exp(u[1]) + u[0] ** 3

    def f_u(u):  # its gradient by hand
        return np.array([2 * np.cos(2 * u[0]) * np.exp(u[1]) + 3 * u[0] ** 2,
                         np.sin(2 * u[0]) * np.exp(u[1])])  # fmt: skip

    def loss(values, t):
        return f(
            ControlSchedule(TS, values[0], values[1], interpolation=interpolation)(t)
        )

    vals = np.stack([D, DD])
    g = jax.jit(jax.grad(loss))
    jloss = jax.jit(loss)
    h = 1e-6
    for t in [0.4, 1.0, 2.5, 3.2, 5.9, 8.0]:
        grad = np.asarray(g(vals, t))
        num = np.zeros_like(grad)
        for i in range(2):
            for j in range(TS.size):
                e = np.zeros_like(grad)
                e[i, j] = h
                num[i, j] = (float(jloss(vals + e, t)) - float(jloss(vals - e, t))) / (
                    2 * h
                )
        np.testing.assert_allclose(grad, num, rtol=0, atol=1e-8)
        # Closed form: f'(u(t)) times each breakpoint's interpolation weight (hat
        # functions for linear, the held breakpoint for previous).
        if interpolation == "linear":
            w = np.array([np.interp(t, TS, e) for e in np.eye(TS.size)])
            u = np.array([np.interp(t, TS, D), np.interp(t, TS, DD)])
        else:
            w = np.eye(TS.size)[max(0, np.searchsorted(TS, t, side="right") - 1)]
            u = vals[:, max(0, np.searchsorted(TS, t, side="right") - 1)]
        np.testing.assert_allclose(grad, np.outer(f_u(u), w), rtol=1e-12, atol=1e-14)


def test_time_derivative_of_linear_schedule():
    ctrl = ControlSchedule(TS, D, DD)
    du = jax.jacfwd(ctrl)(1.7)
    np.testing.assert_allclose(du, [0.0, -0.3 / 1.5], atol=1e-14)


def test_from_series_fills_gaps():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    d = np.array([np.nan, 1.0, np.nan, np.nan, 4.0, np.nan])
    dd = np.array([0.0, 0.0, 0.5, np.nan, np.nan, 1.0])
    ctrl = ControlSchedule.from_series(t, d, dd)
    np.testing.assert_allclose(ctrl.delta, [1.0, 1.0, 2.0, 3.0, 4.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(
        ctrl.delta_delta, [0, 0, 0.5, 2 / 3, 5 / 6, 1.0], atol=1e-12
    )
    # NaN times are dropped with their samples.
    ctrl = ControlSchedule.from_series([0.0, np.nan, 1.0], [1.0, 5.0, 3.0])
    np.testing.assert_allclose(ctrl.ts, [0.0, 1.0])
    np.testing.assert_allclose(ctrl(0.5), [2.0, 0.0])


@pytest.mark.parametrize(
    "make, match",
    [
        (
            lambda: ControlSchedule([0.0, 1.0, 1.0], [0, 1, 2]),
            r"strictly increasing: ts\[1\]",
        ),
        (
            lambda: ControlSchedule([0.0, 2.0, 1.0], [0, 1, 2]),
            r"ts\[1\] = 2.0 >= ts\[2\]",
        ),
        (lambda: ControlSchedule([0.0, 1.0], [0, 1, 2]), r"delta has shape \(3,\)"),
        (lambda: ControlSchedule([0.0, 1.0], [0, np.nan]), r"delta\[1\] = nan"),
        (lambda: ControlSchedule([], []), r"at least one time"),
        (lambda: ControlSchedule([0.0, 1.0], [0, 1], interpolation="cubic"), r"'cubic'"),
        (
            lambda: ControlSchedule.from_series([0.0, 1.0], [np.nan, np.nan]),
            r"channel delta is NaN at every sample",
        ),
        (
            lambda: ControlSchedule.from_series([0.0, 1.0], [0.0, 1.0], [np.nan] * 2),
            r"channel delta_delta is NaN",
        ),
        (lambda: ControlSchedule.from_series([1.0, 0.0], [0, 1]), r"strictly increasing"),
        (lambda: ConstantControl(np.inf), r"ConstantControl.delta must be finite"),
    ],
)
def test_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_vmap_over_schedule_values_equals_loop():
    vals = jnp.asarray(np.stack([D, 2 * D, -D]))
    f = jax.jit(jax.vmap(lambda v: ControlSchedule(TS, v, DD)(3.3)))
    loop = np.stack([ControlSchedule(TS, np.asarray(v), DD)(3.3) for v in vals])
    np.testing.assert_allclose(f(vals), loop, rtol=1e-14)


@pytest.mark.slow
def test_jump_times_let_diffrax_integrate_steps_exactly():
    # y' = delta(t) with a zero-order-hold schedule: y(t1) is the exact area under the
    # steps. With jump_ts the adaptive solver steps onto each discontinuity, and the
    # result is exact to rounding with few rejected steps.
    import diffrax

    ctrl = ControlSchedule(TS, D, DD, interpolation="previous")
    term = diffrax.ODETerm(lambda t, y, args: args(t)[0])
    exact = float(np.sum(D[:-1] * np.diff(TS)) + D[-1] * 1.5)
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Tsit5(),
        t0=0.0,
        t1=8.5,
        dt0=0.1,
        y0=jnp.array(0.0),
        args=ctrl,
        stepsize_controller=diffrax.PIDController(
            rtol=1e-10, atol=1e-12, jump_ts=ctrl.jump_times()
        ),
    )
    np.testing.assert_allclose(sol.ys[-1], exact, rtol=1e-12)
    assert int(sol.stats["num_rejected_steps"]) <= 2


@pytest.mark.parametrize("interpolation", ["linear", "previous"])
def test_constructor_under_jit_and_vmap_directly_equals_a_loop(interpolation):
    # The constructor itself transformed (every argument traced, the times included):
    # the concrete checks are skipped for traced times, the values agree with a loop.
    tss = np.stack([TS, 1.5 * TS, TS + 0.25])
    ds = np.stack([D, 2 * D, -D])

    def at(ts, d):
        return ControlSchedule(ts, d, DD, interpolation=interpolation)(3.3)

    vm = jax.jit(jax.vmap(at))(jnp.asarray(tss), jnp.asarray(ds))
    loop = np.stack([at(t, d) for t, d in zip(tss, ds, strict=True)])
    np.testing.assert_allclose(vm, loop, rtol=1e-14)
    built = jax.vmap(ControlSchedule)(jnp.asarray(tss), jnp.asarray(ds))
    np.testing.assert_allclose(built.ts, tss)
    jit_built = jax.jit(ControlSchedule)(jnp.asarray(TS), jnp.asarray(D))
    np.testing.assert_allclose(jit_built(QUERY[4]), ControlSchedule(TS, D)(QUERY[4]))
    with pytest.raises(ValueError, match="1-D array"):
        jax.jit(ControlSchedule)(jnp.zeros((2, 2)), jnp.zeros((2, 2)))
