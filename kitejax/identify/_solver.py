"""The solver loops of a fit and their convergence tests.

The optimistix solver (Levenberg-Marquardt or Gauss-Newton) is stepped interactively
(init/step), so that every iteration is logged, non-finite or diverging iterates stop
the fit with a clear message while the best iterate is kept, and convergence is
declared on relative cost change, parameter change and the (scale-free) gradient
together, or statistically on the Gauss-Newton decrement. An optax Adam loop serves
fits with very many parameters.

The best iterate of the running solver stage is kept host-side after every
improvement ([`best_iterate`][]): an interrupted fit (Ctrl-C between or during steps)
can still report it.

Every solver step is one model evaluation (simulation with its Jacobian); the step
memoises its accepted point, so the driver's evaluations at that point (convergence
tests, noise re-estimation) are free, and the solver state's static part is cached
by the problem's structure so that fits of the same structure share one compilation.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx


@dataclasses.dataclass(frozen=True)
class _Tolerances:
    """Convergence tests of one solver stage (see [`kitejax.fit`][]): relative cost
    change, largest change of a scaled parameter, gradient cosine and Gauss-Newton
    decrement (chi-square/2 units)."""

    cost_rtol: float
    step_tol: float
    grad_tol: float
    decrement_tol: float


class _Outcome(NamedTuple):
    """What a solver stage returns: the best iterate `theta` (scaled), the status
    (`"converged"`, `"max_steps"`, `"diverged"`, `"stalled"`) and its message, the
    iterations and model evaluations it took, and the last gradient cosine."""

    theta: Any
    status: str
    message: str
    iterations: int
    evaluations: int
    gradient_cosine: float


class BestIterate(NamedTuple):
    """The best iterate of the latest solver stage: the unknowns' `names` and
    physical `values`, the `cost` (0.5 chi-square with that stage's weights), the outer
    iteration (`-1`: a growing-horizon stage) and the solver iteration."""

    names: tuple[str, ...]
    values: np.ndarray
    cost: float
    outer: int
    iteration: int


_BEST: list = [None]  # the BestIterate of the latest stage


def best_iterate() -> BestIterate | None:
    """The best iterate of the latest solver stage (None before the first step)."""
    return _BEST[0]


def clear_best_iterate() -> None:
    _BEST[0] = None


def physical_host(problem, theta) -> np.ndarray:
    """`problem.physical(theta)` in numpy, on the host: no device work, so that it
    can run while the device is busy (a Ctrl-C during a long solver step)."""
    a, b = np.asarray(problem.tr_a), np.asarray(problem.tr_b)
    th = np.asarray(theta, dtype=float)
    out = np.empty(len(problem.unknowns))
    for i, u in enumerate(problem.unknowns):
        if u.transform == "log":
            out[i] = b[i] + a[i] * np.exp(th[i])
        elif u.transform == "upperlog":
            out[i] = b[i] - a[i] * np.exp(th[i])
        elif u.transform == "logistic":
            out[i] = b[i] + a[i] / (1.0 + np.exp(-th[i]))
        else:
            out[i] = a[i] * th[i]
    return out


def _note_best(lsq, theta, cost: float, outer: int, step: int) -> None:
    """Keep a new best iterate with its physical values (host-side numpy)."""
    problem = getattr(lsq, "problem", None)
    if problem is None:
        return
    values = physical_host(problem, theta)
    names = tuple(u.name for u in problem.unknowns)
    _BEST[0] = BestIterate(names, values, float(cost), int(outer), int(step))


_EVAL_MEMO: dict = {}


def _memo_key(fn, theta, weights):
    return (
        id(fn),
        np.asarray(theta).tobytes(),
        tuple(np.asarray(w).tobytes() for w in jax.tree_util.tree_leaves(weights)),
    )


def _evaluate_jit(fn, theta, weights):
    """(per-record predictions, weighted residuals, their Jacobian) at `theta`.

    Served by the solver step itself (one optimistix Levenberg-Marquardt step from a
    fresh state evaluates and linearises the problem at its start point): the driver
    then compiles the expensive simulation once, for `_solver_step`, instead of once
    more for a separate evaluation. Every solver step also memoises its accepted
    point, so the driver's convergence tests and noise re-estimation are free."""
    key = _memo_key(fn, theta, weights)
    if key not in _EVAL_MEMO:
        solver = _solver_for("lm")
        options = dict(jac="fwd")
        state = _init_state(solver, fn, jnp.asarray(theta), weights, options)
        _solver_step(solver, fn, jnp.asarray(theta), weights, options, state)
        if key not in _EVAL_MEMO:  # (theta is the accepted point of a first step)
            raise RuntimeError("internal: the evaluation step did not memoise theta")
    return _EVAL_MEMO[key][1]


def _residual_jit(fn, theta, weights):
    return _evaluate_jit(fn, theta, weights)[1]


def _jacobian_jit(fn, theta, weights):
    J = _evaluate_jit(fn, theta, weights)[2]
    if not isinstance(J, jax.Array):  # materialised on demand from the step's state
        J = _state_jacobian(J)
        key = _memo_key(fn, theta, weights)
        _EVAL_MEMO[key] = (fn, _EVAL_MEMO[key][1][:2] + (J,))
    return J


@eqx.filter_jit
def _state_jacobian(state):
    """The Jacobian at a step's accepted point, from its linearisation (separately
    compiled: materialising it inside every step would double the step's cost)."""
    return state.f_info.jac.as_matrix()


_N_MODEL_EVALUATIONS = [0]  # simulations with Jacobian (= compiled solver steps) run


def _solver_step(solver, fn, y, args, options, state):
    """One optimistix step; returns (y, state, cost) at the accepted point and memoises
    (predictions, residual, Jacobian) there."""
    y, state, cost, r, aux = _solver_step_compiled(solver, fn, y, args, options, state)
    _N_MODEL_EVALUATIONS[0] += 1
    _EVAL_MEMO.clear()
    _EVAL_MEMO[_memo_key(fn, y, args)] = (fn, (aux, r, state))
    return y, state, cost


@eqx.filter_jit
def _solver_step_compiled(solver, fn, y, args, options, state):
    y, state, _ = solver.step(fn, y, args, options, state, frozenset())
    r = state.f_info.residual
    return y, state, 0.5 * jnp.sum(r**2), r, state.aux


# The solver state's static part holds closure-converted jaxprs, compared by identity.
# A fresh `init` for every fit would therefore recompile `_solver_step` even for a fit of
# identical structure (a batch of noise realisations, a profile likelihood). The static
# part is cached by the problem's structure (treedef, which includes every static field,
# and the shapes/dtypes of all leaves) and reused.
_STATE_STATIC: dict = {}


def _init_state(solver, fn, y, args, options):
    leaves, treedef = jax.tree_util.tree_flatten((solver, fn, y, args))
    key = (
        treedef,
        tuple(
            (getattr(x, "shape", None), str(getattr(x, "dtype", type(x)))) for x in leaves
        ),
        tuple(sorted(options.items())),
    )
    if key in _STATE_STATIC:
        # The Gauss-Newton-family initial state depends on the start point only through
        # `y_eval` (everything else is zeros and the trust-region defaults); reusing it
        # also skips re-tracing the problem in `init`'s eval_shape.
        return eqx.tree_at(lambda s: s.y_eval, _STATE_STATIC[key], y)
    f_struct, aux_struct = jax.eval_shape(lambda: fn(y, args))
    state = solver.init(fn, y, args, options, f_struct, aux_struct, frozenset())
    _STATE_STATIC[key] = state
    return state


def _default_progress(msg: str) -> None:
    from .._stages import said

    said()
    print(msg, file=sys.stderr, flush=True)


def _cosine(J, r) -> float:
    """Largest |cos| between the residual and a Jacobian column (scale-free gradient)."""
    g = J.T @ r
    denom = np.linalg.norm(J, axis=0) * max(np.linalg.norm(r), 1e-300)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(denom > 0, np.abs(g) / denom, 0.0)
    return float(np.max(c)) if c.size else 0.0


def _decrement(J, r) -> float:
    """Cost decrease a full Gauss-Newton step would give: `0.5 |P_J r|^2`."""
    if J.shape[1] == 0:
        return 0.0
    norms = np.linalg.norm(J, axis=0)
    Jn = J / np.where(norms > 0, norms, 1.0)[None, :]
    U, sv, _ = np.linalg.svd(Jn, full_matrices=False)
    keep = sv > 1e-12 * max(sv[0], 1e-300)
    return float(0.5 * np.sum((U[:, keep].T @ r) ** 2))


# One solver instance per method: jit caches key on the solver's static fields, and a
# fresh instance per fit would recompile every step function. Built on first use, not
# at import: constructing them starts JAX's backend, and `jax.distributed.initialize`
# must run before that (multi-process Monte Carlo).
_SOLVERS: dict[str, Any] = {}


def _solver_for(method: str):
    if not _SOLVERS:
        _SOLVERS["lm"] = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)
        _SOLVERS["gn"] = optx.GaussNewton(rtol=1e-10, atol=1e-12)
    return _SOLVERS[method]


