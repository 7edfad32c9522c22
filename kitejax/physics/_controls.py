"""Control inputs of a steerable canopy: `delta(t)` and `deltaDelta(t)`.

`delta` is the symmetric stroke (both control lines shortened together: manoeuvre in
the glide plane) and `deltaDelta` the differential stroke (turn), in the units the
aerodynamic model's coefficients were identified in (commonly the stroke as a fraction of
its maximum, or metres). They are known inputs: constant, a breakpoint schedule, or a
logged time series, interpolated in time and differentiable in their values (so a fit
can also estimate control offsets or a schedule).
"""

import abc
import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, ArrayLike, Float

__all__ = ["AbstractControl", "ConstantControl", "ControlSchedule", "NoControl"]


class AbstractControl(eqx.Module):
    """Base of control inputs: `u(t) = [delta, deltaDelta]`."""

    @abc.abstractmethod
    def __call__(self, t: ArrayLike) -> Float[Array, "2"]:
        """Controls `[delta, deltaDelta]` at time `t` (s)."""

    def jump_times(self) -> Float[Array, " jumps"] | None:
        """Times of discontinuities of the controls, for diffrax's
        `PIDController(jump_ts=...)` (so the integrator steps exactly onto them
        instead of rejecting steps across them), or `None` if there are none."""
        return None


class NoControl(AbstractControl):
    """Both controls zero at all times (an uncontrolled canopy)."""

    def __call__(self, t: ArrayLike) -> Float[Array, "2"]:
        return jnp.zeros((2,), dtype=jnp.result_type(jnp.asarray(t), float))


def _finite_scalar(name, value):
    arr = jnp.asarray(value, dtype=float)
    if arr.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    try:
        v = float(arr)
    except Exception:  # traced
        return arr
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return arr


class ConstantControl(AbstractControl):
    """Constant controls.

    **Arguments:**

    - `delta`: symmetric stroke.
    - `delta_delta`: differential stroke (turn), default 0.
    """

    delta: Float[Array, ""]
    delta_delta: Float[Array, ""]

    def __init__(self, delta: ArrayLike = 0.0, delta_delta: ArrayLike = 0.0):
        self.delta = _finite_scalar("ConstantControl.delta", delta)
        self.delta_delta = _finite_scalar("ConstantControl.delta_delta", delta_delta)

    def __call__(self, t: ArrayLike) -> Float[Array, "2"]:
        z = 0.0 * jnp.asarray(t)
        return jnp.stack([self.delta + z, self.delta_delta + z])


