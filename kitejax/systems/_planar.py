"""The planar parachute-load system of the 1964 report (docs/model/planar.md).

Two bodies, a canopy and a point-mass load, joined rigidly and moving in a vertical
plane. Body axes sit at the system's centre of mass, `x` along the parachute axis
pointing from the canopy towards the load (down in a steady descent), `y` normal to it in
the plane of motion. The state is

- `v_x`, `v_y`: body-axis components of the velocity of the centre of mass;
- `omega`: angular velocity of the parachute axis (positive about `+z`);
- `theta`: angle of the parachute axis from the vertical (`theta = alpha + beta`).

The nonlinear equations 22-24 of the report are implemented as printed:

    (m_p + m_ax + m_L) (v_x' - v_y omega) + m_ax L2 omega^2 + T - W cos(theta) = 0
    (m_p + m_ay + m_L) (v_y' + v_x omega) - m_ay L2 omega' + N + W sin(theta) = 0
    (I_cm + I_a) omega' - L1 N = 0

with the apparent masses acting at the canopy's centre of volume (distance `L_2` above
the centre of mass), `N = C_N q pi r^2`, `T = C_T q pi r^2` at the centre of pressure
(distance `L_1`), `q = rho |v_cv|^2 / 2` from the velocity of the centre of volume
`v_cv = (v_x, v_y - omega L_2)`, `C_N = (dC_N/dalpha) alpha_p` with the canopy angle of
attack `alpha_p = atan2(omega L_2 - v_y, v_x)` (eqs 29-31 before linearisation) and
`W = (m_p + m_L) g` (the enclosed air's weight is balanced by its buoyancy, report
eq 8). The moment equation is deliberately *not* Kirchhoff's: the report leaves the
apparent-mass moment `m_ay L_2 (...)` out of eq 24 because its effect is contained in the
measured apparent moment of inertia `I_a` (report p. 7; docs/model/planar.md).

Parametrisation. The ten physical parameters are stored in the report's dimensionless
form (eq 35): masses `m/(pi rho r^3)`, inertias `I/(pi rho r^5)`, lengths `L/r`. Written
with `tau = v_0 t / r`, `v/v_0` and the equilibrium relation `W = C_T rho v_0^2 pi r^2/2`
(eq 36), the equations depend on these ten numbers only. Optionally the system carries
the reference scales `r` (m), `rho` (kg/m^3) and `g` (m/s^2); it then works in SI:
`v_0 = sqrt(2 (m_p + m_L) g r / C_T)` (from eq 36 with `W = (m_p + m_L) g`) and the time
unit is the second. Without scales it works in the report's dimensionless units: time
`tau`, velocities in units of `v_0`, `omega` per unit `tau`.
"""

from __future__ import annotations

import math
from typing import Final

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._base import AbstractSystem, ParamRef

__all__ = ["PLANAR_PARAMETER_NAMES", "PlanarParachuteLoad"]

#: The ten dimensionless parameters, in the order of the report's eq 62 (and the TOML
#: file's `[parameters]` table).
PLANAR_PARAMETER_NAMES: Final[tuple[str, ...]] = (
    "m_p",
    "m_ax",
    "m_ay",
    "m_L",
    "I_cm",
    "I_a",
    "L1",
    "L2",
    "dCN_dalpha",
    "C_T",
)

# Physically positive parameters (masses, inertias, tangent-force coefficient): fits
# log-transform them. Lengths may be zero or negative (centre of pressure below the
# centre of mass); the normal-force slope is negative for a statically stable canopy.
_POSITIVE: Final[frozenset[str]] = frozenset(
    {"m_p", "m_ax", "m_ay", "m_L", "I_cm", "I_a", "C_T"}
)
# Construction-time checks: the load, the inertia about the centre of mass and C_T
# must be > 0 (else v_0 or the mass matrix is undefined); cloth and apparent masses and
# the apparent inertia may be zero (a massless canopy, no added mass), never negative.
_STRICTLY_POSITIVE: Final[frozenset[str]] = frozenset({"m_L", "I_cm", "C_T"})
_NONNEGATIVE: Final[frozenset[str]] = frozenset({"m_p", "m_ax", "m_ay", "I_a"})

_SCALE_NAMES: Final[tuple[str, ...]] = ("r", "rho", "g")


