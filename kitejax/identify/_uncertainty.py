"""Uncertainty of output-error estimates: Cramér-Rao bounds, the coloured-residual
correction, correlations, identifiability (the profile likelihood, which refits, is in
`kitejax.identify._profile`).

With the weighted residual Jacobian `J` (rows `R^{-1/2} dy_i/dtheta`, the weights being
the final, re-estimated noise levels), the Fisher information is `M = J^T J` and the
Cramér-Rao bound is `M^{-1}`. It is exact for white Gaussian measurement noise and a
correct model, and optimistic when the residuals are coloured (turbulence, unmodelled
dynamics, Gauss-Markov sensor errors). Morelli & Klein (AIAA 95-3499, "Determining the
accuracy of maximum likelihood parameter estimates with colored residuals") give the
corrected covariance

$\\mathrm{Cov} = M^{-1} \\Big[\\sum_i \\sum_j J_i^T \\hat\\rho(i - j) J_j\\Big] M^{-1}$

with `rho` the autocovariance of the weighted residuals. It is evaluated per channel
component (components assumed uncorrelated with each other), as a Toeplitz product
computed with FFTs, over lags up to a window `L` with a Bartlett taper (which keeps the
middle matrix positive semi-definite). `L` is chosen from where the residual
autocorrelation first falls into its white-noise band `2/sqrt(N)` (four times that lag),
unless given. For white residuals the middle matrix equals `M` and both bounds agree.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "Uncertainty",
    "analyse",
    "autocorrelation",
    "coloured_middle",
    "weak_combinations",
]


@dataclasses.dataclass
class Uncertainty:
    """Uncertainty analysis of a fit (physical parameters only; nuisance unknowns such
    as shooting-segment states are marginalised out).

    - `names`: parameter names; `values`: estimates.
    - `covariance`, `std`: plain Cramér-Rao covariance and standard errors.
    - `covariance_coloured`, `std_coloured`: Morelli-Klein corrected ones.
    - `ci95`: (p, 2) 95% intervals from the corrected standard errors.
    - `correlation`: correlation matrix (from the corrected covariance).
    - `high_correlations`: pairs `(name_i, name_j, r)` with |r| > 0.9.
    - `singular_values`: of the column-normalised Jacobian (all unknowns);
      `condition_number`: their ratio max/min.
    - `null_directions`: for each singular value below `rank_tol * max`, a list of
      `(name, coefficient)` (largest first): parameter combinations the data cannot
      separate. `warnings`: human-readable identifiability warnings.
    - `lags`: per channel component, the lag window used for the correction.
    - `combinations`: the weakest combinations of the system parameters (see
      [`weak_combinations`][]): per combination `relative_std` and `terms`
      `[(name, coefficient, scale)]`, weakest first.
    """

    names: list[str]
    values: np.ndarray
    covariance: np.ndarray
    std: np.ndarray
    covariance_coloured: np.ndarray
    std_coloured: np.ndarray
    ci95: np.ndarray
    correlation: np.ndarray
    high_correlations: list[tuple[str, str, float]]
    singular_values: np.ndarray
    condition_number: float
    null_directions: list[list[tuple[str, float]]]
    warnings: list[str]
    lags: dict[str, int]
    combinations: list[dict] = dataclasses.field(default_factory=list)


def autocorrelation(e: np.ndarray, max_lag: int | None = None) -> np.ndarray:
    """Biased autocovariance `rho(k) = (1/N) sum_m e_m e_{m+k}`, k = 0..max_lag
    (NaN/zero-weight samples should be passed as 0). Computed by FFT."""
    e = np.asarray(e, float)
    N = e.shape[0]
    if max_lag is None:
        max_lag = N - 1
    nfft = 1 << int(math.ceil(math.log2(max(2 * N, 2))))
    f = np.fft.rfft(e, nfft)
    ac = np.fft.irfft(f * np.conj(f), nfft)[: max_lag + 1] / N
    return ac


def _choose_lag(rho: np.ndarray, N: int) -> int:
    if rho[0] <= 0:
        return 0
    band = 2.0 / math.sqrt(max(N, 1))
    r = rho / rho[0]
    below = np.flatnonzero(np.abs(r[1:]) < band)
    k = int(below[0]) + 1 if below.size else len(r) - 1
    return int(min(max(4 * k, 1), N // 4 if N >= 8 else N - 1))


def coloured_middle(
    J: np.ndarray, e: np.ndarray, *, max_lag: int | None = None
) -> tuple[np.ndarray, int]:
    """`sum_i sum_j J_i^T w(i-j) rho(i-j) J_j` for one residual series.

    **Arguments:**

    - `J`: (N, p) weighted sensitivities of the series; `e`: (N,) weighted residuals.
    - `max_lag`: lag window (default chosen from the autocorrelation, see module doc).

    **Returns:** the (p, p) middle matrix and the lag window used.
    """
    N = e.shape[0]
    rho_full = autocorrelation(e, min(N - 1, max(N // 4, 1)))
    L = _choose_lag(rho_full, N) if max_lag is None else int(min(max_lag, N - 1))
    rho = autocorrelation(e, L)
    taper = 1.0 - np.arange(L + 1) / (L + 1.0)  # Bartlett
    c = rho * taper
    # Toeplitz(c) @ J via FFT convolution with the symmetric kernel c[|k|].
    kern = np.concatenate([c[::-1], c[1:]])  # lags -L..L
    nfft = 1 << int(math.ceil(math.log2(N + 2 * L + 1)))
    Kf = np.fft.rfft(kern, nfft)
    Jf = np.fft.rfft(J, nfft, axis=0)
    conv = np.fft.irfft(Jf * Kf[:, None], nfft, axis=0)[L : L + N]
    return J.T @ conv, L


def _pinv_sym(M: np.ndarray, rtol: float = 1e-12):
    s, U = np.linalg.eigh(0.5 * (M + M.T))
    keep = s > rtol * max(s.max(), 1e-300)
    inv = (U[:, keep] / s[keep]) @ U[:, keep].T
    return inv, int((~keep).sum())


class _Scaled(NamedTuple):
    """SVD of the column-normalised Jacobian and the white-noise inverse information."""

    zero_cols: list[str]  # parameters with zero sensitivity
    sv: np.ndarray  # singular values, largest first
    Vt: np.ndarray  # right singular vectors (rows)
    cond: float
    Minv: np.ndarray  # (p, p) pseudo-inverse of J^T J


def _scaled_svd(J: np.ndarray, names_all: list[str], rank_tol: float) -> _Scaled:
    """Scale-free analysis: the SVD of the column-normalised Jacobian and the
    pseudo-inverse of `J^T J` (directions below `rank_tol` dropped)."""
    norms = np.linalg.norm(J, axis=0)
    zero_cols = [names_all[i] for i in np.flatnonzero(norms == 0)]
    norms_safe = np.where(norms > 0, norms, 1.0)
    Jn = J / norms_safe[None, :]
    _, sv, Vt = np.linalg.svd(Jn, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    Dinv = np.diag(1.0 / norms_safe)
    Minv_n, _ = _pinv_sym(Jn.T @ Jn, rtol=rank_tol**2)
    return _Scaled(zero_cols, sv, Vt, cond, Dinv @ Minv_n @ Dinv)


def _coloured_covariance(J, e, layout, Minv, max_lag) -> tuple[np.ndarray, dict]:
    """`(covariance, lags)`: the sandwich covariance with the coloured-residual
    correction, series by series, and the lag window of each series."""
    p_all = J.shape[1]
    middle = np.zeros((p_all, p_all))
    lags = {}
    covered = np.zeros(e.shape[0], bool)
    for k, name, off, N, d in layout:
        if name.startswith("#"):
            continue
        rows = off + np.arange(N * d).reshape(N, d)
        for j in range(d):
            r = rows[:, j]
            mid, L = coloured_middle(J[r], e[r], max_lag=max_lag)
            middle += mid
            key = f"{name}[{j}]" if k <= 0 else f"{name}[{j}]#{k}"
            lags[key] = L
            covered[r] = True
    rest = ~covered
    if rest.any():  # continuity and prior rows: white by construction
        middle += J[rest].T @ J[rest]
    return Minv @ middle @ Minv, lags


def _correlations(cov_c, std_c, names, corr_flag):
    """`(correlation, high)`: the correlation matrix and the pairs above `corr_flag`."""
    m = len(names)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_c / np.outer(std_c, std_c)
    corr[~np.isfinite(corr)] = 0.0
    np.fill_diagonal(corr, 1.0)
    high = [
        (names[i], names[j], float(corr[i, j]))
        for i in range(m)
        for j in range(i + 1, m)
        if abs(corr[i, j]) > corr_flag
    ]
    return corr, high


def _direction_warnings(sc: _Scaled, names_all, rank_tol, weak_tol):
    """`(nulls, warnings)`: the unidentifiable directions, and the warnings about
    zero-sensitivity parameters, null and (the three weakest) poor directions."""
    sv, Vt = sc.sv, sc.Vt
    nulls = []
    warnings = []
    for zc in sc.zero_cols:
        warnings.append(
            f"parameter {zc!r} has no influence on the fitted channels (zero "
            f"sensitivity): it cannot be identified from these data"
        )
    weak = np.flatnonzero(sv < weak_tol * sv[0])
    # Every null direction, and at most the three weakest poorly identifiable ones.
    weak = [i for i in weak if sv[i] < rank_tol * sv[0]] + [
        i for i in weak[::-1] if sv[i] >= rank_tol * sv[0]
    ][:3]
    for i in weak:
        # Right singular vectors of the column-scaled Jacobian: directions in
        # (parameter / its sensitivity) space along which the cost hardly changes.
        v = Vt[i]
        order = np.argsort(-np.abs(v))
        combo = [(names_all[q], float(v[q])) for q in order if abs(v[q]) > 0.1]
        terms = " ".join(f"{c:+.2f}*{nm}" for nm, c in combo[:6])
        if sv[i] < rank_tol * sv[0]:
            nulls.append(combo)
            warnings.append(
                f"unidentifiable combination (singular value {sv[i] / sv[0]:.1e} of "
                f"the largest): {terms} — the data cannot separate these parameters; "
                f"fix some of them or add excitation (manoeuvres, swings, control steps)"
            )
        else:
            warnings.append(
                f"poorly identifiable combination (singular value {sv[i] / sv[0]:.1e} "
                f"of the largest, coefficients of the column-scaled parameters): "
                f"{terms} — these parameters are separated only weakly by the data"
            )
    return nulls, warnings


def analyse(
    result,
    *,
    max_lag: int | None = None,
    rank_tol: float = 1e-6,
    weak_tol: float = 1e-4,
    corr_flag: float = 0.9,
) -> Uncertainty:
    """Uncertainty of a [`FitResult`][kitejax.FitResult].

    **Arguments:**

    - `result`: the fit (uses `result.jacobian`, `result.extra["weighted_residual"]`
      and `result.residual_layout`).
    - `max_lag`: force the lag window of the coloured correction (None: automatic).
    - `rank_tol`: singular values of the column-normalised Jacobian below
      `rank_tol * max` are reported as unidentifiable directions (`null_directions`),
      those below `weak_tol * max` as poorly identifiable ones (warnings).
    - `corr_flag`: |r| above this is flagged.

    **Returns:** an [`Uncertainty`][].
    """
    J = np.asarray(result.jacobian)
    e = np.asarray(result.extra["weighted_residual"])
    names_all = list(result.names)
    sc = _scaled_svd(J, names_all, rank_tol)
    cov_c_all, lags = _coloured_covariance(J, e, result.residual_layout, sc.Minv, max_lag)
    m = result.n_physical
    names = names_all[:m]
    cov = sc.Minv[:m, :m]
    cov_c = cov_c_all[:m, :m]
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    std_c = np.sqrt(np.clip(np.diag(cov_c), 0, None))
    vals = np.asarray(result.values[:m])
    ci = np.stack([vals - 1.959964 * std_c, vals + 1.959964 * std_c], axis=1)
    corr, high = _correlations(cov_c, std_c, names, corr_flag)
    nulls, warnings = _direction_warnings(sc, names_all, rank_tol, weak_tol)
    combos = weak_combinations(result)
    warnings += [_combination_text(c) for c in combos]
    for a, b, r in high:
        warnings.append(f"high correlation r = {r:+.3f} between {a!r} and {b!r}")
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = std_c / np.abs(vals)
    for i in np.flatnonzero(rel > 1.0):
        warnings.append(
            f"parameter {names[i]!r} is poorly determined: standard error "
            f"{std_c[i]:.3g} exceeds |estimate| {abs(vals[i]):.3g}"
        )
    return Uncertainty(
        names=names,
        values=vals,
        covariance=cov,
        std=std,
        covariance_coloured=cov_c,
        std_coloured=std_c,
        ci95=ci,
        correlation=corr,
        high_correlations=high,
        singular_values=sc.sv,
        condition_number=sc.cond,
        null_directions=nulls,
        warnings=warnings,
        lags=lags,
        combinations=combos,
    )


# -- named combinations the record cannot determine --


def _marginal_fisher(M: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The Fisher information of the `keep` block with the others marginalised out
    (their Schur complement: what the data say about `keep` whatever the others are)."""
    other = ~keep
    A = M[np.ix_(keep, keep)]
    if not other.any():
        return A
    B = M[np.ix_(keep, other)]
    inv, _ = _pinv_sym(M[np.ix_(other, other)])
    return A - B @ inv @ B.T


