"""Global variance-based sensitivity: Sobol first-order and total indices.

Saltelli's design (Saltelli et al. 2010, "Variance based sensitivity analysis of model
output", Comput. Phys. Commun. 181): two independent `(n, k)` sample matrices `A` and
`B` of the inputs and, for each input `i`, `AB_i` = `A` with column `i` taken from `B`;
`n (k + 2)` model runs in all, evaluated as one batch. The estimators, with `V` the
variance of `f` over `A` and `B` together:

- first order (Saltelli 2010, table 2 (b)): `S_i = mean(f(B) (f(AB_i) - f(A))) / V`;
- total (Jansen 1999): `ST_i = mean((f(A) - f(AB_i))^2) / (2 V)`;

with bootstrap confidence intervals (resampling the `n` rows). The inputs must be
independent (the indices are defined for independent inputs); each is sampled from
its own distribution through the same normal-score transforms as the Monte Carlo
([`sample_design`][]). Rows with a failed run (non-finite output) in any of their
`k + 2` evaluations are dropped from every estimate and counted.

Why not SALib: it is well kept and installable here (1.6.0), but it brings pandas,
scipy and multiprocess as runtime dependencies for what is, given batched runs, a
sampling step and two one-line estimators; this implementation is tested on the
Ishigami function against its analytic indices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np

from ._sampling import Design, Variable

__all__ = [
    "SobolIndices",
    "saltelli_design",
    "sobol",
    "sobol_indices",
    "sobol_montecarlo",
]


@dataclasses.dataclass(frozen=True)
class SobolIndices:
    """First-order `S1` and total `ST` indices, `(quantities, k)`, with 95 % bootstrap
    half-widths `S1_conf`, `ST_conf`; `names` (inputs), `quantities`, `n` (rows used),
    `dropped` (rows with a failed run), `variance` of each quantity."""

    names: tuple[str, ...]
    quantities: tuple[str, ...]
    S1: np.ndarray
    ST: np.ndarray
    S1_conf: np.ndarray
    ST_conf: np.ndarray
    n: int
    dropped: int
    variance: np.ndarray

    def as_dict(self) -> dict:
        return {
            q: {
                name: {"S1": float(self.S1[a, i]), "S1_conf": float(self.S1_conf[a, i]),
                       "ST": float(self.ST[a, i]), "ST_conf": float(self.ST_conf[a, i])}
                for i, name in enumerate(self.names)
            }
            for a, q in enumerate(self.quantities)
        }  # fmt: skip


def saltelli_design(variables: Sequence[Variable], n: int, seed: int) -> Design:
    """The `n (k + 2)` input rows `[A; B; AB_1; ...; AB_k]` (blocks of `n` rows).

    **Arguments:**

    - `variables`: independent inputs with their distributions.
    - `n`: base sample size (>= 2).
    - `seed`: seed of `numpy.random.default_rng`.

    **Returns:** a [`Design`][] (feed it to `run_montecarlo` or any batched function).
    """
    if not (isinstance(n, int) and n >= 2):
        raise ValueError(f"base sample size n must be an integer >= 2, got {n!r}")
    k = len(variables)
    if k < 1:
        raise ValueError("need at least one input variable")
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((2, n, k))
    A, B = (
        np.stack([v.distribution.from_standard_normal(zz[:, i])
                  for i, v in enumerate(variables)], axis=1)
        for zz in z
    )  # fmt: skip
    blocks = [A, B]
    for i in range(k):
        ABi = A.copy()
        ABi[:, i] = B[:, i]
        blocks.append(ABi)
    return Design(tuple(v.name for v in variables), np.concatenate(blocks), int(seed))


def _estimate(fA, fB, fAB):
    """S1 and ST for arrays `(n, q)`, `(n, q)`, `(k, n, q)`."""
    # Centring leaves the estimators' expectations unchanged and removes the
    # variance that a large mean adds to mean(f(B) (f(AB_i) - f(A))).
    mu = np.mean(np.concatenate([fA, fB]), axis=0)
    fA, fB, fAB = fA - mu, fB - mu, fAB - mu
    V = np.var(np.concatenate([fA, fB]), axis=0)
    V = np.where(V > 0, V, np.nan)
    S1 = np.mean(fB[None] * (fAB - fA[None]), axis=1) / V
    ST = 0.5 * np.mean((fA[None] - fAB) ** 2, axis=1) / V
    return S1.T, ST.T, V  # (q, k)


def sobol_indices(
    outputs,
    n: int,
    names: Sequence[str],
    quantities: Sequence[str] | None = None,
    *,
    bootstrap: int = 200,
    seed: int = 0,
) -> SobolIndices:
    """Sobol indices from the outputs on a [`saltelli_design`][].

    **Arguments:**

    - `outputs`: `(n (k + 2),)` or `(n (k + 2), q)` model outputs in design order.
    - `n`: the base sample size of the design; `names`: its inputs (k).
    - `quantities`: names of the output columns.
    - `bootstrap`: resamples for the confidence intervals (0: none).
    - `seed`: seed of the bootstrap resampling.

    **Returns:** [`SobolIndices`][]. A quantity with zero variance gets NaN indices
    (flagged by `variance == 0`).
    """
    Y = np.asarray(outputs, float)
    Y = Y[:, None] if Y.ndim == 1 else Y
    k = len(names)
    if Y.shape[0] != n * (k + 2):
        raise ValueError(f"expected n (k + 2) = {n * (k + 2)} output rows for n = {n}, "
                         f"k = {k}, got {Y.shape[0]}")  # fmt: skip
    blocks = Y.reshape(k + 2, n, Y.shape[1])
    good = np.all(np.isfinite(blocks), axis=(0, 2))
    blocks = blocks[:, good]
    m = int(good.sum())
    if m < 2:
        raise ValueError(f"only {m} complete rows (runs failed): cannot estimate")
    fA, fB, fAB = blocks[0], blocks[1], blocks[2:]
    S1, ST, V = _estimate(fA, fB, fAB)
    S1c = np.zeros_like(S1)
    STc = np.zeros_like(ST)
    if bootstrap > 0:
        rng = np.random.default_rng(seed)
        boots = []
        for _ in range(bootstrap):
            idx = rng.integers(0, m, m)
            boots.append(_estimate(fA[idx], fB[idx], fAB[:, idx])[:2])
        b1 = np.stack([b[0] for b in boots])
        bT = np.stack([b[1] for b in boots])
        S1c, STc = 1.96 * np.std(b1, axis=0), 1.96 * np.std(bT, axis=0)
    qn = tuple(quantities) if quantities is not None else tuple(
        f"q{j}" for j in range(Y.shape[1])
    )  # fmt: skip
    return SobolIndices(tuple(names), qn, S1, ST, S1c, STc, m, n - m,
                        np.nan_to_num(V, nan=0.0))  # fmt: skip


def sobol(
    fn: Callable[[np.ndarray], np.ndarray],
    variables: Sequence[Variable],
    n: int,
    seed: int = 0,
    *,
    bootstrap: int = 200,
) -> SobolIndices:
    """Sobol indices of a batched function `fn(X) -> (rows,)` or `(rows, q)` whose
    rows `X` are input vectors in the order of `variables`."""
    d = saltelli_design(variables, n, seed)
    return sobol_indices(fn(d.values), n, d.names, bootstrap=bootstrap, seed=seed + 1)


def sobol_montecarlo(
    system,
    y0,
    variables: Sequence[Variable],
    n: int,
    t0,
    t1,
    *,
    seed: int = 0,
    quantities: Sequence[str] | None = None,
    bootstrap: int = 200,
    **run_kwargs,
):
    """Sobol indices of a system's quantities of interest from one batched run.

    **Arguments:**

    - `system`, `y0`, `t0`, `t1`: as for [`run_montecarlo`][].
    - `variables`: independent inputs (parameters or `release.*`) with distributions.
    - `n`: base sample size (`n (k + 2)` runs).
    - `quantities`: which quantities (default: all of [`quantity_names`][]).
    - `run_kwargs`: options of [`run_montecarlo`][] (`chunk_size`, `ts`, `rtol`, ...).

    **Returns:** `(SobolIndices, MonteCarloResult)`. Members that failed, or (canopy)
    did not land for the landing quantities, drop their row from the estimate.
    """
    from ._montecarlo import run_montecarlo

    design = saltelli_design(variables, n, seed)
    res = run_montecarlo(system, y0, design, t0, t1, **run_kwargs)
    qn = tuple(res.quantities) if quantities is None else tuple(quantities)
    Y = np.stack([np.where(res.usable(q), res.quantities[q], np.nan) for q in qn], 1)
    idx = sobol_indices(Y, n, design.names, qn, bootstrap=bootstrap, seed=seed + 1)
    return idx, res
