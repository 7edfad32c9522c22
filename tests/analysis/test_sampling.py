"""Samplers against their distributions (moments, bounds, CDF, correlation) with
statistical tolerances (4 standard errors: a wrong transform fails them), and the
footprint ellipses against the closed form on a synthetic Gaussian cloud."""

import math

import numpy as np
import pytest
import scipy.stats

import kitejax as kj

N = 200_000
Z = 4.0  # standard errors allowed


def _draw(dist, n=N, seed=3):
    return kj.sample_design([kj.Variable("x", dist)], n, seed).values[:, 0]


def _check_moments(x, mean, std):
    assert abs(x.mean() - mean) < Z * std / math.sqrt(x.size)
    # Standard error of the sample std from its variance (kurtosis-aware).
    k = scipy.stats.kurtosis(x, fisher=False)
    se_std = std * math.sqrt((k - 1) / (4 * x.size))
    assert abs(x.std() - std) < Z * se_std


def _check_cdf(x, cdf, qs=(0.05, 0.25, 0.5, 0.75, 0.95)):
    for q in qs:
        point = np.quantile(x, q)
        p = cdf(point)
        assert abs(p - q) < Z * math.sqrt(q * (1 - q) / x.size) + 1e-4


def test_normal():
    x = _draw(kj.Normal(2.0, 0.5))
    _check_moments(x, 2.0, 0.5)
    _check_cdf(x, scipy.stats.norm(2.0, 0.5).cdf)


def test_log_normal():
    d = kj.LogNormal(3.0, 0.4)
    x = _draw(d)
    _check_moments(np.log(x), math.log(3.0), 0.4)
    mean, std = d.moments()
    ref = scipy.stats.lognorm(s=0.4, scale=3.0)
    np.testing.assert_allclose([mean, std], [ref.mean(), ref.std()], rtol=1e-12)
    _check_cdf(x, ref.cdf)
    assert x.min() > 0


def test_uniform():
    x = _draw(kj.Uniform(-1.0, 3.0))
    assert x.min() >= -1.0 and x.max() <= 3.0
    _check_moments(x, 1.0, 4.0 / math.sqrt(12))
    _check_cdf(x, scipy.stats.uniform(-1.0, 4.0).cdf)


@pytest.mark.parametrize(
    "low,high", [(-0.5, 2.0), (1.0, math.inf), (-math.inf, 0.2), (2.5, 3.5)]
)
def test_truncated_normal(low, high):
    d = kj.TruncatedNormal(1.0, 1.0, low, high)
    x = _draw(d)
    assert x.min() >= low and x.max() <= high
    ref = scipy.stats.truncnorm(low - 1.0, high - 1.0, loc=1.0, scale=1.0)
    mean, std = d.moments()
    np.testing.assert_allclose([mean, std], [ref.mean(), ref.std()], rtol=1e-9)
    _check_moments(x, mean, std)
    _check_cdf(x, ref.cdf)


def test_correlated_pairs():
    vs = [kj.Variable("a", kj.Normal(0.0, 2.0)), kj.Variable("b", kj.Normal(5.0, 1.0)),
          kj.Variable("c", kj.LogNormal(1.0, 0.3)),
          kj.Variable("d", kj.Uniform(0.0, 1.0))]  # fmt: skip
    rho = {("a", "b"): 0.7, ("c", "a"): -0.4}
    d = kj.sample_design(vs, N, 11, rho)
    a, b, c, u = (d.column(n) for n in "abcd")
    # Standard error of a sample correlation: (1 - rho^2) / sqrt(n).
    r_ab = np.corrcoef(a, b)[0, 1]
    assert abs(r_ab - 0.7) < Z * (1 - 0.49) / math.sqrt(N)
    r_ca = np.corrcoef(np.log(c), a)[0, 1]
    assert abs(r_ca + 0.4) < Z * (1 - 0.16) / math.sqrt(N)
    assert abs(np.corrcoef(u, a)[0, 1]) < Z / math.sqrt(N)
    _check_moments(b, 5.0, 1.0)  # the marginal is untouched by the copula


def test_seed_reproducible_and_slices():
    vs = [kj.Variable("a", kj.Normal(0.0, 1.0)), kj.Variable("b", kj.Uniform(0, 1))]
    d1 = kj.sample_design(vs, 101, 5)
    d2 = kj.sample_design(vs, 101, 5)
    d3 = kj.sample_design(vs, 101, 6)
    np.testing.assert_array_equal(d1.values, d2.values)
    assert not np.allclose(d1.values, d3.values)
    parts = [d1.take(kj.process_slice(101, i, 3)).values for i in range(3)]
    assert [p.shape[0] for p in parts] == [34, 34, 33]
    np.testing.assert_array_equal(np.concatenate(parts), d1.values)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: kj.Normal(0.0, -1.0), "sigma must be > 0"),
        (lambda: kj.LogNormal(-1.0, 0.1), "median must be > 0"),
        (lambda: kj.Uniform(2.0, 1.0), "low < high"),
        (lambda: kj.TruncatedNormal(0.0, 1.0, 40.0, 50.0), "holds no probability"),
        (lambda: kj.Normal(math.nan, 1.0), "finite"),
    ],
)
def test_bad_distributions(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_correlations():
    vs = [kj.Variable(n, kj.Normal(0.0, 1.0)) for n in "abc"]
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        kj.sample_design(vs, 10, 0, {("a", "b"): 1.2})
    with pytest.raises(ValueError, match="unknown variable 'z'"):
        kj.sample_design(vs, 10, 0, {("a", "z"): 0.2})
    with pytest.raises(ValueError, match="not positive semi-definite"):
        kj.sample_design(vs, 10, 0, {("a", "b"): 0.9, ("b", "c"): 0.9, ("a", "c"): -0.9})
    # |rho| = 1 is allowed (a singular but valid copula): b is a function of a.
    d = kj.sample_design(vs[:2], 1000, 0, {("a", "b"): -1.0})
    np.testing.assert_allclose(d.column("b"), -d.column("a"), atol=1e-12)


def test_footprint_ellipses_closed_form():
    cov = np.array([[16.0, 6.0], [6.0, 4.0]])
    n = 100_000
    P = np.random.default_rng(0).multivariate_normal([10.0, -3.0], cov, size=n)
    fp = kj.footprint_ellipses(P)
    w = np.sort(np.linalg.eigvalsh(cov))[::-1]
    # Principal-axis angle of a 2x2 covariance: tan(2 phi) = 2 s_xy / (s_xx - s_yy).
    phi = math.degrees(0.5 * math.atan2(2 * 6.0, 16.0 - 4.0)) % 180.0
    np.testing.assert_allclose(fp["center"], [10.0, -3.0], atol=Z * 4.0 / math.sqrt(n))
    for e in fp["ellipses"]:
        k = e["k"]
        # Relative standard error of sqrt(eigenvalue) ~ 1 / sqrt(2 n).
        np.testing.assert_allclose(
            e["semi_axes"], k * np.sqrt(w), rtol=Z / math.sqrt(2 * n)
        )
        assert abs(e["angle_deg"] - phi) < 0.5
        p = 1.0 - math.exp(-0.5 * k * k)
        assert e["probability"] == pytest.approx(p)
        assert abs(e["fraction_inside"] - p) < Z * math.sqrt(p * (1 - p) / n)
    assert kj.footprint_ellipses(P[:2]) is None
