"""`simulate`: one integration entry point shared by every system.

Integrates `system.vector_field` with diffrax (adaptive Tsit5 by default, float64
tolerances), saves at requested times, ends the run at ground impact through a
differentiable `diffrax.Event` (root found by Newton, so d(t_impact)/d(theta) is exact),
and reports a result status instead of raising (so one failing ensemble member under
vmap is flagged and the batch goes on).
"""

from __future__ import annotations

from typing import Any, Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float

from ..systems._base import AbstractSystem
from ._adjoint import DiscreteAdjoint, discrete_solve
from ._interp_adjoint import InterpolatedAdjoint, interpolated_solve

__all__ = ["Trajectory", "simulate"]


class Trajectory(eqx.Module):
    """Result of [`simulate`][].

    - `ts`: save times (s). After a ground impact, remaining save times hold `inf`
      and the states `inf` too (diffrax's convention); `valid` masks them.
    - `ys`: states, shape `(times, n)`.
    - `t_end`, `y_end`: time and state where integration stopped (the impact time and
      state if the ground was reached; differentiable in the parameters).
    - `impacted`: whether the run ended at ground impact.
    - `success`: whether the solver finished without error (NaN, max_steps, ...).
    - `result`: the diffrax result code (`diffrax.RESULTS`).
    - `num_steps`: accepted + rejected steps taken.
    """

    ts: Float[Array, " times"]
    ys: Float[Array, "times n"]
    t_end: Float[Array, ""]
    y_end: Float[Array, " n"]
    impacted: Bool[Array, ""]
    success: Bool[Array, ""]
    result: Any
    num_steps: Array

    @property
    def valid(self) -> Bool[Array, " times"]:
        return jnp.isfinite(self.ts)

    def outputs(self, system: AbstractSystem, controls=None) -> dict[str, Array]:
        """Derived outputs of `system` at every saved time (vmapped over times)."""
        ts = jnp.where(self.valid, self.ts, self.t_end)
        ys = jnp.where(self.valid[:, None], self.ys, self.ys[0][None, :])
        return jax.vmap(lambda t, y: system.outputs(t, y, controls))(ts, ys)


def _make_adjoint(adjoint):
    if isinstance(adjoint, (diffrax.AbstractAdjoint, InterpolatedAdjoint)):
        return adjoint
    if adjoint == "recursive":
        return diffrax.RecursiveCheckpointAdjoint()
    if adjoint == "forward":
        return diffrax.ForwardMode()
    if adjoint == "direct":
        return diffrax.DirectAdjoint()
    if adjoint == "discrete":
        return DiscreteAdjoint()
    if adjoint == "interpolated":
        return InterpolatedAdjoint()
    raise ValueError(
        f"adjoint must be 'recursive', 'forward', 'direct', 'discrete', "
        f"'interpolated', a kj.InterpolatedAdjoint or a diffrax adjoint, got {adjoint!r}"
    )


def simulate(
    system: AbstractSystem,
    y0: Float[Array, " n"],
    t0: float | Array,
    t1: float | Array,
    *,
    ts: Float[Array, " times"] | None = None,
    controls=None,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | Array = 1e-8,
    atol: float | Array = 1e-10,
    dt0: float | None = None,
    max_steps: int = 100_000,
    adjoint: Literal["recursive", "forward", "direct", "discrete", "interpolated"]
    | diffrax.AbstractAdjoint
    | InterpolatedAdjoint = "recursive",
    stop_at_ground: bool = True,
    jump_ts: Float[Array, " jumps"] | None = None,
) -> Trajectory:
    """Integrate a system from `y0` at `t0` to `t1`.

    **Arguments:**

    - `system`: any [`AbstractSystem`][].
    - `y0`: initial flat state (see `system.state_names()`).
    - `t0`, `t1`: start and end time (s).
    - `ts`: save times (default: 201 points from `t0` to `t1`).
    - `controls`: an `AbstractControl` (delta(t), deltaDelta(t)) or `None`.
    - `solver`: a diffrax solver (default `diffrax.Tsit5()`). An IMEX solver
      (`kj.imex_solver()`, diffrax's KenCarp3/4/5) integrates the system's split
      `vector_field_explicit` + `vector_field_implicit` (`TetheredBodies`: the
      threads' tensions implicit); use it when a stiff thread holds Tsit5's step to
      its axial modes (README, tether section).
    - `rtol`, `atol`: step-size controller tolerances (scalars; traced, so a new
      tolerance reuses the compiled solve).
    - `max_steps`: bound on steps (needed by reverse-mode checkpointing).
    - `adjoint`: `"recursive"` (reverse mode, default), `"forward"` (forward mode: use it
      for Jacobians with many residuals and few parameters, as in fits), `"direct"` or
      `"discrete"` (reverse mode by a hand-written discrete adjoint: keeps the state
      at every accepted step, `max_steps` states of memory, and sweeps back once over
      the accepted steps; the same gradient as `"recursive"`, faster; explicit
      Runge-Kutta solvers only; no derivatives with respect to the times), or
      `"interpolated"` / `kj.InterpolatedAdjoint(rtol=..., atol=...)` (a continuous
      adjoint integrated backward with its own adaptive steps on an interpolant of
      the stored forward: the continuous problem's gradient to its tolerance, 4e-7
      relative from `"discrete"` and 1.5-1.8x faster on the 60 s canopy run, pinned to
      one core; same limits as `"discrete"`).
    - `stop_at_ground`: end the run when `system.termination_height` crosses zero.
    - `jump_ts`: times of known discontinuities (control steps) for the controller.

    **Returns:** a [`Trajectory`][]; failures are reported in `success`/`result`,
    never raised (safe under `jax.vmap`).
    """
    y0 = jnp.asarray(y0)
    if ts is None:
        ts = jnp.linspace(t0, t1, 201)
    ts = jnp.asarray(ts, dtype=y0.dtype)
    # Times go in as arrays so that new t0/t1/dt0 values reuse the compiled solve.
    t0 = jnp.asarray(t0, dtype=y0.dtype)
    t1 = jnp.asarray(t1, dtype=y0.dtype)
    dt0 = None if dt0 is None else jnp.asarray(dt0, dtype=y0.dtype)
    rtol, atol = (
        _tolerance(v, name, y0.dtype) for v, name in ((rtol, "rtol"), (atol, "atol"))
    )
    jump_ts = None if jump_ts is None else jnp.asarray(jump_ts, dtype=y0.dtype)
    return _simulate_jit(
        system,
        y0,
        t0,
        t1,
        ts,
        controls,
        diffrax.Tsit5() if solver is None else solver,
        rtol,
        atol,
        dt0,
        max_steps,
        _make_adjoint(adjoint),
        stop_at_ground,
        jump_ts,
    )


