"""Virtual drop tests: flight logs generated from a kitejax system with realistic sensors.

[`make_virtual_log`][] simulates a system once (at the union of all sensors' sample
times), maps the state to every sensor through the same measurement models the fit
uses (`kitejax.identify._measurement`), and corrupts each channel the way real sensors do:

- its own sample rate, on an exact microsecond grid (channels at commensurate rates
  share rows of the CSV);
- white Gaussian noise, plus optional first-order Gauss-Markov noise (exact discrete
  form `x_{k+1} = e^{-dt/tau} x_k + sigma sqrt(1 - e^{-2 dt/tau}) w_k`, stationary
  start) for slowly wandering errors (GNSS multipath, baro drift);
- a constant bias (given, plus an optional random part drawn per seed);
- latency (the value stamped `t` was true at `t - latency`, as GNSS receivers report);
- quantisation to a step (`round(x / q) q`);
- random gaps: a Poisson process of outages with exponential durations (NaN runs).

The written folder holds `log.csv` (one time column, NaN where a channel has no
sample), `map.toml` (its channel map: nominal sigma = white-noise sigma, the
Gauss-Markov part as `markov_sigma`/`markov_tau` (the sensor's stated noise model),
latency),
`system.toml` (the true system), `truth.json` (true parameters, initial state, noise
settings and the drawn biases, seed) and a `README.md` with the regenerating command.
Everything is a deterministic function of the inputs and the seed (numpy PCG64 streams
spawned per sensor from the seed; JAX on CPU is deterministic), so regeneration is
bit-exact on the same platform and library versions.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._atomic import MANIFEST, OutputFolder, atomic_write_text, guard_outputs
from .._toml import Section, TomlDoc, load_toml, loads_toml
from ..analysis._simulate import simulate
from ..logs._channel_map import channel_map_from_text, read_csv_text
from ..logs._flightlog import (
    Channel,
    FlightLog,
    SensorPlacement,
    default_components,
    kind_dimension,
)
from ..systems._base import AbstractSystem
from ._measurement import measurement_for

__all__ = [
    "SENSOR_PRESETS",
    "SensorSpec",
    "SensorSuite",
    "load_sensors",
    "make_virtual_log",
    "parse_sensors",
]


@dataclass(frozen=True)
class SensorSpec:
    """One virtual sensor (one channel).

    - `name`, `kind` (a channel kind), `rate` (Hz);
    - `sigma`: (d,) white-noise standard deviation (SI);
    - `bias`: (d,) constant bias (SI); `bias_sigma`: (d,) std of a random constant bias
      drawn per seed and added to `bias`;
    - `markov_sigma` (d,), `markov_tau` (s): first-order Gauss-Markov noise (off when
      `markov_sigma` is zero);
    - `latency` (s), `quantum` (SI step, 0 = none);
    - `gap_rate` (outages per second), `gap_length` (mean outage length, s);
      `gap_group`: sensors with the same non-empty group share their outages (one
      receiver: GNSS position and velocity drop out together), drawn from the first
      member's settings;
    - `sensor`: placement; `units`: SI unit names for `output:` kinds.
    """

    name: str
    kind: str
    rate: float
    sigma: tuple[float, ...]
    bias: tuple[float, ...] = ()
    bias_sigma: tuple[float, ...] = ()
    markov_sigma: tuple[float, ...] = ()
    markov_tau: float = 60.0
    latency: float = 0.0
    quantum: float = 0.0
    gap_rate: float = 0.0
    gap_length: float = 0.5
    sensor: SensorPlacement | None = None
    units: tuple[str, ...] = ()
    gap_group: str = ""

    @property
    def dim(self) -> int:
        return len(self.sigma)

    def to_json(self) -> dict:
        out = {
            "kind": self.kind,
            "rate": self.rate,
            "sigma": list(self.sigma),
            "bias": list(self.bias),
            "bias_sigma": list(self.bias_sigma),
            "markov_sigma": list(self.markov_sigma),
            "markov_tau": self.markov_tau,
            "latency": self.latency,
            "quantum": self.quantum,
            "gap_rate": self.gap_rate,
            "gap_length": self.gap_length,
            "gap_group": self.gap_group,
        }
        if self.sensor is not None:
            out["sensor"] = {
                "body": self.sensor.body,
                "position": self.sensor.position.tolist(),
                "orientation": self.sensor.orientation.tolist(),
            }
        return out


_DEG = math.pi / 180.0

# Realistic consumer/industrial-grade sensors (u-blox class GNSS, MEMS IMU, MS5611
# class barometer). Lever arms: GNSS antenna on the payload 1.0 m below the koush
# along the body x axis is typical of drop-test articles; the IMU sits in the payload.
SENSOR_PRESETS: dict[str, tuple[SensorSpec, ...]] = {
    "gnss-10hz": (
        SensorSpec(
            name="gnss_pos",
            kind="position_ned",
            rate=10.0,
            sigma=(0.8, 0.8, 1.5),
            markov_sigma=(0.3, 0.3, 0.5),
            markov_tau=20.0,
            latency=0.1,
            quantum=0.001,
            gap_rate=0.01,
            gap_length=1.0,
            gap_group="gnss",
            sensor=SensorPlacement(position=np.array([1.0, 0.0, 0.0])),
        ),
        SensorSpec(
            name="gnss_vel",
            kind="velocity_ned",
            rate=10.0,
            sigma=(0.08, 0.08, 0.1),
            latency=0.1,
            quantum=0.001,
            gap_rate=0.01,
            gap_length=1.0,
            gap_group="gnss",
            sensor=SensorPlacement(position=np.array([1.0, 0.0, 0.0])),
        ),
    ),
    "imu-100hz": (
        SensorSpec(
            name="gyro",
            kind="angular_rate",
            rate=100.0,
            sigma=(0.5 * _DEG,) * 3,
            bias_sigma=(0.2 * _DEG,) * 3,
            quantum=0.01 * _DEG,
            gap_rate=0.002,
            gap_length=0.05,
            gap_group="imu",
            sensor=SensorPlacement(position=np.array([1.1, 0.05, 0.0])),
        ),
        SensorSpec(
            name="accel",
            kind="specific_force",
            rate=100.0,
            sigma=(0.1,) * 3,
            bias_sigma=(0.03,) * 3,
            quantum=0.005,
            gap_rate=0.002,
            gap_length=0.05,
            gap_group="imu",
            sensor=SensorPlacement(position=np.array([1.1, 0.05, 0.0])),
        ),
    ),
    # An AHRS's attitude solution (3-2-1 Euler angles: yaw, pitch, roll): heading
    # worse than the tilt, and slowly wandering (Gauss-Markov, 10 s).
    "ahrs-50hz": (
        SensorSpec(
            name="ahrs",
            kind="euler321",
            rate=50.0,
            sigma=(1.0 * _DEG, 0.3 * _DEG, 0.3 * _DEG),
            markov_sigma=(1.0 * _DEG, 0.3 * _DEG, 0.3 * _DEG),
            markov_tau=10.0,
            quantum=0.01 * _DEG,
            gap_rate=0.002,
            gap_length=0.05,
            gap_group="imu",
            sensor=SensorPlacement(position=np.array([1.1, 0.05, 0.0])),
        ),
    ),
    "baro-20hz": (
        SensorSpec(
            name="baro",
            kind="altitude",
            rate=20.0,
            sigma=(0.5,),
            markov_sigma=(0.3,),
            markov_tau=60.0,
            quantum=0.01,
            sensor=SensorPlacement(position=np.array([1.1, 0.0, 0.0])),
        ),
    ),
}


def _vec(sec: Section, key: str, d: int, default: float) -> tuple[float, ...]:
    if key not in sec:
        sec.get_any(key, None)
        return (default,) * d
    v = sec.get_any(key)
    if isinstance(v, int | float) and not isinstance(v, bool):
        return (sec.get_float(key, nonnegative=True),) * d
    out = tuple(sec.get_floats(key, length=d))
    if any(x < 0 for x in out) and key != "bias":
        raise sec.error(f"must be >= 0, got {list(out)}", key)
    return out


def _parse_sensor_table(name: str, sec: Section) -> SensorSpec:
    from ..logs._channel_map import _parse_sensor

    kind = sec.get_str("kind")
    try:
        d = kind_dimension(kind)
    except ValueError as e:
        raise sec.error(str(e), "kind") from None
    if d is None:
        d = sec.get_int("dim", 1, minimum=1)
    elif "dim" in sec:
        raise sec.error(f"'dim' is only for output: kinds (kind {kind!r} has {d})", "dim")
    rate = sec.get_float("rate", positive=True)
    sigma = _vec(sec, "sigma", d, 0.0)
    if "sigma" not in sec.data:
        raise sec.error("missing required key 'sigma' (white-noise std, SI)")
    if not all(s > 0 for s in sigma):
        raise sec.error(f"sigma must be > 0, got {list(sigma)}", "sigma")
    units = sec.get_any("units", None)
    if units is None:
        units = ()
    else:
        if isinstance(units, str):
            units = [units] * d
        if not isinstance(units, list) or len(units) != d:
            raise sec.error(f"'units' must be {d} SI unit names", "units")
        units = tuple(units)
    spec = SensorSpec(
        name=name,
        kind=kind,
        rate=rate,
        sigma=sigma,
        bias=_vec(sec, "bias", d, 0.0),
        bias_sigma=_vec(sec, "bias_sigma", d, 0.0),
        markov_sigma=_vec(sec, "markov_sigma", d, 0.0),
        markov_tau=sec.get_float("markov_tau", 60.0, positive=True),
        latency=sec.get_float("latency", 0.0, nonnegative=True),
        quantum=sec.get_float("quantum", 0.0, nonnegative=True),
        gap_rate=sec.get_float("gap_rate", 0.0, nonnegative=True),
        gap_length=sec.get_float("gap_length", 0.5, positive=True),
        sensor=_parse_sensor(sec.sub("sensor")) if "sensor" in sec else None,
        units=units,
        gap_group=sec.get_str("gap_group", ""),
    )
    if "sensor" not in sec:
        sec.get_any("sensor", None)
    sec.finish()
    return spec


@dataclass(frozen=True)
class SensorSuite:
    """Parsed sensor configuration: the sensors and log-level settings."""

    sensors: tuple[SensorSpec, ...]
    ground_altitude_msl: float = 0.0
    source: str = ""
    meta: dict = field(default_factory=dict)
    scenario: Section | None = None


def parse_sensors(doc: TomlDoc) -> SensorSuite:
    """Validate a sensor configuration TOML document.

    Format: optional `presets = ["gnss-10hz", "imu-100hz", "baro-20hz"]` (their sensors
    come first), `[log] ground_altitude_msl` (m, for pressure sensors), and
    `[sensors.<name>]` tables with `kind`, `rate` (Hz), `sigma`, optional `bias`,
    `bias_sigma`, `markov_sigma`, `markov_tau`, `latency`, `quantum`, `gap_rate`,
    `gap_length`, `units` (for `output:` kinds), `dim` (size of an `output:` kind) and
    a `[sensors.<name>.sensor]` placement (`body`, `position`, `euler321_deg` or
    `orientation`). A table with a preset sensor's name replaces that sensor. An
    optional `[scenario]` table (release state, controls, end time) is kept unparsed
    for `kitejax make-drop`.

    **Raises:** [`ConfigError`][] naming file:line and key.
    """
    root = doc.root()
    presets = root.get_any("presets", [])
    if isinstance(presets, str):
        presets = [presets]
    if not isinstance(presets, list) or not all(isinstance(p, str) for p in presets):
        raise root.error(
            f"'presets' must be a list of preset names, got {presets!r}", "presets"
        )
    sensors: dict[str, SensorSpec] = {}
    for p in presets:
        if p not in SENSOR_PRESETS:
            raise root.error(
                f"unknown sensor preset {p!r}; presets: {sorted(SENSOR_PRESETS)}",
                "presets",
            )
        for s in SENSOR_PRESETS[p]:
            sensors[s.name] = s
    log = root.sub("log")
    h0 = log.get_float("ground_altitude_msl", 0.0)
    log.finish()
    sens = root.sub("sensors")
    for name in sens.keys():
        sensors[name] = _parse_sensor_table(name, sens.sub(name))
    sens.finish()
    # [scenario] (release state, controls, end time) is read by `kitejax make-drop`
    scenario = root.sub("scenario") if "scenario" in root else None
    if scenario is None:
        root.get_any("scenario", None)
    root.finish()
    if not sensors:
        raise doc.error("no sensors: give presets = [...] or [sensors.<name>] tables")
    return SensorSuite(
        tuple(sensors.values()),
        ground_altitude_msl=h0,
        source=doc.path,
        scenario=scenario,
    )


def load_sensors(
    spec: str | os.PathLike | Sequence[str] | SensorSuite | None,
) -> SensorSuite:
    """A sensor suite from a TOML file, a list of preset names, or `None` (the three
    presets `gnss-10hz`, `imu-100hz`, `baro-20hz`)."""
    if isinstance(spec, SensorSuite):
        return spec
    if spec is None:
        spec = ["gnss-10hz", "imu-100hz", "baro-20hz"]
    if isinstance(spec, list | tuple):
        text = "presets = [" + ", ".join(json.dumps(s) for s in spec) + "]\n"
        return parse_sensors(loads_toml(text, "<sensor presets>"))
    return parse_sensors(load_toml(spec))


# --------------------------------------------------------------------------------------
# Noise


def _gauss_markov(rng, n: int, dt: np.ndarray, sigma: np.ndarray, tau: float):
    """(n, d) first-order Gauss-Markov samples with steps dt (n-1,), stationary start."""
    d = sigma.shape[0]
    x = np.zeros((n, d))
    x[0] = sigma * rng.standard_normal(d)
    w = rng.standard_normal((n - 1, d)) if n > 1 else np.zeros((0, d))
    for k in range(1, n):
        phi = math.exp(-dt[k - 1] / tau)
        x[k] = phi * x[k - 1] + sigma * math.sqrt(1.0 - phi * phi) * w[k - 1]
    return x


def _outages(rng, t0: float, t1: float, rate: float, mean_length: float):
    """Outage intervals `[start, end)` on `[t0, t1]`: a Poisson process of starts with
    `rate` per second and exponential durations of mean `mean_length`."""
    if rate <= 0 or not t1 > t0:
        return np.zeros(0), np.zeros(0)
    span = t1 - t0
    n_gaps = rng.poisson(rate * span)
    starts = np.sort(t0 + rng.uniform(0.0, span, n_gaps))
    lengths = rng.exponential(mean_length, n_gaps)
    return starts, starts + lengths


# --------------------------------------------------------------------------------------
# Generation

_GRID = 1_000_000  # time stamps on an exact microsecond grid


def _stamps(spec: SensorSpec, t0: float, t_end: float) -> np.ndarray:
    """Microsecond stamps t0 + k/rate whose model time lies in [t0, t_end]."""
    period = 1.0 / spec.rate
    k0 = math.ceil(spec.latency / period - 1e-9)
    k1 = math.floor((t_end - t0 + spec.latency) / period + 1e-9)
    k = np.arange(k0, k1 + 1)
    return np.round((t0 + k * period) * _GRID).astype(np.int64)


def _format(x: float) -> str:
    if math.isnan(x):
        return "nan"
    return f"{x:.10g}"


def _map_text(suite: SensorSuite, specs: Sequence[SensorSpec], columns) -> str:
    lines = [
        "# Channel map of a kitejax virtual drop test (written by kitejax make-drop).",
        "",
        "[log]",
        f"ground_altitude_msl = {suite.ground_altitude_msl!r}",
        "",
        "[time]",
        'column = "time"',
        'unit = "s"',
        "",
    ]
    for spec in specs:
        cols = columns[spec.name]
        lines.append(f"[channels.{spec.name}]")
        lines.append(f'kind = "{spec.kind}"')
        lines.append("columns = [" + ", ".join(f'"{c}"' for c in cols) + "]")
        if spec.kind.startswith("output:"):
            units = spec.units or ("1",) * spec.dim
        else:
            units = default_components(spec.kind, spec.dim)[1]
        lines.append("units = [" + ", ".join(f'"{u}"' for u in units) + "]")
        lines.append("sigma = [" + ", ".join(repr(float(s)) for s in spec.sigma) + "]")
        if spec.markov_sigma and any(spec.markov_sigma):
            lines.append(
                "markov_sigma = ["
                + ", ".join(repr(float(s)) for s in spec.markov_sigma)
                + "]"
            )
            lines.append(f"markov_tau = {float(spec.markov_tau)!r}")
        if spec.latency:
            lines.append(f"latency = {spec.latency!r}")
        if spec.sensor is not None:
            s = spec.sensor
            lines.append(f"[channels.{spec.name}.sensor]")
            lines.append(f'body = "{s.body}"')
            lines.append(
                "position = [" + ", ".join(repr(float(v)) for v in s.position) + "]"
            )
            rows = ", ".join(
                "[" + ", ".join(repr(float(v)) for v in row) + "]"
                for row in s.orientation
            )
            lines.append(f"orientation = [{rows}]")
        lines.append("")
    return "\n".join(lines)


@eqx.filter_jit
def _simulate_jit(system, y0, t0, t1, ts, controls, jump_ts, *, rtol, atol, max_steps):
    # One jit around the whole truth run: `simulate` builds a fresh closure per call,
    # so without it every virtual log would recompile the solver.
    return simulate(
        system,
        y0,
        t0,
        t1,
        ts=ts,
        controls=controls,
        rtol=rtol,
        atol=atol,
        jump_ts=jump_ts,
        max_steps=max_steps,
        throw=False,
    )


@eqx.filter_jit
def _evaluate(measurement, system, ts, ys, controls):
    return jax.vmap(lambda t, y: measurement(system, t, y, controls))(ts, ys)


class _Truth(NamedTuple):
    """The truth run at every sensor's model times (microsecond integers)."""

    stamps: dict[str, np.ndarray]  # time stamps per sensor
    model_us: dict[str, np.ndarray]  # model times per sensor
    all_model: np.ndarray  # their sorted union
    valid: np.ndarray  # (n,) union times before the end of the run
    ys: np.ndarray  # (n, state) states at the union times
    traj: Any


