"""Flight logs: named, time-stamped channels in SI units (plain numpy, never traced).

A [`FlightLog`][] holds one [`Channel`][] per measured quantity. Every channel has its
own time stamps (its own rate), its values in SI units after unit conversion, `NaN`
where a sample is missing (a gap), the names and SI units of its components, an optional
nominal noise level, the placement of the sensor on the vehicle and a known latency.

Loaders (`kitejax.logs` channel maps and presets, `kitejax.identify` virtual drops)
build flight logs from CSV files; the identification (`kitejax.identify._fit`) maps a
simulated state to each channel through a measurement model
(`kitejax.identify._measurement`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "KINDS",
    "Channel",
    "FlightLog",
    "SensorPlacement",
    "kind_dimension",
]

KINDS: dict[str, int] = {
    "position_ned": 3,
    "velocity_ned": 3,
    "acceleration_ned": 3,
    "altitude": 1,
    "pressure": 1,
    "angular_rate": 3,
    "specific_force": 3,
    "attitude_quat": 4,
    "euler321": 3,
    "seed_angles": 3,
    "tether_force": 1,
    "control": 2,
    "reel_speed": 1,
}
"""Channel kinds and their dimension. `acceleration_ned` (kinematic acceleration of the
sensor in NED, as some autopilots log it) is an addition to the identification
interface. Besides these, `"output:<key>"` measures `system.outputs(...)[key]` of any
system (any dimension)."""

# Default component names and SI units of each kind.
_KIND_COMPONENTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "position_ned": (("N", "E", "D"), ("m", "m", "m")),
    "velocity_ned": (("vN", "vE", "vD"), ("m/s",) * 3),
    "acceleration_ned": (("aN", "aE", "aD"), ("m/s^2",) * 3),
    "altitude": (("h",), ("m",)),
    "pressure": (("p",), ("Pa",)),
    "angular_rate": (("p", "q", "r"), ("rad/s",) * 3),
    "specific_force": (("fx", "fy", "fz"), ("m/s^2",) * 3),
    "attitude_quat": (("q0", "q1", "q2", "q3"), ("1",) * 4),
    "euler321": (("yaw", "pitch", "roll"), ("rad",) * 3),
    "seed_angles": (("theta", "gamma", "phi"), ("rad",) * 3),
    "tether_force": (("F",), ("N",)),
    "control": (("delta", "delta_delta"), ("1", "1")),
    "reel_speed": (("v_reel",), ("m/s",)),
}


def kind_dimension(kind: str) -> int | None:
    """Dimension of a channel kind; `None` for `"output:<key>"` (any dimension).

    **Raises:** `ValueError` for an unknown kind.
    """
    if kind in KINDS:
        return KINDS[kind]
    if kind.startswith("output:") and len(kind) > len("output:"):
        return None
    raise ValueError(
        f"unknown channel kind {kind!r}; known kinds: {sorted(KINDS)} or "
        f"'output:<key>' for any system output"
    )


def default_components(kind: str, d: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Default component names and SI units of a kind with `d` components."""
    if kind in _KIND_COMPONENTS:
        return _KIND_COMPONENTS[kind]
    key = kind.split(":", 1)[1]
    names = (key,) if d == 1 else tuple(f"{key}[{i}]" for i in range(d))
    return names, ("1",) * d


