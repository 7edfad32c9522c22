"""Horizontal wind profiles `W(h)` in NED components versus height above ground.

Direction convention (meteorological): `direction_deg` is the direction the wind blows
**from**, in degrees clockwise from north. A wind from 270 deg (a westerly) blows towards
the east: `W = (0, +speed, 0)`. In general
`W = -speed * (cos(direction), sin(direction), 0)`.

The wind is horizontal (its down component is zero). Its height gradient `dW/dh`, which
enters the body-frame rate of the wind in Kirchhoff's equations
(docs/model/kirchhoff.md), comes from [`AbstractWind.gradient`][] by forward-mode
differentiation of the profile, so every profile gets it exactly and for free.
"""

import abc
import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, ArrayLike, Float, Scalar, Vec3
from .._params import ParamRef

__all__ = [
    "AbstractWind",
    "ConstantWind",
    "LogWind",
    "NoWind",
    "PowerLawWind",
    "TabulatedWind",
    "wind_vector",
]


def wind_vector(speed: ArrayLike, direction_deg: ArrayLike) -> Vec3:
    """NED wind vector of a horizontal wind.

    **Arguments:**

    - `speed`: wind speed (m/s); may be negative (a reversed wind) for differentiability.
    - `direction_deg`: meteorological from-direction, degrees clockwise from north.

    **Returns:** `-speed * (cos(dir), sin(dir), 0)`.
    """
    d = jnp.deg2rad(direction_deg)
    s = jnp.asarray(speed)
    return jnp.stack([-s * jnp.cos(d), -s * jnp.sin(d), jnp.zeros_like(s * d)])


def _scalar(name: str, value, *, positive: bool = False, nonnegative: bool = False):
    """Validate a concrete scalar at construction (skipped for tracers)."""
    arr = jnp.asarray(value, dtype=float)
    if arr.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    try:
        v = float(arr)
    except Exception:  # traced: nothing to check concretely
        return arr
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if positive and not v > 0.0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    if nonnegative and not v >= 0.0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")
    return arr


class AbstractWind(eqx.Module):
    """Base of wind profiles: a horizontal NED wind vector as a function of height."""

    @abc.abstractmethod
    def velocity(self, h: ArrayLike) -> Vec3:
        """NED wind vector (m/s) at height `h` (m) above ground."""

    @abc.abstractmethod
    def parameter_refs(
        self, get: Callable[[Any], "AbstractWind"], prefix: str = "wind."
    ) -> dict[str, ParamRef]:
        """Named scalar parameters.

        **Arguments:**

        - `get`: function `system -> this wind`.
        - `prefix`: prepended to every name (default `"wind."`).

        **Returns:** dict name -> [`ParamRef`][], e.g. `"wind.speed"`,
        `"wind.direction_deg"`, `"wind.speeds[3]"`.
        """

    def gradient(self, h: ArrayLike) -> Vec3:
        """Height gradient `dW/dh` (1/s) at `h`, by forward-mode differentiation.

        **Arguments:**

        - `h`: height above ground (m).

        **Returns:** `dW/dh`, NED components.
        """
        h = jnp.asarray(h, dtype=jnp.result_type(float))
        return jax.jvp(self.velocity, (h,), (jnp.ones_like(h),))[1]


class NoWind(AbstractWind):
    """Still air."""

    def velocity(self, h: ArrayLike) -> Vec3:
        return jnp.zeros((3,), dtype=jnp.result_type(jnp.asarray(h), float))

    def parameter_refs(self, get, prefix: str = "wind.") -> dict[str, ParamRef]:
        return {}


class ConstantWind(AbstractWind):
    """The same wind at every height.

    **Arguments:**

    - `speed`: wind speed (m/s), >= 0.
    - `direction_deg`: from-direction, degrees clockwise from north.
    """

    speed: Scalar
    direction_deg: Scalar

    def __init__(self, speed: ArrayLike, direction_deg: ArrayLike = 0.0):
        self.speed = _scalar("ConstantWind.speed", speed, nonnegative=True)
        self.direction_deg = _scalar("ConstantWind.direction_deg", direction_deg)

    def velocity(self, h: ArrayLike) -> Vec3:
        return wind_vector(self.speed, self.direction_deg) + 0.0 * jnp.asarray(h)

    def parameter_refs(self, get, prefix: str = "wind.") -> dict[str, ParamRef]:
        return {
            prefix + "speed": ParamRef(lambda s: get(s).speed),
            prefix + "direction_deg": ParamRef(lambda s: get(s).direction_deg),
        }