def _truth_run(system, y0, t0, t1, suite, controls, rtol, atol) -> _Truth:
    """Sample stamps on the full span, then the truth run at every model time."""
    dtype = y0.dtype
    jump_ts = None
    if controls is not None and hasattr(controls, "jump_times"):
        jump_ts = controls.jump_times()
    stamps = {s.name: _stamps(s, t0, t1) for s in suite.sensors}
    model_us = {
        s.name: stamps[s.name] - int(round(s.latency * _GRID)) for s in suite.sensors
    }
    all_model = np.unique(np.concatenate(list(model_us.values())))
    ts = jnp.asarray(all_model / _GRID, dtype=dtype)
    ts = jnp.clip(ts, t0, t1)
    max_steps = int(max(16_384, 200 * (t1 - t0)))
    traj = _simulate_jit(
        system,
        y0,
        jnp.asarray(t0, dtype),
        jnp.asarray(t1, dtype),
        ts,
        controls,
        jump_ts,
        rtol=rtol,
        atol=atol,
        max_steps=max_steps,
    )
    if not bool(traj.success):
        raise ValueError(
            f"truth simulation failed (diffrax result {traj.result}); check the initial "
            f"state and t1"
        )
    t_end = float(traj.t_end)
    valid = np.asarray(traj.valid) & (np.asarray(ts) <= t_end)
    return _Truth(stamps, model_us, all_model, valid, np.asarray(traj.ys), traj)


