"""Designing a drop test before the flight: the predicted Cramér-Rao covariance of
named parameters for a control schedule, a sensor set and a duration, and schedules
optimised by gradients through it.

The prediction uses the fit's own measurement models and noise statements
(`kitejax.identify._measurement`, the sensor tables of `kitejax make-drop`): with the
outputs `y_c(t_i; theta)` of every sensor `c` at its model times, the noise-weighted
sensitivities `J = R^{-1/2} dy/dtheta` (forward-mode derivatives with respect to the
free parameters, the Gauss-Markov part of a stated noise whitened as the fit does)
give the Fisher information `M = J^T J` and the predicted covariance `M^{-1}`, exactly
the white-noise bound the fit reports at the truth on a noise-free record.

The simulation under the design is a fixed-step classical Runge-Kutta (RK4)
`lax.scan` on the union of the sensors' model times (sub-stepped to at most `dt_max`):
its derivatives in every direction are those of the discrete solution, so the
information (forward mode inside) can itself be differentiated in reverse mode with
respect to the schedule, at the cost of a few information evaluations whatever the
number of schedule values.

Schedules ([`ScheduleSpace`][]): `delta` and `deltaDelta` at breakpoints of a fixed
time grid, linearly interpolated. Their increments are bounded by the rate limits
(`r dt tanh(u)`) and their values mapped into the amplitude limits by
`c + a tanh((x - c) / a)` (slope at most 1), so a schedule honours both limits by
construction, whatever the optimiser does. The flight envelope ([`Envelope`][]:
airspeed, angle of attack, bank, minimum altitude, tether tension) is a quadratic
penalty on the simulated trajectory, and its margins are reported.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..logs._flightlog import Channel
from ..physics._controls import ControlSchedule
from ..systems._base import AbstractSystem
from ._measurement import measurement_for
from ._records import _whiten, _whitening
from ._uncertainty import weak_combinations
from ._virtual import SensorSpec, SensorSuite, load_sensors

__all__ = [
    "DesignProblem",
    "DesignResult",
    "Envelope",
    "Prediction",
    "ScheduleSpace",
    "criterion_value",
    "design_problem",
    "information",
    "optimise_schedule",
    "predicted_uncertainty",
    "prior_draws",
    "sensor_informations",
]

_GRID = 1_000_000  # microsecond stamps, as the virtual sensors use


# --------------------------------------------------------------------------------------
# Schedules


@dataclasses.dataclass(frozen=True)
class ScheduleSpace:
    """Control schedules on a fixed breakpoint grid, within actuator limits.

    - `ts`: (K,) strictly increasing breakpoint times (s).
    - `delta_limits`, `delta_delta_limits`: `(low, high)` amplitude limits.
    - `delta_rate`, `delta_delta_rate`: largest rates (per s).
    - `start`: `(delta, deltaDelta)` at `ts[0]`, the release trim's controls (inside
      the limits). Later values are free.

    A schedule's unconstrained parameters `u` have shape (2, K - 1): the increments
    `x_k = x_{k-1} + r dt_k tanh(u_k)` never exceed the rate, and the values
    `c + a tanh((x - c) / a)` (centre `c`, half range `a`) never leave the limits and
    change no faster than `x` (slope at most 1).
    """

    ts: tuple[float, ...]
    delta_limits: tuple[float, float] = (0.0, 0.5)
    delta_delta_limits: tuple[float, float] = (-0.15, 0.15)
    delta_rate: float = 0.6
    delta_delta_rate: float = 0.3
    start: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        ts = np.asarray(self.ts, float)
        if ts.ndim != 1 or ts.size < 2 or not np.all(np.isfinite(ts)):
            raise ValueError(
                f"ScheduleSpace.ts must be at least two finite times, got {self.ts!r}"
            )
        if np.any(np.diff(ts) <= 0):
            raise ValueError(f"ScheduleSpace.ts must be strictly increasing: {self.ts!r}")
        for name in ("delta_limits", "delta_delta_limits"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(
                    f"ScheduleSpace.{name} must be (low, high) with low < high, got "
                    f"{getattr(self, name)!r}"
                )
        for name in ("delta_rate", "delta_delta_rate"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ScheduleSpace.{name} must be > 0, got {v!r}")
        for v, (lo, hi), nm in zip(
            self.start,
            (self.delta_limits, self.delta_delta_limits),
            ("delta", "deltaDelta"),
            strict=True,
        ):
            if not lo <= v <= hi:
                raise ValueError(
                    f"ScheduleSpace.start {nm} = {v!r} is outside its limits "
                    f"[{lo!r}, {hi!r}]"
                )

    @classmethod
    def uniform(cls, t1: float, n: int, **kw) -> ScheduleSpace:
        """`n` breakpoints evenly spaced on `[0, t1]`."""
        if not (n >= 2 and t1 > 0):
            raise ValueError(f"need n >= 2 breakpoints and t1 > 0, got {n}, {t1}")
        return cls(ts=tuple(float(t) for t in np.linspace(0.0, t1, n)), **kw)

    @property
    def n_free(self) -> int:
        return 2 * (len(self.ts) - 1)

    def _limits(self):
        lim = np.array([self.delta_limits, self.delta_delta_limits], float)
        centre = lim.mean(axis=1)
        half = 0.5 * (lim[:, 1] - lim[:, 0])
        return centre, half

    def values(self, u) -> jax.Array:
        """(2, K) schedule values `[delta, deltaDelta]` at `ts` from `u` (2, K - 1)."""
        ts = np.asarray(self.ts, float)
        rate = np.array([self.delta_rate, self.delta_delta_rate])
        centre, half = self._limits()
        dt = np.diff(ts)
        x0 = self._pre_squash(np.asarray(self.start, float))
        steps = jnp.tanh(u) * jnp.asarray(rate[:, None] * dt[None, :])
        x = jnp.concatenate(
            [jnp.asarray(x0)[:, None], jnp.asarray(x0)[:, None] + jnp.cumsum(steps, 1)],
            axis=1,
        )
        c, a = jnp.asarray(centre)[:, None], jnp.asarray(half)[:, None]
        return c + a * jnp.tanh((x - c) / a)

    def _pre_squash(self, v: np.ndarray) -> np.ndarray:
        """The value before the amplitude map of a value `v` (clipped just inside the
        limits, where the map has no inverse)."""
        centre, half = self._limits()
        shape = (2,) + (1,) * (np.ndim(v) - 1)
        centre, half = centre.reshape(shape), half.reshape(shape)
        s = np.clip((v - centre) / half, -0.95, 0.95)
        return centre + half * np.arctanh(s)

    def controls(self, u) -> ControlSchedule:
        """The [`ControlSchedule`][] (linear interpolation) of parameters `u`."""
        v = self.values(u)
        return ControlSchedule(jnp.asarray(self.ts, float), v[0], v[1])

    def initial_parameters(self, controls=None) -> np.ndarray:
        """Parameters `u` (2, K - 1) whose schedule follows `controls` (an
        `AbstractControl`, sampled at `ts`, or None: the start values held) as far as
        the limits allow; a small alternating part keeps the start off the flat
        centre of `tanh`."""
        ts = np.asarray(self.ts, float)
        if controls is None:
            target = np.tile(np.asarray(self.start, float)[:, None], (1, ts.size))
        else:
            target = np.stack([np.asarray(controls(t)) for t in ts], axis=1)
        x = self._pre_squash(target)
        rate = np.array([self.delta_rate, self.delta_delta_rate])[:, None]
        steps = np.diff(x, axis=1) / (rate * np.diff(ts)[None, :])
        u = np.arctanh(np.clip(steps, -0.95, 0.95))
        return u + 0.05 * (-1.0) ** np.arange(u.shape[1])[None, :]

    def to_toml(self, u, *, comment: str = "") -> str:
        """The schedule of `u` as a `[controls]` table (system file syntax)."""
        v = np.asarray(self.values(jnp.asarray(u)))

        def row(a):
            return "[" + ", ".join(f"{float(x):.6g}" for x in a) + "]"

        lines = [f"# {line}" for line in comment.splitlines()] if comment else []
        lines += [
            "[controls]",
            'kind = "schedule"',
            f"ts = {row(self.ts)}",
            f"delta = {row(v[0])}",
            f"delta_delta = {row(v[1])}",
            'interpolation = "linear"',
            "",
        ]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------
# The flight envelope


@dataclasses.dataclass(frozen=True)
class Envelope:
    """Flight-envelope limits, each `None` when not constrained.

    - `airspeed`: `(min, max)` (m/s) at the canopy's centre of pressure.
    - `alpha1`: `(min, max)` (rad) of the canopy's flow angle `alpha1`.
    - `bank`: largest sideways swing |gamma| (rad) of the seed angles
      `(theta, gamma, phi)` (the canopy's bank over its koush).
    - `min_altitude`: lowest altitude above ground (m).
    - `tension`: `(min, max)` (N) of the first tether's tension (tethered kinds;
      `min` 0 keeps the tether taut).
    - `weight`: penalty weight (per squared relative violation, on the criterion's
      scale).
    """

    airspeed: tuple[float, float] | None = None
    alpha1: tuple[float, float] | None = None
    bank: float | None = None
    min_altitude: float | None = 50.0
    tension: tuple[float, float] | None = None
    weight: float = 1e3

    def __post_init__(self):
        for name in ("airspeed", "alpha1", "tension"):
            lim = getattr(self, name)
            if lim is None:
                continue
            lo, hi = (float(v) for v in lim)
            if not (lo < hi):
                raise ValueError(
                    f"Envelope.{name} must be (min, max) with min < max, got {lim!r}"
                )
        if self.bank is not None and not self.bank > 0:
            raise ValueError(f"Envelope.bank must be > 0, got {self.bank!r}")

    def limits(self) -> list[tuple[str, str, float, float]]:
        """`(name, output key, sign, limit)`: each bound as `sign * (value - limit) <=
        0` is violated when positive (sign +1 an upper limit, -1 a lower one)."""
        out = []
        if self.airspeed is not None:
            out += [("airspeed min", "airspeed", -1.0, self.airspeed[0])]
            out += [("airspeed max", "airspeed", 1.0, self.airspeed[1])]
        if self.alpha1 is not None:
            out += [("alpha1 min", "alpha1", -1.0, self.alpha1[0])]
            out += [("alpha1 max", "alpha1", 1.0, self.alpha1[1])]
        if self.bank is not None:
            out += [("bank", "bank", 1.0, self.bank)]
        if self.min_altitude is not None:
            out += [("altitude min", "altitude", -1.0, self.min_altitude)]
        if self.tension is not None:
            out += [("tension min", "tether_force", -1.0, self.tension[0])]
            out += [("tension max", "tether_force", 1.0, self.tension[1])]
        return out


def _envelope_values(system, ts, ys, controls, keys) -> dict[str, jax.Array]:
    """The envelope quantities along a trajectory (`bank` = |gamma|)."""

    def one(t, y):
        o = system.outputs(t, y, controls)
        out = {}
        for k in keys:
            if k == "bank":  # the sideways swing gamma of the seed angles
                out[k] = jnp.abs(o["seed_angles"][1])
            else:
                out[k] = jnp.reshape(o[k], ())
        return out

    return jax.vmap(one)(ts, ys)


# --------------------------------------------------------------------------------------
# The problem: samples, weights, simulation


class _SensorLayout(eqx.Module):
    """One sensor's samples: indices into the simulation grid, weights 1/sigma and
    (optionally) the whitening coefficients of a stated Gauss-Markov part."""

    idx: jax.Array  # (N,) int
    t: jax.Array  # (N,) model times
    weight: jax.Array  # (d,)
    white: jax.Array | None
    measurement: Any


@dataclasses.dataclass(frozen=True, eq=False)
class DesignProblem:
    """What a design holds fixed: the system, the release state, the duration, the
    sensors and the free parameters. Build it with [`design_problem`][].

    - `system`, `y0`, `t1`; `names`: the free parameters; `scales`: their sizes
      (|value|, or 1 where zero) for scale-free criteria.
    - `sensors`: the sensor specs; `layouts`: per sensor its samples and weights.
    - `grid`: (G,) the simulation times (the union of the model times and 0);
      `substeps`: RK4 steps per grid interval.
    - `ties`: per free name, the `(other name, coefficient)` it also sets.
    - `envelope_keys`, `envelope`: the envelope quantities and limits; `every`: the
      envelope is evaluated at every `every`-th grid time.
    """

    system: AbstractSystem
    y0: np.ndarray
    t1: float
    names: tuple[str, ...]
    scales: np.ndarray
    sensors: tuple[SensorSpec, ...]
    layouts: tuple[_SensorLayout, ...]
    grid: np.ndarray
    substeps: int
    ties: dict
    envelope: Envelope
    every: int
    # compiled functions of this problem (identity-keyed: one compilation each)
    cache: dict = dataclasses.field(default_factory=dict, repr=False)


def _dummy_channel(spec: SensorSpec, t_stamp: np.ndarray, ground: float) -> Channel:
    return Channel(
        name=spec.name,
        kind=spec.kind,
        t=t_stamp,
        values=np.zeros((t_stamp.shape[0], spec.dim)),
        units=spec.units,
        sensor=spec.sensor,
        latency=spec.latency,
        meta={"ground_altitude_msl": ground},
    )


def _model_times(spec: SensorSpec, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, model times) in microseconds, as the virtual sensors sample."""
    period = 1.0 / spec.rate
    k0 = math.ceil(spec.latency / period - 1e-9)
    k1 = math.floor((t1 + spec.latency) / period + 1e-9)
    stamps = np.round(np.arange(k0, k1 + 1) * period * _GRID).astype(np.int64)
    return stamps, stamps - int(round(spec.latency * _GRID))