class PowerLawWind(AbstractWind):
    """Power-law boundary layer: `speed(h) = speed_ref (h / h_ref)^exponent`.

    At and below the ground (`h <= 0`) the speed is 0, with zero gradient (the
    double-where trick keeps values and gradients finite there; just above the ground
    the gradient grows like `h^(exponent - 1)` as the physical profile does).

    **Arguments:**

    - `speed_ref`: speed at the reference height (m/s), >= 0.
    - `h_ref`: reference height (m), > 0 (commonly 10 m).
    - `exponent`: the power (about 1/7 over open terrain), >= 0.
    - `direction_deg`: from-direction, degrees clockwise from north (height-independent).
    """

    speed_ref: Scalar
    h_ref: Scalar
    exponent: Scalar
    direction_deg: Scalar

    def __init__(
        self,
        speed_ref: ArrayLike,
        h_ref: ArrayLike = 10.0,
        exponent: ArrayLike = 1.0 / 7.0,
        direction_deg: ArrayLike = 0.0,
    ):
        self.speed_ref = _scalar("PowerLawWind.speed_ref", speed_ref, nonnegative=True)
        self.h_ref = _scalar("PowerLawWind.h_ref", h_ref, positive=True)
        self.exponent = _scalar("PowerLawWind.exponent", exponent, nonnegative=True)
        self.direction_deg = _scalar("PowerLawWind.direction_deg", direction_deg)

    def velocity(self, h: ArrayLike) -> Vec3:
        h = jnp.asarray(h)
        above = h > 0.0
        h_safe = jnp.where(above, h, self.h_ref)
        speed = jnp.where(
            above, self.speed_ref * (h_safe / self.h_ref) ** self.exponent, 0.0
        )
        return wind_vector(speed, self.direction_deg)

    def parameter_refs(self, get, prefix: str = "wind.") -> dict[str, ParamRef]:
        return {
            prefix + "speed_ref": ParamRef(lambda s: get(s).speed_ref),
            prefix + "h_ref": ParamRef(lambda s: get(s).h_ref, positive=True),
            prefix + "exponent": ParamRef(lambda s: get(s).exponent),
            prefix + "direction_deg": ParamRef(lambda s: get(s).direction_deg),
        }


class LogWind(AbstractWind):
    """Logarithmic boundary layer: `speed(h) = speed_ref ln(h / z0) / ln(h_ref / z0)`.

    The log law gives zero speed at the roughness length `z0` and negative values
    below it, which are unphysical: for `h <= z0` the speed is set to 0 with zero
    gradient (double-where, so values and gradients stay finite at and below `z0`).

    **Arguments:**

    - `speed_ref`: speed at the reference height (m/s), >= 0.
    - `h_ref`: reference height (m), > `z0`.
    - `z0`: roughness length (m), > 0 (0.03 m for open flat terrain).
    - `direction_deg`: from-direction, degrees clockwise from north.
    """

    speed_ref: Scalar
    h_ref: Scalar
    z0: Scalar
    direction_deg: Scalar

    def __init__(
        self,
        speed_ref: ArrayLike,
        h_ref: ArrayLike = 10.0,
        z0: ArrayLike = 0.03,
        direction_deg: ArrayLike = 0.0,
    ):
        self.speed_ref = _scalar("LogWind.speed_ref", speed_ref, nonnegative=True)
        self.h_ref = _scalar("LogWind.h_ref", h_ref, positive=True)
        self.z0 = _scalar("LogWind.z0", z0, positive=True)
        self.direction_deg = _scalar("LogWind.direction_deg", direction_deg)
        try:
            ok = float(self.h_ref) > float(self.z0)
        except Exception:
            return
        if not ok:
            raise ValueError(
                f"LogWind: h_ref = {float(self.h_ref)!r} m must exceed "
                f"z0 = {float(self.z0)!r} m"
            )

    def velocity(self, h: ArrayLike) -> Vec3:
        h = jnp.asarray(h)
        above = h > self.z0
        h_safe = jnp.where(above, h, self.h_ref)
        ratio = jnp.log(h_safe / self.z0) / jnp.log(self.h_ref / self.z0)
        speed = jnp.where(above, self.speed_ref * ratio, 0.0)
        return wind_vector(speed, self.direction_deg)

    def parameter_refs(self, get, prefix: str = "wind.") -> dict[str, ParamRef]:
        return {
            prefix + "speed_ref": ParamRef(lambda s: get(s).speed_ref),
            prefix + "h_ref": ParamRef(lambda s: get(s).h_ref, positive=True),
            prefix + "z0": ParamRef(lambda s: get(s).z0, positive=True),
            prefix + "direction_deg": ParamRef(lambda s: get(s).direction_deg),
        }


