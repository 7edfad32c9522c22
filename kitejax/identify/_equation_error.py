"""Equation-error start values from a flight log (canopy systems).

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

The aerodynamic weights enter the 6-DOF equations linearly (coefficient =
`features @ weights`, and Kirchhoff's equations are solved linearly for the
accelerations), so once the states and their derivatives are reconstructed from the
sensors, the weights follow from one linear least-squares problem
([`equation_error_start`][kitejax.equation_error_start]). This module does the
reconstruction for a [`CanopyPayload`][kitejax.CanopyPayload] log:

- time grid: the gyro's samples in `[t0, t1]`;
- angular rate `omega` and its derivative: the gyro (sensor axes -> body, bias and
  scale of its measurement model removed), smoothed and differentiated by a local
  quadratic (Savitzky-Golay) fit over `smooth_rate` seconds (attitude, velocity and
  specific force are smoothed over `smooth`);
- attitude `q`: the attitude channel (quaternion, 3-2-1 Euler or the paper's angles),
  interpolated;
- velocity `v` (of the reference point O over the ground, body axes): GNSS velocity
  with the antenna's lever arm removed; position from GNSS position or barometric
  altitude;
- acceleration: the accelerometer's specific force, moved from its mounting point to
  O (`- omega_dot x r - omega x (omega x r)`), plus gravity in body axes; then
  `v_dot = a_O - omega x v` (body-axes derivative of `v`).

The derivative rows (velocity and rate rows) are weighted by the inverse scatter of
their own equation-error residuals (two passes). Equation error is biased by noise in
the reconstructed states (errors-in-variables) and ignores apparent-mass parameters
unless they are given: it is a START for the output-error fit, which then does the
estimation. It needs an attitude channel; without one, use the output-error fit from
the system file's values (or a growing-horizon continuation).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..physics._frames import (
    dcm_to_quat,
    euler321_to_dcm,
    quat_to_dcm,
    seed_angles_to_dcm,
)
from ..systems._base import AbstractSystem

__all__ = [
    "canopy_states_from_log",
    "equation_error_start",
    "linear_parameters",
    "savgol",
]

_ATTITUDE_KINDS = ("attitude_quat", "euler321", "seed_angles")


def savgol(t: np.ndarray, x: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Local quadratic least-squares fit (Savitzky-Golay) of `x` (N, d) sampled at the
    uniform times `t` over a window of `width` seconds: (smoothed x, dx/dt).
    Near the ends the window is shifted inside the record (same order)."""
    t = np.asarray(t, float)
    x = np.asarray(x, float)
    N = t.shape[0]
    dt = float(np.median(np.diff(t)))
    m = max(2, int(round(0.5 * width / dt)))
    m = min(m, (N - 1) // 2)
    if m < 1:
        raise ValueError("savgol: need at least 3 samples")
    k = np.arange(-m, m + 1) * dt
    A = np.stack([np.ones_like(k), k, k**2], axis=1)
    P = np.linalg.pinv(A)  # (3, 2m+1): rows give value, slope, curvature
    xs = np.empty_like(x)
    dx = np.empty_like(x)
    for j in range(x.shape[1]):
        col = x[:, j]
        # interior: correlation with the kernels
        val = np.convolve(col, P[0][::-1], mode="valid")
        der = np.convolve(col, P[1][::-1], mode="valid")
        xs[m : N - m, j] = val
        dx[m : N - m, j] = der
        # ends: one fit over the first / last 2m+1 samples, evaluated at each point
        ends = (
            (slice(0, 2 * m + 1), np.arange(m)),
            (slice(N - 2 * m - 1, N), np.arange(N - m, N)),
        )
        for sl, idx in ends:
            seg_t = t[sl]
            coef = np.polyfit(seg_t - seg_t[m], col[sl], 2)
            tt = t[idx] - seg_t[m]
            xs[idx, j] = np.polyval(coef, tt)
            dx[idx, j] = np.polyval(np.polyder(coef), tt)
    return xs, dx


def _pick(log, kinds: Sequence[str], body: str = "canopy"):
    for ch in log:
        if ch.kind in kinds and ch.placement.body == body:
            return ch
    return None


def _interp(ch, tq: np.ndarray, angles: bool = False) -> np.ndarray:
    """Channel values at `tq` (linear in the model times, gaps bridged; `angles`:
    unwrapped first, so that a +-180 deg crossing is not interpolated through 0)."""
    tm = ch.model_times
    out = np.empty((tq.shape[0], ch.dim))
    for j in range(ch.dim):
        ok = np.isfinite(ch.values[:, j])
        v = ch.values[ok, j]
        out[:, j] = np.interp(tq, tm[ok], np.unwrap(v) if angles else v)
    return out


def _calibrated(ch, meas, z: np.ndarray) -> np.ndarray:
    """Remove a measurement model's bias and scale: the ideal sensor values."""
    z = z - np.asarray(meas.bias)[None, :]
    if getattr(meas, "fit_scale", False):
        z = z / float(meas.scale)
    return z


class _CanopySensors(NamedTuple):
    gyro: Any  # angular_rate
    acc: Any  # specific_force
    att: Any  # attitude_quat, euler321 or seed_angles
    vel: Any  # velocity_ned
    pos: Any  # position_ned or altitude


def _canopy_sensors(system, log) -> _CanopySensors:
    """The canopy-body channels the reconstruction needs (a clear error naming the
    missing ones)."""
    names = [n.split()[0] for n in system.state_names()]
    if len(names) != 13 or names[7:13] != ["u", "v", "w", "p", "q", "r"]:
        raise ValueError(
            f"canopy_states_from_log: needs a canopy system with states (N, E, D, q0..q3,"
            f" u, v, w, p, q, r), got {type(system).__name__} {names}"
        )
    sensors = _CanopySensors(
        gyro=_pick(log, ("angular_rate",)),
        acc=_pick(log, ("specific_force",)),
        att=_pick(log, _ATTITUDE_KINDS),
        vel=_pick(log, ("velocity_ned",)),
        pos=_pick(log, ("position_ned",)) or _pick(log, ("altitude",)),
    )
    missing = [
        what
        for what, ch in (
            ("angular_rate", sensors.gyro),
            ("specific_force", sensors.acc),
            ("attitude (attitude_quat, euler321 or seed_angles)", sensors.att),
            ("velocity_ned", sensors.vel),
            ("position_ned or altitude", sensors.pos),
        )
        if ch is None
    ]
    if missing:
        raise ValueError(
            "equation-error start: the log lacks channels on the canopy for "
            + ", ".join(missing)
            + f" (has {[f'{c.name}:{c.kind}' for c in log]}); use the output-error fit "
            "from the system file's values instead"
        )
    return sensors


def _body_rates(gyro, mg, ts, smooth_rate):
    """`(omega, omega_dot)` (N, 3): smoothed body rates and their derivatives."""
    w_s = _calibrated(gyro, mg, _interp(gyro, ts))
    Cg = np.asarray(mg.C)
    w_s, wd_s = savgol(ts, w_s, smooth_rate)
    return w_s @ Cg.T, wd_s @ Cg.T  # body = C sensor


def _body_attitude(att, ma, ts, smooth):
    """`(R, q)`: body -> NED direction cosines (N, 3, 3) and quaternions (N, 4, q0 >=
    0) from the smoothed attitude channel."""
    za = _interp(att, ts, angles=att.kind != "attitude_quat")
    za = savgol(ts, za, smooth)[0]  # regressor noise biases equation error: smooth
    Ca = np.asarray(ma.C)
    if att.kind == "attitude_quat":
        za = za / np.linalg.norm(za, axis=1, keepdims=True)
        Rs = np.asarray(jax.vmap(quat_to_dcm)(jnp.asarray(za)))
    elif att.kind == "euler321":
        za = _calibrated(att, ma, za)
        Rs = np.asarray(jax.vmap(euler321_to_dcm)(*jnp.asarray(za.T)))
    else:
        za = _calibrated(att, ma, za)
        Rs = np.asarray(jax.vmap(seed_angles_to_dcm)(*jnp.asarray(za.T)))
    R = Rs @ Ca.T  # measured: R_sensor = R_body C
    q = np.asarray(jax.vmap(dcm_to_quat)(jnp.asarray(R)))
    return R, np.where(q[:, :1] < 0, -q, q)


def _body_velocity(vel, mv, ts, R, omega, smooth):
    """(N, 3) body velocity of O from the (smoothed) antenna velocity NED."""
    r_v = np.asarray(mv.r)
    v_ant = savgol(ts, _calibrated(vel, mv, _interp(vel, ts)), smooth)[0]
    v_ned = v_ant - np.einsum("nij,nj->ni", R, np.cross(omega, r_v))
    return np.einsum("nji,nj->ni", R, v_ned)


def _position(pos, mp, ts, R):
    """(N, 3) position NED of O (altitude channels: N, E = 0)."""
    r_p = np.asarray(mp.r)
    zp = _calibrated(pos, mp, _interp(pos, ts))
    lever = np.einsum("nij,j->ni", R, r_p)
    if pos.kind == "position_ned":
        return zp - lever
    # altitude above ground of the sensor point: h_O = h + (R r)_D
    p_ned = np.zeros((ts.shape[0], 3))
    p_ned[:, 2] = -(zp[:, 0] + lever[:, 2])
    return p_ned


def _velocity_rate(acc, mf, ts, R, omega, omega_dot, v_body, g, smooth):
    """(N, 3) body-frame `d(u, v, w)/dt` from the (smoothed) specific force moved to O."""
    r_a = np.asarray(mf.r)
    f_point = savgol(ts, _calibrated(acc, mf, _interp(acc, ts)), smooth)[0]
    f_point = f_point @ np.asarray(mf.C).T
    f_O = f_point - np.cross(omega_dot, r_a) - np.cross(omega, np.cross(omega, r_a))
    g_body = np.einsum("nji,j->ni", R, np.array([0.0, 0.0, g]))
    return f_O + g_body - np.cross(omega, v_body)


def canopy_states_from_log(
    system,
    log,
    *,
    t0: float | None = None,
    t1: float | None = None,
    measurements: dict | None = None,
    smooth: float = 0.5,
    smooth_rate: float = 0.3,
):
    """Reconstruct the 13 states of a canopy system and their derivatives from a log.

    **Arguments:**

    - `system`: a [`CanopyPayload`][kitejax.CanopyPayload] (states: position NED,
      quaternion body -> NED, body velocity of O over the ground, body rates).
    - `log`: the flight log; needs, on the canopy body, an angular-rate, a
      specific-force and an attitude channel, a velocity-NED channel, and a
      position-NED or altitude channel.
    - `t0`, `t1`: span (default: the gyro's).
    - `measurements`: channel name -> measurement model (their bias, scale and
      placement are used; default `measurement_for(channel, system)`).
    - `smooth`: width (s) of the local quadratic fit that smooths the attitude,
      velocity and specific force (noise in these regressors biases equation error);
      `smooth_rate`: the same for the gyro and its derivative (faster dynamics).

    **Returns:** `(ts (N,), ys (N, 13), ydots (N, 13))`; only the velocity and rate
    rows (7..12) of `ydots` are reconstructed (the others are NaN).
    """
    from ._measurement import measurement_for

    sn = _canopy_sensors(system, log)
    meas = dict(measurements or {})

    def model(ch):
        return meas[ch.name] if ch.name in meas else measurement_for(ch, system)

    tg = sn.gyro.model_times
    lo = tg[0] if t0 is None else float(t0)
    hi = tg[-1] if t1 is None else float(t1)
    sel = (tg >= lo) & (tg <= hi)
    ts = tg[sel]
    if ts.shape[0] < 10:
        raise ValueError(
            f"equation-error start: fewer than 10 gyro samples in [{lo}, {hi}]"
        )
    # Uniform grid assumption of the smoother: the gyro's own rate.
    omega, omega_dot = _body_rates(sn.gyro, model(sn.gyro), ts, smooth_rate)
    R, q = _body_attitude(sn.att, model(sn.att), ts, smooth)
    v_body = _body_velocity(sn.vel, model(sn.vel), ts, R, omega, smooth)
    p_ned = _position(sn.pos, model(sn.pos), ts, R)
    v_dot = _velocity_rate(
        sn.acc, model(sn.acc), ts, R, omega, omega_dot, v_body, float(system.g), smooth
    )
    ys = np.concatenate([p_ned, q, v_body, omega], axis=1)
    ydots = np.full_like(ys, np.nan)
    ydots[:, 7:10] = v_dot
    ydots[:, 10:13] = omega_dot
    return ts, ys, ydots


def linear_parameters(system, names: Sequence[str], t, y, controls=None) -> list[str]:
    """The subset of `names` in which the vector field is affine at the sample points
    `t` (K,), `y` (K, n) (each parameter tested alone, from two base values)."""
    names = list(names)
    if not names:
        return []
    w0 = jnp.asarray(system.get_parameters(names))
    w1 = w0 + 0.37 * (jnp.abs(w0) + 1.0)
    d = [None] * len(names)
    for idx, (rest, dyn0, dyn1, tan) in _perturbations(system, names, w0, w1):
        if not jax.tree_util.tree_leaves(tan):  # no leaf moves: zero derivatives
            out = np.zeros((len(idx), 2, 1, 1))
        else:
            out = np.asarray(_field_jacobians(rest, dyn0, dyn1, tan, t, y, controls))
        for row, i in enumerate(idx):
            d[i] = out[row]
    lin = []
    for nm, (d0, d1) in zip(names, d, strict=True):
        scale = max(float(np.max(np.abs(d0))), float(np.max(np.abs(d1))))
        if scale == 0.0 or float(np.max(np.abs(d1 - d0))) / scale < 1e-6:
            lin.append(nm)
    return lin


def _perturbations(system, names, w0, w1):
    """Each name set alone (`with_parameters([name], w)`, so names sharing a leaf are
    perturbed one at a time, as in a loop over names): the system at `w0[i]` and
    `w1[i]` and its tangent `d system / d w` (exact: setting a leaf is affine), as
    floating-point leaves stacked over the names, grouped by the rest of the tree
    (one group unless a name turns a non-array leaf into an array).

    **Returns:** a list of `(indices, (rest, dyn0, dyn1, tangent))`: `rest` the
    system without the leaves some name moves, the other three those leaves."""
    groups: list[tuple[list[int], Any, list, list, list]] = []
    for i, nm in enumerate(names):

        def at(w, nm=nm):
            return system.with_parameters([nm], w[None])

        s0, tan = eqx.filter_jvp(at, (w0[i],), (jnp.ones_like(w0[i]),))
        dyn0, static = eqx.partition(s0, eqx.is_inexact_array)
        dyn1 = eqx.filter(at(w1[i]), eqx.is_inexact_array)
        tan = jax.tree_util.tree_map(
            lambda d, x: jnp.zeros_like(d) if x is None else x,
            dyn0,
            eqx.filter(tan, eqx.is_inexact_array),
            is_leaf=lambda x: x is None,
        )
        for g in groups:
            if eqx.tree_equal(g[1], static) is True:
                break
        else:
            g = ([], static, [], [], [])
            groups.append(g)
        for lst, item in zip(g[2:], (dyn0, dyn1, tan), strict=True):
            lst.append(item)
        g[0].append(i)

    def stack(trees):
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)

    out = []
    for idx, static, dyn0, dyn1, tan in groups:
        dyn0, dyn1, tan = stack(dyn0), stack(dyn1), stack(tan)
        # Leaves no name moves (zero tangent): one unbatched copy, not differentiated.
        moved = jax.tree_util.tree_map(lambda x: bool(jnp.any(x != 0)), tan)
        fixed = jax.tree_util.tree_map(lambda m, x: None if m else x[0], moved, dyn0)
        keep = eqx.combine(fixed, static)
        out.append((idx, (keep, *(_moved_leaves(moved, x) for x in (dyn0, dyn1, tan)))))
    return out