class _Recorded(NamedTuple):
    """One sensor's record: stamps (microseconds), noisy values with NaN gaps."""

    stamps: np.ndarray  # (N,) int
    z: np.ndarray  # (N, d)
    bias: np.ndarray  # (d,) drawn bias
    gap: np.ndarray  # (N,) bool
    t_model: np.ndarray  # (N,) model times (s)
    clean: np.ndarray  # (N, d) noise-free measurements


def _clean_measurements(spec, suite, system, truth: _Truth, controls, dtype):
    """The sensor's stamps before the end of the run, their model times and the
    noise-free measurements there."""
    idx = np.searchsorted(truth.all_model, truth.model_us[spec.name])
    ok = truth.valid[idx]
    st = truth.stamps[spec.name][ok]
    idx = idx[ok]
    if st.shape[0] < 2:
        raise ValueError(f"sensor {spec.name!r}: fewer than 2 samples before t_end")
    t_model = truth.all_model[idx] / _GRID
    d = spec.dim
    dummy = Channel(
        name=spec.name,
        kind=spec.kind,
        t=st / _GRID,
        values=np.zeros((st.shape[0], d)),
        units=spec.units,
        sensor=spec.sensor,
        latency=spec.latency,
        meta={"ground_altitude_msl": suite.ground_altitude_msl},
    )
    m = measurement_for(dummy, system, ground_altitude_msl=suite.ground_altitude_msl)
    clean = np.asarray(
        _evaluate(
            m, system, jnp.asarray(t_model, dtype), jnp.asarray(truth.ys[idx]), controls
        )
    )
    if clean.shape != (st.shape[0], d):
        raise ValueError(
            f"sensor {spec.name!r}: measurement has shape {clean.shape[1:]}, "
            f"expected ({d},)"
        )
    return st, t_model, clean


