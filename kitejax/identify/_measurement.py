"""Measurement models: the noise-free value of a logged channel from a simulated state.

Each model maps `(system, t, y, controls)` at one instant to the channel's components in
SI units. Rigid-body sensors read the system's outputs (for the canopy system:
`"position_ned"`, `"velocity_ned"`, `"quat"`, `"omega_body"`, `"accel_body"`,
`"omega_dot_body"`, `"specific_force_body"`, `"altitude"`) and add the lever arm of the
sensor mounting point `r` (body axes, from the reference point O) and its orientation
`C` (`v_body = C v_sensor`):

- GNSS antenna position `p = p_O + R r`, velocity `v = v_O + R (omega x r)`;
- kinematic acceleration `a = R (a_O + omega_dot x r + omega x (omega x r))`;
- barometric altitude `h = h_O - (R r)_D` and static pressure `p_ISA(h)` (ISA from
  `kitejax.physics._atmosphere` with the ground altitude above mean sea level);
- gyro `C^T omega`; accelerometer (specific force at the mounting point, sensor axes)
  `C^T (f_O + omega_dot x r + omega x (omega x r))` with `f_O = a_O - g`;
- attitude of the sensor frame `R C` as a quaternion, 3-2-1 Euler or seed angles;
- the control inputs `controls(t)`, and `"output:<key>"` for any system output.

Calibration parameters are leaves of every model: an additive bias per component, an
optional scale factor and an optional time offset `dt`. The offset is applied to first
order along the vector field, `m(t + dt) ~ m(t) + dt dm/dt` with
`dm/dt = dm/dt|_y + dm/dy f(t, y)` from one `jax.jvp` (exact enough for the small clock
offsets it is meant for; known latencies are applied exactly by evaluating at
`Channel.model_times`). Prediction: `scale * m(t + dt) + bias`.

Every model handles one instant; vmap over samples.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..logs._flightlog import Channel
from ..physics._frames import (
    dcm_to_euler321,
    dcm_to_quat,
    dcm_to_seed_angles,
    quat_multiply,
    quat_normalise,
    quat_to_dcm,
)
from ..systems._base import AbstractSystem, ParamRef

__all__ = [
    "AbstractMeasurement",
    "AccelerationNED",
    "AngularRate",
    "Attitude",
    "BaroAltitude",
    "ControlMeasurement",
    "GnssPosition",
    "GnssVelocity",
    "OutputMeasurement",
    "SpecificForce",
    "StaticPressure",
    "measurement_for",
    "wrap_angle",
]


def wrap_angle(x):
    """Wrap angles (rad) into `[-pi, pi)`."""
    return (x + jnp.pi) % (2 * jnp.pi) - jnp.pi


class AbstractMeasurement(eqx.Module):
    """A model of one channel: noise-free predicted value at one instant."""

    @abc.abstractmethod
    def __call__(self, system, t, y, controls) -> Float[Array, " d"]:
        """Noise-free predicted channel value at one instant (SI, channel's components).

        **Arguments:**

        - `system`: the simulated [`AbstractSystem`][].
        - `t`: time (s) (the channel's model time `t - latency`).
        - `y`: the system's flat state at `t`.
        - `controls`: the control input (`AbstractControl`) or `None`.

        **Returns:** the predicted measurement, shape `(d,)`.
        """

    @abc.abstractmethod
    def parameter_refs(self, get: Callable[[Any], Any]) -> dict[str, ParamRef]:
        """Named parameters of this measurement (`get(root) -> self`): biases
        `"<channel>.bias[i]"`, the scale factor `"<channel>.scale"` and time offset
        `"<channel>.dt"` where enabled."""

    @abc.abstractmethod
    def residual(
        self, z: Float[Array, " d"], m: Float[Array, " d"]
    ) -> Float[Array, " d"]:
        """Measured minus predicted, `z - m`, with angles wrapped into `[-pi, pi)` and a
        predicted quaternion taken in the measured one's hemisphere (`q` and `-q` are
        the same attitude)."""


class _CalibratedMeasurement(AbstractMeasurement):
    """Shared calibration (bias, scale, time offset) over an ideal sensor model."""

    name: eqx.AbstractVar[str]
    bias: eqx.AbstractVar[Float[Array, " d"]]
    scale: eqx.AbstractVar[Float[Array, ""]]
    dt: eqx.AbstractVar[Float[Array, ""]]
    fit_scale: eqx.AbstractVar[bool]
    fit_dt: eqx.AbstractVar[bool]

    @abc.abstractmethod
    def ideal(self, system, t, y, controls) -> Float[Array, " d"]:
        """The quantity the sensor measures, without calibration errors."""

    @abc.abstractmethod
    def residual_kind(self) -> str:
        """'plain', 'angles' or 'quaternion' (how residuals are formed)."""

    def __call__(self, system, t, y, controls):
        t = jnp.asarray(t, dtype=jnp.result_type(y))
        if self.fit_dt:
            f = system.vector_field(t, y, controls)
            m, dm = jax.jvp(
                lambda tt, yy: self.ideal(system, tt, yy, controls),
                (t, y),
                (jnp.ones_like(t), f),
            )
            m = m + self.dt * dm
        else:
            m = self.ideal(system, t, y, controls)
        if self.fit_scale:
            m = self.scale * m
        return m + self.bias

    def parameter_refs(self, get):
        name = self.name
        refs = {
            f"{name}.bias[{i}]": ParamRef(lambda r: get(r).bias, (i,))
            for i in range(self.bias.shape[0])
        }
        if self.fit_scale:
            refs[f"{name}.scale"] = ParamRef(lambda r: get(r).scale)
        if self.fit_dt:
            refs[f"{name}.dt"] = ParamRef(lambda r: get(r).dt)
        return refs

    def residual(self, z, m):
        kind = self.residual_kind()
        if kind == "angles":
            return wrap_angle(z - m)
        if kind == "quaternion":
            s = jnp.where(jnp.dot(z, m) < 0, -1.0, 1.0)
            return z - s * m
        return z - m


def _out(system, t, y, controls, key: str) -> Array:
    return jnp.asarray(system.outputs(t, y, controls)[key])


def _lever(system, t, y, controls, prefix: str):
    """(outputs dict, R body->NED) for lever-arm sensors."""
    out = system.outputs(t, y, controls)
    q = quat_normalise(jnp.asarray(out[prefix + "quat"]))
    return out, quat_to_dcm(q)


# Each final class below declares the calibration fields itself (equinox: fields and
# __init__ in one class) and implements `ideal` and `residual_kind`.


class GnssPosition(_CalibratedMeasurement):
    """GNSS antenna position in NED (m): `p_O + R r_ant`."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 3"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    r: Float[Array, " 3"]
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        out, R = _lever(system, t, y, controls, self.prefix)
        return jnp.asarray(out[self.prefix + "position_ned"]) + R @ self.r

    def residual_kind(self):
        return "plain"


class GnssVelocity(_CalibratedMeasurement):
    """GNSS antenna velocity in NED (m/s): `v_O + R (omega x r_ant)`."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 3"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    r: Float[Array, " 3"]
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        out, R = _lever(system, t, y, controls, self.prefix)
        w = jnp.asarray(out[self.prefix + "omega_body"])
        return jnp.asarray(out[self.prefix + "velocity_ned"]) + R @ jnp.cross(w, self.r)

    def residual_kind(self):
        return "plain"


def _point_accel_body(out, prefix, r, key):
    """`a_O + omega_dot x r + omega x (omega x r)` in body axes (`key`: accel or
    specific force at O)."""
    w = jnp.asarray(out[prefix + "omega_body"])
    wd = jnp.asarray(out[prefix + "omega_dot_body"])
    a = jnp.asarray(out[prefix + key])
    return a + jnp.cross(wd, r) + jnp.cross(w, jnp.cross(w, r))


class AccelerationNED(_CalibratedMeasurement):
    """Kinematic acceleration of the sensor point in NED (m/s^2) (as autopilots log it):
    `R (a_O + omega_dot x r + omega x (omega x r))`."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 3"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    r: Float[Array, " 3"]
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        out, R = _lever(system, t, y, controls, self.prefix)
        return R @ _point_accel_body(out, self.prefix, self.r, "accel_body")

    def residual_kind(self):
        return "plain"


class SpecificForce(_CalibratedMeasurement):
    """Accelerometer: specific force at the mounting point in sensor axes (m/s^2):
    `C^T (f_O + omega_dot x r + omega x (omega x r))`, `f_O = a_O - g` (body axes)."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 3"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    r: Float[Array, " 3"]
    C: Float[Array, "3 3"]
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        out = system.outputs(t, y, controls)
        f = _point_accel_body(out, self.prefix, self.r, "specific_force_body")
        return self.C.T @ f

    def residual_kind(self):
        return "plain"


class AngularRate(_CalibratedMeasurement):
    """Gyro: angular velocity in sensor axes (rad/s), `C^T omega`."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 3"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    C: Float[Array, "3 3"]
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        return self.C.T @ _out(system, t, y, controls, self.prefix + "omega_body")

    def residual_kind(self):
        return "plain"


class BaroAltitude(_CalibratedMeasurement):
    """Barometric altitude above ground of the sensor point (m): `h_O - (R r)_D`."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 1"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    r: Float[Array, " 3"]
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        out, R = _lever(system, t, y, controls, self.prefix)
        h = jnp.reshape(jnp.asarray(out[self.prefix + "altitude"]), ())
        return jnp.reshape(h - (R @ self.r)[2], (1,))

    def residual_kind(self):
        return "plain"


class StaticPressure(_CalibratedMeasurement):
    """Static pressure at the sensor point (Pa): ISA pressure at the sensor's altitude
    above ground, with the atmosphere's ground altitude above mean sea level."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 1"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    r: Float[Array, " 3"]
    atmosphere: Any
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        out, R = _lever(system, t, y, controls, self.prefix)
        h = jnp.reshape(jnp.asarray(out[self.prefix + "altitude"]), ())
        return jnp.reshape(self.atmosphere.pressure(h - (R @ self.r)[2]), (1,))

    def residual_kind(self):
        return "plain"


class Attitude(_CalibratedMeasurement):
    """Attitude of the sensor frame (`R C`, sensor -> NED) as a quaternion (4,),
    3-2-1 Euler angles (yaw, pitch, roll) or seed angles (theta, gamma, phi) (rad)."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " d"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    C: Float[Array, "3 3"]
    representation: str = eqx.field(static=True, default="quat", kw_only=True)
    prefix: str = eqx.field(static=True, default="", kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def __check_init__(self):
        if self.representation not in ("quat", "euler321", "seed_angles"):
            raise ValueError(
                f"Attitude representation must be 'quat', 'euler321' or "
                f"'seed_angles', got {self.representation!r}"
            )

    def ideal(self, system, t, y, controls):
        q = quat_normalise(_out(system, t, y, controls, self.prefix + "quat"))
        if self.representation == "quat":
            qs = quat_multiply(q, dcm_to_quat(self.C))
            return jnp.where(qs[0] < 0, -qs, qs)
        Rs = quat_to_dcm(q) @ self.C
        if self.representation == "euler321":
            return jnp.stack(dcm_to_euler321(Rs))
        return jnp.stack(dcm_to_seed_angles(Rs))

    def residual_kind(self):
        return "quaternion" if self.representation == "quat" else "angles"


class ControlMeasurement(_CalibratedMeasurement):
    """Logged control inputs `[delta, deltaDelta]` = `controls(t)` (zero if none)."""

    name: str = eqx.field(static=True)
    bias: Float[Array, " 2"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        if controls is None:
            return jnp.zeros(2, dtype=jnp.result_type(y))
        return jnp.asarray(controls(t), dtype=jnp.result_type(y)).reshape(2)

    def residual_kind(self):
        return "plain"


class OutputMeasurement(_CalibratedMeasurement):
    """Any system output: `system.outputs(t, y, controls)[key]`, flattened to `(d,)`.

    This is how systems without rigid-body sensors (the planar system) and
    system-specific quantities (tether force, reel-out speed) are measured.
    """

    name: str = eqx.field(static=True)
    key: str = eqx.field(static=True)
    bias: Float[Array, " d"]
    scale: Float[Array, ""]
    dt: Float[Array, ""]
    angles: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_scale: bool = eqx.field(static=True, default=False, kw_only=True)
    fit_dt: bool = eqx.field(static=True, default=False, kw_only=True)

    def ideal(self, system, t, y, controls):
        return jnp.reshape(_out(system, t, y, controls, self.key), (-1,))

    def residual_kind(self):
        return "angles" if self.angles else "plain"


# --------------------------------------------------------------------------------------
# measurement_for


_RIGID_KEYS = {
    "position_ned": ("position_ned", "quat"),
    "velocity_ned": ("velocity_ned", "quat", "omega_body"),
    "acceleration_ned": ("accel_body", "quat", "omega_body", "omega_dot_body"),
    "altitude": ("altitude", "quat"),
    "pressure": ("altitude", "quat"),
    "angular_rate": ("omega_body",),
    "specific_force": ("specific_force_body", "omega_body", "omega_dot_body"),
    "attitude_quat": ("quat",),
    "euler321": ("quat",),
    "seed_angles": ("quat",),
}
_OUTPUT_KINDS = {"tether_force": "tether_force", "reel_speed": "reel_speed"}


def _output_shapes(system: AbstractSystem) -> dict[str, tuple[int, ...]]:
    n = len(system.state_names())
    y = jax.ShapeDtypeStruct((n,), jnp.result_type(float))
    t = jax.ShapeDtypeStruct((), jnp.result_type(float))
    shapes = jax.eval_shape(lambda tt, yy: system.outputs(tt, yy, None), t, y)
    return {k: tuple(v.shape) for k, v in shapes.items()}


def measurement_for(
    channel: Channel,
    system: AbstractSystem,
    *,
    time_offset: bool = False,
    scale_factor: bool = False,
    free: Iterable[str] = (),
    atmosphere: Any = None,
    ground_altitude_msl: float | None = None,
    angles: bool | None = None,
) -> AbstractMeasurement:
    """The measurement model of a channel for a system.

    **Arguments:**

    - `channel`: the logged [`Channel`][] (its kind, sensor placement and meta decide
      the model).
    - `system`: the system to be measured; its outputs are checked (by `eval_shape`)
      for the keys the model needs.
    - `time_offset`: add the time offset parameter `"<channel>.dt"`.
    - `scale_factor`: add the scale factor parameter `"<channel>.scale"`.
    - `free`: names of parameters to be freed: naming `"<channel>.dt"` or
      `"<channel>.scale"` switches them on.
    - `atmosphere`: for `pressure` channels, an atmosphere with `pressure(h)` (h above
      ground); default `ISA(h_ground_msl=...)` with the ground altitude below.
    - `ground_altitude_msl`: ground altitude above MSL (m) for pressure channels
      (default: the channel's `meta["ground_altitude_msl"]`, else 0).
    - `angles`: for `output:` channels, wrap residuals as angles (default: whether the
      channel's units are all `rad`).

    **Returns:** an [`AbstractMeasurement`][] with zero biases, unit scale and zero
    time offset.

    **Raises:** `ValueError` naming the channel if the system lacks the outputs the
    kind needs or the output's size differs from the channel's.
    """
    free = set(free)
    name = channel.name
    fit_dt = bool(time_offset) or f"{name}.dt" in free
    fit_scale = bool(scale_factor) or f"{name}.scale" in free
    d = channel.dim
    zeros = jnp.zeros((d,))
    common = dict(
        name=name,
        bias=zeros,
        scale=jnp.asarray(1.0),
        dt=jnp.asarray(0.0),
        fit_scale=fit_scale,
        fit_dt=fit_dt,
    )
    kind = channel.kind
    shapes = _output_shapes(system)
    where = f"channel {name!r} (kind {kind!r})"

    def need(keys):
        missing = [k for k in keys if k not in shapes]
        if missing:
            raise ValueError(
                f"{where}: {type(system).__name__} has no output(s) {missing} needed "
                f"by this kind; its outputs are {sorted(shapes)}"
            )

    if kind == "control":
        return ControlMeasurement(**common)
    if kind.startswith("output:") or kind in _OUTPUT_KINDS:
        key = kind.split(":", 1)[1] if kind.startswith("output:") else _OUTPUT_KINDS[kind]
        need([key])
        size = int(np.prod(shapes[key], dtype=int))
        if size != d:
            raise ValueError(
                f"{where}: output {key!r} has {size} components, the channel has {d}"
            )
        if angles is None:
            angles = all(u == "rad" for u in channel.units)
        return OutputMeasurement(key=key, angles=bool(angles), **common)

    placement = channel.placement
    prefix = "" if placement.body == "canopy" else placement.body + "."
    need([prefix + k for k in _RIGID_KEYS[kind]])
    r = jnp.asarray(placement.position)
    C = jnp.asarray(placement.orientation)
    if kind == "position_ned":
        return GnssPosition(r=r, prefix=prefix, **common)
    if kind == "velocity_ned":
        return GnssVelocity(r=r, prefix=prefix, **common)
    if kind == "acceleration_ned":
        return AccelerationNED(r=r, prefix=prefix, **common)
    if kind == "altitude":
        return BaroAltitude(r=r, prefix=prefix, **common)
    if kind == "pressure":
        if atmosphere is None:
            from ..physics._atmosphere import ISA

            h0 = ground_altitude_msl
            if h0 is None:
                h0 = float(channel.meta.get("ground_altitude_msl", 0.0))
            atmosphere = ISA(h_ground_msl=h0)
        return StaticPressure(r=r, atmosphere=atmosphere, prefix=prefix, **common)
    if kind == "specific_force":
        return SpecificForce(r=r, C=C, prefix=prefix, **common)
    if kind == "angular_rate":
        return AngularRate(C=C, prefix=prefix, **common)
    rep = {"attitude_quat": "quat", "euler321": "euler321", "seed_angles": "seed_angles"}
    return Attitude(C=C, representation=rep[kind], prefix=prefix, **common)
