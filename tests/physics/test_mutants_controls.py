"""Control schedules refuse an empty time table, also when built under `jit`.

Written to kill planted bugs the older tests missed: the shape check of traced times
(a schedule built inside `jit` or `vmap`) must refuse zero breakpoints, as the
concrete check does.
"""

import jax
import jax.numpy as jnp
import pytest

import kitejax as kj


def test_empty_schedule_is_refused_concrete_and_traced():
    with pytest.raises(ValueError, match="at least one time"):
        kj.ControlSchedule(jnp.zeros(0), jnp.zeros(0))

    @jax.jit
    def build(ts, d):
        return kj.ControlSchedule(ts, d).ts

    with pytest.raises(ValueError, match="at least one time"):
        build(jnp.zeros(0), jnp.zeros(0))
    assert build(jnp.array([0.0, 1.0]), jnp.array([0.1, 0.2])).shape == (2,)