def _noisy(spec, rng, st: np.ndarray, clean: np.ndarray):
    """`(z, bias)`: the measurements with bias, white and Gauss-Markov noise,
    normalised (quaternions) and quantised."""
    d = spec.dim
    bias = np.array(spec.bias or (0.0,) * d)
    if spec.bias_sigma and any(spec.bias_sigma):
        bias = bias + np.array(spec.bias_sigma) * rng.standard_normal(d)
    else:
        rng.standard_normal(d)  # keep the stream layout independent of settings
    noise = np.array(spec.sigma) * rng.standard_normal((st.shape[0], d))
    if spec.markov_sigma and any(spec.markov_sigma):
        noise += _gauss_markov(
            rng,
            st.shape[0],
            np.diff(st / _GRID),
            np.array(spec.markov_sigma),
            spec.markov_tau,
        )
    z = clean + bias + noise
    if spec.kind == "attitude_quat":
        z = z / np.linalg.norm(z, axis=1, keepdims=True)
    if spec.quantum > 0:
        z = np.round(z / spec.quantum) * spec.quantum
    return z, bias


def _gap_mask(spec, rng, st, t0, t_end, group_ss, group_gaps) -> np.ndarray:
    """(N,) outage mask of a sensor: its own outages, or its group's (drawn once from
    the group's stream, cached in `group_gaps`)."""
    if spec.gap_group:
        if spec.gap_group not in group_gaps:
            grng = np.random.default_rng(group_ss[spec.gap_group])
            group_gaps[spec.gap_group] = _outages(
                grng, t0, t_end + spec.latency, spec.gap_rate, spec.gap_length
            )
        starts, ends = group_gaps[spec.gap_group]
    else:
        starts, ends = _outages(
            rng, t0, t_end + spec.latency, spec.gap_rate, spec.gap_length
        )
    tt = st / _GRID
    gap = np.zeros(tt.shape[0], dtype=bool)
    for a, b in zip(starts, ends, strict=True):
        gap |= (tt >= a) & (tt < b)
    return gap


