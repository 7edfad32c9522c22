"""Wind given by its NED components: the Cartesian alternative to speed and direction.

The polar profiles of `kitejax.physics._wind` give the wind as a speed and a
from-direction. Near zero wind that parameterisation is singular: at `speed = 0` the
wind does not depend on the direction, so a fit that starts from still air has a zero
Jacobian column for `wind.direction_deg` (and a speed that the log transform of a
non-negative parameter cannot move through zero). [`CartesianWind`][] gives the same
profiles with the wind's north and east components (and an optional vertical one) as
the parameters: every component has a nonzero derivative at every wind, zero included.

Sign convention: the components are those of the air's velocity over the ground, NED
(a wind blowing towards the east, i.e. from 270 deg, has `east > 0`); the polar
`direction_deg` is where the wind comes **from**. `down > 0` is a sinking air mass
(NED down), height-independent.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import ArrayLike, Scalar, Vec3
from .._params import ParamRef
from ._wind import AbstractWind, _scalar

__all__ = ["CartesianWind"]

PROFILES = ("constant", "power-law", "log")


class CartesianWind(AbstractWind):
    """Wind `W(h) = (north f(h), east f(h), down)` (NED, m/s) with a height profile `f`:

    - `profile="constant"`: `f = 1`;
    - `"power-law"`: `f = (h / h_ref)^exponent` above the ground, 0 at and below it;
    - `"log"`: `f = ln(h / z0) / ln(h_ref / z0)` above `z0`, 0 at and below it;

    the same shapes as [`ConstantWind`][], [`PowerLawWind`][] and [`LogWind`][] (with
    their double-where guards), so `CartesianWind(n, e, profile=...)` equals the polar
    profile of speed `hypot(n, e)` from the direction `atan2(-e, -n)`.

    **Arguments:**

    - `north`, `east`: horizontal components (m/s) at `h_ref` (any height for
      `"constant"`), of the air's velocity (towards, not from); any sign.
    - `down`: vertical component (m/s, positive down), the same at every height
      (default 0).
    - `profile`: `"constant"`, `"power-law"` or `"log"` (static).
    - `h_ref`: reference height (m), > 0 (> `z0` for `"log"`); `exponent` (power law,
      >= 0); `z0` (log law, roughness length, m, > 0).

    Named parameters `wind.north`, `wind.east`, `wind.down` and the profile's
    `wind.h_ref`, `wind.exponent` / `wind.z0`.
    """

    north: Scalar
    east: Scalar
    down: Scalar
    h_ref: Scalar
    exponent: Scalar
    z0: Scalar
    profile: Literal["constant", "power-law", "log"] = eqx.field(static=True)

    def __init__(
        self,
        north: ArrayLike,
        east: ArrayLike,
        down: ArrayLike = 0.0,
        *,
        profile: Literal["constant", "power-law", "log"] = "constant",
        h_ref: ArrayLike = 10.0,
        exponent: ArrayLike = 1.0 / 7.0,
        z0: ArrayLike = 0.03,
    ):
        if profile not in PROFILES:
            raise ValueError(
                f"CartesianWind.profile must be one of {list(PROFILES)}, got {profile!r}"
            )
        self.north = _scalar("CartesianWind.north", north)
        self.east = _scalar("CartesianWind.east", east)
        self.down = _scalar("CartesianWind.down", down)
        self.h_ref = _scalar("CartesianWind.h_ref", h_ref, positive=True)
        self.exponent = _scalar("CartesianWind.exponent", exponent, nonnegative=True)
        self.z0 = _scalar("CartesianWind.z0", z0, positive=True)
        self.profile = profile
        if profile == "log":
            try:
                ok = float(self.h_ref) > float(self.z0)
            except Exception:  # traced
                return
            if not ok:
                raise ValueError(
                    f"CartesianWind: h_ref = {float(self.h_ref)!r} m must exceed "
                    f"z0 = {float(self.z0)!r} m"
                )

    def shape(self, h: ArrayLike):
        """The profile factor `f(h)` of the horizontal components."""
        h = jnp.asarray(h)
        if self.profile == "constant":
            return jnp.ones_like(h, dtype=jnp.result_type(h, float))
        floor = 0.0 if self.profile == "power-law" else self.z0
        above = h > floor
        h_safe = jnp.where(above, h, self.h_ref)
        if self.profile == "power-law":
            f = (h_safe / self.h_ref) ** self.exponent
        else:
            f = jnp.log(h_safe / self.z0) / jnp.log(self.h_ref / self.z0)
        return jnp.where(above, f, 0.0)

    def velocity(self, h: ArrayLike) -> Vec3:
        f = self.shape(h)
        return jnp.stack([self.north * f, self.east * f, self.down + 0.0 * f])

    def parameter_refs(self, get, prefix: str = "wind.") -> dict[str, ParamRef]:
        refs = {
            prefix + "north": ParamRef(lambda s: get(s).north),
            prefix + "east": ParamRef(lambda s: get(s).east),
            prefix + "down": ParamRef(lambda s: get(s).down),
        }
        if self.profile != "constant":
            refs[prefix + "h_ref"] = ParamRef(lambda s: get(s).h_ref, positive=True)
        if self.profile == "power-law":
            refs[prefix + "exponent"] = ParamRef(lambda s: get(s).exponent)
        if self.profile == "log":
            refs[prefix + "z0"] = ParamRef(lambda s: get(s).z0, positive=True)
        return refs