def _moved_leaves(mask, tree):
    """The leaves of `tree` where `mask` is True (None elsewhere)."""
    return jax.tree_util.tree_map(lambda m, x: x if m else None, mask, tree)


@eqx.filter_jit
def _field_jacobians(rest, dyn0, dyn1, tan, t, y, controls):
    """`d field / d w` of each stacked name at its two points and the samples:
    `(names, 2, K, n)` (one compiled call whatever the number of names; `rest`: the
    system without the moved leaves, see [`_perturbations`][])."""

    def jac(dyn, tn, t_, y_):
        def field(d):
            return eqx.combine(d, rest).vector_field(t_, y_, controls)

        return jax.jvp(field, (dyn,), (tn,))[1]

    samples = jax.vmap(jac, in_axes=(None, None, 0, 0))

    def both(d0, d1, tn):
        return jnp.stack([samples(d0, tn, t, y), samples(d1, tn, t, y)])

    return jax.vmap(both)(dyn0, dyn1, tan)


def equation_error_values(
    system,
    records,
    names: Sequence[str],
    *,
    measurements: Sequence[dict] | None = None,
    smooth: float = 0.5,
    say=None,
) -> dict[str, float]:
    """Equation-error estimates of those of `names` that enter the vector field
    linearly (the aerodynamic weights), from the records' logs (stacked).

    Two passes: rows first weighted by the inverse scatter of the reconstructed
    derivatives, then by the inverse RMS of their own equation-error residuals.
    Returns `{name: value}` (empty if no name is linear).
    """
    ts_all, ys_all, yd_all, ctl = [], [], [], []
    for k, rec in enumerate(records):
        ts, ys, yd = canopy_states_from_log(
            system,
            rec.log,
            t0=rec.t0,
            t1=rec.t1,
            measurements=dict(
                measurements[k] if measurements is not None else rec.measurements or {}
            ),
            smooth=smooth,
        )
        ts_all.append(ts)
        ys_all.append(ys)
        yd_all.append(yd)
        ctl.append(rec.controls)
    sys_names = [n for n in names if n in system.parameter_refs()]
    if not sys_names:
        return {}
    pick = np.linspace(0, ts_all[0].shape[0] - 1, 32).astype(int)
    lin = linear_parameters(
        system,
        sys_names,
        jnp.asarray(ts_all[0][pick]),
        jnp.asarray(ys_all[0][pick]),
        ctl[0],
    )
    if not lin:
        return {}
    rows = list(range(7, 13))

    def solve(weights):
        # One linear least-squares problem over the samples of all records.
        sols = []
        lhs, rhs = [], []
        for ts, ys, yd, c in zip(ts_all, ys_all, yd_all, ctl, strict=True):
            A, b = _affine_field(system, tuple(lin), system.get_parameters(lin),
                                 jnp.asarray(ts), jnp.asarray(ys), c)  # fmt: skip
            A, b = np.asarray(A), np.asarray(b)
            lhs.append((A[:, rows, :] * weights[None, :, None]).reshape(-1, len(lin)))
            rhs.append(((yd - b)[:, rows] * weights[None, :]).reshape(-1))
            sols.append((A, b))
        L, r = np.concatenate(lhs), np.concatenate(rhs)
        ok = np.all(np.isfinite(L), axis=1) & np.isfinite(r)
        x, *_ = np.linalg.lstsq(L[ok], r[ok], rcond=None)
        res = [
            (yd - (b + np.einsum("nip,p->ni", A, x)))[:, rows]
            for (A, b), yd in zip(sols, yd_all, strict=True)
        ]
        return x, np.concatenate(res)

    yd_rows = np.concatenate(yd_all)[:, rows]
    w1 = 1.0 / np.maximum(np.nanstd(yd_rows, axis=0), 1e-12)
    x, res = solve(w1)
    rms = np.sqrt(np.nanmean(res**2, axis=0))
    x, res = solve(1.0 / np.maximum(rms, 1e-12))
    if say is not None:
        say(
            f"equation-error start: {len(lin)} linear parameters from "
            f"{sum(t.shape[0] for t in ts_all)} samples; row RMS "
            + ", ".join(f"{v:.3g}" for v in np.sqrt(np.nanmean(res**2, axis=0)))
        )
    return {n: float(v) for n, v in zip(lin, x, strict=True)}