@dataclasses.dataclass
class _Loop:
    """The running state of one optimistix stage (host side): the best iterate so
    far, the last accepted point, consecutive rejections, counters."""

    lsq: Any
    w: Any
    tol: _Tolerances
    history: list[dict]
    best_theta: Any
    best_cost: float = math.inf
    prev_cost: float = math.inf
    prev_theta: np.ndarray | None = None
    rejections: int = 0
    n_eval: int = 0
    grad_cos: float = float("nan")
    checked: Any = None  # the best point whose decrement was last tested

    def outcome(self, theta, status: str, message: str, step: int) -> _Outcome:
        return _Outcome(theta, status, message, step, self.n_eval, self.grad_cos)

    def gradient_tests(self, th) -> tuple[float, float]:
        """(gradient cosine, Gauss-Newton decrement) at `th` (one Jacobian)."""
        J = np.asarray(_jacobian_jit(self.lsq, th, self.w))
        r = np.asarray(_residual_jit(self.lsq, th, self.w))
        self.n_eval += 2
        self.grad_cos = _cosine(J, r)
        return self.grad_cos, _decrement(J, r)

    def decrement_test(self, th) -> tuple[float, bool]:
        """(decrement, whether it is below `decrement_tol`) at `th`, recorded in the
        last history entry."""
        grad_cos, dec = self.gradient_tests(th)
        self.history[-1]["gradient_cosine"] = grad_cos
        self.history[-1]["decrement"] = dec
        return dec, dec < self.tol.decrement_tol


