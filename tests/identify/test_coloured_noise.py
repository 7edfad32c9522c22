"""Stated coloured sensor noise (Channel.markov_sigma / markov_tau): the fit weights such
a channel by its full noise covariance (generalised least squares). Checked against a
direct numpy GLS solve (dense covariance, no Cholesky), on gaps, by a Monte Carlo of
the estimator's scatter against its bound, and through the channel map."""

import os

import numpy as np
import pytest

from kitejax.identify._fit import FitRecord, fit
from kitejax.identify._records import _bucket, _whiten, _whitening
from kitejax.logs._channel_map import ConfigError, channel_map_from_text, read_csv_text
from kitejax.logs._flightlog import Channel, FlightLog

from .test_identify import FREE, TRUE, Y0, _x  # noqa: E402  (same linear test system)

T = np.linspace(0.0, 4.0, 81)
SW, SM, TAU = 0.05, 0.08, 1.5  # white, Gauss-Markov sigma, correlation time (s)


def _cov(t, mask):
    C = SW**2 * np.eye(t.size) + SM**2 * np.exp(-np.abs(t[:, None] - t[None, :]) / TAU)
    return C[np.ix_(mask, mask)]


def _noise(rng, t):
    L = np.linalg.cholesky(_cov(t, np.ones(t.size, bool)))
    return L @ rng.standard_normal(t.size)


def _log(seed, gaps=False, stated=True):
    rng = np.random.default_rng(seed)
    x = _x(T) + _noise(rng, T)
    if gaps:
        x[20:26] = np.nan
        x[50] = np.nan
    kw = dict(markov_sigma=[SM], markov_tau=TAU) if stated else {}
    return FlightLog({"x": Channel("x", "output:x", T, x[:, None], sigma=[SW], **kw)})


def _design(t):
    A = np.stack([np.ones_like(t), t, t**2 / 2, t**3 / 6], axis=1)  # x0, v0, c0, c1
    return A[:, [2, 3, 0, 1]]  # order of FREE: c0, c1, y0[0], y0.v


def test_innovation_whitening_whitens_the_stated_covariance():
    t = np.sort(np.random.default_rng(0).uniform(0, 10, 70))
    mask = np.ones((70, 1))
    mask[10:14] = 0.0
    ch = Channel(
        "c",
        "output:c",
        t,
        np.zeros((70, 1)),
        sigma=[SW],
        markov_sigma=[SM],
        markov_tau=TAU,
    )
    white = _whitening(ch, t, mask)
    # the whitening is linear: its matrix column by column (unit residual vectors)
    W = np.stack([np.asarray(_whiten(white, e[:, None]))[:, 0] for e in np.eye(70)], 1)
    W = W * mask  # gap rows: zero output (the fit masks them)
    assert np.allclose(W, np.tril(W))
    m = mask[:, 0] > 0
    C = _cov(t, m) / SW**2
    Wm = W[np.ix_(m, m)]
    np.testing.assert_allclose(Wm @ C @ Wm.T, np.eye(m.sum()), atol=1e-10)
    # gap rows are decoupled: whitened present rows do not see the gap entries
    assert np.all(W[np.ix_(m, ~m)] == 0) and np.all(W[np.ix_(~m, m)] == 0)


