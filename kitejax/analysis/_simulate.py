"""`simulate`: one integration entry point shared by every system.

Integrates `system.vector_field` with diffrax (adaptive Tsit5 by default, float64
tolerances), saves at requested times, ends the run at ground impact through a
differentiable `diffrax.Event` (root found by Newton, so d(t_impact)/d(theta) is exact),
and raises a [`SimulationError`][] naming the reason when the solve fails (max_steps
reached, a non-finite state, a failed implicit or event solve), as diffrax does.
`throw=False` returns the partial trajectory with `success=False` instead: ensembles,
Monte Carlo and sensitivities use it, so that one failing member under vmap is flagged
and the batch goes on.
"""

from __future__ import annotations

from typing import Any, Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax import lax
from jaxtyping import Array, Bool, Float

from ..systems._base import AbstractSystem
from ._adjoint import DiscreteAdjoint, discrete_solve
from ._interp_adjoint import InterpolatedAdjoint, interpolated_solve

__all__ = ["SimulationError", "Trajectory", "simulate"]


class SimulationError(RuntimeError):
    """A simulation that did not reach its end time (nor the ground): raised by
    [`simulate`][] unless `throw=False`. The message names the reason, the time
    reached and what to try. Attributes: `reason` (the diffrax result name, e.g.
    `"max_steps_reached"`), `t_end` (s), `num_steps`."""

    def __init__(self, message: str, reason: str, t_end: float, num_steps: int):
        super().__init__(message)
        self.reason = reason
        self.t_end = t_end
        self.num_steps = num_steps


# What to try, per diffrax result (the reason's own text comes from diffrax).
_HINTS = {
    "max_steps_reached": "raise max_steps or loosen rtol/atol; a stiff thread may need "
    "an implicit solver (kj.imex_solver(), kj.RosenbrockW())",
    "nonfinite": "the state or its derivative became NaN or inf: check the initial "
    "state and the parameters",
    "dt_min_reached": "the step size fell to its minimum: check the initial state and "
    "the parameters",
    "nonlinear_max_steps_reached": "the implicit solver's Newton iteration (or the "
    "ground-impact root find) did not converge: lower the step (rtol/atol) or use an "
    "explicit solver",
    "nonlinear_divergence": "the implicit solver's Newton iteration (or the "
    "ground-impact root find) diverged: lower the step (rtol/atol) or use an explicit "
    "solver",
}


def _reason_name(index: int) -> str:
    for name in diffrax.RESULTS._name_to_item:
        if diffrax.RESULTS._name_to_item[name]._value == index:
            return name
    return f"result {index}"


def _failure_message(
    index: int, t_end=None, t1=None, num_steps=None, budget: str | None = None
) -> str:
    name = _reason_name(index)
    text = diffrax.RESULTS._index_to_message[index].split("\n")[0].split(". ")[0]
    text = text.rstrip(".")
    where = "" if t_end is None else f" at t = {t_end:.6g} s (t1 = {t1:.6g} s)"
    steps = "" if num_steps is None else f" after {num_steps} steps"
    hint = budget if budget is not None else _HINTS.get(name)
    return (
        f"simulate failed{where}{steps}: {name}: {text}"
        + ("" if hint is None else f"; {hint}")
        + ". Pass throw=False to get the partial trajectory with success=False."
    )


def _step_budget(system, t0, t1, solver) -> str | None:
    """For a run out of steps with an explicit solver: how many steps the system's
    stiffest thread needs ([`explicit_steps_needed`][]), or None (no thread, an
    implicit solver, traced values)."""
    if solver is not None and not isinstance(solver, diffrax.AbstractERK):
        return None
    from ..systems._multibody import explicit_steps_needed

    est = explicit_steps_needed(system, t0, t1)
    return None if est is None else est.message


def failure_message(traj: Trajectory, system=None, t0=None, t1=None, solver=None):
    """Why a simulation run with `throw=False` failed, in the words
    [`SimulationError`][] uses (the reason, the time reached, the steps taken, what
    to try; for a run out of steps on a stiff thread, how many steps it needs), or
    None when it succeeded. Concrete values only.

    **Arguments:** the [`Trajectory`][]; the `system`, `t0`, `t1` and `solver` it was
    simulated with (for the step estimate; optional).
    """
    if bool(traj.success):
        return None
    i = int(traj.result._value)
    t_end, n = float(traj.t_end), int(traj.num_steps)
    budget = None
    if _reason_name(i) == "max_steps_reached" and system is not None and t0 is not None:
        budget = _step_budget(system, t0, t1, solver)
    t1 = t_end if t1 is None else float(t1)
    return _failure_message(i, t_end, t1, n, budget)


class Trajectory(eqx.Module):
    """Result of [`simulate`][].

    - `ts`: save times (s). After a ground impact, remaining save times hold `inf`
      and the states `inf` too (diffrax's convention); `valid` masks them.
    - `ys`: states, shape `(times, n)`.
    - `t_end`, `y_end`: time and state where integration stopped (the impact time and
      state if the ground was reached; differentiable in the parameters).
    - `impacted`: whether the run ended at ground impact.
    - `success`: whether the solver finished without error (NaN, max_steps, ...);
      only ever False with `simulate(..., throw=False)` (else the failure raises).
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
    throw: bool = True,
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
    - `throw`: raise when the solve fails (default, as diffrax). Called eagerly, the
      error is a [`SimulationError`][] naming the reason, the time reached and what to
      try; under `jax.jit`, `jax.grad` or `jax.vmap` it is equinox's runtime error
      with the reason (under vmap: raised if any member fails). `throw=False`
      returns the partial trajectory with `success=False` and the reason in `result`
      (what ensembles, Monte Carlo and sensitivities use, flagging failed members).

    **Returns:** a [`Trajectory`][]. Failures (`max_steps_reached`, `nonfinite`,
    `dt_min_reached`, a failed implicit or event solve) raise unless `throw=False`;
    reaching the ground is a success (`impacted`).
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
    traj = _simulate_jit(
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
    return _check(traj, t1, system, t0, solver) if throw else traj


def flagging(kwargs: dict, caller: str) -> dict:
    """`simulate` options of a batch (`kwargs`) with `throw=False`: a batch flags
    its failed members in `success` and goes on, so `throw` is not an option there."""
    if "throw" in kwargs:
        raise ValueError(
            f"{caller} does not take throw: it flags failed members in `success` "
            f"(read it) and goes on with the others"
        )
    return {**kwargs, "throw": False}


def _check(traj: Trajectory, t1, system=None, t0=None, solver=None) -> Trajectory:
    """Raise if `traj` failed: a `SimulationError` when the values are concrete (for a
    run out of steps on a stiff thread, with the steps it needs), an equinox runtime
    error (per-reason message) when traced (jit, grad, vmap)."""
    index = traj.result._value
    if isinstance(index, jax.core.Tracer) or isinstance(traj.success, jax.core.Tracer):
        messages = tuple(_failure_message(i) for i in range(len(diffrax.RESULTS)))
        # the flag and the reason carry no derivative: pass them through a float
        # stop_gradient, so that a custom adjoint's (float0) tangents of them never
        # reach the error check's batching primitive
        failed = lax.stop_gradient(jnp.invert(traj.success).astype(float)) > 0.5
        which = lax.stop_gradient(jnp.asarray(index).astype(float)).astype(int)
        return eqx.branched_error_if(traj, failed, which, messages)
    if not bool(traj.success):
        i = int(index)
        t_end, n = float(traj.t_end), int(traj.num_steps)
        raise SimulationError(
            failure_message(traj, system, t0, t1, solver), _reason_name(i), t_end, n
        )
    return traj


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
