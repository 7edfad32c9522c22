"""Atmosphere models: air density (and, where defined, temperature and pressure) versus
height above ground.

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

- [`ConstantDensity`][]: the paper's assumption (density changes over the flight are
  "extremely small"); it defines a density only.
- [`ISA`][]: the International Standard Atmosphere (ICAO 1993 / US 1976 below 20 km),
  with the sea-level temperature, pressure and tropospheric lapse rate as differentiable
  parameters, so that a fit can adjust the day's atmosphere, and the barometric inverse
  [`ISA.altitude`][] for barometer measurement models.

Heights `h` are geometric heights above the ground (m); the ground itself is at
`h_ground_msl` above mean sea level for the ISA.
"""

import abc
import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import ArrayLike, Scalar
from .._params import ParamRef

__all__ = [
    "AbstractAtmosphere",
    "AbstractThermodynamicAtmosphere",
    "ConstantDensity",
    "ISA",
    "R_AIR",
    "G0",
    "EARTH_RADIUS",
]

R_AIR = 287.05287  # specific gas constant of dry air (J/(kg K)), ICAO/US 1976
G0 = 9.80665  # standard gravity (m/s^2)
EARTH_RADIUS = 6356766.0  # Earth radius used for geopotential altitude (m), US 1976
H_TROPOPAUSE = 11000.0  # geopotential altitude of the tropopause (m)
H_STRATO_TOP = 20000.0  # top of the isothermal layer (m geopotential)


def _check_scalar(name: str, value, *, positive: bool = False, finite: bool = True):
    """Validate a concrete scalar parameter at construction (skipped under tracing)."""
    arr = jnp.asarray(value, dtype=float)
    if arr.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    try:
        v = float(arr)
    except Exception:  # a tracer (inside jit/vmap): nothing to check concretely
        return arr
    if finite and not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if positive and not v > 0.0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    return arr


class AbstractAtmosphere(eqx.Module):
    """Base of atmosphere models: air density versus height above ground."""

    @abc.abstractmethod
    def density(self, h: ArrayLike) -> Scalar:
        """Air density (kg/m^3) at height `h` (m) above ground."""

    @abc.abstractmethod
    def parameter_refs(
        self, get: Callable[[Any], "AbstractAtmosphere"], prefix: str = ""
    ) -> dict[str, ParamRef]:
        """Named scalar parameters.

        **Arguments:**

        - `get`: function `system -> this atmosphere` (where it sits in the system).
        - `prefix`: prepended to every name (the system composes names).

        **Returns:** a dict name -> [`ParamRef`][] (e.g. `"rho"` for
        [`ConstantDensity`][]).
        """


class AbstractThermodynamicAtmosphere(AbstractAtmosphere):
    """An atmosphere that also defines temperature and pressure (ideal gas, dry air):
    `rho = p / (R T)`. Needed by barometric measurement models."""

    @abc.abstractmethod
    def temperature(self, h: ArrayLike) -> Scalar:
        """Static air temperature (K) at height `h` (m) above ground."""

    @abc.abstractmethod
    def pressure(self, h: ArrayLike) -> Scalar:
        """Static pressure (Pa) at height `h` (m) above ground."""

    @abc.abstractmethod
    def altitude(self, p: ArrayLike) -> Scalar:
        """Height above ground (m) at which the static pressure is `p` (Pa): the
        inverse of `pressure` (barometric altitude)."""

    def density(self, h: ArrayLike) -> Scalar:
        return self.pressure(h) / (R_AIR * self.temperature(h))


class ConstantDensity(AbstractAtmosphere):
    """Air density independent of height (the paper's assumption).

    Temperature and pressure are not defined by this model (a barometric measurement
    model needs an [`ISA`][]).

    **Arguments:**

    - `rho`: air density (kg/m^3), > 0; default 1.225 (ISA sea level).
    """

    rho: Scalar

    def __init__(self, rho: ArrayLike = 1.225):
        self.rho = _check_scalar("ConstantDensity.rho", rho, positive=True)

    def density(self, h: ArrayLike) -> Scalar:
        return self.rho + jnp.zeros_like(jnp.asarray(h, dtype=jnp.result_type(self.rho)))

    def parameter_refs(self, get, prefix: str = "") -> dict[str, ParamRef]:
        return {prefix + "rho": ParamRef(lambda s: get(s).rho, positive=True)}


def _geopotential(z_msl):
    """Geopotential altitude (m') of a geometric altitude above mean sea level (m)."""
    return EARTH_RADIUS * z_msl / (EARTH_RADIUS + z_msl)


def _geometric(H):
    """Inverse of `_geopotential`."""
    return EARTH_RADIUS * H / (EARTH_RADIUS - H)


