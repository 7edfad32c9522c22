"""Tethers: weightless rigid link, weightless elastic link, lumped-mass elastic thread.

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

One interface, [`AbstractTether`][] (docs/model/tethers.md). A tether joins end `a` to end
`b`; the assembly (`kitejax.systems.MultiBody`) gives it the positions and velocities
of its two end points in NED and its unstretched length `L(t)` with its rates (a winch
changes `L` at its reel-out speed), and the tether returns the forces it applies at its
ends, the rate of its own state, its tensions and the lumped masses its ends carry.

Conventions:

- Tension `T >= 0` pulls the ends together: with `e` the unit vector from end `a` to
  end `b`, the force on `a` is `+T e`, on `b` it is `-T e`.
- Hooke's law of the paper, `f = m_T0 / m_T = 1 + alpha T`, is the strain law
  `eps = alpha T`, `EA = 1 / alpha` (force units); Kelvin-Voigt damping adds
  `c_d eps'` (`c_d` in N s, per unit strain rate). With a changing `L(t)` the strain
  rate is the material one, `eps' = |d|' / l0 - |d| l0' / l0^2`.
- **Tension only, and none while slack.** A rope's fibres are unloaded while it is
  slack, so neither its stiffness nor its damping acts: the tension is
  `T = G(EA eps / s) * s softplus((EA eps + c_d eps') / s)` ([`cable_tension`][])
  with the stated width `s = tension_width` (N, default 0.1 N, a static option of
  each tether). The *taut gate* `G` ([`taut_gate`][]) is a C^2 smooth step of the
  strain: exactly 0 for `eps <= 0` (a slack segment, lengthening or not, transmits
  nothing: its free end falls freely), exactly 1 once the elastic tension `EA eps`
  reaches `s` (a strain of `s / EA`), the quintic `10 u^3 - 15 u^4 + 6 u^5`,
  `u = EA eps / s`, between. The softplus is a smooth `max(0, EA eps + c_d eps')`:
  a taut rope in fast contraction (`c_d eps' < -EA eps`) cannot push either, its
  tension falls to (nearly) zero. Where `EA eps >= s` the gate is exactly 1 and the
  tension is the softplus alone; where moreover `EA eps + c_d eps' > 10 s` it
  differs from the linear Kelvin-Voigt law by less than `5e-5 s` (by nothing at all
  in float64 once it exceeds about `37 s`). Choose `s` well below the working
  tensions (the default suits tensions of tens of newtons and more; the tests use
  1e-4 N for a 6 N chain); a larger `s` eases the step-size controller at the
  instant a slack rope snaps taut (the damping force `c_d eps'` then rises over the
  strain `s / EA` instead of jumping).
- **Length change.** A winch changes the unstretched length `L(t)`; the thread keeps its
  node count and every segment shares the change: `l0 = L(t) / N` (uniform
  distribution over the segments, no node is added or removed). Node masses follow,
  `m_T0 l0`; the momentum carried by the paid-out material is neglected.
- **Lumped mass.** N segments; N - 1 interior nodes of mass `m_T0 l0`; the two end
  half-masses `m_T0 l0 / 2` go to the attached bodies (returned as `mass_a`, `mass_b`
  for the assembly to carry at the attachment points) or to a ground point. A *free*
  end (`free_a`/`free_b`, e.g. the lower end of a hanging chain or of a towed cable) is
  a state node of half mass.
- **Drag** per segment with the relative wind at its midpoint height (cross-flow
  principle): `F_n = -0.5 rho d_T |d_j| C_N |u_n| u_n`,
  `F_t = -0.5 rho pi d_T |d_j| C_f |u_t| u_t` with `u` the segment's midpoint velocity
  minus the wind, half to each end node. `|u|` is evaluated as
  `sqrt(|u|^2 + u_eps^2)` (`u_eps = 1e-6 m/s`) so that the drag is differentiable at
  zero relative speed.
- **Rigid link.** A bilateral constraint `|d| = L(t)`: the tether gives the assembly
  the direction `e` and the right-hand side of the acceleration-level constraint
  `e . (a_b - a_a) = L'' - |d'_perp|^2 / |d| - 2 zeta omega g' - omega^2 g`,
  `g = |d| - L` (Baumgarte drift stabilisation); the assembly solves the tensions of
  all rigid links at once with the bodies' mass matrices (apparent mass included). A
  negative solved tension (the link would go slack) is kept as it is (the constraint
  is bilateral) and reported: its state is the *slack impulse* `int max(0, -T) dt`
  (N s), zero exactly when the tension never went negative.
"""

from __future__ import annotations

import abc
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Scalar, Vec3
from .._params import ParamRef
from ._atmosphere import AbstractAtmosphere
from ._wind import AbstractWind

__all__ = [
    "AbstractReel",
    "AbstractTether",
    "ElasticLink",
    "FixedLength",
    "LoggedReel",
    "LumpedThread",
    "ReelSchedule",
    "RigidLink",
    "TetherEnds",
    "TetherForces",
    "TetherLength",
    "cable_tension",
    "smooth_tension",
    "taut_gate",
]


