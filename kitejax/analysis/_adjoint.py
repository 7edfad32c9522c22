"""A discrete adjoint for `simulate(..., adjoint="discrete")`.

The forward pass is diffrax's own adaptive solve, run once without differentiation,
that also keeps the state at every accepted step (`SaveAt(steps=True)`: `max_steps`
states of memory). The backward pass sweeps once over the accepted steps, last to
first, in one `lax.while_loop`: each step's Runge-Kutta stages are replayed from its
stored start state with its stored times (the solver's Butcher tableau, a loop over
the stages) and transposed stage by stage, one `jax.vjp` of the vector field each
(only the differentiated leaves get cotangents), the saved points inside the step
adding their cotangents through the solver's dense interpolant. diffrax's step-size
controller is non-differentiable (its step factors are `stop_gradient`ed), so
differentiating the discrete solution on the fixed accepted grid is what `jax.grad`
through diffrax computes: the same gradient, without diffrax's transposed loop
machinery (controller, event checks, save loop).

The ground event: the forward solve stops at the end of the step in which the height
changes sign (a boolean diffrax event), then finds the root of the height on that
step's interpolant with the same Newton root finder `simulate` gives diffrax, and
blanks the saves after it, as diffrax does. Its derivative is the implicit-function
one: `t* = t0* - g(t0*, y(t0*)) / stop_gradient(dg/dt)`, exact to first order.

Derivatives with respect to the times (`t0`, `t1`, `ts`, `dt0`, `jump_ts`) are zero
under this adjoint; the system, the controls and `y0` are differentiated.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
import optimistix as optx
from jax import lax

__all__ = ["DiscreteAdjoint", "discrete_solve"]


class DiscreteAdjoint(eqx.Module):
    """Marker selected by `simulate(..., adjoint="discrete")` (see the module doc)."""


def _field(t, y, args):
    system, controls = args
    return system.vector_field(t, y, controls)


_TERM = diffrax.ODETerm(_field)


def _root_finder():
    return optx.Newton(rtol=1e-10, atol=1e-10)


def _tableau(solver):
    """`(A, b, c)` of an explicit Runge-Kutta solver as dense float arrays."""
    tab = solver.tableau
    n = len(tab.b_sol)
    A = np.zeros((n, n))
    for i, row in enumerate(tab.a_lower):
        A[i + 1, : len(row)] = row
    return A, np.asarray(tab.b_sol, float), np.concatenate([[0.0], tab.c])


def _stage_field(args, t, y, h):
    system, controls = args
    return h * system.vector_field(t, y, controls)


def _dense_only_stage(solver) -> bool:
    """Whether the last stage is read by the dense interpolant only (zero weight in
    the solution, no later stage uses it: Tsit5's first-same-as-last stage)."""
    A, b, _ = _tableau(solver)
    return b[-1] == 0.0 and not np.any(A[:, -1])


def _stages(solver, args, y_a, t_a, t_b, n_st=None):
    """Stage inputs `Y_i` and increments `k_i = h f(t_i, Y_i)` of one step, in a
    `fori_loop` over the stages (one vector field in the loop body); with `n_st`
    (possibly traced) only the first `n_st` stages (the others stay zero)."""
    A, _, c = _tableau(solver)
    h = t_b - t_a
    n_all = A.shape[0]

    def body(i, carry):
        Ys, ks = carry
        y_i = y_a + jnp.asarray(A)[i] @ ks
        k_i = _stage_field(args, t_a + jnp.asarray(c)[i] * h, y_i, h)
        return Ys.at[i].set(y_i), ks.at[i].set(k_i)

    zero = jnp.zeros((n_all,) + y_a.shape, y_a.dtype)
    return lax.fori_loop(0, n_all if n_st is None else n_st, body, (zero, zero))


def _step(solver, args, y_a, t_a, t_b):
    """One step of the explicit Runge-Kutta `solver` from `(t_a, y_a)` to `t_b`:
    `(y_b, dense_info)`, from its Butcher tableau (what `solver.step` computes,
    without the error estimate and the solver state)."""
    _, b, _ = _tableau(solver)
    _, ks = _stages(solver, args, y_a, t_a, t_b)
    y_b = y_a + jnp.asarray(b) @ ks
    return y_b, dict(y0=y_a, y1=y_b, k=ks)


def _step_transpose(solver, diff, static, Ys, t_a, t_b, lam, d_bar, n_st=None):
    """Reverse-mode sweep over the stages (inputs `Ys`) of one step: given the
    cotangent `lam` of `y_b` and `d_bar` of the dense info, `(cotangent of y_a, of
    the parameters)`. One vector-field VJP per stage, in a `fori_loop` (stages last
    to first); with `n_st` (possibly traced) only the first `n_st` stages (the
    others must have zero cotangents)."""
    A, b, c = _tableau(solver)
    h = t_b - t_a
    lam = lam + d_bar["y1"]
    k_bar = d_bar["k"] + jnp.asarray(b)[:, None] * lam[None, :]
    n_all = A.shape[0]

    def body(j, carry):
        k_bar, y_bar, p_bar = carry
        i = n_all - 1 - j
        _, pull = jax.vjp(
            lambda d, y: _stage_field(
                eqx.combine(d, static), t_a + jnp.asarray(c)[i] * h, y, h
            ),
            diff,
            Ys[i],
        )
        d_i, y_i = pull(k_bar[i])
        k_bar = k_bar + jnp.asarray(A)[i][:, None] * y_i[None, :]
        return k_bar, y_bar + y_i, jtu.tree_map(jnp.add, p_bar, d_i)

    zero = jtu.tree_map(jnp.zeros_like, diff)
    start = 0 if n_st is None else n_all - n_st
    carry = (k_bar, lam + d_bar["y0"], zero)
    _, y_bar, p_bar = lax.fori_loop(start, n_all, body, carry)
    return y_bar, p_bar


def _interp(solver, t_a, t_b, dense, t):
    return solver.interpolation_cls(t0=t_a, t1=t_b, **dense).evaluate(t)


def _height_on_step(solver, args, t_a, t_b, dense, t):
    system, _ = args
    return system.termination_height(t, _interp(solver, t_a, t_b, dense, t))


def _event_root(solver, args, t_a, t_b, dense):
    """Root of the height on one step's interpolant (Newton from `t_b`, as diffrax)."""
    sol = optx.root_find(
        lambda t, _: _height_on_step(solver, args, t_a, t_b, dense, t),
        _root_finder(),
        y0=t_b,
        options={"lower": t_a, "upper": t_b},
        throw=False,
    )
    return sol.value, sol.result


def _event_end(solver, args, t_a, t_b, dense, t_root):
    """`(t*, y(t*))` with first-order exact derivatives through the root `t_root`."""
    t_root = lax.stop_gradient(t_root)
    g = _height_on_step(solver, args, t_a, t_b, dense, t_root)
    _, dg_dt = jax.jvp(
        lambda t: _height_on_step(
            solver, lax.stop_gradient(args), t_a, t_b, lax.stop_gradient(dense), t
        ),
        (t_root,),
        (jnp.ones_like(t_root),),
    )
    t_star = t_root - g / dg_dt
    return t_star, _interp(solver, t_a, t_b, dense, t_star)


def _sign_changed(t, y, args, **kwargs):
    system, _ = args
    return jnp.sign(system.termination_height(t, y)) != kwargs["sign0"]


def _forward(args, y0, t0, t1, ts, solver, rtol, atol, dt0, max_steps, stop, jump_ts):
    """Diffrax solve keeping every accepted step; `(outputs, residuals)`."""
    event = None
    if stop:
        sign0 = jnp.sign(args[0].termination_height(t0, y0))
        event = diffrax.Event(
            lambda t, y, args, **kw: _sign_changed(t, y, args, sign0=sign0),
            root_finder=_root_finder(),
        )
    saveat = diffrax.SaveAt(
        subs=[
            diffrax.SubSaveAt(ts=ts),
            diffrax.SubSaveAt(t1=True),
            diffrax.SubSaveAt(steps=True),
        ]
    )
    sol = diffrax.diffeqsolve(
        _TERM,
        solver,
        t0,
        t1,
        dt0,
        y0,
        args=args,
        saveat=saveat,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol, jump_ts=jump_ts),
        event=event,
        max_steps=max_steps,
        throw=False,
    )
    (ts_out, t_last, steps_t), (ys, y_last, steps_y) = sol.ts, sol.ys
    n_acc = sol.stats["num_accepted_steps"]
    impacted = sol.result == diffrax.RESULTS.event_occurred
    result = sol.result
    t_end, y_end = t_last[-1], y_last[-1]
    if stop:
        t_a, y_a, t_b = _step_bounds(steps_t, steps_y, n_acc - 1, t0, y0)

        def _root():
            _, dense = _step(solver, args, y_a, t_a, t_b)
            t_root, root_result = _event_root(solver, args, t_a, t_b, dense)
            return t_root, _interp(solver, t_a, t_b, dense, t_root), root_result

        t_end, y_end, root_result = lax.cond(
            impacted & (n_acc > 0),
            _root,
            lambda: (t_end, y_end, optx.RESULTS.successful),
        )
        ys = jnp.where((ts > t_end)[:, None], jnp.inf, ys)
        ts_out = jnp.where(ts > t_end, jnp.inf, ts_out)
        result = diffrax.RESULTS.where(
            root_result == optx.RESULTS.successful,
            result,
            diffrax.RESULTS.promote(root_result),
        )
    out = (ys, t_end, y_end, ts_out, impacted, result, sol.stats["num_steps"])
    return out, (steps_t, steps_y, n_acc, t_end, impacted)


