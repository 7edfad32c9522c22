"""Local sensitivities: derivatives of quantities of interest w.r.t. named inputs.

`d q / d theta` for the [`quantities`][] of one trajectory (landing point, time of
flight, mean descent rate, peak load, swing amplitude, ...) with respect to any system
parameters and release conditions, by automatic differentiation through the solve:

- forward mode (`jax.jacfwd` through `diffrax.ForwardMode`) when there are no more
  inputs than quantities, reverse mode (`jax.jacrev` through diffrax's
  checkpointed adjoint) otherwise (`mode="auto"`); both give the same Jacobian;
- the time of flight and the landing point are differentiated through the ground
  event: diffrax finds the event's root by Newton and differentiates it implicitly,
  so `d t_end / d theta = -(d h / d theta) / (d h / d t)` at impact (the older
  discrete-terminating events gave zero, diffrax #451);
- peaks use the smooth maximum of [`quantities`][] (`smooth=True`, log-sum-exp with
  temperature `smooth_rel |peak|`), so their derivatives exist and average the
  near-maximal saved points.

For a batch of input vectors the Jacobian is vmapped (one compilation; see
[`local_sensitivities`][]'s `values`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..systems._base import AbstractSystem
from ._quantities import quantities, quantity_names
from ._release import RELEASE_PREFIX, apply_release, check_release_names, release_values
from ._simulate import flagging, simulate

__all__ = ["LocalSensitivity", "local_sensitivities", "nominal_values", "tornado"]


@dataclasses.dataclass(frozen=True)
class LocalSensitivity:
    """Result of [`local_sensitivities`][].

    - `names`: the inputs; `quantities`: the quantities of interest (row order);
    - `values`: input values, `(p,)` or `(members, p)`;
    - `q`: quantity values, `(k,)` or `(members, k)` (smooth peaks);
    - `jacobian`: `d q / d theta`, `(k, p)` or `(members, k, p)`;
    - `mode`: `"forward"` or `"reverse"`; `success`: the solves succeeded.
    """

    names: tuple[str, ...]
    quantities: tuple[str, ...]
    values: np.ndarray
    q: np.ndarray
    jacobian: np.ndarray
    mode: str
    success: np.ndarray

    def scaled(self, scales) -> np.ndarray:
        """`jacobian * scales`: the change of each quantity for a change `scales[j]`
        of input `j` (e.g. half its range, or its standard deviation)."""
        return self.jacobian * np.asarray(scales, float)


def nominal_values(system: AbstractSystem, y0, names: Sequence[str]) -> np.ndarray:
    """The nominal values of named parameters and release conditions."""
    params = [n for n in names if not n.startswith(RELEASE_PREFIX)]
    release = [n for n in names if n.startswith(RELEASE_PREFIX)]
    pv = dict(zip(params, np.asarray(system.get_parameters(params)), strict=True))
    rv = dict(zip(release, np.asarray(release_values(system, y0, release)), strict=True))
    return np.array([pv[n] if n in pv else rv[n] for n in names], dtype=float)


def _qoi_function(system, y0, names, qnames, t0, t1, controls, smooth_rel, kw):
    params = tuple(n for n in names if not n.startswith(RELEASE_PREFIX))
    release = tuple(n for n in names if n.startswith(RELEASE_PREFIX))
    p_idx = jnp.array([names.index(n) for n in params], dtype=int)
    r_idx = jnp.array([names.index(n) for n in release], dtype=int)

    def f(theta):
        s = system.with_parameters(params, theta[p_idx])
        y = apply_release(s, y0, release, theta[r_idx])
        tr = simulate(s, y, t0, t1, controls=controls, **kw)
        q = quantities(s, tr, t0, controls, smooth=True, smooth_rel=smooth_rel)
        qv = jnp.stack([q[k] for k in qnames])
        return qv, (qv, tr.success)

    return f


@eqx.filter_jit
def _jacobians(system, y0, values, t0, t1, controls, kw, names, qnames, mode, smooth_rel):
    f = _qoi_function(system, y0, names, qnames, t0, t1, controls, smooth_rel, kw)
    jac = jax.jacfwd if mode == "forward" else jax.jacrev

    def one(theta):
        J, (q, ok) = jac(f, has_aux=True)(theta)
        return q, J, ok

    return jax.vmap(one)(values)


def local_sensitivities(
    system: AbstractSystem,
    y0,
    t0,
    t1,
    names: Sequence[str],
    *,
    values=None,
    quantities: Sequence[str] | None = None,
    controls=None,
    mode: Literal["auto", "forward", "reverse"] = "auto",
    smooth_rel: float = 1e-3,
    **simulate_kwargs,
) -> LocalSensitivity:
    """Jacobian of quantities of interest w.r.t. named inputs, by autodiff.

    **Arguments:**

    - `system`, `y0`: nominal system and initial state; `t0`, `t1`: the span.
    - `names`: system parameter names and/or release conditions (`release.*`).
    - `values`: where to differentiate: `(p,)` or a batch `(members, p)` (default:
      the nominal values, [`nominal_values`][]).
    - `quantities`: names from [`quantity_names`][] (default: all of them).
    - `controls`: shared controls.
    - `mode`: `"forward"`, `"reverse"`, or `"auto"` (forward when `p <= k`).
    - `smooth_rel`: relative temperature of the smooth peaks.
    - `simulate_kwargs`: options of [`simulate`][] (`ts`, `rtol`, `atol`, ...;
      `adjoint` is set by `mode`).

    **Returns:** a [`LocalSensitivity`][] (batched when `values` is 2-D).
    """
    names = tuple(names)
    params = [n for n in names if not n.startswith(RELEASE_PREFIX)]
    system._refs(params)
    check_release_names(system, [n for n in names if n.startswith(RELEASE_PREFIX)])
    qnames = tuple(quantity_names(system) if quantities is None else quantities)
    unknown = [q for q in qnames if q not in quantity_names(system)]
    if unknown:
        raise ValueError(f"unknown quantities {unknown}; known: "
                         f"{list(quantity_names(system))}")  # fmt: skip
    if mode == "auto":
        mode = "forward" if len(names) <= len(qnames) else "reverse"
    if mode not in ("forward", "reverse"):
        raise ValueError(f"mode must be 'auto', 'forward' or 'reverse', got {mode!r}")
    if values is None:
        values = nominal_values(system, y0, names)
    values = jnp.asarray(values, dtype=float)
    batched = values.ndim == 2
    vb = values if batched else values[None]
    if vb.shape[1] != len(names):
        raise ValueError(f"values must have {len(names)} columns for {list(names)}, "
                         f"got shape {values.shape}")  # fmt: skip
    kw = flagging(simulate_kwargs, "local_sensitivities")
    kw["adjoint"] = "forward" if mode == "forward" else "recursive"
    q, J, ok = _jacobians(system, jnp.asarray(y0, float), vb, jnp.asarray(t0, float),
                          jnp.asarray(t1, float), controls, kw, names, qnames, mode,
                          smooth_rel)  # fmt: skip
    q, J, ok = np.asarray(q), np.asarray(J), np.asarray(ok)
    if not batched:
        q, J, ok = q[0], J[0], ok[0]
    return LocalSensitivity(names, qnames, np.asarray(values), q, J, mode, ok)


def tornado(
    system: AbstractSystem,
    y0,
    t0,
    t1,
    names: Sequence[str],
    lows,
    highs,
    **run_kwargs,
) -> dict:
    """One-at-a-time swings: each input at its low and its high value, the others
    nominal (one batch of `2 p + 1` runs through [`run_montecarlo`][]).

    **Returns:** `{"nominal": {q: value}, "low": {q: (p,)}, "high": {q: (p,)},
    "names", "lows", "highs"}` (NaN where a run failed or did not land).
    """
    from ._montecarlo import run_montecarlo
    from ._sampling import Design

    names = tuple(names)
    p = len(names)
    nominal = nominal_values(system, y0, names)
    rows = np.repeat(nominal[None], 2 * p + 1, axis=0)
    for j in range(p):
        rows[1 + j, j] = lows[j]
        rows[1 + p + j, j] = highs[j]
    res = run_montecarlo(system, y0, Design(names, rows, 0), t0, t1, **run_kwargs)
    out: dict = {"names": names, "lows": list(map(float, lows)),
                 "highs": list(map(float, highs)), "nominal": {}, "low": {},
                 "high": {}}  # fmt: skip
    for q, v in res.quantities.items():
        v = np.where(res.usable(q), v, np.nan)
        out["nominal"][q] = float(v[0])
        out["low"][q] = v[1 : 1 + p]
        out["high"][q] = v[1 + p :]
    return out