def run_optimistix(
    method,
    lsq,
    theta,
    w,
    max_steps,
    tol: _Tolerances,
    div,
    max_rej,
    history,
    outer,
    say,
    check_start=True,
) -> _Outcome:
    """Stage: step an optimistix least-squares solver from `theta`.

    **Arguments:**

    - `method`: `"lm"` or `"gn"`; `lsq`: the `_LSQFn`; `theta`: the scaled start;
      `w`: the weights (per record, per channel 1/sigma).
    - `max_steps`, `tol`: step limit and [`_Tolerances`][]; `div`: divergence factor;
      `max_rej`: consecutive rejections that stop the stage.
    - `history`: list the iterations are appended to; `outer`: the outer-iteration
      number recorded with them; `say`: progress callback.
    - `check_start`: test the decrement at the start point.

    **Returns:** an `_Outcome`.

    Besides the cost/step/gradient tests, the Gauss-Newton decrement (the cost decrease
    a full step would give) is tested at the start (`check_start`), after accepted
    steps with a small decrease, and at the best point when a step is first rejected:
    Levenberg-Marquardt steps that are rejected at a point that is already
    statistically converged are then not paid for."""
    solver = _solver_for(method)
    options = dict(jac="fwd")
    state = _init_state(solver, lsq, theta, w, options)
    y = theta
    loop = _Loop(lsq, w, tol, history, best_theta=theta, prev_theta=np.asarray(theta))
    t_iter = time.perf_counter()
    for step in range(max_steps + 1):
        y, state, cost = _solver_step(solver, lsq, y, w, options, state)
        loop.n_eval += 1
        cost = float(cost)
        accepted, dstep = _record_step(loop, state, y, cost, step, outer, t_iter)
        if accepted and math.isfinite(cost) and cost < loop.best_cost:
            loop.best_theta, loop.best_cost = y, cost
            _note_best(lsq, y, cost, outer, step)
        if accepted:  # (after keeping the best: a Ctrl-C at the line finds it)
            say(
                f"  outer {outer} iter {step:3d}  cost {cost:.8e}  step {dstep:.3e}"
                + ("" if step else "  (start)")
            )
        out = _early_decrement(loop, step, cost, accepted, check_start)
        out = out or _divergence(loop, step, cost, div)
        if out is not None:
            return out
        _count_rejection(loop, method, step, cost, accepted)
        if loop.rejections >= max_rej:
            return _stall(loop, step)
        if accepted and step:
            out = _converged_after_step(loop, y, step, cost, dstep, state)
            if out is not None:
                return out
        if accepted:
            loop.prev_cost = cost
            loop.prev_theta = np.asarray(y)
    return loop.outcome(
        loop.best_theta,
        "max_steps",
        f"reached max_steps={max_steps} without meeting the convergence tests",
        max_steps,
    )