def _check_free(system: AbstractSystem, free: Sequence[str]) -> tuple[str, ...]:
    free = tuple(free)
    if not free:
        raise ValueError("design: the free parameter set is empty; name at least one")
    refs = system.parameter_refs()
    unknown = [n for n in free if n not in refs]
    if unknown:
        raise ValueError(
            f"design: unknown parameter name(s) {unknown} for "
            f"{type(system).__name__}; known names: {sorted(refs)}"
        )
    dup = sorted({n for n in free if free.count(n) > 1})
    if dup:
        raise ValueError(f"design: parameter(s) {dup} named twice in the free set")
    return free


def _ties(system, names) -> dict:
    """Per free name, the preset ties it drives to parameters that are not free."""
    out = {}
    for n, tie in system.parameter_ties().items():
        if n in names:
            out[n] = tuple((m, float(c)) for m, c in tie.items() if m not in names)
    return out


def design_problem(
    system: AbstractSystem,
    y0,
    t1: float,
    sensors: SensorSuite | str | Sequence[str] | None,
    free: Sequence[str],
    *,
    dt_max: float = 0.02,
    envelope: Envelope | None = None,
    envelope_rate: float = 5.0,
) -> DesignProblem:
    """The fixed part of a design.

    **Arguments:**

    - `system`, `y0`: the system (its values are the nominal parameters) and its
      release state; `t1`: the duration (s, from 0).
    - `sensors`: a sensor suite, a sensor TOML file, preset names or None (the
      default presets), as for `kitejax make-drop`.
    - `free`: names of the system parameters to be identified.
    - `dt_max`: the largest RK4 step (s).
    - `envelope`: the flight envelope (default [`Envelope`][]`()`: minimum altitude).
    - `envelope_rate`: how often (Hz) the envelope is checked along the trajectory.

    **Returns:** a [`DesignProblem`][]. Raises `ValueError` for an empty or unknown
    free set, a non-positive duration or a sensor without samples.
    """
    names = _check_free(system, free)
    t1 = float(t1)
    if not (math.isfinite(t1) and t1 > 0):
        raise ValueError(f"design: the duration must be > 0 s, got {t1!r}")
    suite = load_sensors(sensors)
    stamps = {s.name: _model_times(s, t1) for s in suite.sensors}
    union = np.unique(
        np.concatenate([[0], *[m for _, m in stamps.values()], [round(t1 * _GRID)]])
    )
    union = union[(union >= 0) & (union <= round(t1 * _GRID))]
    grid = union / _GRID
    substeps = max(1, math.ceil(float(np.max(np.diff(grid))) / dt_max))
    layouts = []
    for spec in suite.sensors:
        st, mt = stamps[spec.name]
        keep = (mt >= 0) & (mt <= union[-1])
        st, mt = st[keep], mt[keep]
        if st.shape[0] < 2:
            raise ValueError(
                f"design: sensor {spec.name!r} has under 2 samples in {t1} s"
            )
        ch = _dummy_channel(spec, st / _GRID, suite.ground_altitude_msl)
        meas = measurement_for(ch, system, ground_altitude_msl=suite.ground_altitude_msl)
        white = None
        if spec.markov_sigma and any(spec.markov_sigma):
            noise = SimpleNamespace(
                sigma=np.asarray(spec.sigma, float),
                markov_sigma=np.asarray(spec.markov_sigma, float),
                markov_tau=spec.markov_tau,
            )
            white = jnp.asarray(
                _whitening(noise, mt / _GRID, np.ones((mt.shape[0], spec.dim)))
            )
        layouts.append(
            _SensorLayout(
                idx=jnp.asarray(np.searchsorted(union, mt)),
                t=jnp.asarray(mt / _GRID),
                weight=jnp.asarray(1.0 / np.asarray(spec.sigma, float)),
                white=white,
                measurement=meas,
            )
        )
    values = np.abs(np.asarray(system.get_parameters(names), float))
    env = Envelope() if envelope is None else envelope
    _check_envelope_keys(system, y0, sorted({k for _, k, _, _ in env.limits()}))
    every = max(1, int(round(grid.shape[0] / max(t1 * envelope_rate, 1.0))))
    return DesignProblem(
        system=system,
        y0=np.asarray(y0, float),
        t1=t1,
        names=names,
        scales=np.where(values > 0, values, 1.0),
        sensors=tuple(suite.sensors),
        layouts=tuple(layouts),
        grid=grid,
        substeps=substeps,
        ties=_ties(system, names),
        envelope=env,
        every=every,
    )