def _as_float_array(name: str, value: ArrayLike) -> Array:
    if isinstance(value, int | float):
        # Python numbers become strong-typed arrays of the default float type (weak
        # types would make leaves change dtype under with_parameters).
        value = np.asarray(value, dtype=jax.dtypes.canonicalize_dtype(np.float64))
    arr = jnp.asarray(value)
    if arr.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    return arr


def _check_concrete(
    name: str, value: Array, *, positive: bool, nonnegative: bool = False
) -> None:
    """Validate a concrete (non-traced) value; traced values are left to the caller."""
    try:
        v = float(value)
    except Exception:  # a tracer under jit/grad: nothing to check at trace time
        return
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    if nonnegative and not v >= 0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")


class PlanarParachuteLoad(AbstractSystem):
    """The planar parachute-load system of the 1964 report (eqs 22-24).

    Parameters are dimensionless (report eq 35); `r`, `rho`, `g` (all three or none)
    give the SI scales. See the module docstring for the equations and conventions.

    **Arguments:**

    - `m_p`: canopy cloth mass, `m_p / (pi rho r^3)`.
    - `m_ax`, `m_ay`: apparent masses (enclosed air included) along and across the
      parachute axis, `/(pi rho r^3)`.
    - `m_L`: point-mass load, `/(pi rho r^3)`.
    - `I_cm`: moment of inertia of load and cloth about the system's centre of mass,
      `/(pi rho r^5)`.
    - `I_a`: apparent moment of inertia of the canopy about the centre of mass,
      `/(pi rho r^5)`.
    - `L1`: distance centre of mass to canopy centre of pressure, `/r`.
    - `L2`: distance centre of mass to canopy centre of volume, `/r`.
    - `dCN_dalpha`: slope of the normal-force coefficient (per rad; negative for a
      statically stable canopy in the report's sign convention).
    - `C_T`: tangent-force coefficient (reference area `pi r^2`).
    - `r`: characteristic canopy radius (m), or `None` for dimensionless units.
    - `rho`: air density (kg/m^3), or `None`.
    - `g`: gravitational acceleration (m/s^2), or `None`.
    """

    m_p: Float[Array, ""]
    m_ax: Float[Array, ""]
    m_ay: Float[Array, ""]
    m_L: Float[Array, ""]
    I_cm: Float[Array, ""]
    I_a: Float[Array, ""]
    L1: Float[Array, ""]
    L2: Float[Array, ""]
    dCN_dalpha: Float[Array, ""]
    C_T: Float[Array, ""]
    r: Float[Array, ""] | None
    rho: Float[Array, ""] | None
    g: Float[Array, ""] | None

    def __init__(
        self,
        m_p: ArrayLike,
        m_ax: ArrayLike,
        m_ay: ArrayLike,
        m_L: ArrayLike,
        I_cm: ArrayLike,
        I_a: ArrayLike,
        L1: ArrayLike,
        L2: ArrayLike,
        dCN_dalpha: ArrayLike,
        C_T: ArrayLike,
        *,
        r: ArrayLike | None = None,
        rho: ArrayLike | None = None,
        g: ArrayLike | None = None,
    ):
        values = dict(
            m_p=m_p,
            m_ax=m_ax,
            m_ay=m_ay,
            m_L=m_L,
            I_cm=I_cm,
            I_a=I_a,
            L1=L1,
            L2=L2,
            dCN_dalpha=dCN_dalpha,
            C_T=C_T,
        )
        for name in PLANAR_PARAMETER_NAMES:
            arr = _as_float_array(name, values[name])
            _check_concrete(
                name,
                arr,
                positive=name in _STRICTLY_POSITIVE,
                nonnegative=name in _NONNEGATIVE,
            )
            setattr(self, name, arr)
        scales = dict(r=r, rho=rho, g=g)
        given = [k for k, v in scales.items() if v is not None]
        if given and len(given) != 3:
            missing = [k for k in _SCALE_NAMES if k not in given]
            raise ValueError(
                f"give all of the SI scales r, rho, g or none; missing {missing}"
            )
        for name in _SCALE_NAMES:
            if scales[name] is None:
                setattr(self, name, None)
            else:
                arr = _as_float_array(name, scales[name])
                _check_concrete(name, arr, positive=True)
                setattr(self, name, arr)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_si(
        cls,
        *,
        m_p: ArrayLike,
        m_ax: ArrayLike,
        m_ay: ArrayLike,
        m_L: ArrayLike,
        I_cm: ArrayLike,
        I_a: ArrayLike,
        L1: ArrayLike,
        L2: ArrayLike,
        dCN_dalpha: ArrayLike,
        C_T: ArrayLike,
        r: ArrayLike,
        rho: ArrayLike,
        g: ArrayLike,
    ) -> PlanarParachuteLoad:
        """Build the system from SI quantities (exact inverse of [`to_si`][]).

        **Arguments:** masses in kg, inertias in kg m^2 (about the system's centre of
        mass), lengths in m, `dCN_dalpha` per rad, `C_T`, radius `r` (m), air density
        `rho` (kg/m^3), gravity `g` (m/s^2).

        **Returns:** a [`PlanarParachuteLoad`][] in SI mode.
        """
        r_ = _as_float_array("r", r)
        rho_ = _as_float_array("rho", rho)
        for name, v in (("r", r_), ("rho", rho_)):
            _check_concrete(name, v, positive=True)
        mass = jnp.pi * rho_ * r_**3
        inertia = jnp.pi * rho_ * r_**5
        return cls(
            m_p=jnp.asarray(m_p) / mass,
            m_ax=jnp.asarray(m_ax) / mass,
            m_ay=jnp.asarray(m_ay) / mass,
            m_L=jnp.asarray(m_L) / mass,
            I_cm=jnp.asarray(I_cm) / inertia,
            I_a=jnp.asarray(I_a) / inertia,
            L1=jnp.asarray(L1) / r_,
            L2=jnp.asarray(L2) / r_,
            dCN_dalpha=dCN_dalpha,
            C_T=C_T,
            r=r_,
            rho=rho_,
            g=g,
        )

    @property
    def is_dimensional(self) -> bool:
        """Whether the system works in SI (scales given) or in the report's units."""
        return self.r is not None

    def dimensionless(self) -> PlanarParachuteLoad:
        """The same system without SI scales (time `tau`, velocities in `v_0`)."""
        return PlanarParachuteLoad(**self.parameters_dict())

    def with_scales(
        self, r: ArrayLike, rho: ArrayLike, g: ArrayLike
    ) -> PlanarParachuteLoad:
        """The same dimensionless system with SI scales `r` (m), `rho`, `g`."""
        return PlanarParachuteLoad(**self.parameters_dict(), r=r, rho=rho, g=g)

    def parameters_dict(self) -> dict[str, Array]:
        """The ten dimensionless parameters by name (report eq 62 order)."""
        return {name: getattr(self, name) for name in PLANAR_PARAMETER_NAMES}

    # ------------------------------------------------------------------ scales

    def _require_scales(self, what: str) -> tuple[Array, Array, Array]:
        if self.r is None or self.rho is None or self.g is None:
            raise ValueError(
                f"{what} needs the SI scales r, rho, g; this system is dimensionless "
                "(build it with r=, rho=, g= or use with_scales)"
            )
        return self.r, self.rho, self.g

    def v0(self) -> Float[Array, ""]:
        """Equilibrium descent speed: `sqrt(2 (m_p + m_L) g r / C_T)` in m/s (eq 36
        with `W = (m_p + m_L) g`), or 1 in dimensionless units."""
        if not self.is_dimensional:
            return jnp.ones_like(self.C_T)
        r, _, g = self._require_scales("v0")
        return jnp.sqrt(2.0 * (self.m_p + self.m_L) * g * r / self.C_T)

    def time_scale(self) -> Float[Array, ""]:
        """Seconds per unit of dimensionless time: `r / v_0` (1 when dimensionless)."""
        if not self.is_dimensional:
            return jnp.ones_like(self.C_T)
        return self.r / self.v0()

    def to_si(self) -> dict[str, Array]:
        """The physical parameters in SI (kg, kg m^2, m; exact inverse of `from_si`).

        **Returns:** a dict with the ten parameter names plus `r`, `rho`, `g`, `v0`
        (m/s), `weight` (N, load and cloth) and `time_scale` (s).
        """
        r, rho, g = self._require_scales("to_si")
        mass = jnp.pi * rho * r**3
        inertia = jnp.pi * rho * r**5
        out = {
            "m_p": self.m_p * mass,
            "m_ax": self.m_ax * mass,
            "m_ay": self.m_ay * mass,
            "m_L": self.m_L * mass,
            "I_cm": self.I_cm * inertia,
            "I_a": self.I_a * inertia,
            "L1": self.L1 * r,
            "L2": self.L2 * r,
            "dCN_dalpha": self.dCN_dalpha,
            "C_T": self.C_T,
            "r": r,
            "rho": rho,
            "g": g,
        }
        out["v0"] = self.v0()
        out["weight"] = (out["m_p"] + out["m_L"]) * g
        out["time_scale"] = self.time_scale()
        return out

    def _state_scale(self) -> Float[Array, " 4"]:
        # y = scale * y_bar, with y_bar = (v_x/v0, v_y/v0, omega r/v0, theta).
        v0 = self.v0()
        ts = self.time_scale()
        one = jnp.ones_like(v0)
        return jnp.stack([v0, v0, 1.0 / ts, one])

    def to_dimensionless_state(self, y: Float[Array, " 4"]) -> Float[Array, " 4"]:
        """State in the system's units -> `(v_x/v_0, v_y/v_0, omega r/v_0, theta)`."""
        return jnp.asarray(y) / self._state_scale()

    def from_dimensionless_state(self, y_bar: Float[Array, " 4"]) -> Float[Array, " 4"]:
        """Inverse of [`to_dimensionless_state`][]."""
        return jnp.asarray(y_bar) * self._state_scale()

    def initial_state(
        self,
        alpha: ArrayLike,
        beta: ArrayLike = 0.0,
        theta_dot: ArrayLike = 0.0,
        speed: ArrayLike | None = None,
    ) -> Float[Array, " 4"]:
        """State from the report's initial conditions (section VI).

        **Arguments:**

        - `alpha`: angle of the centre of mass's velocity from the parachute axis (rad).
        - `beta`: angle of that velocity from the vertical (rad); `theta = alpha + beta`.
        - `theta_dot`: `alpha' + beta'` in the system's time unit (rad/s, or per `tau`).
        - `speed`: speed of the centre of mass in the system's units (default `v_0`, so
          that the speed perturbation of eq 40 starts at zero).

        **Returns:** the flat state `(v_x, v_y, omega, theta)`.
        """
        alpha = jnp.asarray(alpha, dtype=self.C_T.dtype)
        beta = jnp.asarray(beta, dtype=self.C_T.dtype)
        v = self.v0() if speed is None else jnp.asarray(speed, dtype=self.C_T.dtype)
        # Report eq 26: v_x = v cos(alpha), v_y = -v sin(alpha).
        return jnp.stack(
            [
                v * jnp.cos(alpha),
                -v * jnp.sin(alpha),
                jnp.asarray(theta_dot, dtype=self.C_T.dtype),
                alpha + beta,
            ]
        )

    # ------------------------------------------------------------------ physics

    def dimensionless_vector_field(self, y_bar: Float[Array, " 4"]) -> Float[Array, " 4"]:
        """`d y_bar / d tau` of the dimensionless eqs 22-24 (autonomous).

        Dividing eqs 22-24 by `pi rho r^2 v_0^2` (and eq 24 by a further `r`) and using
        `W / (pi rho r^2 v_0^2) = C_T / 2` (eq 36) gives, with `q_bar = |v_cv|^2 / 2`:

        - `M1 (vx' - vy w) + m_ax L2 w^2 + C_T q_bar - (C_T/2) cos(theta) = 0`
        - `M2 (vy' + vx w) - m_ay L2 w' + C_N q_bar + (C_T/2) sin(theta) = 0`
        - `(I_cm + I_a) w' - L1 C_N q_bar = 0`

        with `M1 = m_p + m_ax + m_L`, `M2 = m_p + m_ay + m_L`. The mass matrix is
        triangular (eq 24 alone gives `w'`), so it is solved by substitution.
        """
        return jnp.stack(self._rates(y_bar[0], y_bar[1], y_bar[2], y_bar[3]))

    def _rates(self, vx, vy, w, theta):
        """The four dimensionless rates as separate scalars (no stacking: keeps a
        vmapped batch in a few fused loops)."""
        m1 = self.m_p + self.m_ax + self.m_L
        m2 = self.m_p + self.m_ay + self.m_L
        inertia = self.I_cm + self.I_a
        # Velocity of the canopy's centre of volume, at -L2 on the x axis (eq 11).
        vcv_y = vy - w * self.L2
        q_bar = 0.5 * (vx**2 + vcv_y**2)
        # Canopy angle of attack, measured at the centre of volume (eqs 30-31 before
        # linearisation): alpha_p = alpha + omega L2 / v0 to first order. atan2 is
        # smooth everywhere except at zero airspeed, which is outside the model.
        alpha_p = jnp.arctan2(-vcv_y, vx)
        n_bar = self.dCN_dalpha * alpha_p * q_bar
        t_bar = self.C_T * q_bar
        w_bar = 0.5 * self.C_T  # weight, eq 36
        dw = self.L1 * n_bar / inertia
        dvy = (self.m_ay * self.L2 * dw - n_bar - w_bar * jnp.sin(theta)) / m2 - vx * w
        dvx = (-self.m_ax * self.L2 * w**2 - t_bar + w_bar * jnp.cos(theta)) / m1 + vy * w
        return dvx, dvy, dw, w

    def vector_field(self, t, y: Float[Array, " 4"], controls) -> Float[Array, " 4"]:
        """`dy/dt` in the system's units (SI with scales, else per `tau`)."""
        del t, controls  # autonomous and uncontrolled
        if not self.is_dimensional:
            return self.dimensionless_vector_field(y)
        # y = (v0 vx_bar, v0 vy_bar, w_bar / t_s, theta) with t_s = r / v0, written per
        # component (a stacked scale vector doubled the cost of a vmapped batch).
        r, _, g = self._require_scales("vector_field")
        v0 = jnp.sqrt(2.0 * (self.m_p + self.m_L) * g * r / self.C_T)
        inv_ts = v0 / r
        dvx, dvy, dw, w = self._rates(y[0] / v0, y[1] / v0, y[2] / inv_ts, y[3])
        acc = v0 * inv_ts
        return jnp.stack([dvx * acc, dvy * acc, dw * inv_ts**2, w * inv_ts])

    def state_names(self) -> tuple[str, ...]:
        if self.is_dimensional:
            return ("v_x (m/s)", "v_y (m/s)", "omega (rad/s)", "theta (rad)")
        return ("v_x (v0)", "v_y (v0)", "omega (rad per tau)", "theta (rad)")

    def outputs(self, t, y: Float[Array, " 4"], controls) -> dict[str, Array]:
        """Derived quantities at one instant (system units; angles in rad).

        **Returns:** a dict with `alpha` (velocity of the centre of mass from the
        parachute axis), `beta` (that velocity from the vertical), `alpha_plus_beta`
        (= `theta`, the parachute axis from the vertical), `alpha_p` (canopy angle of
        attack at the centre of volume), `omega`, `speed`, `descent_rate`,
        `horizontal_speed`, `tau` (dimensionless time), `normal_force`, `tangent_force`
        (N in SI, else in units of `pi rho r^2 v_0^2`).
        """
        del controls
        vx, vy, w, theta = y[0], y[1], y[2], y[3]
        alpha = jnp.arctan2(-vy, vx)
        y_bar = self.to_dimensionless_state(y)
        vcv_y = y_bar[1] - y_bar[2] * self.L2
        alpha_p = jnp.arctan2(-vcv_y, y_bar[0])
        q_bar = 0.5 * (y_bar[0] ** 2 + vcv_y**2)
        force_unit = jnp.ones_like(self.C_T)
        if self.is_dimensional:
            force_unit = jnp.pi * self.rho * self.r**2 * self.v0() ** 2
        # Down in body axes is (cos theta, -sin theta) (gravity, eq 8).
        return {
            "alpha": alpha,
            "beta": theta - alpha,
            "alpha_plus_beta": theta,
            "alpha_p": alpha_p,
            "omega": w,
            "speed": jnp.sqrt(vx**2 + vy**2),
            "descent_rate": vx * jnp.cos(theta) - vy * jnp.sin(theta),
            "horizontal_speed": vx * jnp.sin(theta) + vy * jnp.cos(theta),
            "tau": jnp.asarray(t) / self.time_scale(),
            "normal_force": self.dCN_dalpha * alpha_p * q_bar * force_unit,
            "tangent_force": self.C_T * q_bar * force_unit,
        }

    def termination_height(self, t, y) -> None:
        """No ground: the report's system descends indefinitely."""
        return None

    def parameter_refs(self) -> dict[str, ParamRef]:
        return {
            name: ParamRef(lambda s, _n=name: getattr(s, _n), positive=name in _POSITIVE)
            for name in PLANAR_PARAMETER_NAMES
        }