def _positive(name, value):
    x = jnp.asarray(value, dtype=float)
    if x.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {x.shape}")
    try:
        v = float(x)
    except Exception:  # traced
        return x
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    return x


def _nonnegative(name, value):
    x = jnp.asarray(value, dtype=float)
    if x.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {x.shape}")
    try:
        v = float(x)
    except Exception:
        return x
    if not (np.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
    return x


def smooth_tension(raw: ArrayLike, scale: ArrayLike) -> Array:
    """`scale * softplus(raw / scale)`: a smooth, strictly positive `max(0, raw)`.

    **Arguments:**

    - `raw`: the linear (Kelvin-Voigt) tension `EA eps + c_d eps'` (N).
    - `scale`: the smoothing width in force units (`tension_width`).

    **Returns:** the tension (N), `> 0`, equal to `raw` up to `scale * exp(-raw/scale)`
    for `raw >> scale`.
    """
    return scale * jax.nn.softplus(raw / scale)


def taut_gate(elastic: ArrayLike, scale: ArrayLike) -> Array:
    """The taut gate of a cable: a C^2 smooth step of the elastic tension `EA eps`.

    **Arguments:**

    - `elastic`: the elastic tension `EA eps` (N); negative while slack.
    - `scale`: the width in force units (`tension_width`, N): the gate opens over the
      strains `0 <= eps <= scale / EA`.

    **Returns:** `G = 10 u^3 - 15 u^4 + 6 u^5` with `u = clip(elastic / scale, 0, 1)`:
    exactly 0 while slack (`eps <= 0`), exactly 1 once `elastic >= scale`, its first
    and second derivatives continuous (zero at both ends of the opening).
    """
    u = jnp.clip(elastic / scale, 0.0, 1.0)
    # G(u) = 1 - G(1 - u): each half from its own end, so that G never exceeds 1
    v = jnp.minimum(u, 1.0 - u)
    half = v**3 * (10.0 + v * (-15.0 + 6.0 * v))
    return jnp.where(u <= 0.5, half, 1.0 - half)


def cable_tension(
    eps: ArrayLike, eps_dot: ArrayLike, EA: ArrayLike, c_d: ArrayLike, scale: ArrayLike
) -> Array:
    """Tension of a Kelvin-Voigt cable that carries no load while slack.

    `T = taut_gate(EA eps, s) * smooth_tension(EA eps + c_d eps', s)`: no stiffness
    and no damping while slack (`eps <= 0`), the softplus-smoothed
    `max(0, EA eps + c_d eps')` once taut (`EA eps >= s`), a smooth blend over the
    strains between; never negative (see the module docstring).

    **Arguments:**

    - `eps`, `eps_dot`: the strain and its material rate (1/s).
    - `EA`: axial stiffness (N); `c_d`: damping (N s per unit strain rate).
    - `scale`: the width `s = tension_width` (N) of the gate and of the softplus.

    **Returns:** the tension (N), `>= 0`; exactly 0 where `eps <= 0`.
    """
    elastic = EA * eps
    return taut_gate(elastic, scale) * smooth_tension(elastic + c_d * eps_dot, scale)


def _dot3(a, b):
    """Column-wise dot product of `(3, n)` component arrays (elementwise)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm3(a, eps=0.0):
    """Column-wise `sqrt(|a|^2 + eps^2)` of a `(3, n)` array; `eps` at zero (finite
    derivatives there)."""
    sq = _dot3(a, a)
    pos = sq > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0) + eps**2), eps)


def _safe_norm(x, axis=-1, eps=0.0):
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0) + eps**2), eps)


# ------------------------------------------------------------------------- reels
class AbstractReel(eqx.Module):
    """Paid-out length of a winch as a function of time (m), with its rates."""

    @abc.abstractmethod
    def payout(self, t: ArrayLike) -> tuple[Scalar, Scalar, Scalar]:
        """`(Delta L, Delta L', Delta L'')` at `t`: length paid out since the start
        (m), reel-out speed (m/s), reel-out acceleration (m/s^2)."""

    @abc.abstractmethod
    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        """Named parameters (`get(system) -> self`)."""


class FixedLength(AbstractReel):
    """No reel-out: a fixed anchor."""

    def payout(self, t):
        z = jnp.zeros((), dtype=jnp.result_type(jnp.asarray(t), float))
        return z, z, z

    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        return {}


class ReelSchedule(AbstractReel):
    """Reel-out speed tabulated at times `ts` (a schedule or a logged series),
    piecewise linear between them and held constant outside; the paid-out length is its
    exact integral from `ts[0]` (so `L(t)` is C^1 and `L''` piecewise constant).

    **Arguments:**

    - `ts`: strictly increasing times (s), at least two.
    - `speeds`: reel-out speeds at `ts` (m/s; positive pays out, lengthening the
      tether). Differentiable leaves (names `<prefix>reel_speed[i]`).
    """

    ts: Float[Array, " n"]
    speeds: Float[Array, " n"]

    def __init__(self, ts: ArrayLike, speeds: ArrayLike):
        ts = jnp.asarray(ts, dtype=float)
        speeds = jnp.asarray(speeds, dtype=float)
        if ts.ndim != 1 or ts.shape[0] < 2 or speeds.shape != ts.shape:
            raise ValueError(
                f"ReelSchedule needs ts and speeds of equal 1-D shape (>= 2 points), "
                f"got {ts.shape} and {speeds.shape}"
            )
        try:
            tn = np.asarray(ts)
            if not np.all(np.diff(tn) > 0):
                raise ValueError(f"ReelSchedule.ts must increase strictly, got {tn}")
            if not np.all(np.isfinite(np.asarray(speeds))):
                raise ValueError("ReelSchedule.speeds must be finite")
        except jax.errors.TracerArrayConversionError:
            pass
        self.ts, self.speeds = ts, speeds

    def payout(self, t):
        ts, vs = self.ts, self.speeds
        n = ts.shape[0]
        t = jnp.asarray(t, dtype=ts.dtype)
        dt = jnp.diff(ts)
        cum = jnp.concatenate(
            [jnp.zeros(1, ts.dtype), jnp.cumsum(0.5 * (vs[1:] + vs[:-1]) * dt)]
        )
        tc = jnp.clip(t, ts[0], ts[-1])
        i = jnp.clip(jnp.searchsorted(ts, tc, side="right") - 1, 0, n - 2)
        slope = (vs[i + 1] - vs[i]) / dt[i]
        tau = tc - ts[i]
        inside = cum[i] + vs[i] * tau + 0.5 * slope * tau**2
        before = vs[0] * jnp.minimum(t - ts[0], 0.0)
        after = vs[-1] * jnp.maximum(t - ts[-1], 0.0)
        in_range = (t >= ts[0]) & (t <= ts[-1])
        speed = jnp.interp(t, ts, vs)
        return inside + before + after, speed, jnp.where(in_range, slope, 0.0)

    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        return {
            f"{prefix}reel_speed[{k}]": ParamRef(lambda s: get(s).speeds, (k,))
            for k in range(self.speeds.shape[0])
        }


# ------------------------------------------------- logged reel (ground-kite)
def _fd_slopes(ts, ys):
    """Knot slopes of a Catmull-Rom-type cubic Hermite interpolant: the second-order
    three-point derivative inside, one-sided differences at the two ends (the same
    formula as `numpy.gradient(ys, ts)`)."""
    h = jnp.diff(ts)
    s = jnp.diff(ys) / h
    if ts.shape[0] == 2:
        return jnp.stack([s[0], s[0]])
    inner = (s[1:] * h[:-1] + s[:-1] * h[1:]) / (h[:-1] + h[1:])
    return jnp.concatenate([s[:1], inner, s[-1:]])


def _hermite(ts, ys, ms, t):
    """Value, first and second derivative at `t` (clipped into `[ts[0], ts[-1]]`) of
    the cubic Hermite interpolant with knot values `ys` and slopes `ms`; also the
    interval index and its local coordinate (for the integral)."""
    n = ts.shape[0]
    tc = jnp.clip(t, ts[0], ts[-1])
    i = jnp.clip(jnp.searchsorted(ts, tc, side="right") - 1, 0, n - 2)
    h = ts[i + 1] - ts[i]
    s = (tc - ts[i]) / h
    y0, y1, m0, m1 = ys[i], ys[i + 1], ms[i] * h, ms[i + 1] * h
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    val = h00 * y0 + h10 * m0 + h01 * y1 + h11 * m1
    d1 = ((6 * s**2 - 6 * s) * (y0 - y1) + (3 * s**2 - 4 * s + 1) * m0
          + (3 * s**2 - 2 * s) * m1) / h  # fmt: skip
    d2 = ((12 * s - 6) * (y0 - y1) + (6 * s - 4) * m0 + (6 * s - 2) * m1) / h**2
    return val, d1, d2, i, s, h


class LoggedReel(AbstractReel):
    """A winch driven by a logged series: the reel-out speed or the paid-out length
    sampled at times `ts` (any spacing), interpolated smoothly and differentiably.

    - `mode="speed"` (from logged speeds `v_k`): the speed is the cubic Hermite
      interpolant of `v_k` with three-point finite-difference knot slopes (C^1 in
      time), and the paid-out length is its **exact integral** from `ts[0]`
      (closed form per interval, `h (v_k + v_k+1) / 2 + h^2 (m_k - m_k+1) / 12` for a
      whole one), so `L(t)` is C^2 and `L''` continuous: no kinks for the step-size
      controller at the 10 Hz samples, unlike a piecewise-linear speed.
    - `mode="length"` (from logged lengths `l_k`, e.g. a drum encoder): the paid-out
      length is the cubic Hermite interpolant of `l_k - l_0` (C^1), the speed its
      derivative.

    Outside `[ts[0], ts[-1]]` the end speed is held (the length continues linearly,
    `L'' = 0`). The samples are differentiable array leaves (names
    `<prefix>reel_speed[k]` or `<prefix>reel_length[k]`); the times are fixed
    abscissae. The winch changes the tether's unstretched length; a `LumpedThread`
    shares the change uniformly over its segments (`l0 = L(t) / N`, see the module
    docstring).

    **Arguments:**

    - `ts`: strictly increasing sample times (s), at least two, finite.
    - `values`: the logged speeds (m/s, positive pays out) or lengths (m), finite
      (drop gaps first, e.g. with [`LoggedReel.from_series`][]).
    - `mode`: `"speed"` (default) or `"length"` (static).
    """

    ts: Float[Array, " n"]
    values: Float[Array, " n"]
    mode: str = eqx.field(static=True)

    def __init__(self, ts: ArrayLike, values: ArrayLike, *, mode: str = "speed"):
        if mode not in ("speed", "length"):
            raise ValueError(f"LoggedReel.mode must be 'speed' or 'length', got {mode!r}")
        tn, vals = np.asarray(ts, dtype=float), jnp.asarray(values, dtype=float)
        if tn.ndim != 1 or tn.shape[0] < 2 or vals.shape != tn.shape:
            raise ValueError(
                f"LoggedReel needs ts and values of equal 1-D shape (>= 2 samples), "
                f"got {tn.shape} and {vals.shape}"
            )
        if not np.all(np.isfinite(tn)) or not np.all(np.diff(tn) > 0):
            i = int(np.flatnonzero(~(np.diff(tn) > 0))[0]) if tn.size > 1 else 0
            raise ValueError(
                f"LoggedReel.ts must be finite and increase strictly (ts[{i}] = "
                f"{tn[i]!r}, ts[{i + 1}] = {tn[min(i + 1, tn.size - 1)]!r})"
            )
        if not isinstance(vals, jax.core.Tracer):  # traced values: checked by the caller
            vn = np.asarray(vals)
            bad = np.flatnonzero(~np.isfinite(vn))
            if bad.size:
                raise ValueError(
                    f"LoggedReel.values[{bad[0]}] = {vn[bad[0]]!r} is not finite (drop "
                    f"gaps with LoggedReel.from_series)"
                )
        self.ts = jnp.asarray(tn)
        self.values = vals
        self.mode = mode

    @classmethod
    def from_series(cls, t: ArrayLike, values: ArrayLike, *, mode: str = "speed"):
        """A reel from a logged series with gaps: the non-finite samples are dropped.

        **Arguments:** `t`, `values` (a `(n,)` or `(n, 1)` channel), `mode`.

        **Returns:** a [`LoggedReel`][].
        """
        t = np.asarray(t, dtype=float)
        v = np.asarray(values, dtype=float).reshape(t.shape[0], -1)[:, 0]
        keep = np.isfinite(t) & np.isfinite(v)
        return cls(t[keep], v[keep], mode=mode)

    def payout(self, t):
        ts, ys = self.ts, self.values
        t = jnp.asarray(t, dtype=ts.dtype)
        ms = _fd_slopes(ts, ys)
        val, d1, d2, i, s, h = _hermite(ts, ys, ms, t)
        in_range = (t >= ts[0]) & (t <= ts[-1])
        before = jnp.minimum(t - ts[0], 0.0)
        after = jnp.maximum(t - ts[-1], 0.0)
        if self.mode == "length":
            v0, v1 = ms[0], ms[-1]
            length = val - ys[0] + v0 * before + v1 * after
            speed = jnp.where(in_range, d1, jnp.where(t < ts[0], v0, v1))
            return length, speed, jnp.where(in_range, d2, 0.0)
        hk = jnp.diff(ts)
        whole = hk * 0.5 * (ys[1:] + ys[:-1]) + hk**2 * (ms[:-1] - ms[1:]) / 12.0
        cum = jnp.concatenate([jnp.zeros(1, ts.dtype), jnp.cumsum(whole)])
        # integral over [0, s] of the Hermite basis (in units of the interval length)
        i00, i10 = s**4 / 2 - s**3 + s, s**4 / 4 - 2 * s**3 / 3 + s**2 / 2
        i01, i11 = -(s**4) / 2 + s**3, s**4 / 4 - s**3 / 3
        part = h * (i00 * ys[i] + i10 * ms[i] * h + i01 * ys[i + 1] + i11 * ms[i + 1] * h)
        length = cum[i] + part + ys[0] * before + ys[-1] * after
        speed = jnp.where(in_range, val, jnp.where(t < ts[0], ys[0], ys[-1]))
        return length, speed, jnp.where(in_range, d1, 0.0)

    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        name = "reel_speed" if self.mode == "speed" else "reel_length"
        return {
            f"{prefix}{name}[{k}]": ParamRef(lambda s: get(s).values, (k,))
            for k in range(self.values.shape[0])
        }


# ------------------------------------------------------------------ the interface
class TetherEnds(NamedTuple):
    """Positions and velocities (NED, m and m/s) of the two end points. For a free end
    the entries are ignored (the tether's own state holds that node)."""

    p_a: Vec3
    v_a: Vec3
    p_b: Vec3
    v_b: Vec3


class TetherLength(NamedTuple):
    """Unstretched length `L(t)` (m) and its first and second time derivatives."""

    L: Scalar
    L_dot: Scalar
    L_ddot: Scalar


class TetherForces(NamedTuple):
    """What a tether returns at one instant.

    - `F_a`, `F_b`: forces on the end points (NED, N), without the end half-masses'
      inertia and weight (the assembly adds those with `mass_a`, `mass_b`).
    - `mass_a`, `mass_b`: lumped tether masses carried at the ends (kg).
    - `rate`: time derivative of the tether's own state.
    - `tension_a`, `tension_b`: tension at each end (N); for a rigid link zero here
      (the assembly solves it).
    - `e`, `constraint_rhs`: for a rigid link, the unit vector a -> b and the
      right-hand side of the acceleration constraint `e . (a_b - a_a) = rhs`; unused
      otherwise.
    - `extra`: per-tether outputs (node positions, segment tensions, ...).
    """

    F_a: Vec3
    F_b: Vec3
    mass_a: Scalar
    mass_b: Scalar
    rate: Float[Array, " s"]
    tension_a: Scalar
    tension_b: Scalar
    e: Vec3
    constraint_rhs: Scalar
    extra: dict


class AbstractTether(eqx.Module):
    """Base of the tether models. `L0` is the unstretched length at the start (m);
    a winch adds its payout to it."""

    L0: eqx.AbstractVar[Scalar]
    is_constraint: ClassVar[bool] = False

    @abc.abstractmethod
    def state_size(self) -> int:
        """Number of entries of the tether's own state (static)."""

    @abc.abstractmethod
    def state_labels(self, prefix: str) -> tuple[str, ...]:
        """Names of its state entries."""

    @abc.abstractmethod
    def initial_state(self, p_a, p_b, v_a=None, v_b=None) -> Float[Array, " s"]:
        """A state with the tether straight from `p_a` to `p_b` (for a free end, its
        given point is the initial position of the free node), node velocities
        interpolated linearly between `v_a` and `v_b` (default zero)."""

    @abc.abstractmethod
    def evaluate(
        self,
        y: Float[Array, " s"],
        ends: TetherEnds,
        length: TetherLength,
        wind: AbstractWind,
        atmosphere: AbstractAtmosphere,
        g: Scalar,
    ) -> TetherForces:
        """Forces at the ends, own state rate, tensions at one instant."""

    @abc.abstractmethod
    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        """Named parameters with `prefix` (`"tether."`): `L0`, `EA`, ..."""


def _zeros3(dtype):
    return jnp.zeros(3, dtype)


def _link_geometry(ends: TetherEnds):
    d = ends.p_b - ends.p_a
    dv = ends.v_b - ends.v_a
    dist = _safe_norm(d)
    e = d / jnp.where(dist > 0, dist, 1.0)
    return d, dv, dist, e


class RigidLink(AbstractTether):
    """Weightless inextensible link of length `L(t)` (the paper's eq. 4): a bilateral
    constraint solved by the assembly (see the module docstring).

    **Arguments:**

    - `L0`: length (m), > 0.
    - `baumgarte_omega`: drift stabilisation rate (rad/s, static, default 20).
    - `baumgarte_zeta`: its damping ratio (static, default 1).

    State (1): the slack impulse `int max(0, -T) dt` (N s).
    """

    L0: Scalar
    baumgarte_omega: float = eqx.field(static=True)
    baumgarte_zeta: float = eqx.field(static=True)
    is_constraint: ClassVar[bool] = True

    def __init__(self, L0, *, baumgarte_omega: float = 20.0, baumgarte_zeta: float = 1.0):
        self.L0 = _positive("RigidLink.L0", L0)
        self.baumgarte_omega = float(baumgarte_omega)
        self.baumgarte_zeta = float(baumgarte_zeta)

    def state_size(self) -> int:
        return 1

    def state_labels(self, prefix: str) -> tuple[str, ...]:
        return (f"{prefix}slack_impulse (N s)",)

    def initial_state(self, p_a, p_b, v_a=None, v_b=None):
        return jnp.zeros(1)

    def evaluate(self, y, ends, length, wind, atmosphere, g):
        d, dv, dist, e = _link_geometry(ends)
        rate_along = jnp.dot(e, dv)
        perp2 = jnp.dot(dv, dv) - rate_along**2
        gap = dist - length.L
        gap_dot = rate_along - length.L_dot
        w, z = self.baumgarte_omega, self.baumgarte_zeta
        rhs = length.L_ddot - perp2 / dist - 2.0 * z * w * gap_dot - w**2 * gap
        zero = jnp.zeros((), d.dtype)
        return TetherForces(
            _zeros3(d.dtype), _zeros3(d.dtype), zero, zero, jnp.zeros(1, d.dtype),
            zero, zero, e, rhs, {"length": dist, "gap": gap},
        )  # fmt: skip

    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        return {prefix + "L0": ParamRef(lambda s: get(s).L0, positive=True)}


class ElasticLink(AbstractTether):
    """Weightless elastic link: tension-only spring with Kelvin-Voigt damping that
    carries no load while slack, `T = cable_tension(eps, eps', EA, c_d, s)`,
    `eps = |d| / L - 1` (see the module docstring).

    **Arguments:**

    - `L0`: unstretched length (m); `EA`: axial stiffness (N); `c_d`: damping (N s per
      unit strain rate, >= 0).
    - `tension_width`: width `s` of the taut gate and of the softplus in force units
      (N, static, default 0.1).
    """

    L0: Scalar
    EA: Scalar
    c_d: Scalar
    tension_width: float = eqx.field(static=True)

    def __init__(self, L0, EA, c_d=0.0, *, tension_width: float = 0.1):
        self.L0 = _positive("ElasticLink.L0", L0)
        self.EA = _positive("ElasticLink.EA", EA)
        self.c_d = _nonnegative("ElasticLink.c_d", c_d)
        self.tension_width = float(tension_width)

    def state_size(self) -> int:
        return 0

    def state_labels(self, prefix: str) -> tuple[str, ...]:
        return ()

    def initial_state(self, p_a, p_b, v_a=None, v_b=None):
        return jnp.zeros(0)

    def evaluate(self, y, ends, length, wind, atmosphere, g):
        d, dv, dist, e = _link_geometry(ends)
        L = length.L
        eps = dist / L - 1.0
        eps_dot = jnp.dot(e, dv) / L - dist * length.L_dot / L**2
        T = cable_tension(eps, eps_dot, self.EA, self.c_d, self.tension_width)
        zero = jnp.zeros((), d.dtype)
        return TetherForces(
            T * e, -T * e, zero, zero, jnp.zeros(0, d.dtype), T, T, e, zero,
            {"length": dist, "strain": eps},
        )  # fmt: skip

    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        return {
            prefix + "L0": ParamRef(lambda s: get(s).L0, positive=True),
            prefix + "EA": ParamRef(lambda s: get(s).EA, positive=True),
            prefix + "c_d": ParamRef(lambda s: get(s).c_d),
        }


class LumpedThread(AbstractTether):
    """Lumped-mass elastic thread (docs/model/tethers.md).

    **Arguments:**

    - `L0`: unstretched length (m).
    - `EA`: axial stiffness (N) (`1 / alpha` of the paper's `f = 1 + alpha T`).
    - `m_T0`: unstretched linear density (kg/m).
    - `d`: diameter (m).
    - `C_N`, `C_f`: normal and tangential drag coefficients.
    - `c_d`: Kelvin-Voigt damping (N s per unit strain rate).
    - `n_segments`: N (static, >= 1).
    - `free_a`, `free_b`: whether an end is free (its node in the state; static).
    - `tension_width`: width `s` of the taut gate and of the softplus in force units
      (N, static, default 0.1; see the module docstring).

    State: the positions (NED, m) then the velocities (m/s) of the state nodes (the
    N - 1 interior nodes plus any free end), `6 n` entries.
    """

    L0: Scalar
    EA: Scalar
    m_T0: Scalar
    d: Scalar
    C_N: Scalar
    C_f: Scalar
    c_d: Scalar
    n_segments: int = eqx.field(static=True)
    free_a: bool = eqx.field(static=True)
    free_b: bool = eqx.field(static=True)
    tension_width: float = eqx.field(static=True)
    u_eps: float = eqx.field(static=True)

    def __init__(
        self, L0, EA, m_T0, d=0.0, C_N=0.0, C_f=0.0, c_d=0.0, *, n_segments: int = 10,
        free_a: bool = False, free_b: bool = False, tension_width: float = 0.1,
        u_eps: float = 1e-6,
    ):  # fmt: skip
        self.L0 = _positive("LumpedThread.L0", L0)
        self.EA = _positive("LumpedThread.EA", EA)
        self.m_T0 = _positive("LumpedThread.m_T0", m_T0)
        self.d = _nonnegative("LumpedThread.d", d)
        self.C_N = _nonnegative("LumpedThread.C_N", C_N)
        self.C_f = _nonnegative("LumpedThread.C_f", C_f)
        self.c_d = _nonnegative("LumpedThread.c_d", c_d)
        if int(n_segments) < 1:
            raise ValueError(f"LumpedThread.n_segments must be >= 1, got {n_segments}")
        if free_a and free_b:
            raise ValueError("LumpedThread: at most one end can be free")
        self.n_segments = int(n_segments)
        self.free_a, self.free_b = bool(free_a), bool(free_b)
        self.tension_width = float(tension_width)
        self.u_eps = float(u_eps)

    @property
    def n_state_nodes(self) -> int:
        return self.n_segments - 1 + int(self.free_a) + int(self.free_b)

    def state_size(self) -> int:
        return 6 * self.n_state_nodes

    def state_labels(self, prefix: str) -> tuple[str, ...]:
        first = 0 if self.free_a else 1
        nodes = range(first, first + self.n_state_nodes)
        pos = [f"{prefix}node{j}.{c} (m)" for j in nodes for c in ("x_N", "y_E", "z_D")]
        vel = [f"{prefix}node{j}.{c} (m/s)" for j in nodes for c in ("v_N", "v_E", "v_D")]
        return tuple(pos + vel)

    def initial_state(self, p_a, p_b, v_a=None, v_b=None):
        p_a, p_b = jnp.asarray(p_a, float), jnp.asarray(p_b, float)
        v_a = jnp.zeros(3) if v_a is None else jnp.asarray(v_a, float)
        v_b = jnp.zeros(3) if v_b is None else jnp.asarray(v_b, float)
        s = jnp.linspace(0.0, 1.0, self.n_segments + 1)[:, None]
        P = p_a[None, :] * (1.0 - s) + p_b[None, :] * s
        V = v_a[None, :] * (1.0 - s) + v_b[None, :] * s
        sl = self._state_slice()
        return jnp.concatenate([P[sl].reshape(-1), V[sl].reshape(-1)])

    def stiffest_rate(self, L: float | None = None) -> float:
        """Spectral radius (1/s) of the thread's taut axial dynamics at unstretched
        length `L` (default `L0`): the largest `|lambda|` of
        `m lambda^2 + (c_d / l0) kappa lambda + (EA / l0) kappa = 0` with
        `m = m_T0 l0`, `l0 = L / N` and `kappa` the largest eigenvalue of the chain's
        mass-weighted connectivity (the state nodes free, ends at bodies or the ground
        held: a body is far heavier than a node). Undamped, it is the stiffest
        segment's frequency `sqrt(kappa) sqrt(EA / (l0 m))`, up to
        `2 sqrt(EA / m_T0) / l0` for a long chain. An explicit solver's step is held
        to about its stability bound over this rate (see
        `kitejax.systems.explicit_steps_needed`).

        **Arguments:**

        - `L`: the unstretched length (m; concrete).

        **Returns:** the rate (1/s); 0 for a single segment between two held ends (no
        node of its own).
        """
        L = float(self.L0 if L is None else L)
        N = self.n_segments
        l0 = L / N
        m = float(self.m_T0) * l0
        k, c = float(self.EA) / l0, float(self.c_d) / l0
        K = np.zeros((N + 1, N + 1))
        for j in range(N):  # segment j joins nodes j and j + 1
            K[j : j + 2, j : j + 2] += np.array([[1.0, -1.0], [-1.0, 1.0]])
        w = np.ones(N + 1)
        w[0] = w[N] = 0.5
        sl = self._state_slice()
        idx = np.arange(N + 1)[sl]
        if idx.size == 0:
            return 0.0
        Ks = K[np.ix_(idx, idx)] / np.sqrt(np.outer(w[idx], w[idx]))
        kappa = float(np.max(np.linalg.eigvalsh(Ks)))
        omega2, b = kappa * k / m, kappa * c / m
        if b * b <= 4.0 * omega2:
            return float(np.sqrt(omega2))
        return float(0.5 * (b + np.sqrt(b * b - 4.0 * omega2)))

    def _state_slice(self) -> slice:
        return slice(0 if self.free_a else 1, self.n_segments + (1 if self.free_b else 0))

    def nodes(self, y, ends: TetherEnds):
        """All N + 1 node positions and velocities (NED), ends included, as
        `(N + 1, 3)` arrays."""
        X, V = self._nodes3(y, ends)
        return X.T, V.T

    # The stages below work on component arrays of shape (3, n) (x, y, z rows), so
    # that dot products and norms are elementwise sums of rows rather than reductions:
    # XLA's CPU backend then fuses a stage into a few kernels instead of one kernel
    # per reduction (the right-hand side is bound by the kernel count, not by flops).
    def _nodes3(self, y, ends: TetherEnds):
        n = self.n_state_nodes
        P, V = y[: 3 * n].reshape(n, 3).T, y[3 * n :].reshape(n, 3).T
        head_p = [] if self.free_a else [ends.p_a[:, None]]
        head_v = [] if self.free_a else [ends.v_a[:, None]]
        tail_p = [] if self.free_b else [ends.p_b[:, None]]
        tail_v = [] if self.free_b else [ends.v_b[:, None]]
        return (
            jnp.concatenate([*head_p, P, *tail_p], axis=1),
            jnp.concatenate([*head_v, V, *tail_v], axis=1),
        )

    def _segments(self, X, V, length: TetherLength):
        """Stage 1: segment geometry, strain, smoothed Kelvin-Voigt tension."""
        N = self.n_segments
        l0 = length.L / N
        l0_dot = length.L_dot / N
        D = X[:, 1:] - X[:, :-1]
        dist = _norm3(D)
        e = D / dist[None, :]
        dist_dot = _dot3(e, V[:, 1:] - V[:, :-1])
        eps = dist / l0 - 1.0
        eps_dot = dist_dot / l0 - dist * l0_dot / l0**2
        T = cable_tension(eps, eps_dot, self.EA, self.c_d, self.tension_width)
        return l0, D, dist, e, eps, eps_dot, T

    def _drag(self, X, V, dist, e, wind, atmosphere):
        """Stage 2: cross-flow drag on each segment with the wind at its midpoint."""
        h = -0.5 * (X[2, 1:] + X[2, :-1])
        W = jax.vmap(wind.velocity)(h).T
        rho = jax.vmap(atmosphere.density)(h)
        u = 0.5 * (V[:, 1:] + V[:, :-1]) - W
        u_t = _dot3(u, e)[None, :] * e
        u_n = u - u_t
        k = 0.5 * rho * self.d * dist
        speed_n = _norm3(u_n, eps=self.u_eps)
        speed_t = _norm3(u_t, eps=self.u_eps)
        k_n, k_t = k * self.C_N * speed_n, k * jnp.pi * self.C_f * speed_t
        return -k_n[None, :] * u_n - k_t[None, :] * u_t, W

    def _node_rate(self, V, F, l0, grav, *, positions: bool):
        """The state rate from the node forces `F` (3, N + 1): position rates (the node
        velocities, or zero) and accelerations `F / m + grav`."""
        N = self.n_segments
        w = jnp.ones(N + 1, V.dtype).at[0].set(0.5).at[N].set(0.5)
        sl = self._state_slice()
        acc = F[:, sl] / (self.m_T0 * l0 * w[sl])[None, :] + grav[:, None]
        pos = V[:, sl] if positions else jnp.zeros_like(V[:, sl])
        return jnp.concatenate([pos.T.reshape(-1), acc.T.reshape(-1)])

    @staticmethod
    def _pull(Te, half=None):
        """Node forces (3, N + 1): segment j pulls node j-1 with `Te_j + half_j` and
        node j with `-Te_j + half_j`."""
        z = jnp.zeros((3, 1), Te.dtype)
        a, b = (Te, -Te) if half is None else (Te + half, half - Te)
        return jnp.concatenate([a, z], axis=1) + jnp.concatenate([z, b], axis=1)

    def stiff_forces(self, y, ends: TetherEnds, length: TetherLength):
        """The stiff part of the thread (the implicit term of an IMEX split,
        `TetheredBodies.vector_field_implicit`): the segment tensions (elastic and
        Kelvin-Voigt) alone, no drag, no gravity.

        **Arguments:** as `evaluate` (the ends' positions and velocities, `L(t)`).

        **Returns:** `(rate, F_a, F_b)`: the state rate (node velocities as position
        rates, tension forces over node masses; `evaluate`'s rate is this plus
        the drag and gravity terms) and the tension forces on the two ends (NED, N).
        """
        X, V = self._nodes3(y, ends)
        l0, _, _, e, _, _, T = self._segments(X, V, length)
        F = self._pull(T[None, :] * e)
        rate = self._node_rate(V, F, l0, jnp.zeros(3, X.dtype), positions=True)
        return rate, F[:, 0], F[:, self.n_segments]

    def evaluate(self, y, ends, length, wind, atmosphere, g):
        return self._forces(y, ends, length, wind, atmosphere, g, stiff=True)

    def nonstiff_forces(self, y, ends, length, wind, atmosphere, g) -> TetherForces:
        """`evaluate` less `stiff_forces`: the explicit term of an IMEX split
        (`TetheredBodies.vector_field_explicit`), evaluated directly rather than as a
        difference. Drag and gravity on the nodes, the drag halves at the two ends;
        the node position rates are zero (they are in the stiff part), and so are the
        tensions (`tension_a`, `tension_b`).

        **Arguments:** as `evaluate`.

        **Returns:** a `TetherForces`; `extra` holds the segment drag and the wind.
        """
        return self._forces(y, ends, length, wind, atmosphere, g, stiff=False)

    def _forces(self, y, ends, length, wind, atmosphere, g, *, stiff: bool):
        X, V = self._nodes3(y, ends)
        N = self.n_segments
        zero = jnp.zeros((), X.dtype)
        if stiff:
            l0, D, dist, e, eps, eps_dot, T = self._segments(X, V, length)
        else:  # geometry only: no strain, no tension
            l0 = length.L / N
            D = X[:, 1:] - X[:, :-1]
            dist = _norm3(D)
            e = D / dist[None, :]
        F_drag, W = self._drag(X, V, dist, e, wind, atmosphere)
        F = self._pull(T[None, :] * e if stiff else jnp.zeros_like(e), 0.5 * F_drag)
        grav = jnp.stack([jnp.zeros_like(g), jnp.zeros_like(g), g])
        rate = self._node_rate(V, F, l0, grav, positions=stiff)
        m_end = self.m_T0 * l0 * 0.5
        extra = {"drag": F_drag.T, "wind": W.T}
        if stiff:
            extra.update(nodes_ned=X.T, tension=T, strain=eps, strain_rate=eps_dot)
        T_a, T_b = (T[0], T[-1]) if stiff else (zero, zero)
        return TetherForces(
            F[:, 0], F[:, N], jnp.where(self.free_a, zero, m_end),
            jnp.where(self.free_b, zero, m_end), rate, T_a, T_b,
            e[:, 0], zero, extra,
        )  # fmt: skip

    def parameter_refs(self, get, prefix: str) -> dict[str, ParamRef]:
        refs = {}
        for name in ("L0", "EA", "m_T0", "d", "C_N", "C_f", "c_d"):
            pos = name in ("L0", "EA", "m_T0")
            refs[prefix + name] = ParamRef(
                lambda s, n=name: getattr(get(s), n), positive=pos
            )
        return refs