def _system_at(problem: DesignProblem, values) -> AbstractSystem:
    """The system with the free parameters (and their ties) at `values`."""
    names, vals = list(problem.names), [values[i] for i in range(len(problem.names))]
    for i, n in enumerate(problem.names):
        for m, c in problem.ties.get(n, ()):
            names.append(m)
            vals.append(c * values[i])
    return problem.system.with_parameters(names, jnp.stack(vals))


# classical RK4 as four stages of one form, `k_i = f(t + a_i h, y + a_i h k_{i-1})`,
# `y + h sum_i b_i k_i`: a `lax.scan` over the stages traces the vector field once
# (a quarter of the program to compile, and to differentiate twice)
_RK4_A = (0.0, 0.5, 0.5, 1.0)
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


def _rk4(system, y0, grid, substeps: int, controls):
    """States (G, n) at the grid times: `substeps` classical RK4 steps per interval
    (one `lax.scan`, each interval rematerialised in reverse mode)."""
    field = system.prepare()
    dts = jnp.diff(grid) / substeps
    coeffs = (jnp.asarray(_RK4_A, y0.dtype), jnp.asarray(_RK4_B, y0.dtype))

    def rk4_step(y, t, h):
        def stage(carry, ab):
            k_prev, acc = carry
            a, b = ab
            k = field.vector_field(t + a * h, y + (a * h) * k_prev, controls)
            return (k, acc + b * k), None

        zero = jnp.zeros_like(y)
        (_, acc), _ = jax.lax.scan(stage, (zero, zero), coeffs)
        return y + h * acc

    @jax.checkpoint
    def interval(y, inp):
        t, h = inp

        def sub(j, y):
            return rk4_step(y, t + j * h, h)

        y = jax.lax.fori_loop(0, substeps, sub, y) if substeps > 1 else sub(0, y)
        return y, y

    _, ys = jax.lax.scan(interval, y0, (grid[:-1], dts))
    return jnp.concatenate([y0[None, :], ys], axis=0)