def _as_float_array(x: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {a.shape}: {x!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {x!r}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SensorPlacement:
    """Where a sensor sits on the vehicle and how it is turned.

    - `body`: name of the rigid body that carries the sensor (`"canopy"` is the main
      body of a canopy system: canopy and payload move as one rigid body).
    - `position`: (3,) m, body axes, from the body's reference point (the koush O).
    - `orientation`: (3, 3) direction cosine matrix `C` with `v_body = C @ v_sensor`
      (a proper rotation; identity = sensor axes along body axes).
    """

    body: str = "canopy"
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    orientation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self):
        if not isinstance(self.body, str) or not self.body:
            raise ValueError(f"sensor body must be a non-empty string, got {self.body!r}")
        pos = _as_float_array(self.position, (3,), "sensor position")
        C = _as_float_array(self.orientation, (3, 3), "sensor orientation")
        err = np.max(np.abs(C.T @ C - np.eye(3)))
        if err > 1e-6 or np.linalg.det(C) < 0:
            raise ValueError(
                f"sensor orientation must be a proper rotation matrix (C^T C = I, "
                f"det C = +1); got C = {C.tolist()} (|C^T C - I| = {err:.2e}, "
                f"det = {np.linalg.det(C):.6f})"
            )
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "orientation", C)

    @property
    def is_identity(self) -> bool:
        return bool(np.all(self.position == 0) and np.all(self.orientation == np.eye(3)))


@dataclass(frozen=True, eq=False)
class Channel:
    """One measured quantity of a flight log.

    - `name`: channel name (unique in its log), used in parameter names such as
      `"<name>.bias[0]"`.
    - `kind`: a key of [`KINDS`][] or `"output:<key>"`.
    - `t`: (N,) s, strictly increasing and finite.
    - `values`: (N, d) in SI units; `NaN` marks a missing sample (a gap).
    - `components`: the d component names; `units`: the SI unit of each.
    - `sigma`: (d,) nominal noise standard deviation in SI units, or `None`.
    - `markov_sigma`, `markov_tau`: optional stated coloured part of the noise: a
      first-order Gauss-Markov error (d,) standard deviation (SI) with correlation time
      `markov_tau` (s) on top of the white `sigma` (e.g. GNSS position, barometer drift,
      from a datasheet or a static test). The fit then weights this channel by the
      full noise covariance (generalised least squares), so estimates and bounds
      account for errors that are correlated over a large part of the record, which a
      residual-based correction cannot see. Needs `sigma`.
    - `sensor`: the [`SensorPlacement`][], or `None` (at the reference point, aligned).
    - `latency`: known latency (s): the value stamped `t` was true at `t - latency`.
      Measurement models are evaluated at [`Channel.model_times`][].
    - `meta`: extra information for the measurement model (e.g.
      `ground_altitude_msl` for static pressure).
    """

    name: str
    kind: str
    t: np.ndarray
    values: np.ndarray
    components: tuple[str, ...] = ()
    units: tuple[str, ...] = ()
    sigma: np.ndarray | None = None
    markov_sigma: np.ndarray | None = None
    markov_tau: float | None = None
    sensor: SensorPlacement | None = None
    latency: float = 0.0
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(
                f"channel name must be a non-empty string, got {self.name!r}"
            )
        where = f"channel {self.name!r}"
        t, values = _checked_samples(where, self.kind, self.t, self.values)
        d = values.shape[1]
        comps, units = default_components(self.kind, d)
        components = tuple(self.components) or comps
        units_ = tuple(self.units) or units
        if len(components) != d or len(units_) != d:
            raise ValueError(
                f"{where}: need {d} component names and units, got {components} "
                f"and {units_}"
            )
        sigma = None
        if self.sigma is not None:
            sigma = np.broadcast_to(np.array(self.sigma, dtype=np.float64), (d,)).copy()
            if not np.all(np.isfinite(sigma) & (sigma > 0)):
                raise ValueError(f"{where}: sigma must be finite and > 0, got {sigma}")
            sigma.setflags(write=False)
        markov_sigma, markov_tau = _checked_markov(
            where, d, sigma, self.markov_sigma, self.markov_tau
        )
        if self.sensor is not None and not isinstance(self.sensor, SensorPlacement):
            raise ValueError(f"{where}: sensor must be a SensorPlacement")
        latency = float(self.latency)
        if not math.isfinite(latency):
            raise ValueError(f"{where}: latency must be finite, got {self.latency!r}")
        for name, value in (
            ("t", t), ("values", values), ("components", components),
            ("units", units_), ("sigma", sigma), ("markov_sigma", markov_sigma),
            ("markov_tau", markov_tau), ("latency", latency), ("meta", dict(self.meta)),
        ):  # fmt: skip
            object.__setattr__(self, name, value)

    @property
    def dim(self) -> int:
        return self.values.shape[1]

    @property
    def model_times(self) -> np.ndarray:
        """Times (s) at which the measurement model is evaluated: `t - latency`."""
        return self.t - self.latency

    @property
    def placement(self) -> SensorPlacement:
        """The sensor placement, defaulting to the reference point, aligned."""
        return self.sensor if self.sensor is not None else SensorPlacement()

    @property
    def valid(self) -> np.ndarray:
        """(N, d) mask of present (non-NaN) samples."""
        return ~np.isnan(self.values)

    def restrict(self, t0: float, t1: float) -> Channel | None:
        """Samples with `t0 <= t <= t1` (None if none remain or all are NaN)."""
        keep = (self.t >= t0) & (self.t <= t1)
        if not np.any(keep) or np.all(np.isnan(self.values[keep])):
            return None
        return dataclasses.replace(self, t=self.t[keep], values=self.values[keep])

    def __repr__(self) -> str:
        n = self.t.shape[0]
        rate = (n - 1) / (self.t[-1] - self.t[0]) if n > 1 else float("nan")
        return (
            f"Channel({self.name!r}, kind={self.kind!r}, n={n}, "
            f"t=[{self.t[0]:.6g}, {self.t[-1]:.6g}] s, ~{rate:.3g} Hz, "
            f"components={self.components}, units={self.units})"
        )


