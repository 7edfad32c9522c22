"""A lock-step batched Dormand-Prince 5(4) integrator for ensembles (forward only).

Every member of the batch takes one step per loop iteration (`jax.lax.while_loop` over
the whole batch), with its own time, step size, error control, save index and status,
on flat state arrays `(members, n)`. The system's `vector_field` is vmapped over the
members: the physics knows nothing about batches, so any [`AbstractSystem`][] works.
Compared with `vmap` of a `diffrax.diffeqsolve` this drops the machinery a batch of
one fixed structure does not need (per-member solver state pytrees, dense-output
interpolation for saving, the event machinery of every step), which is what makes a
batch faster than a loop of compiled scalar solves (see the README's performance
section).

Details:

- Saved states come from the 4th-order dense output of DOPRI5 (Hairer's CONTD5), so
  save times do not shorten the steps; steps land exactly on `t1`, and on each of
  `jump_ts` from both sides (a step ends just before it, the next starts just after it
  with a fresh derivative: controls may step there).
- Error norm: RMS over the state of `err / (atol + rtol max(|y0|, |y1|))` (diffrax's
  and Hairer's); integral controller `dt *= clip(0.9 err^(-1/5), 0.2, 10)`, no growth
  after a rejection; Hairer's initial step (`dt0=None`).
- Failure isolation: a member whose state or derivative becomes non-finite, whose step
  size underflows, or that runs out of `max_steps` stops with its own status; the
  others never see its values (every update is a per-member `where`).
- Ground impact (`termination_height` crossing zero): the root is found on the dense
  output of the step by the Illinois method, then one Newton step with the
  root held constant gives the implicit-function derivative of `t_end`.
- Differentiable in forward mode (`jax.jvp`, `jax.jacfwd`): the step-size choice is
  held constant (`stop_gradient`), so tangents are those of the discrete solution.
  Reverse mode is not available (`lax.while_loop`): use `simulate_ensemble(...,
  method="vmap")` for `jax.grad` through an ensemble.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._simulate import Trajectory

__all__ = ["lockstep_dp5"]

# Dormand-Prince 5(4) tableau (Hairer, Norsett & Wanner, Table 5.2); the last row of A
# is the 5th-order solution (FSAL) and E = b5 - b4 the embedded error weights.
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_E = (
    71 / 57600,
    0.0,
    -71 / 16695,
    71 / 1920,
    -17253 / 339200,
    22 / 525,
    -1 / 40,
)

# Member status codes inside the loop.
_RUNNING, _DONE, _EVENT, _MAX_STEPS, _NONFINITE = 0, 1, 2, 3, 4
_SAFETY, _FAC_MIN, _FAC_MAX = 0.9, 0.2, 10.0
_ROOT_ITERS = 40
_WINDOW = 4  # save times one step may pass (one windowed write per step)


def _wsum(weights, ks):
    """sum_i w_i k_i over the non-zero weights (Python floats: folded by XLA)."""
    out = None
    for w, k in zip(weights, ks, strict=False):
        if w != 0.0:
            out = w * k if out is None else out + w * k
    return out


def _rms(x):
    return jnp.sqrt(jnp.mean(x**2, axis=0))


# Dense output of DOPRI5 (Hairer's CONTD5): a 4th-order interpolant from the stages.
_D = (
    -12715105075 / 11282082432,
    0.0,
    87487479700 / 32700410799,
    -10690763975 / 1880347072,
    701980252875 / 199316789632,
    -1453857185 / 822651844,
    69997945 / 29380423,
)


def _dp5_step(field, t, y, f0, dt):
    """One Dormand-Prince step of every member: `(y1, f1, error, dense coefficients)`."""
    ks = [f0]
    h = dt[None, :]
    for i in range(1, 7):
        yi = y + h * _wsum(_A[i], ks)
        ks.append(field(t + _C[i] * dt, yi))
    y1 = y + h * _wsum(_A[6], ks)
    err = h * _wsum(_E, ks)
    dy = y1 - y
    b = h * f0 - dy
    dense = (y, dy, b, dy - h * ks[-1] - b, h * _wsum(_D, ks))
    return y1, ks[-1], err, dense


def _interpolate(dense, s):
    """The dense-output state at fraction `s` (per member) of the step."""
    r1, r2, r3, r4, r5 = dense
    s = s[None, :]
    return r1 + s * (r2 + (1 - s) * (r3 + s * (r4 + (1 - s) * r5)))


def _initial_dt(field, t0, y0, f0, rtol, atol, order=5):
    """Hairer's starting step (HNW I, II.4), per member, for a method of `order`."""
    sc = atol + rtol * jnp.abs(y0)
    d0, d1 = _rms(y0 / sc), _rms(f0 / sc)
    h0 = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
    f1 = field(t0 + h0, y0 + h0[None, :] * f0)
    d2 = _rms((f1 - f0) / sc) / h0
    dmax = jnp.maximum(d1, d2)
    h1 = jnp.where(
        dmax <= 1e-15, jnp.maximum(1e-6, h0 * 1e-3), (0.01 / dmax) ** (1.0 / order)
    )
    return jnp.minimum(100.0 * h0, h1)