def _weighted_outputs(problem: DesignProblem, system, ys, controls):
    """Per sensor the noise-weighted (whitened) outputs (N, d)."""
    out = []
    for lay in problem.layouts:
        m = jax.vmap(lambda t, y, lay=lay: lay.measurement(system, t, y, controls))(
            lay.t, ys[lay.idx]
        )
        if lay.white is not None:
            m = _whiten(lay.white, m)
        out.append(m * lay.weight[None, :])
    return out


def _sensitivities(problem: DesignProblem, controls, values):
    """(trajectory (G, n), per sensor the weighted sensitivities (N*d, p)) at the
    parameter values `values` (forward mode, one tangent per free parameter)."""
    grid = jnp.asarray(problem.grid)
    y0 = jnp.asarray(problem.y0)

    def outputs(v):
        system = _system_at(problem, v)
        ys = _rk4(system, y0, grid, problem.substeps, controls)
        return ys, _weighted_outputs(problem, system, ys, controls)

    p = values.shape[0]
    ys, dys = jax.vmap(lambda e: jax.jvp(outputs, (values,), (e,)), out_axes=(None, 0))(
        jnp.eye(p, dtype=values.dtype)
    )
    ys_primal = ys[0]
    J = [jnp.moveaxis(d, 0, -1).reshape(-1, p) for d in dys[1]]
    return ys_primal, J