@dataclass(frozen=True, eq=False)
class FlightLog:
    """A set of named channels from one record (one drop, one flight).

    - `channels`: insertion-ordered mapping name -> [`Channel`][].
    - `source`: file path the log was read from (for messages).
    - `meta`: e.g. `ground_altitude_msl`, `origin_lla`, `truth` (path of a virtual
      log's truth file).
    """

    channels: dict[str, Channel]
    source: str = ""
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        channels = dict(self.channels)
        if not channels:
            raise ValueError(f"flight log {self.source or '<memory>'} has no channels")
        for name, ch in channels.items():
            if not isinstance(ch, Channel):
                raise ValueError(f"channel {name!r} is not a Channel: {ch!r}")
            if ch.name != name:
                raise ValueError(f"channel stored as {name!r} is named {ch.name!r}")
        object.__setattr__(self, "channels", channels)
        object.__setattr__(self, "meta", dict(self.meta))

    def _where(self) -> str:
        return f" in {self.source}" if self.source else ""

    def __getitem__(self, name: str) -> Channel:
        try:
            return self.channels[name]
        except KeyError:
            raise KeyError(
                f"no channel {name!r}{self._where()}; channels: {list(self.channels)}"
            ) from None

    def __contains__(self, name: str) -> bool:
        return name in self.channels

    def __iter__(self):
        return iter(self.channels.values())

    def __len__(self) -> int:
        return len(self.channels)

    def names(self) -> tuple[str, ...]:
        return tuple(self.channels)

    def span(self) -> tuple[float, float]:
        """Earliest and latest time stamp over all channels (s)."""
        return (
            float(min(ch.t[0] for ch in self.channels.values())),
            float(max(ch.t[-1] for ch in self.channels.values())),
        )

    def select(self, names: Iterable[str]) -> FlightLog:
        """A log with only the named channels (in the given order)."""
        names = list(names)
        return dataclasses.replace(self, channels={n: self[n] for n in names})

    def restrict(self, t0: float, t1: float) -> FlightLog:
        """The samples with `t0 <= t <= t1`; channels left empty are dropped.

        **Raises:** `ValueError` if no channel has samples in the window.
        """
        if not t1 > t0:
            raise ValueError(f"restrict: need t1 > t0, got t0={t0}, t1={t1}")
        out = {}
        for name, ch in self.channels.items():
            r = ch.restrict(t0, t1)
            if r is not None:
                out[name] = r
        if not out:
            lo, hi = self.span()
            raise ValueError(
                f"no samples{self._where()} in [{t0}, {t1}] s (log spans [{lo}, {hi}] s)"
            )
        return dataclasses.replace(self, channels=out)

    def check_within(self, t0: float, t1: float) -> None:
        """Raise `ValueError` naming every channel with model times outside [t0, t1].

        (The model times are `t - latency`; a channel must lie inside the simulated
        span to be compared with the simulation.)
        """
        bad = []
        for name, ch in self.channels.items():
            tm = ch.model_times
            if tm[0] < t0 or tm[-1] > t1:
                bad.append(
                    f"{name!r} spans [{tm[0]:.6g}, {tm[-1]:.6g}] s"
                    + (f" (latency {ch.latency:g} s)" if ch.latency else "")
                )
        if bad:
            raise ValueError(
                f"channel(s) outside the simulated span [{t0:.6g}, {t1:.6g}] s"
                f"{self._where()}: "
                + "; ".join(bad)
                + " (restrict the log with FlightLog.restrict or extend the simulation)"
            )

    def __repr__(self) -> str:
        lines = [f"FlightLog({self.source!r}, {len(self.channels)} channels)"]
        lines += [f"  {ch!r}" for ch in self.channels.values()]
        return "\n".join(lines)