def _record_sensors(suite, system, truth: _Truth, controls, seed, t0, dtype):
    """Every sensor's record (one noise stream per sensor, spawned from `seed`; shared
    outages: one stream per gap group, spawned after the sensors' own streams)."""
    root_ss = np.random.SeedSequence(seed)
    streams = root_ss.spawn(len(suite.sensors))
    groups = sorted({s.gap_group for s in suite.sensors if s.gap_group})
    group_ss = dict(zip(groups, root_ss.spawn(len(groups)), strict=True))
    group_gaps: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    t_end = float(truth.traj.t_end)
    out = []
    for spec, ss in zip(suite.sensors, streams, strict=True):
        rng = np.random.default_rng(ss)
        st, t_model, clean = _clean_measurements(
            spec, suite, system, truth, controls, dtype
        )
        z, bias = _noisy(spec, rng, st, clean)
        gap = _gap_mask(spec, rng, st, t0, t_end, group_ss, group_gaps)
        z[gap] = np.nan
        out.append(_Recorded(st, z, bias, gap, t_model, clean))
    return out


def _columns(spec) -> list[str]:
    """CSV column names of a sensor."""
    comps = default_components(spec.kind, spec.dim)[0]
    return [spec.name] if spec.dim == 1 else [f"{spec.name}_{c}" for c in comps]