def information(problem: DesignProblem, controls, values=None) -> jax.Array:
    """The Fisher information `M = sum_c J_c^T J_c` (p, p) of the free parameters
    (physical units) for `controls`, at the parameter `values` (default: the
    system's)."""
    if values is None:
        values = problem.system.get_parameters(problem.names)
    _, Js = _sensitivities(problem, controls, jnp.asarray(values))
    return sum(J.T @ J for J in Js)


def sensor_informations(problem: DesignProblem, controls, values=None) -> list:
    """Per sensor of the problem its Fisher information (p, p) (sensors with
    independent noise add up), for concrete `controls` (compiled once per problem)."""
    if values is None:
        values = problem.system.get_parameters(problem.names)
    controls = _padded(controls, problem.t1)
    _, Js = _sensitivities_jit(problem)(controls, jnp.asarray(values))
    return [J.T @ J for J in Js]


# --------------------------------------------------------------------------------------
# Criteria


def _criterion_index(problem: DesignProblem, criterion: str) -> int | None:
    if criterion in ("d", "a"):
        return None
    if criterion not in problem.names:
        raise ValueError(
            f"design: criterion must be 'd', 'a' or a free parameter's name "
            f"{list(problem.names)}, got {criterion!r}"
        )
    return problem.names.index(criterion)