def _checked_samples(where: str, kind: str, t, values):
    """A channel's `(t, values)` as read-only float64 arrays `(N,)`, `(N, d)`: 1-D,
    finite, strictly increasing times; `d` matching the kind; values not all NaN and
    never infinite (NaN marks a gap)."""
    d_kind = kind_dimension(kind)
    t = np.array(t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{where}: t must be 1-D, got shape {t.shape}")
    values = np.array(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if values.ndim != 2 or values.shape[0] != t.shape[0]:
        raise ValueError(
            f"{where}: values must have shape ({t.shape[0]}, d), got {values.shape}"
        )
    d = values.shape[1]
    if d_kind is not None and d != d_kind:
        raise ValueError(f"{where}: kind {kind!r} has {d_kind} components, got {d}")
    if t.shape[0] == 0:
        raise ValueError(f"{where}: no samples")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ValueError(
            f"{where}: non-finite time stamps at samples {bad[:10].tolist()}"
        )
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        pairs = ", ".join(f"{i}->{i + 1} (t={t[i]:.6g}, {t[i + 1]:.6g})" for i in bad[:5])
        what = "duplicate" if np.all(dt[bad] == 0) else "non-increasing"
        raise ValueError(
            f"{where}: {what} time stamps at samples {pairs}"
            + (f" and {bad.size - 5} more" if bad.size > 5 else "")
        )
    if np.all(np.isnan(values)):
        raise ValueError(f"{where}: all values are NaN")
    if np.any(np.isinf(values)):
        raise ValueError(f"{where}: infinite values (use NaN for gaps)")
    t.setflags(write=False)
    values.setflags(write=False)
    return t, values


def _checked_markov(where: str, d: int, sigma, markov_sigma, markov_tau):
    """`(markov_sigma (d,) read-only or None, markov_tau float or None)`, checked:
    finite and >= 0, with the white `sigma` and a positive `markov_tau`."""
    if markov_sigma is None:
        if markov_tau is not None:
            raise ValueError(f"{where}: markov_tau given without markov_sigma")
        return None, None
    ms = np.broadcast_to(np.array(markov_sigma, dtype=np.float64), (d,)).copy()
    if not np.all(np.isfinite(ms) & (ms >= 0)):
        raise ValueError(f"{where}: markov_sigma must be finite and >= 0, got {ms}")
    if sigma is None:
        raise ValueError(
            f"{where}: markov_sigma needs the white-noise sigma of the channel"
        )
    tau = None if markov_tau is None else float(markov_tau)
    if tau is None or not (math.isfinite(tau) and tau > 0):
        raise ValueError(
            f"{where}: markov_sigma needs markov_tau > 0 (s), got {markov_tau!r}"
        )
    ms.setflags(write=False)
    return ms, tau
