"""Rigid bodies joined by tethers: one assembly for every tethered system
(docs/model/multibody.md).

A [`TetheredBodies`][] system is a tuple of rigid bodies ([`Body`][]: mass properties
about its reference point O, an apparent-mass matrix, an aerodynamic model; the pieces of
the 6-DOF canopy) and a tuple of tethers ([`Link`][]: any `AbstractTether`, each end at
a body point [`BodyPoint`][], a ground point with an optional winch
[`GroundPoint`][], or free [`FreeEnd`][]). The wind-kite system of *Mathematical Model of
Spatial Motion of the Controlled Parachute-Tether System of the Wind Kite Type* ("the
paper", docs/references.md), a ground-tethered kite, a canopy with its payload on a
riser and a bare thread between two anchors are configurations of it.

State (flat): for each body, its 13 entries `[x_N, y_E, z_D, q0..q3, u, v, w, p, q, r]`
(as `CanopyPayload`), then each link's own state (none for an elastic link, the slack
impulse for a rigid link, the node positions then velocities for a thread).

One evaluation is a pipeline of named stages (docs/model/multibody.md):

1. `_body_stage`: per body, attitude, wind, air data, aerodynamic and gravity wrench,
   Kirchhoff right-hand side and mass matrix `M_RB + Lambda`;
2. `_end_stage`: positions and velocities of every tether end in NED;
3. the tethers' `evaluate`: end forces, lumped end masses, their own state rates;
4. `_load_stage`: end forces become generalised forces `H^T R^T F` on the bodies; a
   lumped end mass `m` at point P adds `m H^T H` to the mass matrix and
   `m H^T (g_b - c)` to the right-hand side (`a_P = H nu' + c`);
5. `_constraint_stage`: the tensions of all rigid links from one linear solve
   `S T = r` (`S_kj = sum_b s_kb s_jb G_kb M_b^-1 G_jb^T`, SPD), then every body's
   `nu'`.

Parameter names: a body's names are the canopy's (`mass`, `J_xx`, `lambda_26`,
`C_x[a1]`, `S`, ...) with the body's prefix (`""` for the main canopy, `"bp."` for the
braking parachute); a link's are its tether's with the link's prefix (`"tether.EA"`,
`"tether.m_T0"`, `"tether.reel_speed[3]"`); then the atmosphere's (`rho`), the wind's
(`wind.speed`) and `g`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..physics._aero import AbstractCanopyAero, seed_angles, smooth_sideslip
from ..physics._atmosphere import AbstractAtmosphere, ConstantDensity
from ..physics._bodies import ApparentMass, MassProperties, kirchhoff_rhs
from ..physics._frames import (
    dcm_to_euler321,
    euler321_from_quat,
    quat_kinematics,
    quat_to_dcm,
    seed_angles_from_quat,
    skew,
)
from ..physics._tether import (
    AbstractReel,
    AbstractTether,
    FixedLength,
    LumpedThread,
    TetherEnds,
    TetherLength,
)
from ..physics._wind import AbstractWind, NoWind
from ._base import AbstractSystem, ParamRef
from ._canopy import G0, STATE_NAMES

__all__ = [
    "Body",
    "BodyPoint",
    "FreeEnd",
    "GroundPoint",
    "Link",
    "TetheredBodies",
    "StepEstimate",
    "body_admissible",
    "euler321_along",
    "explicit_steps_needed",
]

BODY_STATE = 13


def _mv(A, x):
    """`A @ x` as a multiply and a sum (fuses with its neighbours on XLA's CPU
    backend, where a small `dot` is a kernel of its own)."""
    return jnp.sum(A * x[None, :], axis=-1)


def _mm(A, B):
    """`A @ B` for small matrices, as a broadcast multiply and a sum."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)


def _inv3(A):
    """Inverse of a 3x3 matrix by its adjugate (closed form, elementwise)."""
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    g, h, i = A[2, 0], A[2, 1], A[2, 2]
    adj = jnp.stack(
        [
            jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e]),
            jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f]),
            jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d]),
        ]
    )
    return adj / (a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0])


def inv_spd6(M: Float[Array, "6 6"]) -> Float[Array, "6 6"]:
    """Inverse of a symmetric positive-definite 6x6 matrix (a body's generalised mass
    matrix `M_RB + Lambda`, with any lumped end masses) by 3x3 blocks: the inverse of
    the translational block and of its Schur complement, each by its adjugate.

    A closed form of elementwise operations instead of a LAPACK factorisation per
    evaluation: on XLA's CPU backend the right-hand side is bound by the number of
    small kernels, and a matrix that depends on parameters only (a fixed-length
    tether) is then hoisted out of the solver's loop. Both blocks of an SPD matrix
    are SPD, so no pivoting is needed.

    **Arguments:**

    - `M`: the matrix (symmetric, positive definite).

    **Returns:** `M^-1`.
    """
    A, B, D = M[:3, :3], M[:3, 3:], M[3:, 3:]
    Ai = _inv3(A)
    AiB = _mm(Ai, B)
    Si = _inv3(D - _mm(B.T, AiB))
    top_right = -_mm(AiB, Si)
    top_left = Ai - _mm(top_right, AiB.T)
    return jnp.concatenate(
        [
            jnp.concatenate([top_left, top_right], axis=1),
            jnp.concatenate([top_right.T, Si], axis=1),
        ]
    )