def _tolerance(value, name, dtype):
    value = jnp.asarray(value, dtype=dtype)
    if value.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {value.shape}")
    return value


# The vector field and the event take the system through `args` (no closure over it),
# so every call with a new parameter set of the same structure hits one compilation.
def _field(t, y, args):
    system, controls = args
    return system.vector_field(t, y, controls)


def _field_explicit(t, y, args):
    system, controls = args
    return system.vector_field_explicit(t, y, controls)


def _field_implicit(t, y, args):
    system, controls = args
    return system.vector_field_implicit(t, y, controls)


def _is_imex(solver) -> bool:
    """Whether `solver` is an IMEX solver (`diffrax.KenCarp3/4/5`: a multi-tableau
    Runge-Kutta method), which `simulate` gives the terms
    `MultiTerm(ODETerm(vector_field_explicit), ODETerm(vector_field_implicit))`."""
    return isinstance(getattr(solver, "tableau", None), diffrax.MultiButcherTableau)


def _terms(system, solver):
    if not _is_imex(solver):
        return diffrax.ODETerm(_field)
    if not hasattr(system, "vector_field_implicit"):
        raise ValueError(
            f"solver {type(solver).__name__} is IMEX but {type(system).__name__} has "
            f"no vector_field_explicit/vector_field_implicit split"
        )
    return diffrax.MultiTerm(
        diffrax.ODETerm(_field_explicit), diffrax.ODETerm(_field_implicit)
    )


def _height(t, y, args, **kwargs):
    system, _ = args
    return system.termination_height(t, y)


@eqx.filter_jit
def _simulate_jit(
    system,
    y0,
    t0,
    t1,
    ts,
    controls,
    solver,
    rtol,
    atol,
    dt0,
    max_steps,
    adjoint,
    stop_at_ground,
    jump_ts,
):
    # Parameter-only work (mass matrices, their factors) once per solve: every step's
    # derivative is then taken with respect to those arrays (AbstractSystem.prepare).
    system = system.prepare()
    event = None
    if stop_at_ground and system.termination_height(t0, y0) is not None:
        event = diffrax.Event(_height, root_finder=optx.Newton(rtol=1e-10, atol=1e-10))

    if isinstance(adjoint, (DiscreteAdjoint, InterpolatedAdjoint)):
        return _simulate_discrete(
            system, y0, t0, t1, ts, controls, solver, rtol, atol, dt0, max_steps,
            event is not None, jump_ts, adjoint,
        )  # fmt: skip
    controller = diffrax.PIDController(rtol=rtol, atol=atol, jump_ts=jump_ts)
    saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)])
    sol = diffrax.diffeqsolve(
        _terms(system, solver),
        solver,
        t0,
        t1,
        dt0,
        y0,
        args=(system, controls),
        saveat=saveat,
        stepsize_controller=controller,
        adjoint=adjoint,
        event=event,
        max_steps=max_steps,
        throw=False,
    )
    impacted = sol.result == diffrax.RESULTS.event_occurred
    success = (sol.result == diffrax.RESULTS.successful) | impacted
    (ts_saved, t_last), (ys_saved, y_last) = sol.ts, sol.ys
    return Trajectory(
        ts=ts_saved,
        ys=ys_saved,
        t_end=t_last[-1],
        y_end=y_last[-1],
        impacted=impacted,
        success=success,
        result=sol.result,
        num_steps=sol.stats["num_steps"],
    )


def _simulate_discrete(system, y0, t0, t1, ts, controls, solver, *rest):
    *rest, adjoint = rest
    name = "interpolated" if isinstance(adjoint, InterpolatedAdjoint) else "discrete"
    if not isinstance(solver, diffrax.AbstractERK):
        raise ValueError(
            f'adjoint="{name}" needs an explicit Runge-Kutta solver, got {solver!r}'
        )
    if name == "interpolated":
        rest = (*rest, adjoint)
    solve = interpolated_solve if name == "interpolated" else discrete_solve
    ys, t_end, y_end, ts, impacted, result, num_steps = solve(
        ((system, controls), y0), t0, t1, ts, solver, *rest
    )
    return Trajectory(
        ts=ts,
        ys=ys,
        t_end=t_end,
        y_end=y_end,
        impacted=impacted,
        success=(result == diffrax.RESULTS.successful) | impacted,
        result=result,
        num_steps=num_steps,
    )
