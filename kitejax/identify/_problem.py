"""The residual problem of a fit: `theta -> weighted residual vector`.

`_Root` holds everything a fit can change (system, measurement models, initial states,
segment states); `_Problem` maps the scaled unknowns `theta` onto it, simulates every
record (its segments as one vmapped batch), applies the measurement models and weights
the residuals; `_LSQFn` is its optimistix-shaped form (with optional finite-difference
Jacobians for comparison). `_windowed` cuts a problem at a horizon without changing its
shapes, so that the growing-horizon stages share one compilation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..analysis._simulate import simulate
from ..physics._frames import quat_from_rotation_vector, quat_multiply
from ..systems._base import AbstractSystem
from ._parameters import _Unknown
from ._records import _ChannelData, _RecordData, _whiten


class _Root(eqx.Module):
    """Everything a fit can change: the system, the measurement models, initial states,
    and the multiple-shooting segment states of every record."""

    system: AbstractSystem
    measurements: tuple[dict, ...]
    y0s: tuple[Array, ...]
    seg_states: tuple[Array, ...]  # per record (segments - 1, n)
    # per record: (3 B,) rotations (rad, body axes) of the initial attitudes of the B
    # bodies (`system.attitude_slices()`) from the quaternions in y0, or None when no
    # initial attitude of the record is free
    attitudes: tuple[Array | None, ...] = ()

    def initial_state(self, k: int) -> Array:
        """The initial state of record `k` with its attitude rotation applied."""
        y0 = self.y0s[k]
        att = self.attitudes[k] if self.attitudes else None
        if att is None:
            return y0
        for b, qs in enumerate(self.system.attitude_slices().values()):
            q = quat_multiply(y0[qs], quat_from_rotation_vector(att[3 * b : 3 * b + 3]))
            y0 = y0.at[qs].set(q)
        return y0


@dataclasses.dataclass(frozen=True)
class _SimConfig:
    rtol: float = 1e-7
    atol: float = 1e-9
    max_steps: int = 50_000
    adjoint: str = "forward"
    continuity_weight: float = 1e3
    solver: Any = None
    stop_at_ground: bool = False


def _set_unknowns(root: _Root, unknowns: Sequence[_Unknown], values) -> _Root:
    """Replace every unknown by its physical value (differentiable in `values`)."""
    for i, u in enumerate(unknowns):
        leaf = jnp.asarray(u.where(root))
        v = values[i].astype(leaf.dtype)
        new = leaf.at[u.index].set(v) if u.index else jnp.broadcast_to(v, leaf.shape)
        root = eqx.tree_at(u.where, root, new)
        # Ties: the other leaves the parameter sets (a linear map of its value).
        for (where, index), (_, c) in zip(u.tied_refs, u.tied, strict=True):
            leaf = jnp.asarray(where(root))
            vc = (c * values[i]).astype(leaf.dtype)
            new = leaf.at[index].set(vc) if index else jnp.broadcast_to(vc, leaf.shape)
            root = eqx.tree_at(where, root, new)
    return root


def _simulate_record(root: _Root, k: int, data: _RecordData, cfg: _SimConfig):
    """Simulate record `k` over its segments (one vmapped batch); returns
    (flattened states (K*L, n), segment end states (K, n), success flags (K,))."""
    system = root.system
    # The barrier keeps XLA from fusing the start-state computation (the rotated
    # initial attitude) into the vmapped solve: without it (jax 0.10.2, CPU) the solve
    # started from a wrong, non-unit quaternion whenever `y0.attitude` was non-zero,
    # so values and derivatives were wrong (tests/identify/test_problem_start_state.py).
    y0 = jax.lax.optimization_barrier(root.initial_state(k))
    starts = jnp.concatenate([y0[None, :], root.seg_states[k]], axis=0)

    def one(s0, ta, tb, ts):
        sol = simulate(
            system,
            s0,
            ta,
            tb,
            ts=ts,
            controls=data.controls,
            solver=cfg.solver,
            rtol=cfg.rtol,
            atol=cfg.atol,
            max_steps=cfg.max_steps,
            adjoint=cfg.adjoint,
            jump_ts=data.jump_ts,
            stop_at_ground=cfg.stop_at_ground,
            throw=False,
        )
        return sol.ys, sol.y_end, sol.success

    def run(starts):
        return jax.vmap(one)(starts, data.tb[:-1], data.tb[1:], data.tsave)

    admissible = system.admissible()
    if admissible is None:
        ys, yend, ok = run(starts)
    else:
        # Never simulate an inadmissible system (a non-positive mass matrix, a negative
        # apparent-mass diagonal): its residuals are NaN instead, which the
        # Levenberg-Marquardt trust region rejects like any failed trial step.
        def refuse(starts):
            K, n = starts.shape
            nan = jnp.array(jnp.nan, starts.dtype)
            ys = jnp.full((K, data.tsave.shape[1], n), nan)
            return ys, jnp.full((K, n), nan), jnp.zeros((K,), bool)

        ys, yend, ok = jax.lax.cond(admissible, run, refuse, starts)
    return ys.reshape(-1, ys.shape[-1]), yend, ok


def _predict_channel(root, k, name, cd: _ChannelData, ys_flat, controls):
    """(prediction (N, d), raw residual `meas.residual(z, m)` (N, d), zero at gaps)."""
    meas = root.measurements[k][name]
    y = ys_flat[cd.idx]
    m = jax.vmap(lambda t, yy: meas(root.system, t, yy, controls))(cd.t, y)
    # The measurement's own residual: angles wrapped, quaternion hemisphere matched.
    r = jax.vmap(meas.residual)(cd.z, m)
    return m, jnp.where(cd.mask > 0, r, 0.0)


class _Problem(eqx.Module):
    """The residual function of a fit: `theta -> weighted residual vector`."""

    root: _Root
    data: tuple[_RecordData, ...]
    tr_a: Array  # (p,) transform constants (see _Unknown.constants)
    tr_b: Array
    unknowns: tuple[_Unknown, ...] = eqx.field(static=True)
    cfg: _SimConfig = eqx.field(static=True)

    def physical(self, theta):
        out = []
        for i, u in enumerate(self.unknowns):
            a, b, th = self.tr_a[i], self.tr_b[i], theta[i]
            if u.transform == "log":
                out.append(b + a * jnp.exp(th))
            elif u.transform == "upperlog":
                out.append(b - a * jnp.exp(th))
            elif u.transform == "logistic":
                out.append(b + a * jax.nn.sigmoid(th))
            else:
                out.append(a * th)
        return jnp.stack(out)

    def root_at(self, theta) -> _Root:
        return _set_unknowns(self.root, self.unknowns, self.physical(theta))

    def predictions(self, theta):
        """Per record: (list of predicted channel arrays, continuity mismatch (K-1, n),
        success flags)."""
        root = self.root_at(theta)
        out = []
        for k, data in enumerate(self.data):
            ys_flat, yend, ok = _simulate_record(root, k, data, self.cfg)
            preds = [
                _predict_channel(root, k, nm, cd, ys_flat, data.controls)
                for nm, cd in zip(data.names, data.channels, strict=True)
            ]
            cont = yend[:-1] - root.seg_states[k]
            out.append((preds, cont, ok))
        return out

    def __call__(self, theta, weights):
        """Weighted residuals. `weights`: per record, per channel (d,) 1/sigma."""
        return self.evaluate(theta, weights)[0]

    def evaluate(self, theta, weights):
        """(weighted residuals, predictions as [`_Problem.predictions`][])."""
        parts = []
        predictions = self.predictions(theta)
        for (preds, cont, _), data, w in zip(
            predictions, self.data, weights, strict=True
        ):
            for (_, raw), cd, wc in zip(preds, data.channels, w, strict=True):
                # Gaps: zero weight (jnp.where keeps NaN predictions there harmless).
                r = jnp.where(cd.mask > 0, raw, 0.0)
                if cd.white is not None:  # stated coloured noise: GLS whitening
                    r = _whiten(cd.white, r)
                    r = jnp.where(cd.mask > 0, r, 0.0)
                parts.append((r * wc[None, :]).reshape(-1))
            if cont.shape[0]:
                sc = self.cfg.continuity_weight / data.state_scale
                parts.append((cont * sc[None, :]).reshape(-1))
        p = self.physical(theta)
        pri = [
            (p[i] - u.prior_mean) / u.prior_sigma
            for i, u in enumerate(self.unknowns)
            if u.prior_sigma is not None
        ]
        if pri:
            parts.append(jnp.stack(pri))
        return jnp.concatenate(parts), predictions


# Finite-difference Jacobians (for comparison with the exact forward-mode ones): a
# custom_jvp whose tangent rule computes the whole central-difference Jacobian from the
# primal point (2p residual evaluations) and applies it to the tangent. The
# tangent map is then linear, so optimistix's linearisation evaluates the differences
# once per step, exactly like a classical finite-difference Levenberg-Marquardt.
def _fd_wrap(fn, h: float):
    @jax.custom_jvp
    def f(theta, weights):
        return fn(theta, weights)

    @f.defjvp
    def f_jvp(primals, tangents):
        theta, weights = primals
        dtheta, _ = tangents
        y = fn(theta, weights)
        # the 2p perturbed points one after another (lax.map), as classical finite
        # differences do: a vmapped batch of adaptive solves would run every member
        # for the slowest one's steps
        steps = h * jnp.eye(theta.shape[0], dtype=theta.dtype)
        pts = jnp.concatenate([theta[None, :] + steps, theta[None, :] - steps])
        vals = jax.lax.map(lambda th: fn(th, weights), pts)
        p = theta.shape[0]
        J = ((vals[:p] - vals[p:]) / (2 * h)).T  # (residuals, parameters)
        return y, J @ dtheta

    return f


class _LSQFn(eqx.Module):
    """optimistix-shaped residual function `(y, args) -> (residual, aux)`."""

    problem: _Problem
    fd_step: float | None = eqx.field(static=True, default=None)

    def __call__(self, theta, weights):
        # aux: the predictions (not differentiated), so that one solver step yields
        # residual, Jacobian and predictions at its accepted point.
        if self.fd_step is None:
            return self.problem.evaluate(theta, weights)
        r = _fd_wrap(self.problem, self.fd_step)(theta, weights)
        return r, self.problem.predictions(theta)


def _windowed(problem: _Problem, h: float) -> _Problem:
    """The problem with every record cut at time `h`: simulation end `min(h, t1)`,
    save times clipped to it and later samples given zero weight. All shapes are kept,
    so the windowed problems share the full problem's compilation."""
    datas = []
    for d in problem.data:
        if d.tb.shape[0] != 2:
            raise ValueError("horizons: only single-shooting records (segments = 1)")
        end = jnp.minimum(d.tb[-1], h)
        d = eqx.tree_at(lambda dd: dd.tb, d, d.tb.at[-1].set(end))
        d = eqx.tree_at(lambda dd: dd.tsave, d, jnp.minimum(d.tsave, end))
        chans = tuple(
            eqx.tree_at(
                lambda c: c.mask, c, c.mask * (c.t <= h).astype(c.mask.dtype)[:, None]
            )
            for c in d.channels
        )
        datas.append(eqx.tree_at(lambda dd: dd.channels, d, chans))
    return eqx.tree_at(lambda p: p.data, problem, tuple(datas))