# ----------------------------------------------------------------------------------------
# Equation error: a linear least-squares start for parameters that enter linearly
# ----------------------------------------------------------------------------------------


@eqx.filter_jit
def _affine_field(system, names: tuple[str, ...], w, ts, ys, controls):
    """`(A, b)`: `A = df/dw` at the parameter values `w` (N, n, p) and `b = f` with
    them all zero (N, n), at the samples `(ts, ys)`: `y' = b + A w` where `f` is
    affine in the parameters `names` (one compilation per system structure)."""

    def field(w_, t, y):
        return system.with_parameters(list(names), w_).vector_field(t, y, controls)

    A = jax.vmap(lambda t, y: jax.jacfwd(field)(w, t, y))(ts, ys)
    b = jax.vmap(lambda t, y: field(jnp.zeros_like(w), t, y))(ts, ys)
    return A, b


def equation_error_start(
    system: AbstractSystem,
    names: Sequence[str],
    ts: Float[Array, " N"],
    ys: Float[Array, "N n"],
    ydots: Float[Array, "N n"],
    *,
    rows: Sequence[int] | None = None,
    controls=None,
    weights: Float[Array, " n"] | None = None,
    check_linear: bool = True,
) -> np.ndarray:
    """Equation-error estimate of parameters that enter the vector field linearly.

    The aerodynamic weights enter the force and moment linearly (coefficient =
    `features @ weights`), and the momentum equations are solved linearly for the
    accelerations, so `y' = f(t, y; w)` is affine in those weights for fixed states:
    `y' = b(t, y) + A(t, y) w` with `A = df/dw` (forward mode) and `b = f(t, y; 0)`.
    Given state estimates `ys` and their derivatives `ydots` (from the data), the
    weights follow from one linear least-squares problem over all samples and rows.
    Whatever does not depend on `names` is in `b`, subtracted as known: e.g. a
    kite's rate damping and control-unit drag ([`KiteAero.extra_wrench`][]), which are
    not feature-matrix columns, unless `m_p`, `m_q`, `m_r`, `kcu.CdA` are named too
    (they enter linearly, so they are then estimated with the weights).

    **Arguments:**

    - `system`, `names`: the system and the names of the linear parameters.
    - `ts`, `ys`, `ydots`: times, states and state derivatives (from measurements).
    - `rows`: state rows to use (default: all rows on which the parameters act).
    - `controls`: the known inputs.
    - `weights`: (n,) row weights (e.g. 1/noise of each derivative).
    - `check_linear`: verify that `f` is affine in the parameters (ValueError if not).

    **Returns:** the estimates (numpy, in the order of `names`).
    """
    names = list(names)
    ts, ys, ydots = jnp.asarray(ts), jnp.asarray(ys), jnp.asarray(ydots)
    if ys.ndim != 2 or ydots.shape != ys.shape or ts.shape != (ys.shape[0],):
        raise ValueError(
            f"equation_error_start: need ts (N,), ys and ydots (N, n); got {ts.shape}, "
            f"{ys.shape}, {ydots.shape}"
        )
    w0 = system.get_parameters(names)
    A, b = _affine_field(system, tuple(names), w0, ts, ys, controls)
    if check_linear:
        w1 = w0 + 0.37 * (jnp.abs(w0) + 1.0)
        # the same shapes: no second compilation (the few extra samples are cheap)
        A1, _ = _affine_field(system, tuple(names), w1, ts, ys, controls)
        err = jnp.max(jnp.abs(A1 - A)) / (jnp.max(jnp.abs(A)) + 1e-300)
        if float(err) > 1e-6:
            raise ValueError(
                f"equation_error_start: the vector field is not linear in {names} "
                f"(relative change of df/dw {float(err):.2e}); use the output-error fit"
            )
    A, b = np.asarray(A), np.asarray(b)
    active = np.flatnonzero(np.any(np.abs(A) > 0, axis=(0, 2)))
    use = active if rows is None else np.asarray(rows)
    wt = np.ones(ys.shape[1]) if weights is None else np.asarray(weights)
    lhs = (A[:, use, :] * wt[use][None, :, None]).reshape(-1, len(names))
    rhs = ((np.asarray(ydots) - b)[:, use] * wt[use][None, :]).reshape(-1)
    ok = np.all(np.isfinite(lhs), axis=1) & np.isfinite(rhs)
    if ok.sum() < len(names):
        raise ValueError("equation_error_start: not enough finite samples")
    sol, *_ = np.linalg.lstsq(lhs[ok], rhs[ok], rcond=None)
    return sol
