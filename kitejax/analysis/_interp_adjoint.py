r"""A continuous (optimise-then-discretise) adjoint for
`simulate(..., adjoint="interpolated")`, as SciMLSensitivity's `InterpolatingAdjoint`.

The forward pass is the discrete adjoint's (`_adjoint._forward`: diffrax's adaptive
solve, run once without differentiation, keeping the state at every accepted step),
`max_steps` states of memory). Those states are the nodes of the interpolant of the
forward state in the backward pass: quintic Lagrange through the six nodes around a
time, on the forward's own grid (no vector field at the nodes needed).

The backward pass integrates the adjoint ODE in reversed time,

$\lambda' = -(\partial f/\partial y)^T \lambda, \quad
\mu' = -(\partial f/\partial \theta)^T \lambda,$

from the end of the run to `t0` with its OWN adaptive steps and tolerances (by default
Dopri8's tableau: at the adjoint's tolerance an 8th-order method needs few more steps
than the save times force, 13 new stages a step; an integral controller on the RMS
error of `lambda`), reading the state from the interpolant of the stored forward: one
VJP of the vector field per stage, with respect to the state and the differentiated
leaves together. `lambda` jumps by the
loss's cotangent at every save time (the steps are clipped to land on them and on
`jump_ts`, keeping the step-size proposal across the jump); at the end `lambda(t0)` is
the cotangent of `y0` and `mu(t0)` that of the parameters.

The ground event: `t* ` solves `g(t*, y(t*)) = 0`, so a cotangent `ybar` of `y(t*)`
and `tbar` of `t*` give `lambda(t*) = ybar - c dg/dy` and a direct parameter term
`-c dg/dtheta` with `c = (ybar . f(t*) + tbar) / (dg/dt)` (the implicit-function rule,
total derivative `dg/dt = g_t + g_y f`).

This gradient is that of the continuous problem to the adjoint's tolerance, not the
exact derivative of the discrete forward solution (`adjoint="discrete"`): the two
differ by the forward's and the adjoint's truncation errors (README, gradients).
Derivatives with respect to the times are zero, as under the discrete adjoint.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from ._adjoint import _field, _forward, _tableau

__all__ = ["InterpolatedAdjoint", "interpolated_solve"]

# The backward step is limited to this many forward steps, so that its stages read
# the forward nodes from one window gathered once per step (a few rows of the
# `max_steps`-long buffers) instead of searching the whole grid at every stage.
_WINDOW = 32


def _positive_scalar(value, name):
    arr = jnp.asarray(value)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))  # float64 under x64
    if arr.shape != ():
        raise ValueError(f"InterpolatedAdjoint: {name} must be a scalar, got {value!r}")
    if not isinstance(arr, jax.core.Tracer):
        v = float(arr)
        if not (np.isfinite(v) and v > 0.0):
            raise ValueError(
                f"InterpolatedAdjoint: {name} must be positive and finite, got {v!r}"
            )
    return arr


class InterpolatedAdjoint(eqx.Module):
    """Continuous adjoint on the stored forward solution (module doc), selected by
    `simulate(..., adjoint="interpolated")` or passed as `adjoint=`.

    **Arguments:**

    - `rtol`, `atol`: tolerances of the backward (adjoint) solve's step-size
      controller, on the adjoint state `lambda` (traced: a new value reuses the
      compiled solve; `atol` is in the loss's units per state unit). The defaults
      give the 60 s canopy benchmark's gradient within 5e-7 relative of the discrete
      adjoint's (README, gradients).
    - `solver`: the backward solve's explicit Runge-Kutta method, first same as last
      with an error estimate (default `diffrax.Dopri8()`; `diffrax.Tsit5()` needs
      more steps for the same error on the canopy and is slower).
    - `max_steps`: bound on the backward solve's steps (accepted and rejected); `None`:
      the forward's `max_steps`. Reaching it, or a non-finite adjoint, raises an
      error at run time (`eqx.error_if`) instead of returning NaN.
    """

    rtol: Float[Array, ""]
    atol: Float[Array, ""]
    max_steps: int | None = eqx.field(static=True)
    solver: diffrax.AbstractERK = eqx.field(static=True)

    def __init__(self, rtol=1e-6, atol=1e-12, max_steps: int | None = None, solver=None):
        self.rtol = _positive_scalar(rtol, "rtol")
        self.atol = _positive_scalar(atol, "atol")
        solver = diffrax.Dopri8() if solver is None else solver
        tab = getattr(solver, "tableau", None)
        erk = isinstance(solver, diffrax.AbstractERK)
        if not (erk and tab.fsal and tab.b_error is not None):
            raise ValueError(
                f"InterpolatedAdjoint: solver must be an explicit Runge-Kutta method "
                f"with an embedded error estimate, first same as last (Tsit5, Dopri5, "
                f"Dopri8), got {solver!r}"
            )
        self.solver = solver
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(
                f"InterpolatedAdjoint: max_steps must be a positive int, got "
                f"{max_steps!r}"
            )
        self.max_steps = max_steps


# -- the forward state between the stored nodes -------------------------------------


class _Nodes(eqx.Module):
    """The forward grid as nodes `0..n_acc`: node 0 is `(t0, y0)`, node `k` the end of
    accepted step `k` (row `k - 1` of diffrax's `steps` save), the last one moved to
    the end of the run `(t_end, y_end)` (the ground impact's root where there is one)."""

    t0: Array
    y0: Array
    steps_t: Array
    steps_y: Array
    n_acc: Array
    t_end: Array
    y_end: Array

    def window(self, base):
        """Times and states of nodes `base - _MARGIN .. base + _WINDOW + _MARGIN - 1`
        and which of them exist (missing nodes' times: `-inf` before the first node,
        `inf` after the last)."""
        idx = base - _MARGIN + jnp.arange(_WINDOW + 2 * _MARGIN)
        row = jnp.clip(idx - 1, 0, self.steps_t.shape[0] - 1)
        valid = (idx >= 0) & (idx <= self.n_acc)
        tw = jnp.where(idx == 0, self.t0, self.steps_t[row])
        tw = jnp.where(idx == self.n_acc, self.t_end, tw)
        yw = jnp.where((idx == 0)[:, None], self.y0[None], self.steps_y[row])
        yw = jnp.where((idx == self.n_acc)[:, None], self.y_end[None], yw)
        tw = jnp.where(idx < 0, -jnp.inf, jnp.where(valid, tw, jnp.inf))
        return tw, yw, valid, idx


# Interpolation through the `_ORDER + 1` nodes around a time (Lagrange, on the
# forward's non-uniform grid): no vector field at the nodes is needed, so the forward
# pass is diffrax's solve alone. The window carries `_MARGIN` nodes beyond the
# backward step's span on each side for the stencils at its ends.
_ORDER = 5
_MARGIN = (_ORDER + 1) // 2 + 1


def _interval(window, t):
    """Global index `k` of the node ending the interval that holds `t`."""
    tw, _, _, idx = window
    return idx[0] + jnp.sum(tw < t)


def _interp(window, n_acc, t):
    """The forward state at `t` (inside the window's span) by Lagrange interpolation
    through the `_ORDER + 1` nodes around it (fewer where the run has fewer)."""
    tw, yw, valid, idx = window
    n_st = _ORDER + 1
    # Global index of the node ending the interval that holds t, then the stencil's
    # first node, shifted to stay within nodes 0..n_acc.
    k = _interval(window, t)
    first = jnp.clip(k - (n_st + 1) // 2, 0, jnp.maximum(n_acc - _ORDER, 0))
    loc = first - idx[0]
    ts_ = lax.dynamic_slice_in_dim(tw, loc, n_st)
    ys_ = lax.dynamic_slice_in_dim(yw, loc, n_st)
    ok = lax.dynamic_slice_in_dim(valid, loc, n_st)
    ts_ = jnp.where(ok, ts_, 0.0)
    eye = jnp.eye(n_st, dtype=bool)
    use = ok[None, :] & ~eye
    den = jnp.where(use, ts_[:, None] - ts_[None, :], 1.0)
    num = jnp.where(use, t - ts_[None, :], 1.0)
    w = jnp.where(ok, jnp.prod(num / den, axis=1), 0.0)
    return w @ ys_


def _adjoint_rate(diff, static, t, y, lam):
    """`(J^T lambda, (df/dtheta)^T lambda)` flat: one VJP of the vector field."""
    _, pull = jax.vjp(lambda d, yy: _field(t, yy, eqx.combine(d, static)), diff, y)
    d_bar, y_bar = pull(lam)
    return jnp.concatenate([y_bar, ravel_pytree(d_bar)[0]])


class _Carry(eqx.Module):
    t: Array  # current time (decreasing)
    z: Array  # (lambda, mu flat)
    k0: Array  # the rate at (t, z): first same as last
    h: Array  # step-size proposal
    node: Array  # forward interval containing t: nodes[node - 1] < t <= nodes[node]
    steps: Array  # backward steps taken (accepted and rejected)
    accepted: Array


def _target(t, t0, ts, jump_ts, tw0):
    """The next time the backward step must land on: the latest save or jump time
    before `t`, the window's first node, or `t0`."""
    cands = [jnp.max(jnp.where(ts < t, ts, -jnp.inf)), tw0, t0]
    if jump_ts is not None:
        cands.append(jnp.max(jnp.where(jump_ts < t, jump_ts, -jnp.inf)))
    return jnp.max(jnp.stack(cands))


def _rk_step(solver, diff, static, window, n_acc, t, z, k0, h, n):
    """One step of `solver` (explicit, first same as last) of the reversed-time adjoint
    ODE from `(t, z)` to `t - h`:
    `(z_new, k_last, error, y_last)` (stages on the interpolant of the window;
    `y_last` the forward state at the last stage, `t - h`)."""
    A, b, c = _tableau(solver)
    b_err = np.asarray(solver.tableau.b_error, float)
    n_st = len(b)

    # The forward state at every stage time at once (one batch of small kernels per
    # step instead of one per stage).
    t_st = t - jnp.asarray(c) * h
    y_st = jax.vmap(lambda t_i: _interp(window, n_acc, t_i))(t_st)

    def stage(i, ks):
        lam_i = z[:n] + h * (jnp.asarray(A)[i] @ ks[:, :n])
        return ks.at[i].set(_adjoint_rate(diff, static, t_st[i], y_st[i], lam_i))

    ks = jnp.zeros((n_st,) + z.shape, z.dtype).at[0].set(k0)
    ks = lax.fori_loop(1, n_st, stage, ks)
    z_new = z + h * (jnp.asarray(b) @ ks)
    return z_new, ks[-1], h * (jnp.asarray(b_err) @ ks), y_st[-1]


def _error_ratio(err, z, z_new, n, rtol, atol):
    """RMS of the error of `lambda` over its tolerance (<= 1: accept)."""
    scale = atol + rtol * jnp.maximum(jnp.abs(z[:n]), jnp.abs(z_new[:n]))
    return jnp.sqrt(jnp.mean((err[:n] / scale) ** 2))


def _next_step(ratio, accept, lands, h_prop, h, expo):
    """Integral controller (diffrax's PIDController defaults, exponent 1/order); a
    step cut short to land on a save or jump time keeps the proposal it was cut from."""
    factor = jnp.clip(0.9 * jnp.where(ratio > 0, ratio, 1e-10) ** -expo, 0.2, 10.0)
    factor = jnp.where(accept, factor, jnp.minimum(factor, 0.9))
    return jnp.where(accept & lands, jnp.maximum(h_prop, h * factor), h * factor)


def _backward(nodes, diff, static, ts, ys_bar, jump_ts, z_end, t_end, adj, max_steps):
    """Integrate the adjoint from `(t_end, z_end)` back to `t0`: the final carry."""
    n = nodes.y0.shape[0]
    rtol, atol = (jnp.asarray(v, z_end.dtype) for v in (adj.rtol, adj.atol))
    expo = 1.0 / adj.solver.order(None)

    def rate(t, y, z):
        return _adjoint_rate(diff, static, t, y, z[:n])

    def body(c: _Carry) -> _Carry:
        base = jnp.maximum(c.node - _WINDOW, 0)
        window = nodes.window(base)
        t_tgt = _target(c.t, nodes.t0, ts, jump_ts, window[0][_MARGIN])
        lands = c.h >= c.t - t_tgt
        h = jnp.where(lands, c.t - t_tgt, c.h)
        z_new, k_last, err, y_new = _rk_step(
            adj.solver, diff, static, window, nodes.n_acc, c.t, c.z, c.k0, h, n
        )
        ratio = _error_ratio(err, c.z, z_new, n, rtol, atol)
        accept = ratio <= 1.0
        h_next = _next_step(ratio, accept, lands, c.h, h, expo)
        t_new = jnp.where(lands, t_tgt, c.t - h)
        # The loss's cotangent of the saves at the landing time: lambda jumps, and
        # the first stage of the next step (first same as last) with it (linear).
        jump = jnp.sum(jnp.where((ts == t_new)[:, None] & lands, ys_bar, 0.0), axis=0)
        k_acc = lax.cond(
            accept & jnp.any(jump != 0.0),
            lambda: k_last + rate(t_new, y_new, jump),
            lambda: k_last,
        )
        z_acc = z_new.at[:n].add(jump)
        node = jnp.maximum(_interval(window, t_new), 1)
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        return _Carry(
            t=keep(t_new, c.t), z=keep(z_acc, c.z), k0=keep(k_acc, c.k0), h=h_next,
            node=keep(node, c.node), steps=c.steps + 1,
            accepted=c.accepted + accept,
        )  # fmt: skip

    def cond(c: _Carry):
        ok = jnp.all(jnp.isfinite(c.z)) & (c.steps < max_steps)
        return (c.t > nodes.t0) & ok

    h0 = 2.0 * (t_end - nodes.t0) / jnp.maximum(nodes.n_acc, 1)  # 2x the forward's
    init = _Carry(
        t=t_end, z=z_end, k0=rate(t_end, nodes.y_end, z_end), h=h0,
        node=nodes.n_acc, steps=jnp.array(0), accepted=jnp.array(0),
    )  # fmt: skip
    return lax.while_loop(cond, body, init)


def _terminal(diff, static, t_end, y_end, f_end, y_bar, t_bar, impacted):
    """`(lambda(t*), direct parameter cotangent)` at the end of the run: the cotangents
    of `y_end` and `t_end` through the ground event's implicit function (module doc)."""

    def height(d, t, y):
        return eqx.combine(d, static)[0].termination_height(t, y)

    (g_p, g_y) = jax.grad(lambda d, y: height(d, t_end, y), argnums=(0, 1))(diff, y_end)
    _, g_dot = jax.jvp(
        lambda t, y: height(diff, t, y), (t_end, y_end), (jnp.ones_like(t_end), f_end)
    )
    coef = jnp.where(impacted, (jnp.dot(y_bar, f_end) + t_bar) / g_dot, 0.0)
    return y_bar - coef * g_y, jax.tree_util.tree_map(lambda g: -coef * g, g_p)


@eqx.filter_custom_vjp
def interpolated_solve(vjp_arg, t0, t1, ts, solver, rtol, atol, dt0, ms, stop, jump, adj):
    """`(ys, t_end, y_end, ts, impacted, result, num_steps)` of a solve from
    `vjp_arg = (args, y0)`, differentiated by the interpolated adjoint (module doc)."""
    args, y0 = vjp_arg
    out, _ = _forward(args, y0, t0, t1, ts, solver, rtol, atol, dt0, ms, stop, jump)
    return out


@interpolated_solve.def_fwd
def _interp_fwd(
    perturbed, vjp_arg, t0, t1, ts, solver, rtol, atol, dt0, ms, stop, jump, adj
):
    args, y0 = vjp_arg
    out, (steps_t, steps_y, n_acc, t_end, impacted) = _forward(
        args, y0, t0, t1, ts, solver, rtol, atol, dt0, ms, stop, jump
    )
    return out, (steps_t, steps_y, n_acc, t_end, out[2], impacted)


@interpolated_solve.def_bwd
def _interp_bwd(res, grad_obj, perturbed, vjp_arg, t0, t1, ts, solver, *rest):
    *_, ms, stop, jump, adj = rest
    steps_t, steps_y, n_acc, t_end, y_end, impacted = res
    args, y0 = vjp_arg
    refs = (jnp.zeros(ts.shape + y0.shape, y0.dtype), t_end, y0)
    ys_bar, t_end_bar, y_end_bar = (
        jnp.zeros_like(ref) if g is None else g
        for g, ref in zip(grad_obj[:3], refs, strict=True)
    )
    # Saves after the impact (inf) carry no cotangent.
    ys_bar = jnp.where(jnp.isfinite(ys_bar) & (ts <= t_end)[:, None], ys_bar, 0.0)
    diff, static = eqx.partition(args, perturbed[0])
    flat, unravel = ravel_pytree(diff)
    if stop:  # a ground event: the end time depends on the parameters
        f_end = _field(t_end, y_end, args)
        lam_end, p_end = _terminal(
            diff, static, t_end, y_end, f_end, y_end_bar, t_end_bar, impacted
        )
    else:
        lam_end, p_end = y_end_bar, jax.tree_util.tree_map(jnp.zeros_like, diff)
    lam_end = lam_end + jnp.sum(jnp.where((ts == t_end)[:, None], ys_bar, 0.0), axis=0)
    nodes = _Nodes(t0, y0, steps_t, steps_y, n_acc, t_end, y_end)
    z_end = jnp.concatenate([lam_end, jnp.zeros_like(flat)])
    max_steps = ms if adj.max_steps is None else adj.max_steps
    c = _backward(nodes, diff, static, ts, ys_bar, jump, z_end, t_end, adj, max_steps)
    n = y0.shape[0]
    ok = (c.t <= t0) & jnp.all(jnp.isfinite(c.z))
    z = eqx.error_if(
        c.z, ~ok,
        'adjoint="interpolated": the backward solve failed (non-finite adjoint or '
        "max_steps reached before t0)",
    )  # fmt: skip
    lam, mu = z[:n], unravel(z[n:])
    return jax.tree_util.tree_map(jnp.add, mu, p_end), lam
