"""Seeded, reproducible sampling of named uncertain inputs (Monte Carlo designs).

Every variable is driven by one standard normal `z` (a Gaussian copula): a
`numpy.random.Generator` (`np.random.default_rng(seed)`, PCG64) draws the whole
`(members, variables)` matrix of independent standard normals in one call, correlated
pairs are imposed with the Cholesky factor of the correlation matrix of `z`, and each
marginal maps its `z` through its own transform:

- `Normal(mean, sigma)`: `mean + sigma z`;
- `LogNormal(median, sigma_log)`: `median exp(sigma_log z)` (`ln X` is normal with
  standard deviation `sigma_log`);
- `Uniform(low, high)`: `low + (high - low) Phi(z)`;
- `TruncatedNormal(mean, sigma, low, high)`: the inverse CDF of the normal restricted
  to `[low, high]` at `Phi(z)`.

So the correlation coefficient of a pair is exact for two normals, is that of the
logarithms for log-normals, and is the correlation of the underlying normal scores
otherwise (a Gaussian copula; the rank correlation is kept). The same seed gives the
same matrix on every machine (PCG64 and the transforms are deterministic), and member
`b` of an `n`-member design is the same whichever process evaluates it: a split over
processes ([`process_slice`][]) takes slices of one design.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from jax.scipy.special import ndtr, ndtri

__all__ = [
    "Design",
    "Distribution",
    "LogNormal",
    "Normal",
    "TruncatedNormal",
    "Uniform",
    "Variable",
    "process_slice",
    "sample_design",
]


def _finite(name: str, **values: float) -> None:
    for k, v in values.items():
        if not (isinstance(v, int | float) and math.isfinite(v)):
            raise ValueError(f"{name}: {k} must be a finite number, got {v!r}")


def _phi(z: np.ndarray) -> np.ndarray:
    return np.asarray(ndtr(np.asarray(z, dtype=float)))


def _phi_inv(u: np.ndarray) -> np.ndarray:
    return np.asarray(ndtri(np.asarray(u, dtype=float)))


@dataclasses.dataclass(frozen=True)
class Normal:
    """Normal distribution `N(mean, sigma^2)`, `sigma > 0`."""

    mean: float
    sigma: float

    def __post_init__(self):
        _finite("normal", mean=self.mean, sigma=self.sigma)
        if not self.sigma > 0:
            raise ValueError(f"normal: sigma must be > 0, got {self.sigma!r}")

    def from_standard_normal(self, z: np.ndarray) -> np.ndarray:
        return self.mean + self.sigma * z

    def moments(self) -> tuple[float, float]:
        """(mean, standard deviation)."""
        return self.mean, self.sigma


@dataclasses.dataclass(frozen=True)
class LogNormal:
    """Log-normal distribution: `ln X ~ N(ln median, sigma_log^2)`, `median > 0`."""

    median: float
    sigma_log: float

    def __post_init__(self):
        _finite("log-normal", median=self.median, sigma_log=self.sigma_log)
        if not self.median > 0:
            raise ValueError(f"log-normal: median must be > 0, got {self.median!r}")
        if not self.sigma_log > 0:
            raise ValueError(f"log-normal: sigma_log must be > 0, got {self.sigma_log!r}")

    def from_standard_normal(self, z: np.ndarray) -> np.ndarray:
        return self.median * np.exp(self.sigma_log * z)

    def moments(self) -> tuple[float, float]:
        s2 = self.sigma_log**2
        mean = self.median * math.exp(s2 / 2)
        return mean, mean * math.sqrt(math.expm1(s2))


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform distribution on `[low, high]`, `low < high`."""

    low: float
    high: float

    def __post_init__(self):
        _finite("uniform", low=self.low, high=self.high)
        if not self.low < self.high:
            raise ValueError(
                f"uniform: needs low < high, got low={self.low!r}, high={self.high!r}"
            )

    def from_standard_normal(self, z: np.ndarray) -> np.ndarray:
        return self.low + (self.high - self.low) * _phi(z)

    def moments(self) -> tuple[float, float]:
        return 0.5 * (self.low + self.high), (self.high - self.low) / math.sqrt(12)


@dataclasses.dataclass(frozen=True)
class TruncatedNormal:
    """`N(mean, sigma^2)` restricted to `[low, high]` (either bound may be infinite)."""

    mean: float
    sigma: float
    low: float = -math.inf
    high: float = math.inf

    def __post_init__(self):
        _finite("truncated-normal", mean=self.mean, sigma=self.sigma)
        if not self.sigma > 0:
            raise ValueError(f"truncated-normal: sigma must be > 0, got {self.sigma!r}")
        if not self.low < self.high:
            raise ValueError(
                f"truncated-normal: needs low < high, got low={self.low!r}, "
                f"high={self.high!r}"
            )
        a, b = self._cdf_bounds()
        if not b - a > 1e-12:
            raise ValueError(
                f"truncated-normal: [{self.low}, {self.high}] holds no probability "
                f"for mean {self.mean}, sigma {self.sigma}"
            )

    def _cdf_bounds(self) -> tuple[float, float]:
        a = float(_phi(np.asarray((self.low - self.mean) / self.sigma)))
        b = float(_phi(np.asarray((self.high - self.mean) / self.sigma)))
        return a, b

    def from_standard_normal(self, z: np.ndarray) -> np.ndarray:
        a, b = self._cdf_bounds()
        x = self.mean + self.sigma * _phi_inv(a + (b - a) * _phi(z))
        # Round-off of the CDF near a bound must not step outside it.
        return np.clip(x, self.low, self.high)

    def moments(self) -> tuple[float, float]:
        """Closed-form mean and standard deviation of the truncated normal."""
        al = (self.low - self.mean) / self.sigma
        be = (self.high - self.mean) / self.sigma
        a, b = self._cdf_bounds()
        Z = b - a

        def pdf(x):
            return (
                0.0 if math.isinf(x) else math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
            )

        def xpdf(x):
            return 0.0 if math.isinf(x) else x * pdf(x)

        mean = self.mean + self.sigma * (pdf(al) - pdf(be)) / Z
        var = self.sigma**2 * (
            1 + (xpdf(al) - xpdf(be)) / Z - ((pdf(al) - pdf(be)) / Z) ** 2
        )
        return mean, math.sqrt(var)