def _csv_text(specs, columns, records) -> str:
    """The CSV text: one row per time stamp of any sensor, NaN where it has none."""
    rows: dict[int, dict[str, float]] = {}
    for spec, rec in zip(specs, records, strict=True):
        cols = columns[spec.name]
        for k in range(rec.stamps.shape[0]):
            row = rows.setdefault(int(rec.stamps[k]), {})
            for j, c in enumerate(cols):
                row[c] = float(rec.z[k, j])
    all_cols = [c for s in specs for c in columns[s.name]]
    out_lines = [",".join(["time", *all_cols])]
    for us in sorted(rows):
        row = rows[us]
        vals = [_format(row.get(c, float("nan"))) for c in all_cols]
        out_lines.append(",".join([f"{us / _GRID:.6f}", *vals]))
    return "\n".join(out_lines) + "\n"


def _truth_dict(system, y0, t0, t1, seed, suite, records, truth: _Truth, **info):
    """The truth dictionary written to `truth.json`."""
    truth_sensors, measurement_truth = {}, {}
    for spec, rec in zip(suite.sensors, records, strict=True):
        truth_sensors[spec.name] = {
            **spec.to_json(),
            "bias_drawn": rec.bias.tolist(),
            "n_samples": int(rec.stamps.shape[0]),
            "n_gap_samples": int(rec.gap.sum()),
        }
        for i in range(spec.dim):
            measurement_truth[f"{spec.name}.bias[{i}]"] = float(rec.bias[i])
    names = system.parameter_names()
    values = np.asarray(system.get_parameters(names)) if names else np.zeros(0)
    controls = info["controls"]
    return {
        "description": info["description"],
        "system_type": type(system).__name__,
        "parameters": {n: float(v) for n, v in zip(names, values, strict=True)},
        "measurement_parameters": measurement_truth,
        "state_names": list(system.state_names()),
        "y0": [float(v) for v in np.asarray(y0)],
        "t0": t0,
        "t1": t1,
        "t_end": float(truth.traj.t_end),
        "impacted": bool(truth.traj.impacted),
        "seed": seed,
        "controls": None if controls is None else repr(controls),
        "sensors": truth_sensors,
        "ground_altitude_msl": suite.ground_altitude_msl,
        "command": info["command"],
        "integration": {"rtol": info["rtol"], "atol": info["atol"], "solver": "Tsit5"},
    }


