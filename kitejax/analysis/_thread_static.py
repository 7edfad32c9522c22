"""Static equilibrium of bare lumped-mass threads: a catenary between two anchors (with
its drag in a steady wind), a cable hanging or towed from one anchor with a free end.

[`thread_equilibrium`][] finds the node positions at which every state node of every
`LumpedThread` of a [`TetheredBodies`][] system without bodies is at rest: weight,
segment tensions and the drag of the steady wind (at the nodes' zero velocity) in
balance. A cable towed at a steady speed `U` through still air is the same problem
seen from the cable: an anchor at rest in a wind of speed `U` against the towing
direction (`ConstantWind`). The result's `y` is a full state of the system with zero
node velocities, a start state for [`simulate`][].

Method: Levenberg-Marquardt on the node accelerations (m/s^2) with the Jacobian of
the system's own vector field (forward mode), from a start in which every segment is
taut (a slack segment carries no load and so no stiffness: a Newton step could not
move its nodes): a straight line for a free end, pointing down and leaning with the
wind; for two anchors, a parabola through them with its nodes at equal arc lengths,
stretched until every segment is longer than its unstretched length.

Systems with bodies are refused (trim them with `trim_tethered` and a rigid or elastic
link, then start a thread between the trimmed ends).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..physics._tether import LumpedThread, TetherEnds
from ..systems._multibody import FreeEnd, GroundPoint, TetheredBodies

__all__ = ["ThreadEquilibrium", "thread_equilibrium"]


class ThreadEquilibrium(NamedTuple):
    """Result of [`thread_equilibrium`][].

    - `y`: the system's full state at rest (node positions, zero node velocities).
    - `converged`: whether the largest node acceleration fell below `atol`, or a
      step moved no node by more than `xtol`.
    - `residual`: that largest node acceleration (m/s^2).
    - `iterations`: Levenberg-Marquardt iterations taken.
    - `tensions`: per link prefix, its segment tensions (N, from end a).
    - `nodes`: per link prefix, all its node positions, ends included (NED, m).
    """

    y: jnp.ndarray
    converged: bool
    residual: float
    iterations: int
    tensions: dict
    nodes: dict


# --------------------------------------------------------------------- the problem
def _check(system) -> None:
    if not isinstance(system, TetheredBodies):
        raise TypeError(
            "thread_equilibrium needs a TetheredBodies system, got "
            f"{type(system).__name__}"
        )
    if system.bodies:
        raise ValueError(
            f"thread_equilibrium solves bare threads; this system has "
            f"{len(system.bodies)} bodies (trim it with trim_tethered and a rigid or "
            f"elastic link, then start the thread between the trimmed ends)"
        )
    if not any(isinstance(lk.tether, LumpedThread) for lk in system.links):
        raise ValueError("thread_equilibrium: the system has no LumpedThread")


def _node_slices(system):
    """Per link, the slices of its node positions and velocities in the full state."""
    out = []
    for off, lk in zip(system._link_offsets(), system.links, strict=True):
        size = lk.tether.state_size()
        n3 = size // 2
        out.append((slice(off, off + n3), slice(off + n3, off + size)))
    return out


def _positions(system, y):
    return jnp.concatenate([y[p] for p, _ in _node_slices(system)])


def _with_positions(system, y, x):
    k = 0
    for p, v in _node_slices(system):
        n = p.stop - p.start
        y = y.at[p].set(x[k : k + n]).at[v].set(0.0)
        k += n
    return y


@eqx.filter_jit
def _residual(system, y, x, t):
    y = _with_positions(system, y, x)
    rate = system.vector_field(t, y, None)
    return jnp.concatenate([rate[v] for _, v in _node_slices(system)])


@eqx.filter_jit
def _jacobian(system, y, x, t):
    return jax.jacfwd(lambda z: _residual(system, y, z, t))(x)


# --------------------------------------------------------------------- the start
def _parabola_nodes(p_a, p_b, N, arc):
    """`N + 1` points at equal arc lengths on a parabola from `p_a` to `p_b` sagging
    downwards (+z) in the vertical plane of the chord, of total arc length `arc`."""
    chord = p_b - p_a
    c = np.linalg.norm(chord)
    down = np.array([0.0, 0.0, 1.0])
    sag_dir = down - chord * (chord @ down) / max(c * c, 1e-300)
    if np.linalg.norm(sag_dir) < 1e-9 * max(c, 1.0):  # vertical chord: any side
        sag_dir = np.array([1.0, 0.0, 0.0])
    sag_dir /= np.linalg.norm(sag_dir)
    s = np.linspace(0.0, 1.0, 4001)[:, None]

    def curve(f):
        return p_a + s * chord + f * 4 * s * (1 - s) * sag_dir

    def length(f):
        return np.sum(np.linalg.norm(np.diff(curve(f), axis=0), axis=1))

    lo, hi = 0.0, arc
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if length(mid) < arc else (lo, mid)
    pts = curve(hi)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    targets = np.linspace(0.0, cum[-1], N + 1)
    return np.stack([np.interp(targets, cum, pts[:, k]) for k in range(3)], 1)


def _two_anchor_start(p_a, p_b, N, L):
    """Nodes with every segment stretched (chord > l0) between two anchors."""
    l0 = L / N
    if np.linalg.norm(p_b - p_a) >= L * (1 + 1e-6):
        s = np.linspace(0.0, 1.0, N + 1)[:, None]
        return p_a + s * (p_b - p_a)
    stretch = 1e-4
    for _ in range(60):
        X = _parabola_nodes(p_a, p_b, N, L * (1 + stretch))
        seg = np.linalg.norm(np.diff(X, axis=0), axis=1)
        if np.min(seg) > l0 * (1 + 1e-6):
            return X
        stretch *= 2.0
    raise ValueError(
        "thread_equilibrium: could not start the thread taut between its ends"
    )


def _free_end_start(p_fixed, th, L, system, free_is_b):
    """A straight line from the fixed end, down and leaning with the wind there,
    stretched by twice what its weight and its drag would stretch it."""
    h = -float(p_fixed[2])
    w = np.asarray(system.wind.velocity(h))
    speed = float(np.linalg.norm(w))
    lean = w / speed * min(speed / 10.0, 2.0) if speed > 0 else np.zeros(3)
    d = np.array([0.0, 0.0, 1.0]) + lean
    d /= np.linalg.norm(d)
    rho = float(system.atmosphere.density(h))
    load = float(th.m_T0) * L * float(system.g)
    load += 0.5 * rho * float(th.d) * float(th.C_N) * speed**2 * L
    stretch = (2.0 * load + 20.0 * th.tension_width) / float(th.EA)
    s = np.linspace(0.0, 1.0, th.n_segments + 1)[:, None] * L * (1 + stretch)
    X = p_fixed + s * d
    return X if free_is_b else X[::-1]


def _start(system, t, guess):
    if guess is not None:
        y = jnp.asarray(guess, dtype=float)
        if y.shape != (system.state_size(),):
            raise ValueError(
                f"guess must be a full state of {system.state_size()} entries, got "
                f"shape {y.shape}"
            )
        return y
    parts = []
    for lk in system.links:
        th = lk.tether
        if not isinstance(th, LumpedThread):
            parts.append(jnp.asarray(th.initial_state(jnp.zeros(3), jnp.ones(3))))
            continue
        L = float(lk.length(t).L)
        ends = [lk.end_a, lk.end_b]
        if any(not isinstance(e, (GroundPoint, FreeEnd)) for e in ends):
            raise ValueError(f"link {lk.prefix!r}: ends must be ground points or free")
        N = th.n_segments
        if isinstance(lk.end_b, FreeEnd) or isinstance(lk.end_a, FreeEnd):
            fixed = lk.end_a if isinstance(lk.end_b, FreeEnd) else lk.end_b
            X = _free_end_start(np.asarray(fixed.position), th, L, system,
                                isinstance(lk.end_b, FreeEnd))  # fmt: skip
        else:
            X = _two_anchor_start(np.asarray(lk.end_a.position),
                                  np.asarray(lk.end_b.position), N, L)  # fmt: skip
        P = X[th._state_slice()]
        parts.append(jnp.concatenate([jnp.asarray(P).reshape(-1), jnp.zeros(P.size)]))
    return jnp.concatenate(parts)


# --------------------------------------------------------------------- the solve
def _lm_step(J, r, mu):
    JtJ = J.T @ J
    A = JtJ + mu * jnp.diag(jnp.diag(JtJ) + 1e-30)
    return jnp.linalg.solve(A, -(J.T @ r))


def _try(system, y, t, x, dx, cost):
    """The residual at `x + dx` and whether it lowers the cost."""
    r_new = _residual(system, y, x + dx, t)
    c_new = float(r_new @ r_new)
    return r_new, c_new, bool(np.isfinite(c_new) and c_new < cost)


def _iterate(system, y, t, x, r, cost, mu):
    """One iteration: the Newton step, halved up to 20 times until the squared
    residual falls; failing that, Levenberg-Marquardt steps of growing damping."""
    J = _jacobian(system, y, x, t)
    dx = jnp.linalg.solve(J, -r)
    if bool(jnp.all(jnp.isfinite(dx))):
        for _ in range(20):
            r_new, c_new, ok = _try(system, y, t, x, dx, cost)
            if ok:
                return x + dx, r_new, c_new, mu, float(jnp.max(jnp.abs(dx)))
            dx = 0.5 * dx
    for _ in range(30):
        dx = _lm_step(J, r, mu)
        r_new, c_new, ok = _try(system, y, t, x, dx, cost)
        if ok:
            return x + dx, r_new, c_new, max(mu / 5.0, 1e-12), float(jnp.max(jnp.abs(dx)))
        mu *= 4.0
    return x, r, cost, mu, 0.0


def _solve(system, y, t, atol, xtol, max_iter):
    """Iterate until the largest node acceleration is below `atol` or a step moves
    no node by more than `xtol` (m); `converged` is either."""
    x = _positions(system, y)
    r = _residual(system, y, x, t)
    cost, mu, it, step = float(r @ r), 1e-3, 0, np.inf
    while it < max_iter and float(jnp.max(jnp.abs(r))) >= atol and step > xtol:
        it += 1
        x, r, cost, mu, step = _iterate(system, y, t, x, r, cost, mu)
        if step == 0.0:
            break  # stalled: no step lowers the residual
    res = float(jnp.max(jnp.abs(r)))
    converged = res < atol or 0.0 < step <= xtol
    return _with_positions(system, y, x), res, it, converged


def _report(system, y, t):
    tensions, nodes = {}, {}
    for k, lk in enumerate(system.links):
        if not isinstance(lk.tether, LumpedThread):
            continue
        ys = system.link_state(y, k)
        pa, pb = (
            e.position if isinstance(e, GroundPoint) else jnp.zeros(3)
            for e in (lk.end_a, lk.end_b)
        )
        z = jnp.zeros(3)
        ends = TetherEnds(pa, z, pb, z)
        f = lk.tether.evaluate(ys, ends, lk.length(t), system.wind, system.atmosphere,
                               system.g)  # fmt: skip
        tensions[lk.prefix] = f.extra["tension"]
        nodes[lk.prefix] = f.extra["nodes_ned"]
    return tensions, nodes


def thread_equilibrium(
    system: TetheredBodies,
    *,
    t: float = 0.0,
    guess=None,
    atol: float = 1e-9,
    xtol: float = 1e-11,
    max_iter: int = 200,
) -> ThreadEquilibrium:
    """Static equilibrium of the lumped-mass threads of a system without bodies.

    **Arguments:**

    - `system`: a [`TetheredBodies`][] with no bodies and at least one
      `LumpedThread`, every end a `GroundPoint` or a `FreeEnd`.
    - `t`: the time (s) at which the winches' lengths and the wind are taken.
    - `guess`: a full state to start from (default: every segment taut; see the
      module docstring).
    - `atol`: convergence bound on the largest node acceleration (m/s^2).
    - `xtol`: or on the largest node displacement of an accepted step (m): a stiff
      thread's accelerations stop falling at rounding (`EA / (m l0)` times the
      position's last bit) before its nodes stop moving.
    - `max_iter`: Levenberg-Marquardt iterations at most.

    **Returns:** a [`ThreadEquilibrium`][] (`y`, `converged`, `residual`,
    `iterations`, `tensions`, `nodes`). Where the iteration stalls short of rest
    the result says so (`converged=False`, the `residual`); it is never raised. A
    winch moving at `t` enters through its strain rate (the Kelvin-Voigt term of
    the paid-out length): the state is then the quasi-static one of that instant.
    """
    _check(system)
    for name, v in (("atol", atol), ("xtol", xtol)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    y0 = _start(system, t, guess)
    y, res, it, ok = _solve(system, y0, jnp.asarray(t, dtype=float), atol, xtol,
                            int(max_iter))  # fmt: skip
    tensions, nodes = _report(system, y, t)
    return ThreadEquilibrium(y, bool(ok), res, it, tensions, nodes)