Distribution = Normal | LogNormal | Uniform | TruncatedNormal


@dataclasses.dataclass(frozen=True)
class Variable:
    """One uncertain input: `name` (a system parameter such as `"C_T[const]"` or
    `"wind.speed"`, or a release condition `"release.altitude"`) and its distribution.
    """

    name: str
    distribution: Distribution


@dataclasses.dataclass(frozen=True)
class Design:
    """A sampled Monte Carlo design.

    - `names`: the variables' names, in column order;
    - `values`: `(members, len(names))` sampled values;
    - `seed`: the seed it was drawn with.
    """

    names: tuple[str, ...]
    values: np.ndarray
    seed: int

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.names.index(name)]

    def take(self, index) -> Design:
        """The members `index` (a slice or index array) of this design."""
        return Design(self.names, self.values[index], self.seed)


def correlation_matrix(
    names: Sequence[str], correlations: dict[tuple[str, str], float]
) -> np.ndarray:
    """The correlation matrix of the normal scores from pairwise coefficients.

    **Arguments:**

    - `names`: variable names (matrix order).
    - `correlations`: `{(name_a, name_b): rho}` with `-1 <= rho <= 1`.

    **Returns:** the symmetric matrix (unit diagonal). **Raises** `ValueError` for an
    unknown name, a pair given twice, `|rho| > 1`, or a matrix that is not positive
    semi-definite (inconsistent pairs).
    """
    idx = {n: i for i, n in enumerate(names)}
    C = np.eye(len(names))
    for (a, b), rho in correlations.items():
        for n in (a, b):
            if n not in idx:
                raise ValueError(f"correlation names unknown variable {n!r}")
        if a == b:
            raise ValueError(f"correlation of {a!r} with itself")
        if not (math.isfinite(rho) and -1.0 <= rho <= 1.0):
            raise ValueError(f"correlation of {a!r} and {b!r} must be in [-1, 1], got "
                             f"{rho!r}")  # fmt: skip
        i, j = idx[a], idx[b]
        if C[i, j] != 0.0:
            raise ValueError(f"correlation of {a!r} and {b!r} given twice")
        C[i, j] = C[j, i] = rho
    if len(names) and np.linalg.eigvalsh(C).min() < -1e-12:
        raise ValueError(
            "the correlation coefficients are inconsistent (their matrix is not "
            "positive semi-definite)"
        )
    return C


def _cholesky_psd(C: np.ndarray) -> np.ndarray:
    # |rho| = 1 makes C singular: an eigen-decomposition square root works for PSD too.
    try:
        return np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(C)
        return V * np.sqrt(np.clip(w, 0.0, None))


def sample_design(
    variables: Sequence[Variable],
    n: int,
    seed: int,
    correlations: dict[tuple[str, str], float] | None = None,
) -> Design:
    """Draw `n` members of the variables (reproducible from `seed`).

    **Arguments:**

    - `variables`: the [`Variable`][]s (distinct names).
    - `n`: number of members, >= 1.
    - `seed`: seed of `numpy.random.default_rng`.
    - `correlations`: `{(name_a, name_b): rho}` between pairs of variables (a Gaussian
      copula, see the module notes).

    **Returns:** a [`Design`][].
    """
    names = tuple(v.name for v in variables)
    if len(set(names)) != len(names):
        dup = sorted({n_ for n_ in names if names.count(n_) > 1})
        raise ValueError(f"variables named more than once: {dup}")
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"number of members must be an integer >= 1, got {n!r}")
    C = correlation_matrix(names, correlations or {})
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, len(names)))
    z = z @ _cholesky_psd(C).T
    cols = [v.distribution.from_standard_normal(z[:, i]) for i, v in enumerate(variables)]
    values = np.stack(cols, axis=1) if cols else np.zeros((n, 0))
    return Design(names, values, int(seed))


def process_slice(n: int, process_index: int, process_count: int) -> slice:
    """The members `[start, stop)` of an `n`-member design that process
    `process_index` of `process_count` evaluates (contiguous, sizes differing by at
    most one; the union over processes is `range(n)`, in order)."""
    if not 0 <= process_index < process_count:
        raise ValueError(
            f"process_index must be in [0, {process_count}), got {process_index}"
        )
    base, extra = divmod(n, process_count)
    start = process_index * base + min(process_index, extra)
    return slice(start, start + base + (process_index < extra))
