"""The structured linear algebra of the lock-step W-method (`_lockstep_w.py`). A
sparsity pattern of the stiff part's Jacobian, found once on the host from a concrete
member, gives

1. a column colouring, so that `J` comes from one `jvp` per colour instead of one per
   state (Curtis-Powell-Reid compression), and
2. a Schur reduction of `W = I - gamma h J` onto its non-trivial rows: a row of `J`
   with no non-zero (a quaternion: no stiff rate) or with one off-diagonal non-zero
   in another row's column (a thread node's position: its rate is its velocity)
   gives `u_s = r_s + gamma h J_sc u_c` directly, so only the remaining rows `R` need
   a dense inverse, of `W_RR + W_RS gamma h J_SR` (`|R|^3` instead of `n^3`).

For the wind kite with the 10-segment thread (80 states, 755 non-zeros in the
pattern): 25 colours instead of 80 tangents, and 41 of the 80 rows left, so the
inverse costs about an eighth and each solve about half of the dense ones. A pattern
entry missed by the probe changes only the W-method's matrix: a W-method keeps its
order with any matrix.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Structure",
    "compressed_jacobian",
    "factor",
    "probe_pattern",
    "solve",
    "stiff_structure",
    "structure_of_pattern",
]


class Structure:
    """Static description of the Jacobian's sparsity (hashable: a jit static).

    `pattern` `(n, n)` bool, `colour` `(n,)` column colours, `simple` the rows
    eliminated directly, `simple_col` their non-zero's column (-1: none), `rest`
    the other rows (the reduced system).
    """

    def __init__(self, pattern, colour, simple, simple_col):
        self.pattern = np.asarray(pattern, bool)
        n = self.pattern.shape[0]
        self.colour = np.asarray(colour, np.int32)
        self.n_colours = int(self.colour.max()) + 1 if self.colour.size else 0
        self.simple = np.asarray(simple, np.int32)
        self.simple_col = np.asarray(simple_col, np.int32)
        self.rest = np.setdiff1d(np.arange(n), self.simple).astype(np.int32)
        pos = {int(r): k for k, r in enumerate(self.rest)}
        # each simple row's column as an index into `rest` (0 where none: masked)
        self.col_in_rest = np.array(
            [pos.get(int(c), 0) for c in self.simple_col], np.int32
        )
        self.has_col = self.simple_col >= 0
        order = np.concatenate([self.rest, self.simple])
        self.unorder = np.argsort(order).astype(np.int32)

    def _key(self):
        return (self.pattern.tobytes(), self.colour.tobytes(), self.simple.tobytes(),
                self.simple_col.tobytes(), self.pattern.shape)  # fmt: skip

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, Structure) and self._key() == other._key()

    def __repr__(self):
        return (f"Structure(n={self.pattern.shape[0]}, nnz={int(self.pattern.sum())}, "
                f"colours={self.n_colours}, reduced={self.rest.size})")  # fmt: skip


def _greedy_colouring(pattern):
    """Columns sharing no non-zero row get the same colour (greedy, in order)."""
    n = pattern.shape[1]
    colour = np.zeros(n, np.int32)
    used = []  # rows covered by each colour
    for k in range(n):
        rows = pattern[:, k]
        for c, covered in enumerate(used):
            if not np.any(covered & rows):
                colour[k] = c
                covered |= rows
                break
        else:
            colour[k] = len(used)
            used.append(rows.copy())
    return colour


def structure_of_pattern(pattern, min_gain: float = 1.5) -> Structure | None:
    """The colouring and the directly eliminated rows of a Jacobian pattern, or
    `None` when they would save less than a factor `min_gain` of the dense work
    (`n^3` inverse and `n` tangents against `|R|^3` and the colours)."""
    pattern = np.asarray(pattern, bool)
    n = pattern.shape[0]
    nnz = pattern.sum(axis=1)
    col = np.where(nnz == 1, np.argmax(pattern, axis=1), -1)
    cand = (nnz == 0) | ((nnz == 1) & (col != np.arange(n)))
    # a simple row's column must be one of the reduced rows
    cand &= ~((col >= 0) & cand[np.maximum(col, 0)])
    simple = np.nonzero(cand)[0]
    colour = _greedy_colouring(pattern)
    n_red, n_col = n - simple.size, int(colour.max()) + 1 if n else 0
    if n**3 + n**2 * n < min_gain * (n_red**3 + n_col * n**2):
        return None
    return Structure(pattern, colour, simple, col[simple])


def probe_pattern(jac, y0, probes: int = 3):
    """The non-zero pattern of the Jacobians `jac(y)` (one member, concrete) at `y0`
    and at `probes - 1` nearby states (relative perturbations of 1e-7, seeded; far
    ones could slacken a thread, whose tension derivative is then exactly zero)."""
    y0 = np.asarray(y0)
    rng = np.random.default_rng(0)
    pattern = np.asarray(jac(jnp.asarray(y0))) != 0
    for _ in range(probes - 1):
        y = y0 + 1e-7 * (1.0 + np.abs(y0)) * rng.standard_normal(y0.shape)
        pattern |= np.asarray(jac(jnp.asarray(y))) != 0
    return pattern


def compressed_jacobian(f, y, structure: Structure):
    """The Jacobian of `f` at `y` (one member, `(n,)`) from one `jvp` per colour."""
    n = y.shape[0]
    seeds = jnp.asarray(np.eye(structure.n_colours)[structure.colour], y.dtype)

    def column_sum(s):
        return jax.jvp(f, (y,), (s,))[1]

    compressed = jax.vmap(column_sum, in_axes=1, out_axes=1)(seeds)  # (n, colours)
    J = compressed[:, structure.colour]
    return jnp.where(jnp.asarray(structure.pattern), J, jnp.zeros((n, n), y.dtype))


def factor(J, gh, structure: Structure, inverse):
    """The reduced factors of `W = I - gh J` for a batch `J (B, n, n)`, `gh (B,)`
    (`gamma h` per member; `inverse`: a batched dense inverse)."""
    st = structure
    R, S = jnp.asarray(st.rest), jnp.asarray(st.simple)
    J_R = J[:, R]
    J_RR, J_RS = J_R[:, :, R], J_R[:, :, S]
    rows = jnp.arange(st.simple.size)
    a_S = J[:, S][:, rows, jnp.asarray(np.maximum(st.simple_col, 0))]
    a_S = jnp.where(jnp.asarray(st.has_col)[None, :], a_S, 0.0)  # (B, |S|)
    E = jnp.asarray(np.eye(st.rest.size)[st.col_in_rest], J.dtype)  # (|S|, |R|)
    g = gh[:, None, None]
    eye = jnp.eye(st.rest.size, dtype=J.dtype)[None]
    W_red = eye - g * J_RR - g * g * ((J_RS * a_S[:, None, :]) @ E)
    return inverse(W_red), g * J_RS, (gh[:, None] * a_S).T


def solve(factors, r, structure: Structure):
    """`W^-1 r` for every member from `factor`'s factors; `r` `(n, B)`."""
    st = structure
    Winv_red, gJ_RS, ga_S = factors
    r_R, r_S = r[jnp.asarray(st.rest)], r[jnp.asarray(st.simple)]
    mv = lambda A, x: jnp.einsum("bij,jb->ib", A, x)  # noqa: E731
    u_R = mv(Winv_red, r_R + mv(gJ_RS, r_S))
    u_S = r_S + ga_S * u_R[jnp.asarray(st.col_in_rest)]
    return jnp.concatenate([u_R, u_S])[jnp.asarray(st.unorder)]