class TabulatedWind(AbstractWind):
    """Wind given at a table of heights (a sounding, a forecast, a fitted profile).

    The north and east components `-speed (cos(dir), sin(dir))` of each row are
    interpolated linearly in height (interpolating components, not angles, avoids the
    wrap-around at north); below the first and above the last height the end values are
    held. Differentiable in `speeds` and `directions_deg` (the fit parameters);
    the heights are fixed abscissae (not named parameters).

    **Arguments:**

    - `heights`: strictly increasing heights above ground (m), at least one.
    - `speeds`: wind speeds (m/s) at those heights, >= 0.
    - `directions_deg`: from-directions (deg clockwise from north); a scalar is used for
      every row.
    """

    heights: Float[Array, " rows"]
    speeds: Float[Array, " rows"]
    directions_deg: Float[Array, " rows"]

    def __init__(self, heights: ArrayLike, speeds: ArrayLike, directions_deg: ArrayLike):
        heights_np = np.asarray(heights, dtype=float)
        speeds_np = np.asarray(speeds, dtype=float)
        dirs_np = np.asarray(directions_deg, dtype=float)
        if heights_np.ndim != 1 or heights_np.size < 1:
            raise ValueError(
                f"TabulatedWind.heights must be a 1-D array of at least one height, "
                f"got shape {heights_np.shape}"
            )
        if dirs_np.ndim == 0:
            dirs_np = np.full_like(heights_np, float(dirs_np))
        for name, arr in (("speeds", speeds_np), ("directions_deg", dirs_np)):
            if arr.shape != heights_np.shape:
                raise ValueError(
                    f"TabulatedWind.{name} has shape {arr.shape}, heights have "
                    f"{heights_np.shape}"
                )
        for name, arr in (
            ("heights", heights_np),
            ("speeds", speeds_np),
            ("directions_deg", dirs_np),
        ):
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise ValueError(
                    f"TabulatedWind.{name}[{bad[0]}] = {float(arr[bad[0]])!r} "
                    "is not finite"
                )
        steps = np.diff(heights_np)
        if np.any(steps <= 0.0):
            i = int(np.flatnonzero(steps <= 0.0)[0])
            raise ValueError(
                f"TabulatedWind.heights must be strictly increasing: heights[{i}] = "
                f"{float(heights_np[i])!r} >= heights[{i + 1}] = "
                f"{float(heights_np[i + 1])!r}"
            )
        if np.any(speeds_np < 0.0):
            i = int(np.flatnonzero(speeds_np < 0.0)[0])
            raise ValueError(
                f"TabulatedWind.speeds[{i}] = {float(speeds_np[i])!r} must be >= 0"
            )
        self.heights = jnp.asarray(heights_np)
        self.speeds = jnp.asarray(speeds_np)
        self.directions_deg = jnp.asarray(dirs_np)

    def velocity(self, h: ArrayLike) -> Vec3:
        d = jnp.deg2rad(self.directions_deg)
        north = -self.speeds * jnp.cos(d)
        east = -self.speeds * jnp.sin(d)
        h = jnp.asarray(h, dtype=self.heights.dtype)
        wn = jnp.interp(h, self.heights, north)
        we = jnp.interp(h, self.heights, east)
        return jnp.stack([wn, we, jnp.zeros_like(wn)])

    def parameter_refs(self, get, prefix: str = "wind.") -> dict[str, ParamRef]:
        refs = {}
        for i in range(self.speeds.shape[0]):
            refs[f"{prefix}speeds[{i}]"] = ParamRef(lambda s: get(s).speeds, (i,))
        for i in range(self.directions_deg.shape[0]):
            refs[f"{prefix}directions_deg[{i}]"] = ParamRef(
                lambda s: get(s).directions_deg, (i,)
            )
        return refs