def criterion_value(M, scales, criterion: str, names: Sequence[str]):
    """A scalar of the predicted covariance, on relative parameter changes
    (`Ms = S M S`, `S = diag(scales)`), to be minimised:

    - `"d"`: `log det(Ms^{-1}) = -log det(Ms)` (D-optimal: the volume of the
      confidence ellipsoid);
    - `"a"`: `trace(Ms^{-1})` (A-optimal: the sum of the relative variances);
    - a parameter's name: its relative variance `(Ms^{-1})_ii`.
    """
    S = jnp.asarray(scales)
    Ms = M * S[:, None] * S[None, :]
    Ms = 0.5 * (Ms + Ms.T)
    if criterion == "d":
        return -jnp.linalg.slogdet(Ms)[1]
    Cov = jnp.linalg.inv(Ms)
    if criterion == "a":
        return jnp.trace(Cov)
    i = list(names).index(criterion)
    return Cov[i, i]


# --------------------------------------------------------------------------------------
# Predictions


@dataclasses.dataclass
class Prediction:
    """The predicted uncertainty of a schedule.

    - `names`, `values`: the free parameters and their nominal values.
    - `information`: (p, p) Fisher information; `covariance`, `std`: its inverse
      and the predicted standard errors (white-noise Cramér-Rao bound).
    - `combinations`: the parameter combinations the design determines worst (as
      the fit's identifiability report: relative standard deviation and terms).
    - `margins`: per envelope limit its smallest margin along the trajectory (in the
      limit's units; negative: violated).
    - `trajectory`: `(ts, states)` of the simulated flight.
    """

    names: list[str]
    values: np.ndarray
    information: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    combinations: list[dict]
    margins: dict[str, float]
    trajectory: tuple[np.ndarray, np.ndarray]


def _margins(problem: DesignProblem, system, ys, controls) -> dict[str, float]:
    lims = problem.envelope.limits()
    if not lims:
        return {}
    keys = sorted({k for _, k, _, _ in lims})
    grid = jnp.asarray(problem.grid)
    vals = _envelope_values(system, grid, ys, controls, keys)
    return {name: float(jnp.min(-sign * (vals[k] - lim))) for name, k, sign, lim in lims}


def _check_envelope_keys(system, y0, keys) -> None:
    if not keys:
        return
    shape = jax.eval_shape(lambda: system.outputs(0.0, jnp.asarray(y0), None))
    have = set(shape) | {"bank"}
    missing = [k for k in keys if k not in have]
    if missing:
        raise ValueError(
            f"design: the envelope needs output(s) {missing} that "
            f"{type(system).__name__} does not give (a tension limit needs a tethered "
            f"kind)"
        )