def _step_bounds(steps_t, steps_y, k, t0, y0):
    """Start time, start state and end time of accepted step `k` (0-based)."""
    prev = jnp.maximum(k - 1, 0)
    t_a = jnp.where(k > 0, steps_t[prev], t0)
    y_a = jnp.where(k > 0, steps_y[prev], y0)
    return t_a, y_a, steps_t[jnp.maximum(k, 0)]


def _save_cotangent(solver, t_a, t_b, dense, ts, ys_bar, lo, hi):
    """Cotangent of `dense` from the saves `lo <= j < hi` inside one step."""

    def body(j, acc):
        _, pull = jax.vjp(lambda d: _interp(solver, t_a, t_b, d, ts[j]), dense)
        (d_bar,) = pull(ys_bar[j])
        return jtu.tree_map(jnp.add, acc, d_bar)

    zero = jtu.tree_map(jnp.zeros_like, dense)
    return lax.fori_loop(lo, hi, body, zero)


@eqx.filter_custom_vjp
def discrete_solve(vjp_arg, t0, t1, ts, solver, rtol, atol, dt0, max_steps, stop, jump):
    """`(ys, t_end, y_end, ts, impacted, result, num_steps)` of a solve from
    `vjp_arg = (args, y0)`, differentiated by the discrete adjoint (module doc)."""
    args, y0 = vjp_arg
    out, _ = _forward(
        args, y0, t0, t1, ts, solver, rtol, atol, dt0, max_steps, stop, jump
    )
    return out