@pytest.mark.parametrize("gaps", [False, True])
def test_fit_equals_direct_gls_and_its_covariance(gaps):
    log = _log(3, gaps=gaps)
    res = fit(TRUE, FitRecord(log, Y0), FREE, reestimate_noise=False, decrement_tol=0)
    assert res.converged, res.message
    x = log["x"].values[:, 0]
    m = np.isfinite(x)
    D = _design(T)[m]
    C = _cov(T, m)
    Ci_D = np.linalg.solve(C, D)
    cov = np.linalg.inv(D.T @ Ci_D)
    # the model is x0 + v0 t + c0 t^2/2 + c1 t^3/6 exactly: GLS in closed form
    p = cov @ (Ci_D.T @ x[m])
    # The solver stops at its convergence tolerance, not at the exact optimum: where it
    # stops depends on the CPU's rounding (measured 3e-10 to 6e-8 relative, 1.5e-8 with
    # gaps). What matters is that it is the GLS optimum to a tiny fraction of a
    # standard error, and that the covariance is the GLS one.
    np.testing.assert_array_less(np.abs(res.values - p), 1e-4 * np.sqrt(np.diag(cov)))
    np.testing.assert_allclose(res.values, p, rtol=1e-6, atol=0)
    np.testing.assert_allclose(res.uncertainty.covariance, cov, rtol=1e-11)
    # The whitened residuals are white: the Morelli-Klein correction moves the bound
    # by its sampling scatter only (measured 0.83 - 1.01); a fit that ignores the
    # colour gets 1.34 here.
    ratio = res.uncertainty.std_coloured / res.uncertainty.std
    assert np.all(np.abs(ratio - 1) < 0.2), ratio


def test_monte_carlo_scatter_matches_the_gls_bound_and_not_the_white_one():
    est_gls, est_white = [], []
    for seed in range(40):
        r = fit(
            TRUE,
            FitRecord(_log(200 + seed), Y0),
            FREE,
            reestimate_noise=False,
            uncertainty=False,
        )
        est_gls.append(r.values)
        r = fit(
            TRUE,
            FitRecord(_log(200 + seed, stated=False), Y0),
            FREE,
            reestimate_noise=False,
            uncertainty=seed == 0,
        )
        est_white.append(r.values)
        if seed == 0:
            white_bound = r.uncertainty.std
    D = _design(T)
    gls_bound = np.sqrt(np.diag(np.linalg.inv(D.T @ np.linalg.solve(_cov(T, T >= 0), D))))
    ratio = np.std(est_gls, axis=0, ddof=1) / gls_bound
    assert np.all(np.abs(ratio - 1) < 0.35), ratio  # 40 samples: ~11% scatter
    # ignoring the coloured part, the white bound is several times too small
    assert np.all(np.std(est_white, axis=0, ddof=1) / white_bound > 1.8)


def test_reestimated_noise_level_is_the_whitened_one():
    res = fit(TRUE, FitRecord(_log(5), Y0), FREE)
    assert res.converged
    # the re-estimated level is the white sigma (a GM-inflated RMS would be ~0.09)
    assert abs(res.sigma[0]["x"][0] / SW - 1) < 0.25


def test_padding_buckets():
    assert [_bucket(n) for n in (1, 64, 65, 81, 601, 1201, 6001)] == [
        1,
        64,
        72,
        88,
        640,
        1280,
        6144,
    ]
    for n in range(1, 5000, 7):
        assert n <= _bucket(n) <= 1.125 * n + 1


def _gappy_log(rng, drop_gnss, drop_imu):
    """A 32 s log (GNSS 10 Hz with 5 ms latency, IMU 100 Hz) with the rows of the given
    outages (`[a, b)` seconds) dropped, as a CSV with empty fields reads back."""

    def channel(name, rate, drops, latency=0.0):
        t = np.round(np.arange(latency, 32.0 + 1e-9, 1.0 / rate), 6)
        keep = np.ones(t.size, bool)
        for a, b in drops:
            keep &= ~((t >= a) & (t < b))
        v = rng.standard_normal((t.size, 1))[keep]
        return Channel(name, "output:x", t[keep], v, sigma=1.0, latency=latency)

    g = channel("gnss", 10.0, drop_gnss, latency=0.005)
    m = channel("imu", 100.0, drop_imu)
    return FlightLog({"gnss": g, "imu": m})