def _record_step(loop: _Loop, state, y, cost, step, outer, t_iter):
    """Record one solver step in the history; returns (accepted, largest scaled
    step)."""
    accepted = int(state.num_steps_since_acceptance) == 0
    y_np = np.asarray(y)
    dstep = float(np.max(np.abs(y_np - loop.prev_theta))) if step else float("nan")
    if step == 0:
        # The first step only evaluates the start point.
        accepted = True
    elif accepted and dstep == 0.0:
        accepted = False  # a collapsed trust region: no progress
    loop.history.append(
        dict(
            outer=outer,
            step=step,
            cost=cost,
            accepted=accepted,
            step_norm=dstep,
            time=time.perf_counter() - t_iter,
        )
    )
    return accepted, dstep


def _early_decrement(loop: _Loop, step, cost, accepted, check_start):
    """Convergence test at the start point, and at the best point when a step is first
    rejected (before paying for more rejected steps); an `_Outcome` or None."""
    at_start = step == 0 and check_start and math.isfinite(cost)
    first_rejection = (
        not accepted and loop.rejections == 0 and loop.checked is not loop.best_theta
    )
    if not (at_start or first_rejection):
        return None
    loop.checked = loop.best_theta
    dec, ok = loop.decrement_test(loop.best_theta)
    if not ok:
        return None
    where = "the start" if step == 0 else f"iteration {step}"
    return loop.outcome(
        loop.best_theta,
        "converged",
        f"converged at {where}: a Gauss-Newton step would lower the cost "
        f"by {dec:.2e} (a step of {math.sqrt(2 * dec):.2g} standard errors)",
        step,
    )


def _divergence(loop: _Loop, step, cost, div):
    """A non-finite cost, or one above `div` times the best: an `_Outcome` or None."""
    nonfinite = not math.isfinite(cost)
    if not (nonfinite or (math.isfinite(loop.best_cost) and cost > div * loop.best_cost)):
        return None
    return loop.outcome(
        loop.best_theta,
        "diverged",
        f"the cost became {'non-finite' if nonfinite else f'{cost:.3e}'} "
        f"at iteration {step} (best {loop.best_cost:.6e}); stopped and kept the best "
        f"iterate",
        step,
    )


def _count_rejection(loop: _Loop, method, step, cost, accepted) -> None:
    if method == "gn" and step and cost > loop.prev_cost * (1 + 1e-12) and accepted:
        # Undamped Gauss-Newton increased the cost: count as a failed step.
        loop.rejections += 1
    elif not accepted:
        loop.rejections += 1
    else:
        loop.rejections = 0


def _stall(loop: _Loop, step) -> _Outcome:
    """After too many consecutive rejected steps: converged at the numerical floor of
    the cost, or stalled."""
    grad_cos, dec = loop.gradient_tests(loop.best_theta)
    # The cost of an adaptive ODE solution is not smooth below roughly rtol
    # relative: there the predicted decrease cannot be realised any more.
    if grad_cos < loop.tol.grad_tol or dec < 10 * loop.tol.decrement_tol:
        return loop.outcome(
            loop.best_theta,
            "converged",
            f"no further decrease after {step} iterations (the numerical "
            f"floor of the cost); the gradient cosine is {grad_cos:.2e} "
            f"and a Gauss-Newton step would lower the cost by {dec:.2e} "
            f"(a step of {math.sqrt(2 * dec):.2g} standard errors)",
            step,
        )
    return loop.outcome(
        loop.best_theta,
        "stalled",
        f"{loop.rejections} consecutive rejected steps at iteration {step} "
        f"(gradient cosine {grad_cos:.2e}); kept the best iterate",
        step,
    )