@discrete_solve.def_fwd
def _discrete_fwd(
    perturbed, vjp_arg, t0, t1, ts, solver, rtol, atol, dt0, ms, stop, jump
):
    args, y0 = vjp_arg
    return _forward(args, y0, t0, t1, ts, solver, rtol, atol, dt0, ms, stop, jump)


@discrete_solve.def_bwd
def _discrete_bwd(res, grad_obj, perturbed, vjp_arg, t0, t1, ts, solver, *rest):
    steps_t, steps_y, n_acc, t_end, impacted = res
    args, y0 = vjp_arg
    refs = (jnp.zeros(ts.shape + y0.shape, y0.dtype), t_end, y0)
    ys_bar, t_end_bar, y_end_bar = (
        jnp.zeros_like(ref) if g is None else g
        for g, ref in zip(grad_obj[:3], refs, strict=True)
    )
    ys_bar = jnp.where(jnp.isfinite(ys_bar), ys_bar, 0.0)
    # Only the leaves being differentiated get cotangents (the others are constants).
    diff, static = eqx.partition(args, perturbed[0])

    def step_vjp(k, lam, last):
        """Transpose step `k`: `(cotangent of its start state, of the parameters)`."""
        t_a, y_a, t_b = _step_bounds(steps_t, steps_y, k, t0, y0)
        t_hi = jnp.where(last, t_end, t_b)
        lo = jnp.where(k > 0, jnp.searchsorted(ts, t_a, side="right"), 0)
        hi = jnp.searchsorted(ts, t_hi, side="right")

        if not last:
            # A stage only the interpolant reads has a zero cotangent in a step
            # without saves: it is neither replayed nor transposed there.
            n_st = len(_tableau(solver)[1])
            if _dense_only_stage(solver):
                n_st = jnp.where(hi > lo, n_st, n_st - 1)
            Ys, ks = _stages(solver, eqx.combine(diff, static), y_a, t_a, t_b, n_st)
            dense = dict(y0=y_a, y1=y_a + jnp.asarray(_tableau(solver)[1]) @ ks, k=ks)
            d_bar = _save_cotangent(solver, t_a, t_b, dense, ts, ys_bar, lo, hi)
            y_bar, p_bar = _step_transpose(
                solver, diff, static, Ys, t_a, t_b, lam, d_bar, n_st
            )
            return p_bar, y_bar

        def fn(d, y):
            a = eqx.combine(d, static)
            y_b, dense = _step(solver, a, y, t_a, t_b)
            t_star, y_star = _event_end(solver, a, t_a, t_b, dense, t_end)
            t_out = jnp.where(impacted, t_star, t_end)
            return (jnp.where(impacted, y_star, y_b), t_out), dense

        (_, dense), pull = jax.vjp(fn, diff, y_a)
        d_bar = _save_cotangent(solver, t_a, t_b, dense, ts, ys_bar, lo, hi)
        return pull(((lam, t_end_bar), d_bar))

    zero_diff = jtu.tree_map(jnp.zeros_like, diff)
    diff_bar, lam = lax.cond(
        n_acc > 0,
        lambda: step_vjp(n_acc - 1, y_end_bar, last=True),
        lambda: (zero_diff, y_end_bar),
    )

    def body(carry):
        k, acc, lam = carry
        d_bar, lam = step_vjp(k, lam, last=False)
        return k - 1, jtu.tree_map(jnp.add, acc, d_bar), lam

    _, diff_bar, lam = lax.while_loop(
        lambda c: c[0] >= 0, body, (n_acc - 2, diff_bar, lam)
    )
    # Saves at t0 when no step was taken (t0 == t1) go to y0 directly.
    at_start = (ts <= t0) & (n_acc == 0)
    lam = lam + jnp.sum(jnp.where(at_start[:, None], ys_bar, 0.0), axis=0)
    return diff_bar, lam