def _nonfinite_channels(problem, r, records, chan_names) -> str:
    bad, off = [], 0
    for k, (rec, nm) in enumerate(zip(records, chan_names, strict=True)):
        for j, c in enumerate(nm):
            N, d = problem.data[k].channels[j].mask.shape
            if not np.all(np.isfinite(r[off : off + N * d])):
                bad.append(f"record {k} channel {c!r}")
            off += N * d
        if rec.segments > 1:
            off += (rec.segments - 1) * len(problem.root.y0s[k])
    return ", ".join(bad) or "priors"


# One solver instance per method: jit caches key on the solver's static fields, and a


def make_problem(root: _Root, datas, unknowns, cfg: _SimConfig) -> tuple:
    """Stage: the residual problem and its start point.

    **Arguments:**

    - `root`: the `_Root` at the start values.
    - `datas`: per record, the `_RecordData`.
    - `unknowns`: the `_Unknown`s (from `make_unknowns`).
    - `cfg`: the `_SimConfig`.

    **Returns:** `(problem, theta0)`: the `_Problem` and the scaled start values.
    """
    consts = np.array([u.constants() for u in unknowns], dtype=float)
    problem = _Problem(
        root=root,
        data=tuple(datas),
        tr_a=jnp.asarray(consts[:, 0]),
        tr_b=jnp.asarray(consts[:, 1]),
        unknowns=unknowns,
        cfg=cfg,
    )
    dtype = jnp.zeros(()).dtype
    theta0 = jnp.asarray([u.to_theta(u.start) for u in unknowns], dtype=dtype)
    return problem, theta0


def make_root(system, measurements, y0s, seg_states, attitudes=None) -> _Root:
    """Stage: the `_Root` of a fit with canonical leaves.

    **Arguments:** the system, per record the measurement models, initial state,
    segment start states and (optional) whether its initial attitude is free.

    **Returns:** the `_Root`, every array leaf a numpy-backed `jax.Array` (no weak
    types): two fits of the same structure then trace identically and share every
    compiled function.
    """
    root = _Root(
        system=system,
        measurements=tuple(measurements),
        y0s=tuple(y0s),
        seg_states=tuple(seg_states),
        attitudes=tuple(
            jnp.zeros(3 * max(len(system.attitude_slices()), 1)) if free else None
            for free in (attitudes or [False] * len(y0s))
        ),
    )
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(np.asarray(x)) if eqx.is_array(x) else x, root
    )