def test_records_with_other_gaps_share_the_padded_shapes():
    from kitejax.identify._records import _build_record_data

    rng = np.random.default_rng(0)
    # 320 stamped GNSS samples (321 model times on the nominal grid of [0, 32] s):
    # 288 and 289 lie on both sides of the old bucket boundary (288 -> 288, 289 ->
    # 320) that recompiled calibration fits.
    cases = [
        ((), ()),
        (((5.0, 8.2),), ((1.0, 1.05), (20.0, 20.3))),
        (((28.8, 40.0),), ((0.0, 0.2),)),
        (((3.0, 3.1), (10.0, 13.0), (31.95, 40.0)), ((31.9, 40.0),)),
    ]
    shapes, counts = set(), set()
    for dg, dm in cases:
        log = _gappy_log(rng, dg, dm)
        counts.add((log["gnss"].t.size, log["imu"].t.size))
        rec = FitRecord(log, np.zeros(1), t0=0.0, t1=32.0, segments=3)
        data, _, _ = _build_record_data(rec, 0, ["gnss", "imu"], 1, np.ones(1))
        shapes.add(
            (data.tsave.shape,)
            + tuple((c.idx.shape, c.z.shape, c.mask.shape) for c in data.channels)
        )
        # padded rows carry zero weight; present rows keep theirs
        for c, nm in zip(data.channels, ["gnss", "imu"], strict=True):
            n = log[nm].t.size
            assert np.all(np.asarray(c.mask)[n:] == 0)
            assert np.all(np.asarray(c.mask)[:n] == 1)
            assert np.all(
                np.asarray(data.tsave).ravel()[np.asarray(c.idx)[:n]]
                == log[nm].model_times
            )
    assert len(counts) == len(cases)  # the sample counts differ ...
    assert len(shapes) == 1  # ... the padded shapes do not
    ((tsave, (gi, _, _), (mi, _, _)),) = shapes
    assert gi == (_bucket(321),) and mi == (_bucket(3201),)
    assert tsave[1] <= _bucket(-(-(321 + 3201) // 3))


MAP = """
[time]
column = "time"
[channels.x]
kind = "output:x"
columns = ["x"]
units = ["m"]
sigma = 0.05
{extra}
"""


def test_channel_map_keys_and_errors():
    csv = "time,x\n0,1\n1,2\n2,3\n"
    cm = channel_map_from_text(
        MAP.format(extra="markov_sigma = 0.1\nmarkov_tau = 3.0"), "m.toml"
    )
    ch = read_csv_text(csv, "l.csv", cm)["x"]
    assert ch.markov_sigma.tolist() == [0.1] and ch.markov_tau == 3.0
    with pytest.raises(ConfigError, match=r"m.toml:\d+.*markov_tau"):
        channel_map_from_text(MAP.format(extra="markov_sigma = 0.1"), "m.toml")
    with pytest.raises(ConfigError, match=r"m.toml:\d+.*without markov_sigma"):
        channel_map_from_text(MAP.format(extra="markov_tau = 2.0"), "m.toml")
    with pytest.raises(ConfigError, match=r"markov_sigma must be >= 0"):
        channel_map_from_text(
            MAP.format(extra="markov_sigma = -0.1\nmarkov_tau = 2.0"), "m.toml"
        )
    with pytest.raises(ValueError, match="needs the white-noise sigma"):
        Channel("c", "output:c", T, np.zeros((81, 1)), markov_sigma=[0.1], markov_tau=1.0)


def test_report_shows_the_whitened_residuals_of_a_gls_channel(tmp_path):
    from kitejax.identify._report import _series, write_report

    res = fit(TRUE, FitRecord(_log(7), Y0), FREE, reestimate_noise=False)
    (label, t, z, y, e, unit, ew) = _series(res, 0)[0]
    assert ew is not None

    # the raw residual of a Gauss-Markov channel is correlated, the whitened one not
    def r1(x):
        x = x - x.mean()
        return float(x[1:] @ x[:-1] / (x @ x))

    assert r1(e) > 0.25 and abs(r1(ew)) < 0.25
    paths = write_report(res, tmp_path / "rep")
    assert os.path.exists(paths["autocorr"])