def _locate_root(g, g0, g1):
    """Fraction `s` in [0, 1] where `g(s)` crosses zero (Illinois method)."""

    def body(_, c):
        a, b, ga, gb, side = c
        same = gb == ga
        s = jnp.clip(b - gb * (b - a) / jnp.where(same, 1.0, gb - ga), 0.0, 1.0)
        s = jnp.where(same, 0.5 * (a + b), s)
        gs = g(s)
        left = jnp.sign(gs) == jnp.sign(ga)
        # Illinois: halve the retained end's value when the same end is kept twice.
        ga_new = jnp.where(left, gs, jnp.where(side == 1, 0.5 * ga, ga))
        gb_new = jnp.where(left, jnp.where(side == -1, 0.5 * gb, gb), gs)
        return (
            jnp.where(left, s, a),
            jnp.where(left, b, s),
            ga_new,
            gb_new,
            jnp.where(left, -1, 1),
        )

    init = (jnp.zeros_like(g0), jnp.ones_like(g0), g0, g1, jnp.zeros(g0.shape, int))
    a, b, ga, gb, _ = jax.lax.fori_loop(0, _ROOT_ITERS, body, init)
    return jnp.where(jnp.abs(ga) < jnp.abs(gb), a, b)


def _event_state(height, t, dt, dense, h0, h1, interpolate=_interpolate):
    """Impact time and state inside a step, with implicit-function tangents
    (`interpolate(dense, s)`: the method's dense output)."""

    def g(s_):
        return height(t + s_ * dt, interpolate(dense, s_))

    sg = jax.lax.stop_gradient
    s = sg(_locate_root(lambda s_: sg(g(s_)), sg(h0), sg(h1)))
    gval, gdot = jax.jvp(g, (s,), (jnp.ones_like(s),))
    gdot = sg(jnp.where(gdot == 0, 1.0, gdot))
    # Value s; tangent -(dg/dtheta)/(dg/ds): one Newton step from the frozen root.
    s = s - (gval - sg(gval)) / gdot
    return t + s * dt, interpolate(dense, s)


class _Carry(eqx.Module):
    i: jax.Array
    t: jax.Array
    y: jax.Array
    f: jax.Array
    dt: jax.Array
    k: jax.Array  # next save index
    j: jax.Array  # next jump index
    status: jax.Array
    nsteps: jax.Array
    ys: jax.Array


