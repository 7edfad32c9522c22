"""A single canopy with payload in 6-DOF: the everyday drop-test article
(docs/model/kirchhoff.md).

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

One rigid body (canopy + payload mass properties about the koush O), an apparent-mass
matrix acting on the motion relative to the air, an aerodynamic model (any
`AbstractCanopyAero`: the paper's polynomial preset, a general polynomial model or the
axisymmetric C_T/C_N/C_m model), an atmosphere, a wind profile and gravity.

State `y` (13): `[x_N, y_E, z_D, q0, q1, q2, q3, u, v, w, p, q, r]`: position of O in
NED (m), unit quaternion body -> NED (scalar first), velocity of O relative to the
ground in body axes (m/s), angular velocity in body axes (rad/s). Altitude `h = -z_D`;
the ground (h = 0) ends a simulation.

Equations (docs/model/kirchhoff.md, see `kitejax.physics.kirchhoff_accelerations`):
Kirchhoff's equations in the relative-wind form with `tau` = gravity at the centre of
mass + the aerodynamic wrench at the centre of pressure evaluated with the air-relative
velocity `v - w_b`. Spatial gradients of the flow other than the vertical wind gradient
(through `w_b'`) are neglected."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..physics._aero import AbstractCanopyAero, seed_angles, smooth_sideslip
from ..physics._atmosphere import AbstractAtmosphere, ConstantDensity
from ..physics._bodies import (
    STATE_LABELS,
    ApparentMass,
    MassProperties,
    check_spd,
    kirchhoff_rhs,
)
from ..physics._frames import (
    euler321_from_quat,
    quat_from_euler321,
    quat_from_seed_angles,
    quat_kinematics,
    quat_to_dcm,
    seed_angles_from_quat,
)
from ..physics._vec import components, cross3
from ..physics._wind import AbstractWind, NoWind
from ._base import AbstractSystem, ParamRef

__all__ = ["CanopyPayload", "PreparedCanopyPayload", "canopy_initial_state"]

STATE_NAMES = (
    "x_N (m)",
    "y_E (m)",
    "z_D (m)",
    "q0",
    "q1",
    "q2",
    "q3",
    "u (m/s)",
    "v (m/s)",
    "w (m/s)",
    "p (rad/s)",
    "q (rad/s)",
    "r (rad/s)",
)

G0 = 9.80665


def canopy_initial_state(
    position_ned=(0.0, 0.0, -1000.0),
    *,
    seed_angles: ArrayLike | None = None,
    euler321: ArrayLike | None = None,
    v_body: ArrayLike | None = None,
    velocity_ned: ArrayLike | None = None,
    omega_body: ArrayLike = (0.0, 0.0, 0.0),
) -> Float[Array, 13]:
    """Build the 13-entry state from user quantities.

    **Arguments:**

    - `position_ned`: koush position in NED (m); altitude is `-position_ned[2]`.
    - `seed_angles`: `(theta, gamma, phi)` (rad), docs/model/frames.md; zero is a
      canopy hanging straight above its koush. Give this or `euler321`.
    - `euler321`: `(yaw, pitch, roll)` (rad) of the body axes.
    - `v_body` or `velocity_ned`: velocity of the koush relative to the ground (m/s),
      in body axes or in NED (default: zero).
    - `omega_body`: angular velocity (rad/s, body axes).

    **Returns:** the flat state `y0`.
    """
    if (seed_angles is None) == (euler321 is None):
        raise ValueError(
            "give exactly one of seed_angles=(theta, gamma, phi) or "
            "euler321=(yaw, pitch, roll)"
        )
    if v_body is not None and velocity_ned is not None:
        raise ValueError("give at most one of v_body and velocity_ned")
    pos = _vec(position_ned, 3, "position_ned")
    if seed_angles is not None:
        th, ga, ph = _vec(seed_angles, 3, "seed_angles")
        q = quat_from_seed_angles(th, ga, ph)
    else:
        yaw, pitch, roll = _vec(euler321, 3, "euler321")
        q = quat_from_euler321(yaw, pitch, roll)
    if velocity_ned is not None:
        v = quat_to_dcm(q).T @ _vec(velocity_ned, 3, "velocity_ned")
    elif v_body is not None:
        v = _vec(v_body, 3, "v_body")
    else:
        v = jnp.zeros(3)
    w = _vec(omega_body, 3, "omega_body")
    return jnp.concatenate([pos, q, v, w])


def _vec(x, n, name):
    x = jnp.asarray(x, dtype=float)
    if x.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got shape {x.shape}")
    return x


class CanopyPayload(AbstractSystem):
    """A canopy with its payload as one rigid body in a fluid (6-DOF).

    **Arguments:**

    - `body`: [`MassProperties`][] of canopy + payload about the koush (compose them
      with `kitejax.compose_mass_properties`).
    - `apparent_mass`: [`ApparentMass`][] about the koush.
    - `aero`: an `AbstractCanopyAero` (its `r_D` is the centre of pressure).
    - `atmosphere`: an `AbstractAtmosphere` (default `ConstantDensity(1.225)`).
    - `wind`: an `AbstractWind` (default `NoWind()`).
    - `g`: gravitational acceleration (m/s^2).
    - `k_stab`: quaternion norm stabilisation gain (1/s, static).

    The total mass matrix `M_RB + Lambda` is checked to be symmetric positive definite:
    a `ValueError` naming the offending entries for concrete values, a runtime error
    (`eqx.error_if`) for traced ones. Parameters replaced later with
    `with_parameters` are not re-checked: a non-SPD matrix then gives NaN rates, which
    `simulate` reports as `success = False`.
    """

    body: MassProperties
    apparent_mass: ApparentMass
    aero: AbstractCanopyAero
    atmosphere: AbstractAtmosphere
    wind: AbstractWind
    g: Float[Array, ""]
    k_stab: float = eqx.field(static=True)

    def __init__(
        self,
        body: MassProperties,
        apparent_mass: ApparentMass,
        aero: AbstractCanopyAero,
        atmosphere: AbstractAtmosphere | None = None,
        wind: AbstractWind | None = None,
        g: ArrayLike = G0,
        k_stab: float = 1.0,
    ):
        g = jnp.asarray(g, dtype=float)
        if g.shape != ():
            raise ValueError(f"g must be a scalar, got shape {g.shape}")
        try:
            g_val = float(g)
        except Exception:  # traced
            g_val = None
        if g_val is not None and not (np.isfinite(g_val) and g_val >= 0):
            raise ValueError(f"g must be finite and >= 0, got {g_val!r}")
        total = body.matrix() + apparent_mass.matrix()
        # Concrete: ValueError naming the entries; traced: runtime check carried by g.
        g = check_spd(total, "total mass matrix M_RB + Lambda", STATE_LABELS, carry=g)
        self.body = body
        self.apparent_mass = apparent_mass
        self.aero = aero
        self.atmosphere = ConstantDensity() if atmosphere is None else atmosphere
        self.wind = NoWind() if wind is None else wind
        self.g = g
        self.k_stab = float(k_stab)

    initial_state = staticmethod(canopy_initial_state)

    def state_names(self) -> tuple[str, ...]:
        return STATE_NAMES

    def parameter_ties(self) -> dict[str, dict[str, float]]:
        """The apparent-mass preset's ties ([`ApparentMass.ties`][])."""
        return self.apparent_mass.ties()

    def admissible(self) -> Array:
        """Positive mass and principal moments of inertia about the centre of mass,
        non-negative apparent-mass diagonals and a positive definite total mass
        matrix `M_RB + Lambda` (traceable)."""
        # A test, not a value: no tangents through the eigenvalues (whose derivative
        # is undefined at repeated ones).
        sg = jax.lax.stop_gradient
        lam_diag = jnp.diagonal(sg(self.apparent_mass.matrix()))
        ok = (sg(self.body.mass) > 0) & jnp.all(lam_diag >= 0)
        ok = ok & (jnp.linalg.eigvalsh(sg(self.body.J_cm))[0] > 0)
        return ok & (jnp.linalg.eigvalsh(sg(self.mass_matrix()))[0] > 0)

    def attitude_slice(self) -> slice:
        return slice(3, 7)

    def mass_matrix(self) -> Float[Array, "6 6"]:
        """The total generalised mass matrix `M_RB + Lambda` about the koush."""
        return self.body.matrix() + self.apparent_mass.matrix()

    def prepare(self) -> PreparedCanopyPayload:
        """The vector field with its parameter-only quantities computed once: the
        rigid and apparent mass matrices and the Cholesky factor of their sum
        ([`PreparedCanopyPayload`][]; the same values, bit for bit)."""
        M_RB = self.body.matrix()
        Lam = self.apparent_mass.matrix()
        # Cholesky: the total matrix is SPD for a physical body (checked at
        # construction); the same factor `kirchhoff_accelerations` computes.
        chol, _ = jax.scipy.linalg.cho_factor(M_RB + Lam, lower=True)
        return PreparedCanopyPayload(
            M_RB=M_RB,
            Lam=Lam,
            chol=chol,
            mass=self.body.mass,
            r_c=self.body.r_c,
            g=self.g,
            aero=self.aero,
            atmosphere=self.atmosphere,
            wind=self.wind,
            k_stab=self.k_stab,
        )

    def _evaluate(self, t, y, controls):
        return self.prepare().evaluate(t, y, controls)

    def vector_field(self, t, y, controls):
        return self.prepare().vector_field(t, y, controls)

    def outputs(self, t, y, controls) -> dict[str, Array]:
        """Derived outputs at one instant.

        **Returns:** a dict with `position_ned`, `altitude`, `velocity_ned`, `v_body`,
        `omega_body`, `quat` (normalised), `euler321` (yaw, pitch, roll), `seed_angles`
        (theta, gamma, phi), `alpha1`, `beta1` (the paper's angles of the flow at the
        centre of pressure; `beta1` as printed, valid while `v_Dy` keeps one sign),
        `beta1_domain_ok`, `sideslip` (smooth, `asin(v_Dz/|v_D|)`), `airspeed` (at the
        centre of pressure), `dynamic_pressure`, `aero_force_body`, `aero_moment_body`
        (about O), `accel_body` (inertial acceleration of O, body axes),
        `specific_force_body` (accel minus gravity: what an accelerometer at O reads),
        `omega_dot_body`,
        `delta`, `delta_delta`, `wind_ned`, `v_air_body` (velocity of O relative to the
        air), `load_factor` (|specific force| / g), `density`.
        """
        from ..physics._aero import seed_beta_domain_ok

        e = self._evaluate(t, y, controls)
        v, w = y[7:10], y[10:13]
        v_D = e["v_rel"] + jnp.cross(w, self.aero.r_D)
        airspeed = jnp.linalg.norm(v_D)
        alpha1, beta1 = seed_angles(v_D)
        accel = e["nu_dot"][:3] + jnp.cross(w, v)
        sf = accel - e["g_b"]
        return {
            "position_ned": y[:3],
            "altitude": e["h"],
            "velocity_ned": e["vel_ned"],
            "v_body": v,
            "omega_body": w,
            "quat": e["qn"],
            "euler321": jnp.stack(euler321_from_quat(e["qn"])),
            "seed_angles": jnp.stack(seed_angles_from_quat(e["qn"])),
            "alpha1": alpha1,
            "beta1": beta1,
            "beta1_domain_ok": seed_beta_domain_ok(v_D),
            "sideslip": smooth_sideslip(v_D),
            "airspeed": airspeed,
            "dynamic_pressure": 0.5 * e["rho"] * airspeed**2,
            "aero_force_body": e["F_a"],
            "aero_moment_body": e["M_a"],
            "accel_body": accel,
            "specific_force_body": sf,
            "omega_dot_body": e["nu_dot"][3:],
            "delta": e["ctrl"][0],
            "delta_delta": e["ctrl"][1],
            "wind_ned": e["R"] @ e["w_b"],
            "v_air_body": e["v_rel"],
            "load_factor": jnp.linalg.norm(sf) / jnp.where(self.g > 0, self.g, 1.0),
            "density": e["rho"],
        }

    def termination_height(self, t, y):
        return -y[2]

    def parameter_refs(self) -> dict[str, ParamRef]:
        """Named parameters: `mass`, `r_c[k]`, `J_xx`..`J_yz`, `lambda_ij` (21), the
        aerodynamic names of the aero model (weights, `S`, `L`, `r_D[k]`), the
        atmosphere's (`rho`, ...), the wind's (`wind.speed`, ...) and `g`."""
        refs: dict[str, ParamRef] = {}
        refs.update(self.body.parameter_refs(lambda s: s.body))
        refs.update(self.apparent_mass.parameter_refs(lambda s: s.apparent_mass))
        # Contract names: aero weights and geometry without prefix ("C_x[a1d2]", "S",
        # "r_D[0]"), atmosphere without prefix ("rho"), wind with "wind.".
        refs.update(self.aero.parameter_refs(lambda s: s.aero, prefix=""))
        refs.update(self.atmosphere.parameter_refs(lambda s: s.atmosphere, prefix=""))
        refs.update(self.wind.parameter_refs(lambda s: s.wind, prefix="wind."))
        refs["g"] = ParamRef(lambda s: s.g)
        return refs