def euler321_along(direction_ned: ArrayLike, up_hint: ArrayLike = (0.0, 0.0, -1.0)):
    """3-2-1 Euler angles `(yaw, pitch, roll)` (rad) of body axes whose x axis points
    along `direction_ned`, with y in the plane of x and `up_hint` (a trailing braking
    parachute: x towards the main koush, i.e. along minus the tether direction).

    **Arguments:**

    - `direction_ned`: the wanted body x axis in NED (any length > 0).
    - `up_hint`: a vector not parallel to it (default up).

    **Returns:** `jnp.array([yaw, pitch, roll])` for `canopy_initial_state(euler321=...)`.
    """
    x = jnp.asarray(direction_ned, dtype=float)
    x = x / jnp.linalg.norm(x)
    hint = jnp.asarray(up_hint, dtype=float)
    alt = jnp.array([1.0, 0.0, 0.0]) if abs(float(jnp.dot(x, hint))) > 0.99 else hint
    y = alt - jnp.dot(alt, x) * x
    y = y / jnp.linalg.norm(y)
    R = jnp.stack([x, y, jnp.cross(x, y)], axis=1)  # columns: body axes in NED
    return jnp.stack(dcm_to_euler321(R))


class Body(eqx.Module):
    """A rigid body in a fluid: a canopy (with its payload) or a braking parachute.

    **Arguments:**

    - `body`: [`MassProperties`][] about the body's reference point O (its koush).
    - `apparent_mass`: [`ApparentMass`][] about O.
    - `aero`: an `AbstractCanopyAero` (centre of pressure `r_D`).
    - `prefix`: prefix of its parameter and output names (`""`, `"bp."`; static).
    - `controlled`: whether the system's controls (delta, deltaDelta) act on it
      (static; other bodies see zero controls).
    """

    body: MassProperties
    apparent_mass: ApparentMass
    aero: AbstractCanopyAero
    prefix: str = eqx.field(static=True)
    controlled: bool = eqx.field(static=True)

    def __init__(self, body, apparent_mass, aero, *, prefix: str = "", controlled=True):
        self.body, self.apparent_mass, self.aero = body, apparent_mass, aero
        self.prefix = str(prefix)
        self.controlled = bool(controlled)


class BodyPoint(eqx.Module):
    """A tether end at point `r` (body axes, m, from O) of body number `body`."""

    body: int = eqx.field(static=True)
    r: Float[Array, " 3"]

    def __init__(self, body: int, r: ArrayLike = (0.0, 0.0, 0.0)):
        self.body = int(body)
        self.r = jnp.asarray(r, dtype=float)
        if self.r.shape != (3,):
            raise ValueError(f"BodyPoint.r must have 3 entries, got {self.r.shape}")


class GroundPoint(eqx.Module):
    """A tether end fixed at `position` (NED, m), optionally a winch paying out the
    tether (`reel`: an `AbstractReel`; its payout adds to the tether's `L0`)."""

    position: Float[Array, " 3"]
    reel: AbstractReel

    def __init__(self, position: ArrayLike, reel: AbstractReel | None = None):
        self.position = jnp.asarray(position, dtype=float)
        if self.position.shape != (3,):
            raise ValueError(
                f"GroundPoint.position must have 3 entries, got {self.position.shape}"
            )
        self.reel = FixedLength() if reel is None else reel


class FreeEnd(eqx.Module):
    """A free tether end (a node of a `LumpedThread` with `free_a`/`free_b`)."""


class Link(eqx.Module):
    """A tether with its two ends and the prefix of its names (`"tether."`)."""

    tether: AbstractTether
    end_a: BodyPoint | GroundPoint | FreeEnd
    end_b: BodyPoint | GroundPoint | FreeEnd
    prefix: str = eqx.field(static=True)

    def __init__(self, tether, end_a, end_b, *, prefix: str = "tether."):
        for name, end in (("a", end_a), ("b", end_b)):
            free = isinstance(end, FreeEnd)
            flag = getattr(tether, f"free_{name}", False)
            if free != flag:
                raise ValueError(
                    f"link {prefix!r}: end {name} is {type(end).__name__} but the "
                    f"tether's free_{name} is {flag}"
                )
        if tether.is_constraint and not any(
            isinstance(e, BodyPoint) for e in (end_a, end_b)
        ):
            raise ValueError(f"link {prefix!r}: a rigid link needs a body at one end")
        self.tether, self.end_a, self.end_b = tether, end_a, end_b
        self.prefix = str(prefix)

    def length(self, t) -> TetherLength:
        """Unstretched length `L0 + payout(t)` of every winch end, with its rates."""
        L, Ld, Ldd = self.tether.L0, 0.0, 0.0
        for end in (self.end_a, self.end_b):
            if isinstance(end, GroundPoint):
                dl, dld, dldd = end.reel.payout(t)
                L, Ld, Ldd = L + dl, Ld + dld, Ldd + dldd
        return TetherLength(
            L, jnp.asarray(Ld) * jnp.ones_like(L), jnp.asarray(Ldd) * jnp.ones_like(L)
        )