def _schedule_times(ts):
    """The breakpoint times of a schedule, checked (1-D, finite, strictly increasing)
    where they are concrete; traced times (a constructor under jit / vmap) are checked
    for shape only."""
    if isinstance(ts, jax.core.Tracer):
        arr = jnp.asarray(ts, dtype=float)
        if arr.ndim != 1 or arr.shape[0] < 1:
            raise ValueError(
                f"ControlSchedule.ts must be a 1-D array of at least one time, got "
                f"shape {arr.shape}"
            )
        return arr
    ts_np = np.asarray(ts, dtype=float)
    if ts_np.ndim != 1 or ts_np.size < 1:
        raise ValueError(
            f"ControlSchedule.ts must be a 1-D array of at least one time, got "
            f"shape {ts_np.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(ts_np))
    if bad.size:
        raise ValueError(
            f"ControlSchedule.ts[{bad[0]}] = {float(ts_np[bad[0]])!r} is not finite"
        )
    steps = np.diff(ts_np)
    if np.any(steps <= 0.0):
        i = int(np.flatnonzero(steps <= 0.0)[0])
        raise ValueError(
            f"ControlSchedule.ts must be strictly increasing: ts[{i}] = "
            f"{float(ts_np[i])!r} >= ts[{i + 1}] = {float(ts_np[i + 1])!r}"
        )
    return ts_np


class ControlSchedule(AbstractControl):
    """Controls tabulated at times `ts` (a breakpoint schedule or a logged series).

    - `interpolation="linear"`: piecewise linear between the breakpoints (continuous);
    - `interpolation="previous"`: zero-order hold, each value held until the next
      breakpoint (steps at `ts[1:]`, reported by [`AbstractControl.jump_times`][]).

    Before `ts[0]` and after `ts[-1]` the end values are held. Differentiable in
    `delta` and `delta_delta` (array leaves); the breakpoint times `ts` are array
    leaves too (a schedule can be built under `jit` / `vmap`), checked only when
    concrete.

    **Arguments:**

    - `ts`: strictly increasing times (s), at least one.
    - `delta`, `delta_delta`: values at `ts` (same shape; `delta_delta=None` means 0).
    - `interpolation`: `"linear"` (default) or `"previous"`.
    - `jumps`: whether `jump_times()` reports the breakpoints (default: `True` for
      `"previous"`, whose breakpoints are discontinuities, `False` for `"linear"`, whose
      kinks the adaptive step controller handles; for a dense logged series, stopping
      at every sample would cost a step per sample).

    See also [`ControlSchedule.from_series`][] for logged data with gaps.
    """

    ts: Float[Array, " n"]
    delta: Float[Array, " n"]
    delta_delta: Float[Array, " n"]
    interpolation: Literal["linear", "previous"] = eqx.field(static=True)
    jumps: bool = eqx.field(static=True)

    def __init__(
        self,
        ts: ArrayLike,
        delta: ArrayLike,
        delta_delta: ArrayLike | None = None,
        interpolation: Literal["linear", "previous"] = "linear",
        jumps: bool | None = None,
    ):
        if interpolation not in ("linear", "previous"):
            raise ValueError(
                f"ControlSchedule.interpolation must be 'linear' or 'previous', "
                f"got {interpolation!r}"
            )
        ts_arr = _schedule_times(ts)
        values = {}
        for name, v in (("delta", delta), ("delta_delta", delta_delta)):
            if v is None:
                values[name] = jnp.zeros(ts_arr.shape)
                continue
            arr = jnp.asarray(v, dtype=float)
            if arr.shape != ts_arr.shape:
                raise ValueError(
                    f"ControlSchedule.{name} has shape {arr.shape}, ts has {ts_arr.shape}"
                )
            try:
                arr_np = np.asarray(arr)
            except Exception:  # traced values: no concrete check
                arr_np = None
            if arr_np is not None:
                bad = np.flatnonzero(~np.isfinite(arr_np))
                if bad.size:
                    raise ValueError(
                        f"ControlSchedule.{name}[{bad[0]}] = "
                        f"{float(arr_np[bad[0]])!r} is not finite (use "
                        f"ControlSchedule.from_series for logged data with gaps)"
                    )
            values[name] = arr
        self.ts = jnp.asarray(ts_arr)
        self.delta = values["delta"]
        self.delta_delta = values["delta_delta"]
        self.interpolation = interpolation
        self.jumps = (interpolation == "previous") if jumps is None else bool(jumps)

    @classmethod
    def from_series(
        cls,
        t: ArrayLike,
        delta: ArrayLike,
        delta_delta: ArrayLike | None = None,
        *,
        interpolation: Literal["linear", "previous"] = "linear",
    ) -> "ControlSchedule":
        """A schedule from a logged series with gaps.

        NaN samples (dropouts) are filled by linear interpolation in time between the
        neighbouring valid samples of the same channel (and by holding the first/last
        valid value at the ends). Samples with NaN time are dropped.

        **Arguments:**

        - `t`: sample times (s), strictly increasing once NaN times are dropped.
        - `delta`, `delta_delta`: logged channels (same length as `t`; `None` -> 0).
        - `interpolation`: as for the constructor.

        **Returns:** a [`ControlSchedule`][] on the valid sample times.

        **Raises:** `ValueError` if a channel has no valid sample, or if the times are
        not strictly increasing.
        """
        t_np = np.asarray(t, dtype=float)
        if t_np.ndim != 1:
            raise ValueError(f"from_series: t must be 1-D, got shape {t_np.shape}")
        keep = np.isfinite(t_np)
        if not np.any(keep):
            raise ValueError("from_series: every sample time is NaN")
        filled = {}
        for name, v in (("delta", delta), ("delta_delta", delta_delta)):
            if v is None:
                filled[name] = None
                continue
            v_np = np.asarray(v, dtype=float)
            if v_np.shape != t_np.shape:
                raise ValueError(
                    f"from_series: {name} has shape {v_np.shape}, t has {t_np.shape}"
                )
            v_np = v_np[keep]
            ok = np.isfinite(v_np)
            if not np.any(ok):
                raise ValueError(f"from_series: channel {name} is NaN at every sample")
            tk = t_np[keep]
            if np.any(np.diff(tk) <= 0.0):
                i = int(np.flatnonzero(np.diff(tk) <= 0.0)[0])
                raise ValueError(
                    f"from_series: t must be strictly increasing: t[{i}] = "
                    f"{float(tk[i])!r} >= t[{i + 1}] = {float(tk[i + 1])!r}"
                )
            filled[name] = np.interp(tk, tk[ok], v_np[ok])
        return cls(
            t_np[keep],
            filled["delta"],
            filled["delta_delta"],
            interpolation=interpolation,
        )

    def __call__(self, t: ArrayLike) -> Float[Array, "2"]:
        t = jnp.asarray(t, dtype=self.ts.dtype)
        if self.interpolation == "linear":
            d = jnp.interp(t, self.ts, self.delta)
            dd = jnp.interp(t, self.ts, self.delta_delta)
        else:
            n = self.ts.shape[0]
            i = jnp.clip(jnp.searchsorted(self.ts, t, side="right") - 1, 0, n - 1)
            d = self.delta[i]
            dd = self.delta_delta[i]
        return jnp.stack([d, dd])

    def jump_times(self) -> Float[Array, " jumps"] | None:
        if not self.jumps:
            return None
        if self.interpolation == "previous":
            return self.ts[1:] if self.ts.shape[0] > 1 else None
        return self.ts