def _padded(controls, t1: float, n: int = 64):
    """`controls` as a linear schedule of `n` breakpoints (the later ones after `t1`,
    holding the last value), so that every schedule shares one compilation; other
    controls are returned unchanged."""
    from ..physics._controls import ConstantControl, NoControl

    if controls is None or isinstance(controls, NoControl):
        controls = ConstantControl(0.0, 0.0)
    if isinstance(controls, ConstantControl):
        ts = np.array([0.0, max(t1, 1.0)])
        v = np.stack([np.asarray(controls(0.0))] * 2, axis=1)
        controls = ControlSchedule(ts, v[0], v[1])
    if not isinstance(controls, ControlSchedule) or controls.interpolation != "linear":
        return controls
    ts = np.asarray(controls.ts, float)
    m = n - ts.shape[0]
    if m <= 0:
        return controls
    end = max(float(ts[-1]), t1)
    ts = np.concatenate([ts, end + 1.0 + np.arange(m)])
    d = np.concatenate([np.asarray(controls.delta), np.repeat(controls.delta[-1], m)])
    dd = np.asarray(controls.delta_delta)
    dd = np.concatenate([dd, np.repeat(dd[-1], m)])
    return ControlSchedule(ts, d, dd)


def _sensitivities_jit(problem: DesignProblem):
    if "sensitivities" not in problem.cache:
        problem.cache["sensitivities"] = jax.jit(
            lambda c, v: _sensitivities(problem, c, v)
        )
    return problem.cache["sensitivities"]


def predicted_uncertainty(problem: DesignProblem, controls) -> Prediction:
    """The predicted standard errors, weak combinations and envelope margins of a
    schedule (`controls`: any `AbstractControl`)."""
    values = problem.system.get_parameters(problem.names)
    controls = _padded(controls, problem.t1)
    ys, Js = _sensitivities_jit(problem)(controls, values)
    J = np.concatenate([np.asarray(j) for j in Js], axis=0)
    M = J.T @ J
    cov = np.linalg.pinv(0.5 * (M + M.T))
    p = len(problem.names)
    fake = SimpleNamespace(
        jacobian=J,
        names=list(problem.names),
        kinds=["system"] * p,
        values=np.asarray(values),
        start=np.asarray(values),
        n_physical=p,
    )
    return Prediction(
        names=list(problem.names),
        values=np.asarray(values),
        information=M,
        covariance=cov,
        std=np.sqrt(np.clip(np.diag(cov), 0.0, None)),
        combinations=weak_combinations(fake),
        margins=_margins(problem, problem.system, ys, controls),
        trajectory=(problem.grid, np.asarray(ys)),
    )


# --------------------------------------------------------------------------------------
# Optimisation


def prior_draws(problem: DesignProblem, n: int, spread: float, seed: int = 0):
    """(n + 1, p) parameter sets: the nominal values and `n` draws with independent
    Gaussian relative errors of standard deviation `spread` (each value
    `v (1 + spread z)`, clipped to keep its sign), from numpy's PCG64 with `seed`."""
    if n < 0 or not (0.0 <= spread < 1.0):
        raise ValueError(
            f"design: prior draws need n >= 0 and 0 <= spread < 1, got {n}, {spread}"
        )
    nominal = np.asarray(problem.system.get_parameters(problem.names), float)
    z = np.random.default_rng(seed).standard_normal((n, nominal.shape[0]))
    draws = nominal[None, :] * np.clip(1.0 + spread * z, 0.2, None)
    return np.concatenate([nominal[None, :], draws], axis=0)


def _penalty(problem: DesignProblem, system, ys, controls):
    """The envelope penalty: `weight * sum_limits sum_t dt (violation / scale)^2` on
    the trajectory (every `every`-th grid time)."""
    lims = problem.envelope.limits()
    if not lims:
        return jnp.zeros(())
    keys = sorted({k for _, k, _, _ in lims})
    sl = slice(None, None, problem.every)
    grid = jnp.asarray(problem.grid)[sl]
    vals = _envelope_values(system, grid, ys[sl], controls, keys)
    dt = problem.t1 / grid.shape[0]
    total = jnp.zeros(())
    for _, k, sign, lim in lims:
        scale = abs(lim) if lim != 0 else 1.0
        v = jax.nn.relu(sign * (vals[k] - lim) / scale)
        total = total + dt * jnp.sum(v * v)
    return problem.envelope.weight * total