class PreparedCanopyPayload(eqx.Module):
    """[`CanopyPayload`][]'s vector field with the parameter-only quantities computed
    ahead ([`CanopyPayload.prepare`][]; `simulate` builds one per solve). Only the
    arrays the vector field reads are leaves, so a derivative of one step is taken
    with respect to them (three 6x6 matrices instead of the mass, inertia and 21
    apparent masses through their assembly and factorisation).

    **Arguments:**

    - `M_RB`, `Lam`: the rigid and apparent mass matrices about O.
    - `chol`: lower Cholesky factor of `M_RB + Lam`.
    - `mass`, `r_c`, `g`: mass, centre of mass and gravity (for the weight).
    - `aero`, `atmosphere`, `wind`, `k_stab`: as in [`CanopyPayload`][].
    """

    M_RB: Float[Array, "6 6"]
    Lam: Float[Array, "6 6"]
    chol: Float[Array, "6 6"]
    mass: Float[Array, ""]
    r_c: Float[Array, " 3"]
    g: Float[Array, ""]
    aero: AbstractCanopyAero
    atmosphere: AbstractAtmosphere
    wind: AbstractWind
    k_stab: float = eqx.field(static=True)

    def evaluate(self, t, y, controls) -> dict[str, Array]:
        """The intermediate quantities of the vector field at one instant (a dict:
        `R`, `qn`, `h`, `rho`, `ctrl`, `v_rel`, `w_b`, `vel_ned`, `F_a`, `M_a`,
        `g_b`, `nu_dot`, `q_dot`)."""
        # One split of the state (its transpose is one concatenation).
        pos, q, nu = jnp.split(y, [3, 7])
        v, w = jnp.split(nu, 2)
        qn = q / jnp.linalg.norm(q)
        R = quat_to_dcm(qn)
        h = -components(pos)[2]
        W = self.wind.velocity(h)
        dWdh = self.wind.gradient(h)
        w_b = R.T @ W
        vel_ned = R @ v
        h_dot = -vel_ned[2]
        w_b_dot = -cross3(w, w_b) + (R.T @ dWdh) * h_dot
        rho = self.atmosphere.density(h)
        if controls is None:
            ctrl = jnp.zeros(2, y.dtype)
        else:
            ctrl = jnp.asarray(controls(t), y.dtype)
        v_rel = v - w_b
        F_a, M_a = self.aero.wrench(v_rel, w, rho, *components(ctrl))
        g_b = R.T @ jnp.array([0.0, 0.0, 1.0], y.dtype) * self.g
        F_g = self.mass * g_b
        M_g = cross3(self.r_c, F_g)
        tau = jnp.concatenate([F_a + F_g, M_a + M_g])
        rhs = kirchhoff_rhs(self.M_RB, self.Lam, nu, w_b, w_b_dot, tau)
        nu_dot = jax.scipy.linalg.cho_solve((self.chol, True), rhs)
        q_dot = quat_kinematics(q, w, self.k_stab)
        return dict(
            R=R,
            qn=qn,
            h=h,
            rho=rho,
            ctrl=ctrl,
            v_rel=v_rel,
            w_b=w_b,
            vel_ned=vel_ned,
            F_a=F_a,
            M_a=M_a,
            g_b=g_b,
            nu_dot=nu_dot,
            q_dot=q_dot,
        )

    def vector_field(self, t, y, controls):
        """`dy/dt`, as [`CanopyPayload.vector_field`][]."""
        e = self.evaluate(t, y, controls)
        return jnp.concatenate([e["vel_ned"], e["q_dot"], e["nu_dot"]])

    def termination_height(self, t, y):
        return -y[2]