class TetheredBodies(AbstractSystem):
    """Rigid bodies in a fluid joined by tethers (see the module docstring).

    **Arguments:**

    - `bodies`: sequence of [`Body`][] (may be empty: a bare tether between anchors).
    - `links`: sequence of [`Link`][].
    - `atmosphere`, `wind`, `g`: shared environment (defaults: sea-level density,
      still air, 9.80665).
    - `k_stab`: quaternion-norm stabilisation gain (1/s, static).
    """

    bodies: tuple[Body, ...]
    links: tuple[Link, ...]
    atmosphere: AbstractAtmosphere
    wind: AbstractWind
    g: Float[Array, ""]
    k_stab: float = eqx.field(static=True)

    def __init__(self, bodies: Sequence[Body], links: Sequence[Link], atmosphere=None,
                 wind=None, g: ArrayLike = G0, k_stab: float = 1.0):  # fmt: skip
        self.bodies, self.links = tuple(bodies), tuple(links)
        prefixes = [b.prefix for b in self.bodies] + [lk.prefix for lk in self.links]
        if len(set(prefixes)) != len(prefixes):
            raise ValueError(f"body and link prefixes must be distinct, got {prefixes}")
        for lk in self.links:
            for end in (lk.end_a, lk.end_b):
                if isinstance(end, BodyPoint) and not 0 <= end.body < len(self.bodies):
                    raise ValueError(
                        f"link {lk.prefix!r} names body {end.body}; there are "
                        f"{len(self.bodies)} bodies"
                    )
        self.atmosphere = ConstantDensity() if atmosphere is None else atmosphere
        self.wind = NoWind() if wind is None else wind
        self.g = jnp.asarray(g, dtype=float)
        self.k_stab = float(k_stab)

    # ------------------------------------------------------------------ layout
    def _link_offsets(self) -> list[int]:
        off, out = BODY_STATE * len(self.bodies), []
        for lk in self.links:
            out.append(off)
            off += lk.tether.state_size()
        return out

    def state_size(self) -> int:
        return BODY_STATE * len(self.bodies) + sum(
            lk.tether.state_size() for lk in self.links
        )

    def state_names(self) -> tuple[str, ...]:
        names = [f"{b.prefix}{n}" for b in self.bodies for n in STATE_NAMES]
        for lk in self.links:
            names += list(lk.tether.state_labels(lk.prefix))
        return tuple(names)

    def attitude_slice(self) -> slice | None:
        """The first body's attitude quaternion (see [`attitude_slices`][])."""
        return slice(3, 7) if self.bodies else None

    def attitude_slices(self) -> dict[str, slice]:
        """Every body's attitude quaternion by its prefix (`""`, `"bp."`)."""
        return {
            b.prefix: slice(BODY_STATE * k + 3, BODY_STATE * k + 7)
            for k, b in enumerate(self.bodies)
        }

    def body_state(self, y, k: int):
        """The 13 entries of body `k`."""
        return y[BODY_STATE * k : BODY_STATE * (k + 1)]

    def link_state(self, y, k: int):
        """The own state of link `k`."""
        off = self._link_offsets()[k]
        return y[off : off + self.links[k].tether.state_size()]

    def assemble_state(self, body_states: Sequence[ArrayLike], free_positions=None):
        """Flat initial state from the body states, every tether straight between its
        end points (a free end starts at `free_positions[k]`, NED, for link `k`).

        **Arguments:**

        - `body_states`: one 13-entry state per body (see `canopy_initial_state`).
        - `free_positions`: dict link index -> initial position of its free end.

        **Returns:** the flat state `y0`.
        """
        bs = [jnp.asarray(b, dtype=float) for b in body_states]
        if len(bs) != len(self.bodies) or any(b.shape != (BODY_STATE,) for b in bs):
            raise ValueError(f"need {len(self.bodies)} body states of 13 entries")
        y_b = jnp.concatenate(bs) if bs else jnp.zeros(0)
        kin = [self._point_kinematics(b) for b in bs]
        parts = [y_b]
        free_positions = free_positions or {}
        for k, lk in enumerate(self.links):
            pa = self._end_state(lk.end_a, kin, free_positions.get(k))
            pb = self._end_state(lk.end_b, kin, free_positions.get(k))
            parts.append(lk.tether.initial_state(pa[0], pb[0], pa[1], pb[1]))
        return jnp.concatenate(parts)

    @staticmethod
    def _point_kinematics(yb):
        q = yb[3:7] / jnp.linalg.norm(yb[3:7])
        return yb[:3], quat_to_dcm(q), yb[7:10], yb[10:13]

    def _end_state(self, end, kin, free_pos):
        if not isinstance(end, FreeEnd):
            return self._end_kin(end, kin, jnp.float64)
        if free_pos is None:
            raise ValueError("a free tether end needs its initial position")
        return jnp.asarray(free_pos, dtype=float), jnp.zeros(3)

    # ------------------------------------------------------------------ stages
    def _body_stage(self, b: Body, yb, ctrl):
        pos, q, nu = yb[:3], yb[3:7], yb[7:13]
        v, w = nu[:3], nu[3:]
        qn = q / jnp.linalg.norm(q)
        R = quat_to_dcm(qn)
        h = -pos[2]
        W = self.wind.velocity(h)
        w_b = R.T @ W
        vel_ned = R @ v
        w_b_dot = -jnp.cross(w, w_b) + (R.T @ self.wind.gradient(h)) * (-vel_ned[2])
        rho = self.atmosphere.density(h)
        c = ctrl if b.controlled else jnp.zeros_like(ctrl)
        F_a, M_a = b.aero.wrench(v - w_b, w, rho, c[0], c[1])
        g_b = R.T @ jnp.stack([jnp.zeros_like(self.g), jnp.zeros_like(self.g), self.g])
        F_g = b.body.mass * g_b
        tau = jnp.concatenate([F_a + F_g, M_a + jnp.cross(b.body.r_c, F_g)])
        M_RB, Lam = b.body.matrix(), b.apparent_mass.matrix()
        rhs = kirchhoff_rhs(M_RB, Lam, nu, w_b, w_b_dot, tau)
        return dict(pos=pos, qn=qn, R=R, v=v, w=w, nu=nu, h=h, w_b=w_b, vel_ned=vel_ned,
                    rho=rho, ctrl=c, g_b=g_b, F_a=F_a, M_a=M_a, M=M_RB + Lam, rhs=rhs,
                    q_dot=quat_kinematics(q, w, self.k_stab))  # fmt: skip

    def _end_stage(self, end, bst):
        if isinstance(end, BodyPoint):
            s = bst[end.body]
            p = s["pos"] + s["R"] @ end.r
            return p, s["R"] @ (s["v"] + jnp.cross(s["w"], end.r))
        if isinstance(end, GroundPoint):
            return end.position, jnp.zeros_like(end.position)
        z = jnp.zeros(3, self.g.dtype)
        return z, z

    @staticmethod
    def _H(r):
        return jnp.concatenate([jnp.eye(3, dtype=r.dtype), -skew(r)], axis=1)

    def _load_stage(self, bst, forces):
        M = [s["M"] for s in bst]
        rhs = [s["rhs"] for s in bst]
        for lk, f in zip(self.links, forces, strict=True):
            for end, F, m in ((lk.end_a, f.F_a, f.mass_a), (lk.end_b, f.F_b, f.mass_b)):
                if not isinstance(end, BodyPoint):
                    continue
                k, s = end.body, bst[end.body]
                H = self._H(end.r)
                c = jnp.cross(s["w"], s["v"]) + jnp.cross(
                    s["w"], jnp.cross(s["w"], end.r)
                )
                rhs[k] = rhs[k] + H.T @ (s["R"].T @ F + m * (s["g_b"] - c))
                M[k] = M[k] + m * (H.T @ H)
        return M, rhs

    def _constraint_stage(self, bst, forces, M, rhs):
        rigid = [i for i, lk in enumerate(self.links) if lk.tether.is_constraint]
        nb, nr = len(self.bodies), len(rigid)
        dtype = self.g.dtype
        Gt = [jnp.zeros((6, nr), dtype) for _ in range(nb)]
        cterm = jnp.zeros(nr, dtype)
        for j, i in enumerate(rigid):
            lk, f = self.links[i], forces[i]
            for end, sign in ((lk.end_a, -1.0), (lk.end_b, 1.0)):
                if not isinstance(end, BodyPoint):
                    continue
                k, s = end.body, bst[end.body]
                b_k = s["R"].T @ f.e
                c = jnp.cross(s["w"], s["v"]) + jnp.cross(
                    s["w"], jnp.cross(s["w"], end.r)
                )
                Gt[k] = Gt[k].at[:, j].add(sign * (self._H(end.r).T @ b_k))
                cterm = cterm.at[j].add(sign * jnp.dot(b_k, c))
        Minv = [inv_spd6(M[k]) for k in range(nb)]
        sol = [_mm(Minv[k], jnp.concatenate([rhs[k][:, None], Gt[k]], axis=1))
               for k in range(nb)]  # fmt: skip
        if nr == 0:
            return [x[:, 0] for x in sol], jnp.zeros(0, dtype)
        S = sum(Gt[k].T @ sol[k][:, 1:] for k in range(nb))
        r = sum(Gt[k].T @ sol[k][:, 0] for k in range(nb)) + cterm
        r = r - jnp.stack([forces[i].constraint_rhs for i in rigid])
        T = jnp.linalg.solve(S, r)
        return [sol[k][:, 0] - sol[k][:, 1:] @ T for k in range(nb)], T

    def _controls(self, t, controls):
        if controls is None:
            return jnp.zeros(2, self.g.dtype)
        return jnp.asarray(controls(t), self.g.dtype)

    def _evaluate(self, t, y, controls, *, stiff: bool = True):
        """All stages at one instant; `stiff=False` leaves out the threads' tensions
        (`LumpedThread.nonstiff_forces`: the explicit term of the IMEX split)."""
        ctrl = self._controls(t, controls)
        bst = [self._body_stage(b, self.body_state(y, k), ctrl)
               for k, b in enumerate(self.bodies)]  # fmt: skip
        forces, lengths = [], []
        for k, lk in enumerate(self.links):
            pa, va = self._end_stage(lk.end_a, bst)
            pb, vb = self._end_stage(lk.end_b, bst)
            length = lk.length(t)
            lengths.append(length)
            ends = TetherEnds(pa, va, pb, vb)
            soft = not stiff and isinstance(lk.tether, LumpedThread)
            evaluate = lk.tether.nonstiff_forces if soft else lk.tether.evaluate
            forces.append(
                evaluate(self.link_state(y, k), ends, length, self.wind,
                         self.atmosphere, self.g)
            )  # fmt: skip
        M, rhs = self._load_stage(bst, forces)
        nu_dot, T_rigid = self._constraint_stage(bst, forces, M, rhs)
        return bst, forces, lengths, nu_dot, T_rigid

    # --------------------------------------------------------- AbstractSystem
    def vector_field(self, t, y, controls):
        return self._assemble_rate(self._evaluate(t, y, controls))

    def _assemble_rate(self, evaluated, *, stiff: bool = True):
        bst, forces, _, nu_dot, T_rigid = evaluated
        parts = []
        for s, nd in zip(bst, nu_dot, strict=True):
            # the body position rate `R v` is in the implicit part of the IMEX split
            pos_rate = s["vel_ned"] if stiff else jnp.zeros_like(s["vel_ned"])
            parts += [pos_rate, s["q_dot"], nd]
        j = 0
        for lk, f in zip(self.links, forces, strict=True):
            if lk.tether.is_constraint:
                parts.append(jnp.maximum(-T_rigid[j], 0.0)[None])
                j += 1
            else:
                parts.append(f.rate)
        return jnp.concatenate(parts) if parts else jnp.zeros(0, self.g.dtype)

    # ---------------------------------------------------- IMEX split (KenCarp)
    def vector_field_explicit(self, t, y, controls):
        """The non-stiff part of `vector_field` for an IMEX solver: everything except
        the threads' stiff term (`LumpedThread.stiff_forces`: node position rates and
        the accelerations from their segment tensions) and the body position rates.
        The bodies' whole dynamics (aerodynamics, gravity, the non-tension forces at
        their attachment points) stay here, as do the threads' drag and gravity.

        Evaluated directly (`LumpedThread.nonstiff_forces`; the body accelerations are
        linear in the tension forces, so leaving those out is exactly the
        difference); where a rigid link shares a body with a thread its constraint
        tension depends on the thread's, and the part is `vector_field -
        vector_field_implicit` instead.

        **Returns:** the rate, `vector_field_explicit + vector_field_implicit ==
        vector_field` (to rounding).
        """
        if self._rigid_with_thread():
            return self.vector_field(t, y, controls) - self.vector_field_implicit(
                t, y, controls
            )
        evaluated = self._evaluate(t, y, controls, stiff=False)
        return self._assemble_rate(evaluated, stiff=False)

    def _rigid_with_thread(self) -> bool:
        kinds = [lk.tether for lk in self.links]
        return any(k.is_constraint for k in kinds) and any(
            isinstance(k, LumpedThread) for k in kinds
        )

    def vector_field_implicit(self, t, y, controls):
        """The stiff part of `vector_field` for an IMEX solver (`diffrax.KenCarp4`):
        the tension forces of every `LumpedThread` (`LumpedThread.stiff_forces`) on
        its nodes and on the bodies it is attached to, with the kinematics they act
        through: node velocities as node position rates, the body position rates
        `R v`, and the bodies' `nu' = M^-1 H^T R^T F` (`M` with the lumped end masses,
        as in `vector_field`); zero for the quaternions and the other links. So the
        axial modes of the thread and of a light body on its end segment (the braking
        parachute) are implicit together. No aerodynamics, no constraint solve: the
        Newton iterations evaluate it.

        **Returns:** the rate, shape `(state_size,)`.
        """
        nb = len(self.bodies)
        kin = [self._point_kinematics(self.body_state(y, k)) for k in range(nb)]
        M = [b.body.matrix() + b.apparent_mass.matrix() for b in self.bodies]
        gen = [jnp.zeros(6, y.dtype) for _ in range(nb)]
        links = []
        for k, lk in enumerate(self.links):
            ys = self.link_state(y, k)
            if not isinstance(lk.tether, LumpedThread):
                links.append(jnp.zeros_like(ys))
                continue
            pa, va = self._end_kin(lk.end_a, kin, y.dtype)
            pb, vb = self._end_kin(lk.end_b, kin, y.dtype)
            length = lk.length(t)
            rate, F_a, F_b = lk.tether.stiff_forces(
                ys, TetherEnds(pa, va, pb, vb), length
            )
            links.append(rate)
            m_end = 0.5 * lk.tether.m_T0 * length.L / lk.tether.n_segments
            for end, F in ((lk.end_a, F_a), (lk.end_b, F_b)):
                if isinstance(end, BodyPoint):
                    H, R = self._H(end.r), kin[end.body][1]
                    gen[end.body] = gen[end.body] + H.T @ (R.T @ F)
                    M[end.body] = M[end.body] + m_end * (H.T @ H)
        parts = []
        for k in range(nb):
            _, R, v, _ = kin[k]
            nu_dot = _mv(inv_spd6(M[k]), gen[k])
            parts += [R @ v, jnp.zeros(4, y.dtype), nu_dot]
        return jnp.concatenate(parts + links)

    @staticmethod
    def _end_kin(end, kin, dtype):
        if isinstance(end, BodyPoint):
            pos, R, v, w = kin[end.body]
            return pos + R @ end.r, R @ (v + jnp.cross(w, end.r))
        if isinstance(end, GroundPoint):
            return end.position, jnp.zeros_like(end.position)
        z = jnp.zeros(3, dtype)
        return z, z

    def outputs(self, t, y, controls) -> dict[str, Array]:
        """Derived outputs at one instant.

        **Returns:** per body (names with the body's prefix): `position_ned`,
        `altitude`, `velocity_ned`, `v_body`, `omega_body`, `quat`, `euler321`,
        `seed_angles` (theta, gamma, phi), `alpha1`, `beta1` (the paper's flow angles at
        the centre of pressure; for the braking parachute `bp.alpha1` is the paper's
        alpha_3), `sideslip`, `airspeed`, `accel_body`, `specific_force_body`,
        `omega_dot_body`, `aero_force_body`; per link (with its prefix):
        `tension_a`, `tension_b` (N, at each end), `end_a_ned`, `end_b_ned`,
        `length` (unstretched, m); a rigid link adds `slack` (the solved tension is
        negative) and `slack_impulse`; a thread adds `nodes_ned` (N + 1, 3) and
        `tension` per segment; every link adds `reel_speed` (`L'`, m/s, its
        winches' reel-out speed; the first link's is also `reel_speed`, what the
        `reel_speed` channel kind reads). `tether_force` and `tether_force_b` are the
        first link's tensions at its ends a and b (what a load cell there reads: the
        `tether_force` channel kind reads end a, `output:tether_force_b` end b).
        Also `delta`, `delta_delta`.
        """
        bst, forces, lengths, nu_dot, T_rigid = self._evaluate(t, y, controls)
        out: dict[str, Array] = {}
        for b, s, nd in zip(self.bodies, bst, nu_dot, strict=True):
            out.update(self._body_outputs(b, s, nd))
        j = 0
        for k, (lk, f, ln) in enumerate(zip(self.links, forces, lengths, strict=True)):
            p = lk.prefix
            pa, _ = self._end_stage(lk.end_a, bst)
            pb, _ = self._end_stage(lk.end_b, bst)
            ys = self.link_state(y, k)
            if isinstance(lk.tether, LumpedThread):
                X, _ = lk.tether.nodes(ys, TetherEnds(pa, pa, pb, pb))
                pa, pb = X[0], X[-1]
                out[p + "nodes_ned"] = X
                out[p + "tension"] = f.extra["tension"]
            out[p + "end_a_ned"], out[p + "end_b_ned"] = pa, pb
            out[p + "length"] = ln.L
            out[p + "reel_speed"] = ln.L_dot  # winch reel-out speed (ground-kite)
            if lk.tether.is_constraint:
                out[p + "tension_a"] = out[p + "tension_b"] = T_rigid[j]
                out[p + "slack"] = T_rigid[j] < 0
                out[p + "slack_impulse"] = ys[0]
                j += 1
            else:
                out[p + "tension_a"], out[p + "tension_b"] = f.tension_a, f.tension_b
        if self.links:  # the load-cell outputs the `tether_force` channel kinds read
            first = self.links[0].prefix
            out["tether_force"] = out[first + "tension_a"]
            out["tether_force_b"] = out[first + "tension_b"]
            out["reel_speed"] = out[first + "reel_speed"]  # the `reel_speed` kind
        ctrl = self._controls(t, controls)
        out["delta"], out["delta_delta"] = ctrl[0], ctrl[1]
        return out

    @staticmethod
    def _body_outputs(b: Body, s, nd):
        p, w, v = b.prefix, s["w"], s["v"]
        v_D = v - s["w_b"] + jnp.cross(w, b.aero.r_D)
        alpha1, beta1 = seed_angles(v_D)
        accel = nd[:3] + jnp.cross(w, v)
        qn = s["qn"]
        return {
            p + "position_ned": s["pos"], p + "altitude": s["h"],
            p + "velocity_ned": s["vel_ned"], p + "v_body": v, p + "omega_body": w,
            p + "quat": qn, p + "euler321": jnp.stack(euler321_from_quat(qn)),
            p + "seed_angles": jnp.stack(seed_angles_from_quat(qn)),
            p + "alpha1": alpha1, p + "beta1": beta1,
            p + "sideslip": smooth_sideslip(v_D),
            p + "airspeed": jnp.linalg.norm(v_D), p + "accel_body": accel,
            p + "specific_force_body": accel - s["g_b"], p + "omega_dot_body": nd[3:],
            p + "aero_force_body": s["F_a"],
        }  # fmt: skip

    def termination_height(self, t, y):
        if not self.bodies:
            return None
        return jnp.min(
            jnp.stack([-y[BODY_STATE * k + 2] for k in range(len(self.bodies))])
        )

    def parameter_ties(self) -> dict[str, dict[str, float]]:
        """Every body's apparent-mass preset ties ([`ApparentMass.ties`][]) under the
        body's prefix: an axisymmetric braking parachute's `bp.lambda_22 ->
        bp.lambda_22, bp.lambda_33`, `bp.lambda_55 -> bp.lambda_55, bp.lambda_66`,
        `bp.lambda_26 -> bp.lambda_26, -bp.lambda_35`."""
        out: dict[str, dict[str, float]] = {}
        for b in self.bodies:
            for d, t in b.apparent_mass.ties().items():
                out[b.prefix + d] = {b.prefix + n: float(c) for n, c in t.items()}
        return out

    def admissible(self) -> Array | None:
        """Every body physical (`body_admissible`: positive mass and inertia about
        its centre of mass, non-negative apparent-mass diagonals, a positive definite
        total mass matrix); `None` for a bare tether (traceable)."""
        if not self.bodies:
            return None
        oks = [body_admissible(b) for b in self.bodies]
        return jnp.all(jnp.stack(oks))

    def inadmissible_bodies(self) -> list[str]:
        """The prefixes (`""` for the main body, `"bp."`) of the bodies whose
        parameters are not physical (`body_admissible`; concrete values)."""
        return [b.prefix for b in self.bodies if not bool(body_admissible(b))]

    def parameter_refs(self) -> dict[str, ParamRef]:
        refs: dict[str, ParamRef] = {}
        for k, b in enumerate(self.bodies):

            def get(s, k=k):
                return s.bodies[k]

            p = b.prefix
            for n, r in b.body.parameter_refs(lambda s, get=get: get(s).body).items():
                refs[p + n] = r
            for n, r in b.apparent_mass.parameter_refs(
                lambda s, get=get: get(s).apparent_mass
            ).items():
                refs[p + n] = r
            refs.update(b.aero.parameter_refs(lambda s, get=get: get(s).aero, prefix=p))
        for k, lk in enumerate(self.links):
            refs.update(
                lk.tether.parameter_refs(lambda s, k=k: s.links[k].tether, lk.prefix)
            )
            for name, end in (("end_a", lk.end_a), ("end_b", lk.end_b)):
                if isinstance(end, GroundPoint):

                    def reel(s, k=k, name=name):
                        return getattr(s.links[k], name).reel

                    refs.update(end.reel.parameter_refs(reel, lk.prefix))
                    # the winch position (ground-kite): `tether.anchor_a[0..2]`
                    for j in range(3):
                        refs[f"{lk.prefix}anchor_{name[-1]}[{j}]"] = ParamRef(
                            lambda s, k=k, name=name: getattr(s.links[k], name).position,
                            (j,),
                        )
        refs.update(self.atmosphere.parameter_refs(lambda s: s.atmosphere, prefix=""))
        refs.update(self.wind.parameter_refs(lambda s: s.wind, prefix="wind."))
        refs["g"] = ParamRef(lambda s: s.g)
        return refs