def _converged_after_step(loop: _Loop, y, step, cost, dstep, state):
    """Convergence tests after an accepted step: small relative cost change and step
    with a small gradient, or a small Gauss-Newton decrement; an `_Outcome` or None."""
    tol = loop.tol
    rel = (loop.prev_cost - cost) / max(abs(loop.prev_cost), 1e-300)
    small = abs(rel) < tol.cost_rtol and dstep < tol.step_tol
    # A small accepted decrease: test the Gauss-Newton decrement (one Jacobian).
    near = loop.prev_cost - cost < 10 * tol.decrement_tol
    if not (small or near or bool(state.terminate)):
        return None
    dec, ok = loop.decrement_test(y)
    loop.checked = y if y is loop.best_theta else loop.checked
    if ok:
        return loop.outcome(
            y,
            "converged",
            f"converged after {step} iterations: a Gauss-Newton step "
            f"would lower the cost by {dec:.2e} (a step of "
            f"{math.sqrt(2 * dec):.2g} standard errors)",
            step,
        )
    if (small or bool(state.terminate)) and loop.grad_cos < tol.grad_tol:
        return loop.outcome(
            loop.best_theta,
            "converged",
            f"converged after {step} iterations: relative cost change "
            f"{rel:.2e}, step {dstep:.2e}, gradient cosine {loop.grad_cos:.2e}",
            step,
        )
    return None


@eqx.filter_jit
def _adam_step(lsq, theta, w, opt_state, optimiser):
    def loss(th):
        r = lsq(th, w)[0]
        return 0.5 * jnp.sum(r**2)

    cost, g = jax.value_and_grad(loss)(theta)
    updates, opt_state = optimiser.update(g, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state, cost, g


def run_adam(
    lsq, theta, w, max_steps, lr, tol: _Tolerances, div, history, outer, say
) -> _Outcome:
    """Stage: optax Adam on the cost `0.5 |r|^2` (reverse-mode gradients).

    **Arguments:** `lsq` (an `_LSQFn` with a reverse-mode adjoint), the scaled start
    `theta`, weights `w`, `max_steps`, learning rate `lr`, [`_Tolerances`][] (only
    `cost_rtol` is used), divergence factor `div`, `history`, `outer`, `say` as for
    [`run_optimistix`][].

    **Returns:** an `_Outcome` (evaluations = gradient evaluations).
    """
    optimiser = optax.adam(lr)
    opt_state = optimiser.init(theta)
    best_theta, best_cost = theta, math.inf
    prev = math.inf
    grad_cos = float("nan")
    for step in range(max_steps):
        new_theta, opt_state, cost, g = _adam_step(lsq, theta, w, opt_state, optimiser)
        cost = float(cost)
        history.append(dict(outer=outer, step=step, cost=cost, accepted=True))
        if math.isfinite(cost) and cost < best_cost:
            best_theta, best_cost = theta, cost
            _note_best(lsq, theta, cost, outer, step)
        if step % 10 == 0:
            say(f"  outer {outer} adam {step:4d}  cost {cost:.8e}")
        if not math.isfinite(cost) or (
            math.isfinite(best_cost) and cost > div * best_cost
        ):
            msg = (
                f"the cost became {cost:.3e} at iteration {step} "
                f"(best {best_cost:.6e}); stopped and kept the best iterate"
            )
            return _Outcome(best_theta, "diverged", msg, step, step + 1, grad_cos)
        if step and abs(prev - cost) < tol.cost_rtol * abs(prev):
            msg = f"relative cost change below {tol.cost_rtol:g} after {step} steps"
            return _Outcome(best_theta, "converged", msg, step, step + 1, grad_cos)
        prev = cost
        theta = new_theta
    msg = f"reached max_steps={max_steps}"
    return _Outcome(best_theta, "max_steps", msg, max_steps, max_steps, grad_cos)
