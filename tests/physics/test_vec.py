"""`kitejax.physics._vec`: the same values as `jnp.cross` and plain indexing, bit for
bit, and the same derivatives (against `jnp.cross`'s, and finite differences)."""

import jax
import jax.numpy as jnp
import numpy as np

from kitejax.physics._vec import components, cross3


def test_cross3_matches_jnp_cross_bitwise_and_gradients():
    # Both compiled (jnp.cross is jitted; XLA may contract a * b - c * d into a fused
    # multiply-add, so an op-by-op evaluation can differ in the last bit).
    cross_ref = jax.jit(jnp.cross)
    cross_new = jax.jit(cross3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a, b = (
            jnp.asarray(rng.normal(size=3) * 10.0 ** rng.uniform(-8, 8)) for _ in "ab"
        )
        np.testing.assert_array_equal(
            np.asarray(cross_new(a, b)), np.asarray(cross_ref(a, b))
        )
        ja = jax.jit(jax.jacrev(cross3, argnums=(0, 1)))(a, b)
        jr = jax.jit(jax.jacrev(jnp.cross, argnums=(0, 1)))(a, b)
        for x, y in zip(ja, jr, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # finite differences of a bilinear map are exact up to rounding
    a, b = jnp.array([0.3, -1.2, 2.0]), jnp.array([1.5, 0.2, -0.7])
    J = jax.jacfwd(cross3)(a, b)
    h = 1e-6
    fd = np.stack(
        [(cross3(a + h * e, b) - cross3(a - h * e, b)) / (2 * h) for e in jnp.eye(3)], 1
    )
    np.testing.assert_allclose(np.asarray(J), fd, rtol=0, atol=1e-9)


def test_components_equal_indexing_and_transpose():
    v = jnp.array([[1.0, -2.0], [3.5, 0.0], [-0.0, 7.25]])
    parts = components(v)
    assert len(parts) == 3
    for i, p in enumerate(parts):
        np.testing.assert_array_equal(np.asarray(p), np.asarray(v[i]))
    # the reverse-mode transpose puts each cotangent back in its row
    w = jnp.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    g = jax.grad(lambda v: sum(jnp.sum(w[i] * p) for i, p in enumerate(components(v))))(v)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