def body_admissible(body: Body) -> Array:
    """Whether one body is physical (a scalar bool array, traceable): positive mass and
    principal moments of inertia about its centre of mass, non-negative
    apparent-mass diagonals and a positive definite total mass matrix
    `M_RB + Lambda` about its koush (the test of `CanopyPayload.admissible`)."""
    # A test, not a value: no tangents through the eigenvalues (whose derivative is
    # undefined at repeated ones).
    sg = jax.lax.stop_gradient
    M_RB, Lam = sg(body.body.matrix()), sg(body.apparent_mass.matrix())
    ok = (sg(body.body.mass) > 0) & jnp.all(jnp.diagonal(Lam) >= 0)
    ok = ok & (jnp.linalg.eigvalsh(sg(body.body.J_cm))[0] > 0)
    return ok & (jnp.linalg.eigvalsh(M_RB + Lam)[0] > 0)


# ------------------------------------------------------------- step budget
# Steps per unit of `span * rate` an explicit solver takes on a stiff thread, accepted
# and rejected together: Tsit5 on an undamped hanging chain (10 segments, EA = 2e5 N,
# 1 s) took 1788, 1712 and 2434 steps at rtol 1e-4, 1e-6, 1e-8 for span * rate = 1994,
# whatever the tolerance (the stability bound, not accuracy, sets the step).
_EXPLICIT_STABILITY = 1.15