class ISA(AbstractThermodynamicAtmosphere):
    """International Standard Atmosphere, troposphere and lower stratosphere.

    With geopotential altitude `H` of the point (converted from the geometric altitude
    `h_ground_msl + h` with the US 1976 Earth radius):

    - troposphere (`H <= 11 km`): `T = T0 - lapse H`, `p = p0 (T / T0)^(g0 / (R lapse))`;
    - above, the isothermal lower stratosphere at the tropopause temperature
      `T11 = T0 - lapse * 11 km`: `p = p11 exp(-g0 (H - 11 km) / (R T11))`, continuous in
      `T`, `p`, `rho` at 11 km. With the standard parameters this is the ISA to 20 km
      (US 1976 table values to 5 digits). **Beyond 20 km** the isothermal layer is
      simply continued (the real atmosphere warms by 1 K/km from 20 km: at 25 km the
      density is then over-estimated by about 1.4 %); below sea level the troposphere
      formula is continued.
    - `rho = p / (R T)` with `R = 287.05287 J/(kg K)`.

    Parameters are differentiable leaves: a fit can free `T0` and `p0` (the day's
    sea-level temperature and QNH pressure) or the lapse rate.

    **Arguments:**

    - `h_ground_msl`: altitude of the ground (h = 0) above mean sea level (m), default 0.
    - `T0`: sea-level temperature (K), > 0; default 288.15.
    - `p0`: sea-level pressure (Pa), > 0; default 101325.
    - `lapse`: tropospheric lapse rate (K/m), > 0; default 0.0065. (Must be positive:
      a zero lapse rate makes the troposphere formula singular; use a tiny value for a
      near-isothermal day.)
    """

    h_ground_msl: Scalar
    T0: Scalar
    p0: Scalar
    lapse: Scalar

    def __init__(
        self,
        h_ground_msl: ArrayLike = 0.0,
        T0: ArrayLike = 288.15,
        p0: ArrayLike = 101325.0,
        lapse: ArrayLike = 0.0065,
    ):
        self.h_ground_msl = _check_scalar("ISA.h_ground_msl", h_ground_msl)
        self.T0 = _check_scalar("ISA.T0", T0, positive=True)
        self.p0 = _check_scalar("ISA.p0", p0, positive=True)
        self.lapse = _check_scalar("ISA.lapse", lapse, positive=True)
        try:
            T11 = float(self.T0) - float(self.lapse) * H_TROPOPAUSE
        except Exception:
            return
        if not T11 > 0.0:
            raise ValueError(
                f"ISA: T0 = {float(self.T0)!r} K and lapse = {float(self.lapse)!r} K/m "
                f"give a non-positive tropopause temperature {T11!r} K"
            )

    @classmethod
    def from_ground(
        cls,
        T_ground: ArrayLike,
        p_ground: ArrayLike,
        h_ground_msl: ArrayLike = 0.0,
        lapse: ArrayLike = 0.0065,
    ) -> "ISA":
        """An ISA-shaped atmosphere through the day's ground conditions.

        Sea-level values are extrapolated down the troposphere from a ground station
        (temperature `T_ground`, station pressure `p_ground` at `h_ground_msl`), so that
        `temperature(0) == T_ground` and `pressure(0) == p_ground` (the ground must be
        in the troposphere, below 11 km geopotential).

        **Arguments:**

        - `T_ground`: air temperature at the ground (K), > 0.
        - `p_ground`: static pressure at the ground (Pa), > 0 (QFE).
        - `h_ground_msl`: ground altitude above mean sea level (m).
        - `lapse`: tropospheric lapse rate (K/m), > 0.

        **Returns:** an [`ISA`][] (differentiable in all four arguments).
        """
        T_ground = _check_scalar("ISA.from_ground T_ground", T_ground, positive=True)
        p_ground = _check_scalar("ISA.from_ground p_ground", p_ground, positive=True)
        lapse = _check_scalar("ISA.lapse", lapse, positive=True)
        h_ground_msl = _check_scalar("ISA.h_ground_msl", h_ground_msl)
        Hg = _geopotential(h_ground_msl)
        T0 = T_ground + lapse * Hg
        p0 = p_ground * (T0 / T_ground) ** (G0 / (R_AIR * lapse))
        return cls(h_ground_msl=h_ground_msl, T0=T0, p0=p0, lapse=lapse)

    def _exponent(self):
        return G0 / (R_AIR * self.lapse)

    def _tropopause(self):
        T11 = self.T0 - self.lapse * H_TROPOPAUSE
        p11 = self.p0 * (T11 / self.T0) ** self._exponent()
        return T11, p11

    def _H(self, h):
        return _geopotential(self.h_ground_msl + jnp.asarray(h))

    def temperature(self, h: ArrayLike) -> Scalar:
        H = self._H(h)
        T11, _ = self._tropopause()
        return jnp.where(H <= H_TROPOPAUSE, self.T0 - self.lapse * H, T11)

    def pressure(self, h: ArrayLike) -> Scalar:
        H = self._H(h)
        T11, p11 = self._tropopause()
        # Double-where: each branch only sees arguments inside its own layer, so the
        # unused branch cannot produce inf/NaN values or gradients.
        Ht = jnp.minimum(H, H_TROPOPAUSE)
        Hs = jnp.maximum(H, H_TROPOPAUSE)
        p_trop = self.p0 * ((self.T0 - self.lapse * Ht) / self.T0) ** self._exponent()
        p_strat = p11 * jnp.exp(-G0 * (Hs - H_TROPOPAUSE) / (R_AIR * T11))
        return jnp.where(H <= H_TROPOPAUSE, p_trop, p_strat)

    def altitude(self, p: ArrayLike) -> Scalar:
        p = jnp.asarray(p)
        T11, p11 = self._tropopause()
        pt = jnp.maximum(p, p11)
        ps = jnp.minimum(p, p11)
        H_trop = (self.T0 / self.lapse) * (
            1.0 - (pt / self.p0) ** (1.0 / self._exponent())
        )
        H_strat = H_TROPOPAUSE - (R_AIR * T11 / G0) * jnp.log(ps / p11)
        H = jnp.where(p >= p11, H_trop, H_strat)
        return _geometric(H) - self.h_ground_msl

    def parameter_refs(self, get, prefix: str = "") -> dict[str, ParamRef]:
        return {
            prefix + "h_ground_msl": ParamRef(lambda s: get(s).h_ground_msl),
            prefix + "T0": ParamRef(lambda s: get(s).T0, positive=True),
            prefix + "p0": ParamRef(lambda s: get(s).p0, positive=True),
            prefix + "lapse": ParamRef(lambda s: get(s).lapse, positive=True),
        }