def _save(c, ts_ext, t_old, dt, dense, t_lim, interpolate=_interpolate):
    """Write the save times in (t_old, t_lim] from the step's dense output
    (`interpolate(dense, s)`; `c` any carry with the save index `k` and `ys`).

    One windowed scatter per step: the `_WINDOW` save times from `c.k` on are all
    written (those not yet due get values that later steps overwrite, rows at and
    after the final `k` are masked at the end), and steps are shortened so that no
    member passes more than `_WINDOW` save times in one step.
    """
    idx = c.k[:, None] + jnp.arange(_WINDOW)[None, :]
    t_w = ts_ext[idx]  # (B, W)
    s = jnp.clip((t_w - t_old[:, None]) / dt[:, None], 0.0, 1.0)
    vals = jax.vmap(interpolate, in_axes=(None, 1))(dense, s)  # (W, n, B)
    vals = jnp.transpose(vals, (2, 0, 1))  # (B, W, n)
    ys = jax.vmap(
        lambda y, k, v: jax.lax.dynamic_update_slice(y, v, (k, jnp.zeros_like(k)))
    )(c.ys, c.k, vals)
    due = jnp.sum(t_w <= t_lim[:, None], axis=1)
    return c.k + due.astype(c.k.dtype), ys


def _step_end(c, t1, ts_ext, jumps_ext):
    """This iteration's step of every member: `(dt, end, hit, at_jump, target)`.

    Steps land on t1 and on the jumps, and pass at most `_WINDOW` save times (saved
    from the dense output). A step onto a jump ends just before it (the controls may
    step there); the next one starts just after it, with a fresh derivative.
    """
    t_jump = jumps_ext[c.j]
    target = jnp.minimum(jnp.minimum(t_jump, t1), ts_ext[c.k + _WINDOW - 1])
    hit = c.t + 1.01 * c.dt >= target
    at_jump = hit & (t_jump <= target)
    end = jnp.where(at_jump, jnp.nextafter(target, -jnp.inf), target)
    return jnp.where(hit, end - c.t, c.dt), end, hit, at_jump, target


def _control(y0, y1, f1, err, dt, active, rtol, atol, order):
    """Acceptance and next step: `(accept, dt_next)`. RMS error norm, integral
    controller `dt *= clip(0.9 err^(-1/order), 0.2, 10)`, no growth after a
    rejection; a non-finite error or derivative rejects."""
    scale = atol + rtol * jnp.maximum(jnp.abs(y0), jnp.abs(y1))
    en = _rms(err / scale)
    finite = jnp.isfinite(en) & jnp.all(jnp.isfinite(f1), axis=0)
    en = jnp.where(finite, en, jnp.inf)
    accept = active & (en <= 1.0)
    factor = jnp.where(en == 0, _FAC_MAX, _SAFETY * en ** (-1.0 / order))
    factor = jnp.clip(factor, _FAC_MIN, _FAC_MAX)
    factor = jnp.where(accept, factor, jnp.minimum(factor, 1.0))
    return accept, jax.lax.stop_gradient(dt * factor)


def _advance(c, field, height, t1, ts_ext, step, sol, accept, dt_next,
             interpolate=_interpolate):  # fmt: skip
    """The end of an iteration shared by the lock-step methods: ground impact on the
    dense output, saves, jumps, status. `step` is `_step_end`'s tuple, `sol` the
    step's `(y1, f1, dense)`; returns the carry's per-member fields."""
    dt, end, hit, at_jump, target = step
    y1, f1, dense = sol
    active = c.status == _RUNNING
    t_new = jnp.where(hit, end, c.t + dt)
    event = jnp.zeros_like(accept)
    t_acc, y_acc = t_new, y1
    if height is not None:
        h1 = height(t_new, y1)
        event = accept & (h1 <= 0)
        t_acc, y_acc = jax.lax.cond(
            jnp.any(event),
            lambda: _event_state(
                height, c.t, dt, dense, height(c.t, c.y), h1, interpolate
            ),
            lambda: (t_new, y1),
        )
        t_acc = jnp.where(event, t_acc, t_new)
        y_acc = jnp.where(event[None, :], y_acc, y1)

    t_lim = jnp.where(accept, t_acc, -jnp.inf)
    k, ys = _save(c, ts_ext, c.t, dt, dense, t_lim, interpolate)
    finished = accept & hit & (target >= t1) & ~event
    jumped = accept & at_jump & ~event
    t_acc = jnp.where(jumped, jnp.nextafter(target, jnp.inf), t_acc)
    f_acc = jax.lax.cond(
        jnp.any(jumped),
        lambda: jnp.where(jumped[None, :], field(t_acc, y_acc), f1),
        lambda: f1,
    )
    tiny = dt <= 1e-14 * jnp.maximum(jnp.abs(c.t), jnp.abs(t1))
    failed = active & ~accept & tiny
    status = jnp.where(finished, _DONE, c.status)
    status = jnp.where(event, _EVENT, status)
    status = jnp.where(failed, _NONFINITE, status)
    return dict(
        t=jnp.where(accept, t_acc, c.t),
        y=jnp.where(accept[None, :], y_acc, c.y),
        f=jnp.where(accept[None, :], f_acc, c.f),
        dt=jnp.where(active, dt_next, c.dt),
        k=k,
        j=c.j + jumped.astype(c.j.dtype),
        status=status,
        nsteps=c.nsteps + active.astype(c.nsteps.dtype),
        ys=ys,
    )