def stiff_structure(sysb, y0s, ctrl, controls_batched, t0):
    """The sparsity structure of the stiff part's Jacobian (`_lockstep_w_sparse`)
    probed on the first member, or `None` (dense) where it does not pay or the
    inputs are traced (inside `jit`, `jvp`: the probe needs concrete values)."""
    try:
        first = jax.tree_util.tree_map(
            lambda x: np.asarray(x[0]) if eqx.is_array(x) else x, sysb
        )
        if controls_batched:
            c0 = jax.tree_util.tree_map(
                lambda x: np.asarray(x[0]) if eqx.is_array(x) else x, ctrl
            )
        else:
            c0 = ctrl
        y0 = np.asarray(y0s[0])
        t = float(t0)
    except (TypeError, jax.errors.ConcretizationTypeError,
            jax.errors.TracerArrayConversionError):  # fmt: skip
        return None
    jac = lambda y: _stiff_jacobian_one(first, t, y, c0)  # noqa: E731
    return structure_of_pattern(probe_pattern(jac, y0))


@eqx.filter_jit
def _stiff_jacobian_one(system, t, y, controls):
    """The dense Jacobian of one member's stiff part (for the sparsity probe;
    compiled once per system structure)."""
    s = system.prepare()
    f = getattr(s, "vector_field_implicit", s.vector_field)
    return jax.jacfwd(lambda x: f(t, x, controls))(y)