def weak_combinations(
    result, *, report_tol: float = 0.3, max_combinations: int = 6
) -> list[dict]:
    """The combinations of system parameters a record determines worst.

    The Fisher information `J^T J` of the fit (Cramér–Rao, white-noise form) is
    marginalised over the measurement, initial-state and segment unknowns and scaled by
    the size `s_i` of each system parameter (its estimate's magnitude, or, where that
    is zero, its start's, or 1), so that a direction `v` (unit length) is a
    combination of relative changes `sum_i v_i dp_i / s_i`. Its standard deviation is
    `1 / sqrt(mu)` for the eigenvalue `mu` of the scaled information along it: a
    combination with relative standard deviation above 1 cannot be told from zero by
    the record (unidentifiable: change those parameters together by their own size and
    the fit hardly changes); from `report_tol` on it is weakly determined.

    **Arguments:**

    - `result`: a [`FitResult`][kitejax.FitResult] (uses `jacobian`, `names`,
      `kinds`, `values`, `start`, `n_physical`).
    - `report_tol`: report directions whose relative standard deviation exceeds it.
    - `max_combinations`: at most this many (the weakest).

    **Returns:** per combination, weakest first, a dict with `relative_std` (inf for
    an exact null direction), `identifiable` (relative std <= 1) and `terms`: the
    `(name, coefficient, scale)` of every parameter with |coefficient| > 0.1, largest
    first.
    """
    J = np.asarray(result.jacobian)
    m = result.n_physical
    kinds = list(getattr(result, "kinds", None) or ["system"] * m)
    keep = np.array([i < m and kinds[i] == "system" for i in range(J.shape[1])])
    if not keep.any():
        return []
    M = _marginal_fisher(J.T @ J, keep)
    idx = np.flatnonzero(keep)
    vals = np.abs(np.asarray(result.values, float)[idx])
    starts = np.abs(np.asarray(getattr(result, "start", result.values), float)[idx])
    scale = np.where(vals > 0, vals, np.where(starts > 0, starts, 1.0))
    Ms = M * np.outer(scale, scale)
    mu, V = np.linalg.eigh(0.5 * (Ms + Ms.T))
    tiny = 1e-12 * max(float(mu[-1]), 1e-300)
    out = []
    for k in range(min(max_combinations, mu.shape[0])):
        rel = math.inf if mu[k] <= tiny else 1.0 / math.sqrt(mu[k])
        if rel <= report_tol:
            break
        v = V[:, k] * (1.0 if V[np.argmax(np.abs(V[:, k])), k] > 0 else -1.0)
        order = np.argsort(-np.abs(v))
        terms = [
            (result.names[idx[q]], float(v[q]), float(scale[q]))
            for q in order
            if abs(v[q]) > 0.1
        ]
        out.append(dict(relative_std=rel, identifiable=rel <= 1.0, terms=terms))
    return out


def _combination_text(c: dict) -> str:
    """One line naming a weak combination (relative changes of the parameters)."""
    terms = " ".join(f"{co:+.2f}*d{n}/{s:.3g}" for n, co, s in c["terms"][:8])
    rel = c["relative_std"]
    if not c["identifiable"]:
        return (
            f"unidentifiable from this record: the combination {terms} of relative "
            f"changes has a standard deviation of {rel:.3g} (over 1: moving these "
            f"parameters together by their own size hardly changes the fit); fix some "
            f"of them, tie them, or add excitation"
        )
    return (
        f"weakly determined: the combination {terms} of relative changes has a "
        f"standard deviation of {rel:.3g}"
    )
