"""A lock-step batched linearly implicit W-method (ROS34PW2) for stiff ensembles.

The batched counterpart of [`RosenbrockW`][] (`_imex.py`, same coefficients: Rang &
Angermann's ROS34PW2, order 3 for any matrix in place of the Jacobian, embedded order
2, stiffly accurate) in the lock-step design of `_lockstep.py`: every member takes one
step per iteration of one `jax.lax.while_loop` over the whole batch, with its own
time, step size, error control, save index and status, on flat `(n, members)` arrays.
For a system with an IMEX split (`TetheredBodies`) the matrix is the Jacobian of the
stiff part only (`vector_field_implicit`: the threads' tensions and the kinematics
they act through); the stages evaluate the whole vector field.

The matrix `W = I - gamma h_W J` is kept as its explicit inverse per member, so a stage
solve is one batched matrix-vector product (on XLA's CPU backend 2 us per member for 80
states, against 13 us for a pair of batched triangular solves); the inverse comes from
a recursive 2 x 2 partitioning (batched matrix products, 6-15x faster there than
`jnp.linalg.inv`).

`J` (batched `jacfwd`), the time derivative `f_t` of the same part and `W^-1` are
formed for the WHOLE batch at the start of each block of at most `refresh` loop
iterations; a block ends early when a running member's next step has moved by more
than a factor `1 + max_ratio` from the `h_W` its `W` was formed with (batch-global
predicates). The matrices are loop constants of nested `lax.while_loop`s (blocks,
iterations): a `lax.cond` around their refresh inside one loop copied them at every
iteration (measured +8 us per member and matrix for 80 states), and under `vmap` it
would become a select, every member paying the refresh every step. Within a block a
member integrates with the matrix `J h_W / h`: still a W-method of order 3, but on
stiff problems a stale `h_W` costs accuracy and steps (measured on the stiff
relaxation test), hence the trigger; a stale `J` cost steps on the wind kite
(re-forming `J` only every 20 iterations and `W` per block: 362 iterations against
300, 64 members, rtol 1e-5). With `max_ratio=inf` every block is `refresh`
iterations long and a member's steps do not depend on the others (results equal to
an unbatched run to rounding); with the trigger, members share the refresh times
(results agree to the tolerance).

Details as in `_lockstep.py` (shared helpers): steps land on `t1` and on both sides of
each of `jump_ts`; saves and ground impact from the dense output, here the cubic
Hermite interpolant through both ends of the step (local error O(h^4), the order of
the method); error norm RMS of `err / (atol + rtol max(|y0|, |y1|))`, integral
controller with exponent 1/3; Hairer's initial step; failure isolation per member
(non-finite state, step-size underflow, `max_steps`). Forward-mode differentiable
(`jax.jvp`, `jax.jacfwd`): the step sizes, `J` and `W^-1` are held constant
(`stop_gradient`), so tangents are those of the same W-method applied to the
variational equation (convergent at order 3). Reverse mode is not available
(`lax.while_loop`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._imex import _W_GAMMA, w_stages
from ._lockstep import (
    _RUNNING,
    _advance,
    _Carry,
    _control,
    _running,
    _start,
    _step_end,
    _trajectory,
)
from ._lockstep_w_sparse import Structure, factor, solve
from ._simulate import Trajectory

__all__ = ["lockstep_w"]


def _hermite(dense, s):
    """The cubic Hermite interpolant at fraction `s` (per member) of the step."""
    y0, y1, k0, k1 = dense
    s = s[None, :]
    s2, r = s * s, 1.0 - s
    return (
        (1.0 + 2.0 * s) * r * r * y0
        + s * r * r * k0
        + s2 * (3.0 - 2.0 * s) * y1
        - s2 * r * k1
    )


def _solve(Winv, r):
    """`W^-1 r` for every member: `(B, n, n)`, `(n, B)` -> `(n, B)`."""
    return jnp.einsum("bij,jb->ib", Winv, r)


def _block_inverse(A):
    """Inverses of a batch of matrices `(B, m, m)` by recursive 2 x 2 partitioning
    (Schur complements; batched matrix products, pivoting only inside the blocks of
    at most 12 rows at the bottom). On XLA's CPU backend 6-15x faster than
    `jnp.linalg.inv` for 80 x 80 (whose batched triangular solves dominate). It
    needs the leading blocks invertible, true for `W = I - gamma h J` of the
    tethered systems; an inexact inverse only changes the matrix of the W-method
    (any matrix keeps its order)."""
    m = A.shape[-1]
    if m <= 12:
        return jnp.linalg.inv(A)
    k = m // 2
    a, b, c, d = A[:, :k, :k], A[:, :k, k:], A[:, k:, :k], A[:, k:, k:]
    ai = _block_inverse(a)
    ai_b = ai @ b
    si = _block_inverse(d - c @ ai_b)
    c_ai = c @ ai
    si_c_ai = si @ c_ai
    top = jnp.concatenate([ai + ai_b @ si_c_ai, -ai_b @ si], axis=2)
    return jnp.concatenate([top, jnp.concatenate([-si_c_ai, si], axis=2)], axis=1)


def _inverse_W(J, h):
    """`(I - gamma h J)^-1` for every member, held constant (`stop_gradient`); where
    the partitioned inverse is not finite for a member with a finite `J`, the
    pivoted `jnp.linalg.inv` of the whole batch instead (a batch-global branch)."""
    n = J.shape[-1]
    W = jnp.eye(n, dtype=J.dtype)[None] - _W_GAMMA * h[:, None, None] * J
    Winv = _block_inverse(W)
    finite = lambda x: jnp.all(jnp.isfinite(x), axis=(1, 2))  # noqa: E731
    bad = jnp.any(finite(W) & ~finite(Winv))
    Winv = jax.lax.cond(bad, lambda: jnp.linalg.inv(W), lambda: Winv)
    return jax.lax.stop_gradient(Winv)


def _factorise(J, h, structure: Structure | None):
    """`r -> W^-1 r` for `W = I - gamma h J` of every member: the dense inverse, or
    the reduced one of `_lockstep_w_sparse` (its factors held constant)."""
    if structure is None:
        Winv = _inverse_W(J, h)
        return lambda r: _solve(Winv, r)
    factors = jax.lax.stop_gradient(factor(J, _W_GAMMA * h, structure, _block_inverse))
    return lambda r: solve(factors, r, structure)


def _w_step(field, t, y, f0, dt, solve_W, f_t):
    """One ROS34PW2 step of every member (transformed form, Hairer & Wanner IV.7.25,
    with the frozen time derivative `f_t` of the stiff part): `(y1, f1, error,
    Hermite data)`."""
    h = dt[None, :]
    y1, err = w_stages(field, t, dt, h, y, f0, solve_W, h * h * f_t)
    f1 = field(t + dt, y1)
    return y1, f1, err, (y, y1, h * f0, h * f1)


def _make_step(field, height, t1, ts_ext, jumps_ext, opts):
    """One iteration (one step of every running member) with a given `W^-1`."""
    rtol, atol = opts["rtol"], opts["atol"]

    def step_all(c: _Carry, solve_W, f_t) -> _Carry:
        active = c.status == _RUNNING
        step = _step_end(c, t1, ts_ext, jumps_ext)
        dt = step[0]
        y1, f1, err, dense = _w_step(field, c.t, c.y, c.f, dt, solve_W, f_t)
        if opts["adaptive"]:
            accept, dt_next = _control(c.y, y1, f1, err, dt, active, rtol, atol, 3)
        else:  # fixed steps (convergence tests): every finite step accepted
            accept = active & jnp.all(jnp.isfinite(y1) & jnp.isfinite(f1), axis=0)
            dt_next = c.dt
        upd = _advance(c, field, height, t1, ts_ext, step, (y1, f1, dense), accept,
                       dt_next, _hermite)  # fmt: skip
        return _Carry(i=c.i + 1, **upd)

    return step_all


def _make_block(field, jac, dfdt, height, t1, ts_ext, jumps_ext, opts, max_steps):
    """One block of iterations: `J`, `f_t` and `W^-1` formed for the whole batch with
    every member's next step `h_W`, then up to `refresh` iterations, fewer when a
    running member's next step moves by more than a factor `1 + max_ratio` from its
    `h_W`. The matrices are loop constants of the inner loop (a `lax.cond` around
    their refresh would copy them at every iteration: measured +8 us per member and
    matrix for 80 states)."""
    step_all = _make_step(field, height, t1, ts_ext, jumps_ext, opts)
    running = _running(max_steps)
    grow = 1.0 + opts["max_ratio"]

    def block(carry):
        c, n_blocks = carry
        h_W = jax.lax.stop_gradient(c.dt)
        J = jax.lax.stop_gradient(jac(c.t, c.y))
        f_t = jnp.zeros_like(c.y) if dfdt is None else dfdt(c.t, c.y)
        f_t = jax.lax.stop_gradient(f_t)
        solve_W = _factorise(J, h_W, opts["structure"])

        def cond(s):
            c_, n, moved = s
            return (n < opts["refresh"]) & ~moved & running(c_)

        def body(s):
            c_, n, _ = s
            c_ = step_all(c_, solve_W, f_t)
            off = (c_.dt > grow * h_W) | (grow * c_.dt < h_W)
            return c_, n + 1, jnp.any((c_.status == _RUNNING) & off)

        init = (c, jnp.asarray(0, jnp.int32), jnp.asarray(False))
        c, _, _ = jax.lax.while_loop(cond, body, init)
        return c, n_blocks + 1

    return block


def check_w_options(refresh, max_ratio) -> None:
    """Refuse bad W-method options with a clear error."""
    if isinstance(refresh, bool) or not isinstance(refresh, (int, np.integer)):
        raise ValueError(f"refresh must be an integer >= 1, got {refresh!r}")
    if refresh < 1:
        raise ValueError(f"refresh must be an integer >= 1, got {refresh!r}")
    try:
        ratio = float(max_ratio)
    except (TypeError, ValueError):
        raise ValueError(f"max_ratio must be a number > 0, got {max_ratio!r}") from None
    if not ratio > 0:
        raise ValueError(f"max_ratio must be a number > 0 (inf: never), got {ratio!r}")


def lockstep_w(
    field,
    jac,
    height,
    y0,
    t0,
    t1,
    ts,
    *,
    rtol,
    atol,
    dt0,
    max_steps,
    jump_ts=None,
    refresh: int = 20,
    max_ratio: float = 1.0,
    dfdt=None,
    structure: Structure | None = None,
    adaptive: bool = True,
    return_counts: bool = False,
) -> Trajectory:
    """Integrate a stiff batch `y' = field(t, y)` in lock-step with ROS34PW2 (see the
    module docstring).

    **Arguments:**

    - `field`: batched vector field with the members last, `(t (B,), y (n, B)) ->
      (n, B)`.
    - `jac`: the batched matrix of the W-method, `(t (B,), y (n, B)) -> (B, n, n)`
      (the Jacobian of the stiff part, or of `field`; any matrix keeps order 3).
    - `height`: batched termination height `(t, y) -> (B,)`, or `None`.
    - `y0` `(B, n)`, `t0`, `t1`, `ts`, `rtol`, `atol`, `dt0`, `max_steps`, `jump_ts`:
      as for `lockstep_dp5`.
    - `refresh`: most loop iterations between Jacobians (static, default 20).
    - `max_ratio`: `J` and `W^-1` are re-formed sooner when a running member's next
      step leaves `[h_W / (1 + max_ratio), (1 + max_ratio) h_W]` (default 1.0;
      `inf`: every `refresh` iterations, which makes every member's result
      independent of the others').
    - `dfdt`: the batched time derivative of the same part, `(t, y) -> (n, B)`
      (Rosenbrock's `h^2 gamma_i f_t` term, formed with `J`), or `None`
      (zero: autonomous stiff part).
    - `structure`: the sparsity of `jac`'s matrices (`_lockstep_w_sparse`): `W^-1`
      from the reduced system instead of the dense inverse; `None`: dense.
    - `adaptive`: `False` for fixed steps `dt0` (every step accepted; tests).
    - `return_counts`: also return `dict(iterations, blocks)` (loop iterations, and
      blocks: Jacobians with inverses of `W`, each for the whole batch).

    **Returns:** a [`Trajectory`][] with a leading member axis on every field (and
    the counts).
    """
    check_w_options(refresh, max_ratio)
    if not adaptive and dt0 is None:
        raise ValueError("adaptive=False needs a fixed step dt0")
    carry, ts_ext, jumps_ext = _start(
        field, y0, t0, t1, ts, jump_ts, rtol, atol, dt0, order=3
    )
    carry = (_Carry(**carry), jnp.asarray(0, jnp.int32))
    opts = dict(rtol=rtol, atol=atol, refresh=int(refresh), structure=structure,
                max_ratio=float(max_ratio), adaptive=bool(adaptive))  # fmt: skip
    block = _make_block(field, jac, dfdt, height, t1, ts_ext, jumps_ext, opts, max_steps)
    running = _running(max_steps)
    c, n_blocks = jax.lax.while_loop(lambda x: running(x[0]), block, carry)
    if return_counts:
        return _trajectory(c, ts, t1), dict(iterations=c.i, blocks=n_blocks)
    return _trajectory(c, ts, t1)