def design_objective(problem: DesignProblem, space: ScheduleSpace, criterion: str,
                     draws) -> Any:  # fmt: skip
    """`u -> (objective, (criterion per draw, penalty))`: the criterion averaged over
    the parameter sets `draws` (n, p) (an expected-value robust design) plus the
    envelope penalty at the first (nominal) set."""
    _criterion_index(problem, criterion)
    draws = jnp.asarray(draws)

    def objective(u):
        controls = space.controls(u)

        def crit(values):
            ys, Js = _sensitivities(problem, controls, values)
            M = sum(J.T @ J for J in Js)
            return criterion_value(M, problem.scales, criterion, problem.names), ys

        crits, ys = jax.vmap(crit)(draws)
        pen = _penalty(problem, problem.system, ys[0], controls)
        return jnp.mean(crits) + pen, (crits, pen)

    return objective


@dataclasses.dataclass
class DesignResult:
    """Outcome of [`optimise_schedule`][].

    - `space`, `u`: the schedule space and the best parameters; `controls`: the
      designed [`ControlSchedule`][].
    - `criterion`: the criterion's name; `history`: per step (objective, mean
      criterion, penalty).
    - `designed`, `reference`: the [`Prediction`][]s of the designed schedule and of
      the reference schedule (None when none was given).
    - `draws`: the parameter sets the criterion was averaged over (first: nominal).
    """

    space: ScheduleSpace
    u: np.ndarray
    controls: ControlSchedule
    criterion: str
    history: list[tuple[float, float, float]]
    designed: Prediction
    reference: Prediction | None
    draws: np.ndarray


def optimise_schedule(
    problem: DesignProblem,
    space: ScheduleSpace,
    *,
    criterion: str = "d",
    reference=None,
    steps: int = 60,
    learning_rate: float = 0.1,
    draws: int = 0,
    spread: float = 0.1,
    seed: int = 0,
    u0=None,
    progress=None,
) -> DesignResult:
    """Optimise a control schedule for the identification of the free parameters.

    Adam (optax) on the schedule parameters `u` of `space`, minimising the
    `criterion` (see [`criterion_value`][]) of the predicted covariance, averaged
    over the nominal parameters and `draws` prior draws of relative spread `spread`
    (see [`prior_draws`][]), plus the envelope penalty. The actuator limits hold by
    construction. The best iterate (lowest objective) is kept.

    **Arguments:**

    - `problem`: the [`DesignProblem`][]; `space`: the [`ScheduleSpace`][].
    - `criterion`: `"d"`, `"a"` or a free parameter's name.
    - `reference`: a reference schedule (`AbstractControl`) to start from and to
      compare with (its prediction goes into the result), or None.
    - `steps`, `learning_rate`: Adam steps and step size (on `u`).
    - `draws`, `spread`, `seed`: the robust average.
    - `u0`: start parameters (default: the reference as far as the limits allow).
    - `progress`: callable receiving one line per step, or None.

    **Returns:** a [`DesignResult`][].
    """
    import optax

    if steps < 0:
        raise ValueError(f"design: steps must be >= 0, got {steps}")
    sets = prior_draws(problem, draws, spread, seed)
    objective = design_objective(problem, space, criterion, sets)
    vg = jax.jit(jax.value_and_grad(objective, has_aux=True))
    u = jnp.asarray(space.initial_parameters(reference) if u0 is None else u0)
    if u.shape != (2, len(space.ts) - 1):
        raise ValueError(f"design: u0 must have shape (2, {len(space.ts) - 1})")
    opt = optax.adam(learning_rate)
    state = opt.init(u)
    best, best_u, history = math.inf, u, []
    for k in range(steps + 1):
        (val, (crits, pen)), g = vg(u)
        val = float(val)
        history.append((val, float(jnp.mean(crits)), float(pen)))
        if progress is not None:
            progress(f"step {k}: objective {val:.6g}, penalty {float(pen):.3g}")
        if math.isfinite(val) and val < best:
            best, best_u = val, u
        if k == steps or not math.isfinite(val):
            break
        upd, state = opt.update(g, state, u)
        u = optax.apply_updates(u, upd)
    controls = space.controls(best_u)
    return DesignResult(
        space=space,
        u=np.asarray(best_u),
        controls=controls,
        criterion=criterion,
        history=history,
        designed=predicted_uncertainty(problem, controls),
        reference=None
        if reference is None
        else predicted_uncertainty(problem, reference),
        draws=sets,
    )
