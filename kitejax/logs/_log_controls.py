"""The known inputs of a simulation from a flight log's `control` channel.

A logged control channel (kind `"control"`: `[delta, deltaDelta]`) becomes a
[`ControlSchedule`][] on its sample times. How it is read between samples is the
channel's `interpolation` (a channel-map option, `Channel.meta["interpolation"]`):

- `"linear"` (default): straight lines between samples; a dropout (NaN) is bridged
  by a line between the valid samples either side.
- `"previous"`: zero-order hold, what a flight computer commanding its actuators
  does: each sample holds until the next one, so a step in the log is a step in the
  simulated input at the sample where it was logged (a linear reading would ramp
  it over the sample interval before, starting one sample early). A dropout holds
  the last valid value. Only the samples where the value changes are kept as
  breakpoints: they are the schedule's discontinuities, which the integrator steps
  onto exactly (`AbstractControl.jump_times`), and a held value needs no other.
"""

from __future__ import annotations

import numpy as np

from ..physics._controls import ControlSchedule
from ._flightlog import FlightLog

__all__ = ["controls_from_log"]

INTERPOLATIONS = ("linear", "previous")


def _forward_fill(v: np.ndarray) -> np.ndarray:
    """Each NaN replaced by the last valid value before it (leading NaNs by the first
    valid value); `v` is (N,) with at least one valid value."""
    ok = np.isfinite(v)
    idx = np.where(ok, np.arange(v.size), 0)
    np.maximum.accumulate(idx, out=idx)
    out = v[idx]
    first = int(np.flatnonzero(ok)[0])
    out[:first] = v[first]
    return out


def _held(ch) -> ControlSchedule:
    """The zero-order-hold schedule of a control channel (breakpoints where the
    value changes)."""
    where = f"control channel {ch.name!r}"
    cols = []
    for j, comp in enumerate(ch.components):
        v = np.asarray(ch.values[:, j], dtype=float)
        if not np.any(np.isfinite(v)):
            raise ValueError(f"{where}: component {comp!r} is NaN at every sample")
        cols.append(_forward_fill(v))
    vals = np.stack(cols, axis=1)
    change = np.ones(vals.shape[0], dtype=bool)
    change[1:] = np.any(vals[1:] != vals[:-1], axis=1)
    t = np.asarray(ch.t, dtype=float)[change]
    return ControlSchedule(
        t, vals[change, 0], vals[change, 1], interpolation="previous", jumps=True
    )


def controls_from_log(log: FlightLog, channel: str | None = None):
    """The logged controls of a record as a [`ControlSchedule`][], or `None` when the
    log has no control channel.

    **Arguments:**

    - `log`: a [`FlightLog`][].
    - `channel`: the name of the control channel (default: the first channel of kind
      `"control"`).

    **Returns:** a `ControlSchedule` read as the channel's `interpolation` says
    (`"linear"`: piecewise linear; `"previous"`: zero-order hold, with its steps as
    jump times), or `None`.

    **Raises:** `ValueError` naming the channel for an unknown interpolation, a
    channel that is not a control channel, or a component with no valid sample.
    """
    if channel is None:
        chans = [ch for ch in log if ch.kind == "control"]
        if not chans:
            return None
        ch = chans[0]
    else:
        ch = log[channel]
        if ch.kind != "control":
            raise ValueError(
                f"channel {channel!r} has kind {ch.kind!r}, not 'control': it is not "
                f"an input"
            )
    how = ch.meta.get("interpolation", "linear")
    if how not in INTERPOLATIONS:
        raise ValueError(
            f"control channel {ch.name!r}: unknown interpolation {how!r}; one of "
            f"{list(INTERPOLATIONS)}"
        )
    if how == "previous":
        return _held(ch)
    return ControlSchedule.from_series(ch.t, ch.values[:, 0], ch.values[:, 1])