class StepEstimate(NamedTuple):
    """How many steps an explicit solver needs for the threads of a system.

    - `steps`: the estimated number of steps over the span (stability-bound).
    - `rate`: the stiffest thread's spectral radius (1/s).
    - `link`: the prefix of that thread's link (`"tether."`).
    - `message`: one sentence saying so, with the `max_steps` to set and the
      alternative (an implicit-explicit solver).
    """

    steps: int
    rate: float
    link: str
    message: str


def _min_length(link: Link, t0: float, t1: float) -> float:
    """The shortest unstretched length of a link over `[t0, t1]` (33 samples: a
    winch reeling in shortens the segments and stiffens them)."""
    ts = np.linspace(t0, t1, 33)
    return float(min(float(link.length(float(t)).L) for t in ts))


def _round_up_125(x: float) -> int:
    """The smallest of 1, 2, 5 times a power of ten that is >= `x` (>= 1)."""
    e = 10 ** math.floor(math.log10(max(x, 1.0)))
    return int(next(m * e for m in (1, 2, 5, 10) if m * e >= x))


def explicit_steps_needed(system, t0, t1) -> StepEstimate | None:
    """Estimate the steps an explicit solver (the default Tsit5) needs to integrate
    the lumped-mass threads of a system from `t0` to `t1`.

    A taut thread's axial modes bound an explicit step to about `1.15 / rate`
    (measured with Tsit5, its rejected steps included), where
    `rate` is the stiffest thread's spectral radius
    ([`LumpedThread.stiffest_rate`][]: `2 sqrt(EA / m_T0) / l0` for a long undamped
    chain of segments `l0`, more with strong Kelvin-Voigt damping), at the shortest
    length a winch gives it over the span. The steps are then about
    `(t1 - t0) rate / 1.15`; a sharp wave (a release, a snap) may ask more for
    accuracy at tight tolerances, never much fewer.

    **Arguments:**

    - `system`: any system; only a [`TetheredBodies`][] with a `LumpedThread` gives
      an estimate.
    - `t0`, `t1`: the span (s; concrete).

    **Returns:** a [`StepEstimate`][] (`steps`, `rate`, `link`, `message`), or `None`
    when the system has no thread or its parameters are traced.
    """
    from ..physics._tether import LumpedThread

    links = getattr(system, "links", ())
    best = None
    try:
        span = abs(float(t1) - float(t0))
        for lk in links:
            if isinstance(lk.tether, LumpedThread):
                rate = lk.tether.stiffest_rate(_min_length(lk, float(t0), float(t1)))
                if best is None or rate > best[0]:
                    best = (rate, lk.prefix)
    except Exception:  # traced parameters or times: no estimate
        return None
    if best is None or best[0] <= 0.0:
        return None
    rate, prefix = best
    steps = max(1, math.ceil(span * rate / _EXPLICIT_STABILITY))
    suggest = _round_up_125(1.5 * steps)
    message = (
        f"the thread '{prefix.rstrip('.')}' (stiffest axial rate {rate:.3g} 1/s) "
        f"holds an explicit solver to about {steps:,} steps over {span:g} s: set "
        f"max_steps to {suggest:,} or more, or use an implicit-explicit solver "
        f"(solver=kj.imex_solver(), the thread's tensions implicit)"
    )
    return StepEstimate(steps, rate, prefix, message)
