"""Trim (equilibrium), linearisation and modes of any [`AbstractSystem`][].

The same three steps serve the 6-DOF canopy, the planar parachute-load system and the
multi-body systems built later:

1. [`trim`][]: solve for a steady state with optimistix (Levenberg-Marquardt on the
   residual below, so that redundant or rank-deficient conditions are handled).
2. [`linearise`][]: `A = dF/dx` (and `B = dF/du` for the control values) with
   `jax.jacfwd` at the trim, on a *reduced* state `x`.
3. [`modes`][]: eigenvalues, damping ratio, natural frequency, period, time to half
   or double amplitude, and mode shapes (eigenvectors) with the reduced state names.

**Reduced state.** Ignorable states (positions in NED: the dynamics do not depend on
them, except through altitude-dependent density and wind, which are frozen at the trim
altitude) are dropped. Each unit quaternion `q` is replaced by a 3-parameter attitude
perturbation `dtheta` (body axes) with `q = q* ⊗ exp(dtheta / 2)`, so that the Jacobian
has no spurious mode along the quaternion norm. The perturbation obeys, to first order,
`dq' = q*^-1 ⊗ q' - q*^-1 ⊗ q*' ⊗ dq` with `dtheta = 2 vec(dq)`, which is exact for
steady turns too (`q*' != 0`).

**Trim conditions.** All non-ignorable, non-quaternion states are steady (`f_i = 0`)
and, for each quaternion, the direction of gravity in body axes `R(q)^T e_z` is steady
(the body may turn steadily about the vertical: a straight glide or a steady spiral).
The heading itself is left free by the dynamics; it is fixed at that of the guess by
one extra residual (no rotation about the vertical). Trim is meaningful in still air or
uniform wind for straight flight; a steady turn is steady relative to the air only, so
compute turning trims without wind.

**Layout.** By default the layout is read from `system.state_names()`: four consecutive
names starting with `q0`, `q1`, `q2`, `q3` are a quaternion; names starting with `x_N`,
`y_E`, `z_D` are ignorable positions. Pass a [`StateLayout`][] to override.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ..physics._frames import quat_conjugate, quat_multiply, quat_to_dcm
from ..systems._base import AbstractSystem

__all__ = [
    "Equilibrium",
    "Linearisation",
    "Mode",
    "StateLayout",
    "linearise",
    "mode_table",
    "modes",
    "state_layout",
    "trim",
]

_POSITION_PREFIXES = ("x_N", "y_E", "z_D")


class StateLayout(NamedTuple):
    """Which entries of a flat state are quaternions and which are ignorable.

    - `quaternions`: start index of each unit quaternion (4 entries, scalar first).
    - `ignorable`: indices of states the dynamics do not depend on (positions).
    """

    quaternions: tuple[int, ...] = ()
    ignorable: tuple[int, ...] = ()


def state_layout(system: AbstractSystem) -> StateLayout:
    """The default [`StateLayout`][] of a system, from its state names."""
    names = [n.split()[0] if n.split() else n for n in system.state_names()]
    quats = []
    k = 0
    while k < len(names):
        if names[k : k + 4] == ["q0", "q1", "q2", "q3"]:
            quats.append(k)
            k += 4
        else:
            k += 1
    ign = tuple(i for i, n in enumerate(names) if n.startswith(_POSITION_PREFIXES))
    return StateLayout(tuple(quats), ign)


def _exp_quat(dtheta):
    # exp(dtheta/2) as a unit quaternion, safe (finite gradient) at dtheta = 0.
    a2 = jnp.dot(dtheta, dtheta)
    safe = jnp.where(a2 > 1e-24, a2, 1.0)
    a = jnp.sqrt(safe)
    sinc = jnp.where(a2 > 1e-24, jnp.sin(0.5 * a) / a, 0.5 - a2 / 48.0)
    cos = jnp.where(a2 > 1e-24, jnp.cos(0.5 * a), 1.0 - a2 / 8.0)
    return jnp.concatenate([cos[None], sinc * dtheta])


class _Reduction(eqx.Module):
    """Map between the full state y and the reduced state x about a reference y*."""

    n: int = eqx.field(static=True)
    quats: tuple[int, ...] = eqx.field(static=True)
    plain: tuple[int, ...] = eqx.field(static=True)  # non-ignorable, non-quaternion

    @staticmethod
    def make(n, layout: StateLayout) -> _Reduction:
        qidx = {i for q in layout.quaternions for i in range(q, q + 4)}
        plain = tuple(
            i for i in range(n) if i not in qidx and i not in set(layout.ignorable)
        )
        return _Reduction(n, tuple(layout.quaternions), plain)

    @property
    def size(self) -> int:
        return len(self.plain) + 3 * len(self.quats)

    def names(self, state_names) -> tuple[str, ...]:
        out = [state_names[i] for i in self.plain]
        for k, _ in enumerate(self.quats):
            tag = "" if len(self.quats) == 1 else f"[{k}]"
            out += [f"dtheta_{a}{tag} (rad, body)" for a in "xyz"]
        return tuple(out)

    def to_full(self, x, y_ref):
        y = y_ref
        if self.plain:
            y = y.at[jnp.asarray(self.plain)].set(x[: len(self.plain)])
        off = len(self.plain)
        for k, q0 in enumerate(self.quats):
            dth = x[off + 3 * k : off + 3 * k + 3]
            y = y.at[q0 : q0 + 4].set(quat_multiply(y_ref[q0 : q0 + 4], _exp_quat(dth)))
        return y

    def from_full(self, y):
        parts = [y[jnp.asarray(self.plain)]] if self.plain else []
        parts += [jnp.zeros(3, y.dtype) for _ in self.quats]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), y.dtype)

    def reduced_rate(self, f_y, f_ref, y, y_ref):
        """dx/dt from the full rate `f_y` at `y` and `f_ref` at the reference."""
        parts = [f_y[jnp.asarray(self.plain)]] if self.plain else []
        for q0 in self.quats:
            qs = y_ref[q0 : q0 + 4]
            qsi = quat_conjugate(qs) / jnp.dot(qs, qs)
            dq = quat_multiply(qsi, y[q0 : q0 + 4])
            ddq = quat_multiply(qsi, f_y[q0 : q0 + 4]) - quat_multiply(
                quat_multiply(qsi, f_ref[q0 : q0 + 4]), dq
            )
            parts.append(2.0 * ddq[1:])
        return jnp.concatenate(parts)


def _gravity_dir(q):
    return quat_to_dcm(q / jnp.linalg.norm(q)).T @ jnp.array([0.0, 0.0, 1.0], q.dtype)


class Equilibrium(eqx.Module):
    """Result of [`trim`][].

    - `y`: the full trim state.
    - `residual`: the trim residual at `y` (all zero at an exact equilibrium).
    - `residual_norm`: its 2-norm.
    - `success`: whether the solver converged and the residual is small.
    - `num_steps`: solver iterations.
    """

    y: Float[Array, " n"]
    residual: Float[Array, " m"]
    residual_norm: Array
    success: Array
    num_steps: Array


@eqx.filter_jit
def _trim_solve(system, y_guess, controls, t, red, rtol, atol, max_steps):
    y_guess = jnp.asarray(y_guess, dtype=float)
    g_ref = [_gravity_dir(y_guess[q0 : q0 + 4]) for q0 in red.quats]

    def residual(x, args):
        y = red.to_full(x, y_guess)
        f = system.vector_field(t, y, controls)
        parts = [f[jnp.asarray(red.plain)]] if red.plain else []
        off = len(red.plain)
        for k, q0 in enumerate(red.quats):
            q = y[q0 : q0 + 4]
            # Rate of the gravity direction in body axes (steady attitude w.r.t. the
            # vertical) ...
            _, gdot = jax.jvp(_gravity_dir, (q,), (f[q0 : q0 + 4],))
            # ... and no rotation about the vertical relative to the guess (heading).
            head = jnp.dot(x[off + 3 * k : off + 3 * k + 3], g_ref[k])
            parts += [gdot, head[None]]
        return jnp.concatenate(parts)

    x0 = red.from_full(y_guess)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(residual, solver, x0, max_steps=max_steps, throw=False)
    y = red.to_full(sol.value, y_guess)
    r = residual(sol.value, None)
    return y, r, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


def trim(
    system: AbstractSystem,
    y_guess: Float[Array, " n"],
    *,
    controls=None,
    t: float = 0.0,
    layout: StateLayout | None = None,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    max_steps: int = 500,
    tol: float = 1e-7,
) -> Equilibrium:
    """Find a steady state (straight glide, steady descent or steady turn).

    **Arguments:**

    - `system`: any [`AbstractSystem`][].
    - `y_guess`: initial guess of the full state (its ignorable entries, e.g. the
      position, are kept: they set the altitude of the trim).
    - `controls`: constant controls during the trim (`AbstractControl` evaluated at
      `t`, or `None`).
    - `t`: time at which the controls are evaluated.
    - `layout`: a [`StateLayout`][] (default from the state names).
    - `rtol`, `atol`, `max_steps`: Levenberg-Marquardt options.
    - `tol`: residual norm accepted as an equilibrium (units of the state rates).

    **Returns:** an [`Equilibrium`][]; `success` is False if the solver did not
    converge or the residual norm exceeds `tol` (never raises for that).
    """
    y_guess = jnp.asarray(y_guess, dtype=float)
    layout = state_layout(system) if layout is None else layout
    red = _Reduction.make(y_guess.shape[0], layout)
    y, r, ok, steps = _trim_solve(
        system, y_guess, controls, jnp.asarray(t, float), red, rtol, atol, max_steps
    )
    rn = jnp.linalg.norm(r)
    return Equilibrium(
        y=y, residual=r, residual_norm=rn, success=ok & (rn < tol), num_steps=steps
    )


class Linearisation(eqx.Module):
    """Linear model `x' = A x + B u` about a reference state.

    - `A`: state matrix on the reduced state (see the module docstring).
    - `B`: control matrix (columns: the inexact array leaves of `controls`, flattened,
      e.g. `[delta, delta_delta]` for a `ConstantControl`), or `None`.
    - `names`: names of the reduced state entries.
    - `y_ref`: the full reference state.
    """

    A: Float[Array, "k k"]
    B: Float[Array, "k m"] | None
    names: tuple[str, ...] = eqx.field(static=True)
    y_ref: Float[Array, " n"]


@eqx.filter_jit
def _jacobians(system, y_ref, controls, t, red):
    f_ref = system.vector_field(t, y_ref, controls)

    def F(x, ctrl):
        y = red.to_full(x, y_ref)
        return red.reduced_rate(system.vector_field(t, y, ctrl), f_ref, y, y_ref)

    x0 = red.from_full(y_ref)
    A = jax.jacfwd(F, argnums=0)(x0, controls)
    if controls is None:
        return A, None
    leaves, rest = eqx.partition(controls, eqx.is_inexact_array)
    flat, unravel = jax.flatten_util.ravel_pytree(leaves)
    if flat.shape[0] == 0:
        return A, None

    def Fu(u):
        return F(x0, eqx.combine(unravel(u), rest))

    return A, jax.jacfwd(Fu)(flat)


def linearise(
    system: AbstractSystem,
    y_ref: Float[Array, " n"],
    *,
    controls=None,
    t: float = 0.0,
    layout: StateLayout | None = None,
) -> Linearisation:
    """Linearise `system` about `y_ref` (normally a trim from [`trim`][]).

    **Arguments:**

    - `system`, `controls`, `t`, `layout`: as for [`trim`][].
    - `y_ref`: the reference state.

    **Returns:** a [`Linearisation`][] (A by forward-mode `jax.jacfwd`).
    """
    y_ref = jnp.asarray(y_ref, dtype=float)
    layout = state_layout(system) if layout is None else layout
    red = _Reduction.make(y_ref.shape[0], layout)
    A, B = _jacobians(system, y_ref, controls, jnp.asarray(t, float), red)
    return Linearisation(A=A, B=B, names=red.names(system.state_names()), y_ref=y_ref)


class Mode(NamedTuple):
    """One eigenvalue of a linearisation with its derived quantities.

    - `eigenvalue`: complex (1/s, or 1/time unit of the system).
    - `natural_frequency`: `|lambda|`; `damping_ratio`: `-Re(lambda) / |lambda|`
      (1 for a stable real root, -1 for an unstable one, nan for a zero root).
    - `period`: `2 pi / |Im(lambda)|` (inf for a real root).
    - `time_to_half` / `time_to_double`: `ln 2 / |Re(lambda)|` for a decaying /
      growing mode (inf otherwise).
    - `shape`: eigenvector scaled so that its largest entry is 1 (real, positive).
    - `dominant`: names of the entries with magnitude > 0.3 in `shape`.
    - `oscillatory`: `Im(lambda) != 0` (only the member with `Im > 0` of a complex
      pair is listed by [`modes`][] unless `pairs=True`).
    """

    eigenvalue: complex
    natural_frequency: float
    damping_ratio: float
    period: float
    time_to_half: float
    time_to_double: float
    shape: np.ndarray
    dominant: tuple[str, ...]
    oscillatory: bool


def modes(
    lin: Linearisation, *, pairs: bool = False, zero_tol: float = 1e-9
) -> list[Mode]:
    """Eigen-analysis of a [`Linearisation`][].

    **Arguments:**

    - `lin`: the linearisation.
    - `pairs`: list both members of complex-conjugate pairs (default: the one with
      positive imaginary part).
    - `zero_tol`: eigenvalues with `|lambda|` below this (relative to the largest)
      count as zero (neutral modes, e.g. heading).

    **Returns:** a list of [`Mode`][], sorted by real part (least stable last).
    """
    A = np.asarray(lin.A, dtype=float)
    w, V = np.linalg.eig(A)
    scale = max(1.0, float(np.max(np.abs(w)))) if w.size else 1.0
    out = []
    for lam, vec in zip(w, V.T, strict=True):
        if abs(lam) < zero_tol * scale:
            lam = 0.0 + 0.0j
        im_tol = 1e-10 * scale
        oscillatory = abs(lam.imag) > im_tol
        if oscillatory and lam.imag < 0 and not pairs:
            continue
        if not oscillatory:
            lam = complex(lam.real, 0.0)
        k = int(np.argmax(np.abs(vec)))
        shape = vec / vec[k]
        if not oscillatory:
            shape = shape.real
        wn = abs(lam)
        re = lam.real
        zeta = -re / wn if wn > 0 else math.nan
        period = 2 * math.pi / abs(lam.imag) if oscillatory else math.inf
        t_half = math.log(2) / -re if re < 0 else math.inf
        t_double = math.log(2) / re if re > 0 else math.inf
        dom = tuple(n for n, s in zip(lin.names, shape, strict=True) if abs(s) > 0.3)
        out.append(
            Mode(
                complex(lam), wn, zeta, period, t_half, t_double, shape, dom, oscillatory
            )
        )
    out.sort(key=lambda m: (m.eigenvalue.real, m.eigenvalue.imag))
    return out


def mode_table(mode_list: list[Mode], *, time_unit: str = "s") -> str:
    """A fixed-width text table of modes (one line per real root or complex pair)."""
    head = (
        f"{'eigenvalue':>26} {'omega_n':>9} {'zeta':>8} {'period':>9} "
        f"{'t_half':>9} {'t_double':>9}  dominant states"
    )
    lines = [
        head,
        f"{'':>26} {'1/' + time_unit:>9} {'':>8} {time_unit:>9} "
        f"{time_unit:>9} {time_unit:>9}",
        "-" * len(head),
    ]

    def f(x):
        return f"{x:9.4g}" if math.isfinite(x) else f"{'-':>9}"

    for m in mode_list:
        lam = m.eigenvalue
        ev = (
            f"{lam.real:.5g} ± {abs(lam.imag):.5g}j"
            if m.oscillatory
            else f"{lam.real:.5g}"
        )
        zeta = (
            f"{m.damping_ratio:8.4f}" if math.isfinite(m.damping_ratio) else f"{'-':>8}"
        )
        names = ", ".join(n.split()[0] for n in m.dominant)
        lines.append(
            f"{ev:>26} {f(m.natural_frequency)} {zeta} {f(m.period)} "
            f"{f(m.time_to_half)} {f(m.time_to_double)}  {names}"
        )
    return "\n".join(lines)
