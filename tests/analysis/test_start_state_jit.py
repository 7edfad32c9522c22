"""Start states built inside `jax.jit` and then batched: an XLA CPU miscompilation and
the places kitejax guards against it.

Found in the fit's jitted residual (tests/identify/test_problem_start_state.py): on jax
and jaxlib 0.10.2 (CPU, float64), a state vector written entry by entry from the jitted
function's input, with its attitude quaternion multiplied by a rotation computed from
the input, came out of the compiled program with a wrong, non-unit quaternion as soon
as the state was given a batch axis of size one (`y[None]`, a concatenation with an
empty array of further states, a broadcast to one member) and anything consumed it (a
vmapped solve, or just `+ 0.0`). The eager
computation is right. `jax.lax.optimization_barrier` on the state before it is batched
keeps XLA from fusing its computation with the batching; a barrier inside the vmapped
function (after the batching) does not help.

Paths that build a start state and solve from it in a vmapped batch:
- the fit's residual (`identify._problem._simulate_record`): barrier, tested in
  tests/identify/test_problem_start_state.py;
- `simulate_ensemble` given one start state for every member (broadcast to the batch,
  of one member: the size-1 axis of the reproducer): barrier, tested here under a
  caller's jit; a batch built member by member (`jax.vmap` of the construction) or of
  two or more copies did not show it;
- Monte Carlo (`run_montecarlo`): the members' start states are built in their own
  jitted program (`_prepare`) and handed to the ensemble as arrays (no fusion);
  tested in test_montecarlo_start_state.py, as are the local sensitivities, where the
  release is applied inside the vmapped Jacobian (each member built batched, no
  broadcast).
- `validate`/`predict`, make-drop's truth run and the descent predictions receive a
  concrete start state as an argument of their jitted solve (nothing to fuse); the
  first test below is the guard of the pattern itself.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj


def _cross(a, b):
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _qmul(p, q):
    w = p[0] * q[0] - jnp.dot(p[1:], q[1:])
    return jnp.concatenate([w[None], p[0] * q[1:] + q[0] * p[1:] + _cross(p[1:], q[1:])])


def _rotation(phi):
    t = jnp.sqrt(jnp.dot(phi, phi))
    return jnp.concatenate([jnp.cos(0.5 * t)[None], jnp.sin(0.5 * t) / t * phi])


Y0 = np.array([0.0, 0.0, -600.0, 0.7, 0.1, -0.7, -0.1, 3.2, 5.0, -1.4, 0.0, 0.0, 0.0])
Y0[3:7] /= np.linalg.norm(Y0[3:7])
X = jnp.array([1.0, 0.0, -0.10, -0.14])  # a position and a rotation vector (rad)


def _start(x):
    """The fit's start state in miniature: one entry set from the input, the
    attitude rotated by the input's rotation vector."""
    y = jnp.asarray(Y0).at[0].set(x[0])
    return y.at[3:7].set(_qmul(y[3:7], _rotation(x[1:])))


def _want():
    return np.asarray(_start(X))  # eager, op by op


@pytest.mark.xfail(
    reason="XLA CPU miscompiles this on jax/jaxlib 0.10.2 (wrong, non-unit quaternion); "
    "an XPASS means the installed JAX no longer does",
    strict=False,
)
def test_minimal_reproducer_without_barrier():
    got = np.asarray(jax.jit(lambda x: _start(x)[None] + 0.0)(X))[0]
    np.testing.assert_allclose(got, _want(), rtol=0, atol=1e-14)


def test_barrier_before_batching_gives_the_eager_start_state():
    want = _want()
    assert abs(np.linalg.norm(want[3:7]) - 1.0) < 1e-15
    bar = jax.lax.optimization_barrier
    got = np.asarray(jax.jit(lambda x: bar(_start(x))[None] + 0.0)(X))[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    # and in front of a vmapped loop, as a batched solve has
    body = jax.vmap(lambda y: jax.lax.fori_loop(0, 3, lambda i, y: y + 0 * jnp.sin(y), y))
    got = np.asarray(jax.jit(lambda x: body(bar(_start(x))[None]))(X))[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)


class _Still(kj.AbstractSystem):
    """13 states that do not move (dy/dt = 0): the solve must return its start."""

    c: jax.Array

    def state_names(self):
        return tuple(f"y{i}" for i in range(13))

    def vector_field(self, t, y, controls):
        return 0.0 * self.c * y

    def outputs(self, t, y, controls):
        return {"y": y}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {"c": kj.ParamRef(lambda s: s.c)}


@pytest.mark.parametrize("members", [1, 2])
def test_ensemble_from_one_start_state_built_under_jit(members):
    # one start state for every member: broadcast to (members, n); with one member
    # that is the size-1 batch axis of the reproducer
    c = jnp.arange(1.0, members + 1.0)[:, None]
    sysb = kj.batch_parameters(_Still(c=jnp.array(1.0)), ["c"], c)
    ts = jnp.linspace(0.0, 1.0, 3)

    @jax.jit
    def first_states(x):
        return kj.simulate_ensemble(sysb, _start(x), 0.0, 1.0, ts=ts).ys[:, 0]

    got = np.asarray(first_states(X))
    np.testing.assert_allclose(got, np.stack([_want()] * members), rtol=0, atol=1e-14)