def _make_body(field, height, t1, ts_ext, jumps_ext, rtol, atol):
    def body(c: _Carry) -> _Carry:
        active = c.status == _RUNNING
        dt, end, hit, at_jump, target = _step_end(c, t1, ts_ext, jumps_ext)
        y1, f1, err, dense = _dp5_step(field, c.t, c.y, c.f, dt)
        accept, dt_next = _control(c.y, y1, f1, err, dt, active, rtol, atol, 5)

        upd = _advance(c, field, height, t1, ts_ext, (dt, end, hit, at_jump, target),
                       (y1, f1, dense), accept, dt_next)  # fmt: skip
        return _Carry(i=c.i + 1, **upd)

    return body


_RESULT_OF_STATUS = {
    _DONE: diffrax.RESULTS.successful,
    _EVENT: diffrax.RESULTS.event_occurred,
    _MAX_STEPS: diffrax.RESULTS.max_steps_reached,
    _NONFINITE: diffrax.RESULTS.nonfinite,
}


def _result(status):
    def one(s):
        r = diffrax.RESULTS.internal_error
        for code, item in _RESULT_OF_STATUS.items():
            r = diffrax.RESULTS.where(s == code, item, r)
        return r

    return jax.vmap(one)(status)


def lockstep_dp5(
    field, height, y0, t0, t1, ts, *, rtol, atol, dt0, max_steps, jump_ts=None
) -> Trajectory:
    """Integrate a batch `y' = field(t, y)` in lock-step (see the module docstring).

    **Arguments:**

    - `field`: batched vector field with the members last, `(t (B,), y (n, B)) ->
      (n, B)` (contiguous per state entry: the loop's arithmetic runs along the batch).
    - `height`: batched termination height `(t (B,), y (n, B)) -> (B,)` whose zero ends
      a member, or `None`.
    - `y0`: initial states `(B, n)`; `t0`, `t1`: scalars; `ts`: sorted save times in
      `[t0, t1]`, `(T,)`.
    - `rtol`, `atol`, `dt0` (`None`: Hairer's choice per member), `max_steps` (loop
      iterations: accepted + rejected steps per member), `jump_ts`: sorted times to land
      on without saving (known kinks or steps of the controls).

    **Returns:** a [`Trajectory`][] with a leading member axis on every field.
    """
    carry, ts_ext, jumps_ext = _start(field, y0, t0, t1, ts, jump_ts, rtol, atol, dt0)
    body = _make_body(field, height, t1, ts_ext, jumps_ext, rtol, atol)
    c = jax.lax.while_loop(_running(max_steps), body, _Carry(**carry))
    return _trajectory(c, ts, t1)


