"""IMEX integration of stiff tethered systems: a cheap Newton for diffrax's KenCarp.

`simulate(..., solver=kj.imex_solver())` integrates a system that splits its vector
field into a non-stiff and a stiff part (`vector_field_explicit` +
`vector_field_implicit`, e.g. `kj.TetheredBodies`: the threads' tensions and the
kinematics they act through implicit, the bodies' aerodynamics explicit) with a
diffrax KenCarp method on `MultiTerm(ODETerm(explicit), ODETerm(implicit))`.

The stage equations are solved by [`DenseChord`][]: the dense Jacobian of the stage
relation is formed once per step (at the second stage; diffrax passes the factorised
state on to the later stages, whose diagonal coefficient is the same), LU-factorised
once, and every iteration is one evaluation of the implicit part plus one pair of
triangular solves. diffrax's own `VeryChord` runs the same iteration but rejected more
than half of the wind-kite thread's steps, even in smooth flight (its convergence and
divergence tests, not tracked down further); `optx.Newton` converged but refactorised
every iteration (1.6-2.4x more CPU per run).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array

__all__ = ["DenseChord", "RosenbrockW", "imex_solver"]


def _lu(A):
    """LU factors of `A` and the row permutation (computed once per factorisation:
    `jax.scipy.linalg.lu_solve` turns the pivots into a permutation at every solve,
    which costs far more than the two triangular solves on XLA's CPU backend)."""
    lu, _, perm = jax.lax.linalg.lu(A)
    return lu, perm


def _lu_solve(lu, perm, b):
    x = jax.scipy.linalg.solve_triangular(lu, b[perm], lower=True, unit_diagonal=True)
    return jax.scipy.linalg.solve_triangular(lu, x, lower=False)


class _ChordState(eqx.Module):
    lu: Array
    perm: Array
    size: Array
    size_prev: Array
    step: Array
    ok: Array


def _flat(fn, args, struct):
    _, unravel = jax.flatten_util.ravel_pytree(struct)

    def flat(x):
        out, _ = fn(unravel(x), args)
        return jax.flatten_util.ravel_pytree(out)[0]

    return flat, unravel


class DenseChord(optx.AbstractRootFinder):
    """Chord (simplified Newton) iteration with one dense LU per step.

    **Arguments:**

    - `rtol`, `atol`: the iteration stops when the RMS of the update scaled by
      `atol + rtol |x|` is below `kappa` (after at least one iteration). Left at
      `None` they are filled in from the step-size controller's (diffrax's
      `with_stepsize_controller_tols`, as for its own root finders).
    - `kappa`: that threshold (default 0.05: the update is a twentieth of the local
      error tolerance).
    - `norm`: unused (kept for the optimistix interface).

    A step whose iteration grows (update size more than doubling from one
    iteration to the next while still above the tolerance) or does not converge in
    `root_find_max_steps` is reported as `nonlinear_divergence`: diffrax then
    rejects the step and shrinks it.
    """

    rtol: float
    atol: float
    kappa: float = 0.05
    norm: Callable = optx.rms_norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _ChordState:
        if "init_state" in options:
            return options["init_state"]
        x, _ = jax.flatten_util.ravel_pytree(y)
        flat, _ = _flat(fn, args, y)
        J = jax.jacfwd(flat)(x)
        lu, perm = _lu(J)
        inf = jnp.array(jnp.inf, x.dtype)
        return _ChordState(
            jax.lax.stop_gradient(lu), perm, inf, inf, jnp.array(0), jnp.array(True)
        )

    def step(self, fn, y, args, options, state: _ChordState, tags):
        x, unravel = jax.flatten_util.ravel_pytree(y)
        fx, aux = fn(y, args)
        r, _ = jax.flatten_util.ravel_pytree(fx)
        diff = _lu_solve(state.lu, state.perm, r)
        x_new = x - diff
        scale = self.atol + self.rtol * jnp.abs(x_new)
        size = jnp.sqrt(jnp.mean((diff / scale) ** 2))
        ok = state.ok & jnp.all(jnp.isfinite(x_new))
        new = _ChordState(state.lu, state.perm, size, state.size, state.step + 1, ok)
        return unravel(x_new), new, aux

    def terminate(self, fn, y, args, options, state: _ChordState, tags):
        converged = (state.step >= 1) & (state.size < self.kappa)
        grew = (state.step >= 2) & (state.size > 2.0 * state.size_prev)
        bad = jnp.invert(state.ok) | (grew & jnp.invert(converged))
        result = optx.RESULTS.where(
            bad, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful
        )
        return converged | bad, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


def imex_solver(
    order: int = 4, *, kappa: float = 0.05, max_iterations: int = 6
) -> diffrax.AbstractSolver:
    """A diffrax KenCarp IMEX solver with the [`DenseChord`][] stage solver.

    **Arguments:**

    - `order`: 3, 4 or 5 (`diffrax.KenCarp3/4/5`; default 4, see the README's tether
      section for the measurements behind it).
    - `kappa`: the chord iteration's stopping threshold (in units of the local error
      tolerance).
    - `max_iterations`: iterations per stage before the step is rejected.

    **Returns:** the solver, for `simulate(..., solver=...)` (which then integrates
    `MultiTerm(ODETerm(vector_field_explicit), ODETerm(vector_field_implicit))`).
    """
    cls = {3: diffrax.KenCarp3, 4: diffrax.KenCarp4, 5: diffrax.KenCarp5}.get(order)
    if cls is None:
        raise ValueError(f"imex_solver: order must be 3, 4 or 5, got {order!r}")
    chord = diffrax.with_stepsize_controller_tols(DenseChord)(kappa=kappa)
    return cls(root_finder=chord, root_find_max_steps=int(max_iterations))


# ------------------------------------------- linearly implicit W-method (kitefast)
# ROS34PW2 of J. Rang and L. Angermann, "New Rosenbrock W-methods of order 3 for
# partial differential algebraic equations of index 1", BIT 45 (2005) 761-787: four
# stages, order 3 for ANY matrix in place of the Jacobian (a W-method), embedded order
# 2, stiffly accurate. In the form (I - h gamma J) k_i = h f(y0 + sum_j a_ij k_j) +
# h J sum_j g_ij k_j, y1 = y0 + sum b_i k_i.
_W_GAMMA = 0.43586652150845900
_W_A = np.array(
    [
        [0.0, 0.0, 0.0, 0.0],
        [0.87173304301691801, 0.0, 0.0, 0.0],
        [0.84457060015369423, -0.11299064236484185, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ]
)
_W_G = np.array(
    [
        [_W_GAMMA, 0.0, 0.0, 0.0],
        [-0.87173304301691801, _W_GAMMA, 0.0, 0.0],
        [-0.90338057013044082, 0.054180672388095326, _W_GAMMA, 0.0],
        [0.24212380706095346, -1.2232505839045147, 0.54526025533510214, _W_GAMMA],
    ]
)
_W_B = np.array([0.24212380706095346, -1.2232505839045147, 1.54526025533510214, _W_GAMMA])
_W_BHAT = np.array([0.37810903145819369, -0.096042292212423178, 0.5, 0.21793326075422950])
# The transformed form (Hairer & Wanner IV.7): u_i = sum_j g_ij k_j,
# (I - gamma h J) u_i = gamma (h f(y0 + sum_j A'_ij u_j) + sum_j C'_ij u_j),
# y1 = y0 + sum m_j u_j; the matrix J appears only in W = I - gamma h J.
_W_GINV = np.linalg.inv(_W_G)
_W_AT = _W_A @ _W_GINV
_W_CT = np.diag(1.0 / np.diag(_W_G)) - _W_GINV
_W_M = _W_B @ _W_GINV
_W_E = (_W_B - _W_BHAT) @ _W_GINV
_W_C = _W_A.sum(axis=1)  # stage times
# gamma_i = sum_j g_ij: the weights of the time derivative in the stages
# (Hairer & Wanner IV.7.25, non-autonomous form).
_W_GI = _W_G.sum(axis=1)


def w_stages(field, t, dt, h, y, f0, solve_W, h2_ft=None):
    """The four stages of ROS34PW2 in the transformed form (Hairer & Wanner IV.7.25):
    `(y1, error estimate)`. `field(t, y)` is the vector field, `solve_W(r)` gives
    `W^-1 r` for `W = I - gamma h_W J`; `dt` is the step in the stage times, `h` the
    same step shaped to multiply the state (one trajectory: both the scalar step; a
    lock-step batch `(B,)` and `(1, B)`); `h2_ft`: `h^2 f_t` of a non-autonomous stiff
    part (Rosenbrock's `gamma_i h^2 f_t` term), or `None` (left out)."""
    us = []
    for i in range(4):
        f = f0
        if i > 0:
            yi = y + sum(float(_W_AT[i, j]) * us[j] for j in range(i))
            f = field(t + float(_W_C[i]) * dt, yi)
        rhs = h * f + sum(float(_W_CT[i, j]) * us[j] for j in range(i))
        if h2_ft is not None:
            rhs = rhs + float(_W_GI[i]) * h2_ft
        us.append(_W_GAMMA * solve_W(rhs))
    y1 = y + sum(float(_W_M[j]) * us[j] for j in range(4))
    return y1, sum(float(_W_E[j]) * us[j] for j in range(4))


class _WState(eqx.Module):
    f0: Array  # the vector field at the step's start (first same as last)
    J: Array  # the frozen Jacobian of the stiff part
    h_W: Array  # the step W was formed with: W = I - gamma h_W J
    lu: Array  # LU factors of W
    perm: Array  # and its row permutation
    age: Array  # accepted steps since J was formed


def _stiff_jacobian(terms, t, y, args):
    """The Jacobian of the stiff part: of `system.vector_field_implicit` where diffrax's
    `args` is `kj.simulate`'s `(system, controls)` with an IMEX split, else of the
    whole vector field."""
    system = args[0] if isinstance(args, tuple) and len(args) == 2 else None
    if hasattr(system, "vector_field_implicit"):
        return jax.jacfwd(lambda x: system.vector_field_implicit(t, x, args[1]))(y)
    return jax.jacfwd(lambda x: terms.vf(t, x, args))(y)


class RosenbrockW(diffrax.AbstractAdaptiveSolver):
    """A linearly implicit Rosenbrock W-method (ROS34PW2, Rang & Angermann 2005:
    order 3, embedded order 2, stiffly accurate) with a frozen Jacobian of the stiff
    part only: no Newton iteration, one LU-solve per stage.

    For `kj.simulate` of a system with an IMEX split (`TetheredBodies`), `J` is the
    Jacobian of `vector_field_implicit` (the threads' tensions and the kinematics they
    act through), taken from diffrax's `args` (`(system, controls)`, as `simulate`
    passes them); for any other system, of the whole vector field. A W-method keeps
    its order with any matrix in place of the Jacobian, which is what makes the reuse
    legitimate: `J` is re-formed every `refresh` accepted steps (or after a jump), and
    `W = I - gamma h_W J` is factorised again only when the step has moved more than
    `max_ratio` away from the `h_W` it was formed with (in between, the method runs
    with the matrix `J h_W / h`, still a W-method). Dense output: cubic Hermite
    through both ends (the end value's vector field is the next step's first stage).

    **Arguments:**

    - `refresh`: accepted steps between Jacobians (static, default 10).
    - `max_ratio`: largest `|h / h_W - 1|` before `W` is factorised again (static,
      default 0.25).

    Use it through `kj.simulate(..., solver=kj.RosenbrockW())`; the explicit
    solvers remain the default (README, tether section, for when it pays).
    """

    refresh: int = eqx.field(static=True, default=10)
    max_ratio: float = eqx.field(static=True, default=0.25)
    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation

    def order(self, terms):
        return 3

    def error_order(self, terms):
        return 3

    def init(self, terms, t0, t1, y0, args) -> _WState:
        f0 = terms.vf(t0, y0, args)
        n = y0.shape[0]
        J = jnp.zeros((n, n), y0.dtype)
        inf = jnp.array(jnp.inf, y0.dtype)
        lu, perm = _lu(jnp.eye(n, dtype=y0.dtype))
        return _WState(f0, J, inf, lu, perm, jnp.array(self.refresh))

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def _update(self, terms, t0, y0, args, h, state: _WState, made_jump):
        """Re-form `J` (stale or after a jump) and factorise `W` (step moved)."""
        stale = (state.age >= self.refresh) | made_jump
        moved = jnp.abs(h / state.h_W - 1.0) > self.max_ratio
        J, age = jax.lax.cond(
            stale,
            lambda: (_stiff_jacobian(terms, t0, y0, args), jnp.zeros_like(state.age)),
            lambda: (state.J, state.age),
        )
        eye = jnp.eye(y0.shape[0], dtype=y0.dtype)
        lu, perm, h_W = jax.lax.cond(
            stale | moved,
            lambda: (*_lu(eye - _W_GAMMA * h * J), h),
            lambda: (state.lu, state.perm, state.h_W),
        )
        return J, age, (jax.lax.stop_gradient(lu), perm), h_W

    def step(self, terms, t0, t1, y0, args, solver_state: _WState, made_jump):
        h = t1 - t0
        f0 = jax.lax.cond(
            made_jump, lambda: terms.vf(t0, y0, args), lambda: solver_state.f0
        )
        J, age, W_lu, h_W = self._update(terms, t0, y0, args, h, solver_state, made_jump)
        y1, y_error = w_stages(
            lambda t, y: terms.vf(t, y, args), t0, h, h, y0, f0,
            lambda r: _lu_solve(*W_lu, r),
        )  # fmt: skip
        f1 = terms.vf(t1, y1, args)
        dense_info = dict(y0=y0, y1=y1, k0=h * f0, k1=h * f1)
        ok = jnp.all(jnp.isfinite(y1))
        result = diffrax.RESULTS.where(
            ok, diffrax.RESULTS.successful, diffrax.RESULTS.nonlinear_divergence
        )
        state = _WState(f1, J, h_W, *W_lu, age + 1)
        return y1, y_error, dense_info, state, result
