"""Small-vector helpers whose reverse-mode transposes are single kernels on XLA:CPU.

`v[0], v[1], v[2]` are three slices whose transposes are three pads (and the adds that
sum them), each a kernel of its own in every reverse-mode step; `lax.unstack` is one
operation whose transpose is one concatenation. The arithmetic is that of
`jnp.cross` and plain indexing, operation for operation (same values, bit for bit).
"""

import jax.numpy as jnp
from jax import lax

from .._custom_types import Array, ArrayLike


def components(v: ArrayLike) -> tuple[Array, ...]:
    """The entries of a vector along its first axis (`tuple(v)`, as one operation)."""
    return tuple(lax.unstack(jnp.asarray(v), axis=0))


def cross3(a: ArrayLike, b: ArrayLike) -> Array:
    """`jnp.cross(a, b)` of two 3-vectors (the same formula)."""
    a0, a1, a2 = components(a)
    b0, b1, b2 = components(b)
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