def _start(field, y0, t0, t1, ts, jump_ts, rtol, atol, dt0, order=5):
    """The shared start of a lock-step solve: the carry's fields (a dict), the save
    times and the jumps padded with inf."""
    B, n = y0.shape
    T = ts.shape[0]
    dtype = y0.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    ts_ext = jnp.concatenate([ts, jnp.full((_WINDOW + 1,), inf)])
    jumps = jnp.zeros((0,), dtype) if jump_ts is None else jnp.asarray(jump_ts, dtype)
    # Jumps outside (t0, t1) are never targets (inf), and stay sorted.
    jumps = jnp.sort(jnp.where((jumps > t0) & (jumps < t1), jumps, inf))
    jumps_ext = jnp.concatenate([jumps, inf[None]])
    t = jnp.full((B,), t0, dtype)
    y0_t = y0.T  # members last inside the loop: every op runs along the batch
    f0 = field(t, y0_t)
    ok0 = jnp.all(jnp.isfinite(f0), axis=0) & jnp.all(jnp.isfinite(y0_t), axis=0)
    if dt0 is None:
        dt = _initial_dt(field, t, y0_t, f0, rtol, atol, order)
    else:
        dt = jnp.full((B,), dt0, dtype)
    dt = jax.lax.stop_gradient(jnp.where(ok0 & jnp.isfinite(dt), dt, 1.0))
    at_start = ts <= t0
    ys = jnp.broadcast_to(y0[:, None, :], (B, T + _WINDOW, n))
    k0 = jnp.sum(at_start).astype(jnp.int32)
    carry = dict(
        i=jnp.asarray(0, jnp.int32),
        t=t,
        y=y0_t,
        f=f0,
        dt=dt,
        k=jnp.full((B,), k0, jnp.int32),
        j=jnp.zeros((B,), jnp.int32),
        status=jnp.where(ok0, _RUNNING, _NONFINITE).astype(jnp.int32),
        nsteps=jnp.zeros((B,), jnp.int32),
        ys=ys,
    )
    return carry, ts_ext, jumps_ext


def _running(max_steps):
    def cond(c):
        return (c.i < max_steps) & jnp.any(c.status == _RUNNING)

    return cond


def _trajectory(c, ts, t1) -> Trajectory:
    """The [`Trajectory`][] of a finished lock-step loop's carry."""
    T = ts.shape[0]
    inf = jnp.asarray(jnp.inf, c.y.dtype)
    status = jnp.where(c.status == _RUNNING, _MAX_STEPS, c.status)
    done = status == _DONE
    # Save times equal to t1 beyond the first (duplicates) get the final state too.
    fill = done[:, None] & (ts[None, :] >= t1)
    y_end = c.y.T
    ys = jnp.where(fill[:, :, None], y_end[:, None, :], c.ys[:, :T])
    saved = (jnp.arange(T)[None, :] < c.k[:, None]) | fill
    ys = jnp.where(saved[:, :, None], ys, inf)
    return Trajectory(
        ts=jnp.where(saved, ts[None, :], inf),
        ys=ys,
        t_end=c.t,
        y_end=y_end,
        impacted=status == _EVENT,
        success=done | (status == _EVENT),
        result=_result(status),
        num_steps=c.nsteps,
    )


def check_times(t0, t1, ts, jump_ts) -> None:
    """Concrete checks on the times of a lock-step solve (skipped when traced)."""
    try:
        t0v, t1v, tsv = float(t0), float(t1), np.asarray(ts)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return
    if not t1v > t0v:
        raise ValueError(f"t1 must be > t0 for the lock-step solver, got {t0v}, {t1v}")
    if tsv.ndim != 1 or tsv.size == 0:
        raise ValueError(f"ts must be a non-empty 1-D array, got shape {tsv.shape}")
    if np.any(np.diff(tsv) < 0) or tsv[0] < t0v or tsv[-1] > t1v:
        raise ValueError(
            f"ts must be sorted and inside [t0, t1] = [{t0v}, {t1v}], got "
            f"[{tsv.min()}, {tsv.max()}]"
        )
    if jump_ts is not None:
        try:
            jv = np.asarray(jump_ts)
        except (TypeError, jax.errors.ConcretizationTypeError):
            return
        if np.any(np.diff(jv) < 0):
            raise ValueError("jump_ts must be sorted")