_FOLDER_FILES = ("log.csv", "map.toml", "truth.json", "system.toml", "README.md")


def _write_folder(out_dir, system_toml, map_text, truth, csv_text, log, force) -> None:
    """Write the virtual drop's files (each atomically) and note the truth file.

    A file there that kitejax did not write (see `kitejax._atomic.OutputFolder`) is
    not replaced unless `force`: all are checked before the first is written."""
    names = [n for n in _FOLDER_FILES if system_toml is not None or n != "system.toml"]
    theirs = OutputFolder(out_dir, force=force).foreign(names)
    if theirs:
        raise FileExistsError(
            f"refusing to overwrite {', '.join(theirs)} in {out_dir!r}: kitejax did not "
            f"write them (not in its {MANIFEST}, or changed since); choose another "
            f"folder or pass force=True (kitejax make-drop --force)"
        )
    os.makedirs(out_dir, exist_ok=True)
    with guard_outputs(force=force):
        _write_files(out_dir, system_toml, map_text, truth, csv_text, log)
    log.meta["truth"] = os.path.join(out_dir, "truth.json")


def _write_files(out_dir, system_toml, map_text, truth, csv_text, log) -> None:
    if system_toml is not None:
        atomic_write_text(os.path.join(out_dir, "system.toml"), system_toml)
    atomic_write_text(os.path.join(out_dir, "map.toml"), map_text)
    atomic_write_text(
        os.path.join(out_dir, "truth.json"), json.dumps(truth, indent=1) + "\n"
    )
    atomic_write_text(os.path.join(out_dir, "log.csv"), csv_text)
    atomic_write_text(os.path.join(out_dir, "README.md"), _readme(truth, log))


def make_virtual_log(
    system: AbstractSystem,
    y0,
    t0: float,
    t1: float,
    sensors: SensorSuite | str | os.PathLike | Sequence[str] | None = None,
    *,
    controls=None,
    seed: int = 0,
    out_dir: str | os.PathLike | None = None,
    system_toml: str | None = None,
    command: str | None = None,
    description: str = "",
    rtol: float = 1e-9,
    atol: float = 1e-11,
    keep_clean: bool = False,
    force: bool = False,
) -> tuple[FlightLog, dict[str, Any]]:
    """Simulate a system and record it with virtual sensors.

    **Arguments:**

    - `system`, `y0`, `t0`, `t1`: what to simulate (the run ends earlier at ground
      impact for systems with a termination height).
    - `sensors`: a sensor suite, a sensor TOML file, a list of preset names, or `None`
      for `["gnss-10hz", "imu-100hz", "baro-20hz"]`.
    - `controls`: an `AbstractControl` or `None`.
    - `seed`: the noise seed (int >= 0).
    - `out_dir`: if given, write `log.csv`, `map.toml`, `truth.json`, `system.toml`
      (when `system_toml` is given) and `README.md` there (each atomically), and
      list them in the folder's manifest `.kitejax-manifest.json`. A file of those
      names that kitejax did not write there (not in the manifest, or changed since)
      is never replaced: `FileExistsError` before anything is written.
    - `force`: replace such files too.
    - `command`: the command that regenerates the folder (for its README).
    - `rtol`, `atol`: integration tolerances of the truth simulation.
    - `keep_clean`: also return (not write) the noise-free measurements as
      `truth["clean"][name] = (model_times, values)` (for checking noise statistics).

    **Returns:** `(log, truth)`: the [`FlightLog`][] exactly as it reads back from the
    written CSV, and the truth dictionary written to `truth.json`.

    **Raises:** `ValueError` if the simulation fails or a sensor has no samples.
    """
    suite = load_sensors(sensors)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    t0 = float(t0)
    t1 = float(t1)
    if not t1 > t0:
        raise ValueError(f"need t1 > t0, got t0={t0}, t1={t1}")
    y0 = jnp.asarray(y0)
    # 1. the truth run at every model time; 2. measurements, noise, quantisation, gaps
    truth_run = _truth_run(system, y0, t0, t1, suite, controls, rtol, atol)
    records = _record_sensors(suite, system, truth_run, controls, seed, t0, y0.dtype)
    # 3. CSV and map text; the returned log is parsed back from them.
    specs = list(suite.sensors)
    columns = {spec.name: _columns(spec) for spec in specs}
    csv_text = _csv_text(specs, columns, records)
    map_text = _map_text(suite, specs, columns)
    truth = _truth_dict(
        system,
        y0,
        t0,
        t1,
        seed,
        suite,
        records,
        truth_run,
        controls=controls,
        description=description,
        command=command,
        rtol=rtol,
        atol=atol,
    )
    cmap = channel_map_from_text(map_text, "map.toml")
    src = "log.csv"
    if out_dir is not None:
        out_dir = os.fspath(out_dir)
        src = os.path.join(out_dir, "log.csv")
        cmap = replace(cmap, path=os.path.join(out_dir, "map.toml"))
    log = read_csv_text(csv_text, src, cmap)
    if out_dir is not None:
        _write_folder(out_dir, system_toml, map_text, truth, csv_text, log, force)
    if keep_clean:
        truth["clean"] = {
            spec.name: (rec.t_model, rec.clean)
            for spec, rec in zip(specs, records, strict=True)
        }
    return log, truth


def _readme(truth: dict, log: FlightLog) -> str:
    lines = [
        f"# Virtual drop test: {truth['description'] or truth['system_type']}",
        "",
        "Generated by kitejax (`kitejax make-drop`); not measured data. Regenerate it "
        "exactly (bit for bit on the same platform and library versions) with:",
        "",
        "```bash",
        truth["command"] or "(generated from Python: see truth.json)",
        "```",
        "",
        f"- True system: `system.toml` ({truth['system_type']}); true parameter values, "
        "initial state, drawn sensor biases and noise settings: `truth.json`.",
        f"- Simulated from t = {truth['t0']:g} s to {truth['t_end']:.6g} s"
        + (" (ground impact)" if truth["impacted"] else "")
        + f", seed {truth['seed']}.",
        "- Files: `log.csv` (one `time` column in s, NaN where a channel has no "
        "sample), `map.toml` (its channel map).",
        "",
        "| channel | kind | rate (Hz) | samples | white sigma | extra |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in truth["sensors"].items():
        extra = []
        if any(s["markov_sigma"]):
            extra.append(f"Gauss-Markov {s['markov_sigma']} tau {s['markov_tau']} s")
        if any(s["bias_drawn"]):
            extra.append("bias " + ", ".join(f"{b:.3g}" for b in s["bias_drawn"]))
        if s["latency"]:
            extra.append(f"latency {s['latency']} s")
        if s["quantum"]:
            extra.append(f"quantum {s['quantum']:.3g}")
        if s["gap_rate"]:
            extra.append(f"gaps {s['n_gap_samples']} samples")
        sig = ", ".join(f"{v:.3g}" for v in s["sigma"])
        n = log[name].t.shape[0] if name in log else 0
        lines.append(
            f"| {name} | {s['kind']} | {s['rate']:g} | {n} | {sig} | {'; '.join(extra)} |"
        )
    lines.append("")
    return "\n".join(lines)
