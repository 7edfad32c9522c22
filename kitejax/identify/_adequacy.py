"""Model adequacy after a fit: does the fitted model explain every logged channel?

A converged optimiser says only that the cost stopped falling. When the model cannot
reproduce the data (a missing aerodynamic term, a wrong mass, a unit or time scale
that is off, too few free parameters), the fit still converges, and the noise
re-estimation turns the misfit into larger noise levels, so that the standard errors
look fine. The adequacy check therefore compares every channel component's residual
with the noise the sensor is *stated* to have, never with the re-estimated level.

Per record, channel and component (over the samples present) it computes

- `rms`: the residual RMS `sqrt(mean e^2)`, `e = z - y`;
- `sigma_stated`: the stated noise standard deviation, white and Gauss-Markov parts
  together, `sqrt(sigma^2 + markov_sigma^2)` (the record's `FitRecord.sigma` override,
  else the channel's `sigma` from the channel map or sensors file), and `ratio =
  rms / sigma_stated`;
- `sigma_fit`: the noise level the fit used at the end (re-estimated unless
  `reestimate_noise=False`), for comparison only;
- `r2 = 1 - sum e^2 / sum (z - mean z)^2` and Theil's inequality coefficient
  `tic = rms / (sqrt(mean z^2) + sqrt(mean y^2))`;
- `signal`: the standard deviation of the measured values, and `noise_floor`: the
  data's own sample-to-sample scatter `RMS(second difference of z) / sqrt(6)` (for a
  signal that is smooth over three samples, the white noise of the data);
- whiteness of the residual as the fit weighs it (whitened where the channel states a
  Gauss-Markov part, so that a correct model leaves white residuals): the lag-1
  autocorrelation `lag1` of the demeaned residual and the Ljung-Box statistic `q` over
  `q_lags` lags (white residuals: `q` about `q_lags`, below `q_99` with 99 %
  probability).

Verdict, per component with at least `MIN_SAMPLES` samples (thresholds are the module
constants below):

1. **noise**: with a stated sigma, `rms > RMS_FACTOR * sigma_stated` (3) is not
   explained, unless the model error is a small fraction of the channel's variation
   (`rms <= SMALL_FRACTION * signal`, 5 %, i.e. `R^2 > 0.9975`): real sensors carry
   gusts, swings and filtering that no model reproduces to the sensor's noise, and a
   residual of a few per cent of the signal is the model error a good fit leaves;
2. **variance**: `r2 < 0` on a component with signal (`signal > SIGNAL_FACTOR *
   reference`, the reference being the stated sigma, else the noise floor): the model
   explains less than the channel's mean;
3. **colour**: without a stated sigma, a residual whose lag-1 autocorrelation exceeds
   `LAG1_MAX` (0.9: the residual is more than 3.2 times its own sample-to-sample part)
   and is larger than `RMS_FACTOR` times the noise floor and `SMALL_FRACTION` of the
   signal: a systematic error, not noise. With a stated sigma the colour is reported
   (`coloured`) but is no verdict of its own: the noise test already bounds the size
   of the model error, and coloured residuals of a fit within the stated noise are
   handled by the coloured-residual standard errors.

A fit is a **misfit** when any component is not explained. `Adequacy.summary` words
the worst one (largest ratio to its reference) first, e.g. "the model does not explain
gnss_pos north: RMS 91.6 m against the stated 0.8 m (R^2 -89)".
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["Adequacy", "ChannelAdequacy", "adequacy", "format_adequacy"]

RMS_FACTOR = 3.0
SMALL_FRACTION = 0.05
SIGNAL_FACTOR = 3.0
LAG1_MAX = 0.9
MIN_SAMPLES = 10
Q_LAGS = 20

CRITERIA = dict(
    rms_factor=RMS_FACTOR,
    small_fraction=SMALL_FRACTION,
    signal_factor=SIGNAL_FACTOR,
    lag1_max=LAG1_MAX,
    min_samples=MIN_SAMPLES,
    q_lags=Q_LAGS,
)


@dataclasses.dataclass(frozen=True)
class ChannelAdequacy:
    """Adequacy of one channel component of one record (see the module docstring).

    `sigma_source` is `"record"` (a `FitRecord.sigma` override), `"channel"` (the
    channel's stated sigma) or `"none"` (no stated sigma: `ratio` is then against the
    noise floor). `explained` is the verdict and `reasons` the failed criteria in
    words; `coloured` flags `lag1 > LAG1_MAX` whatever the verdict."""

    record: int
    channel: str
    component: str
    unit: str
    n: int
    rms: float
    sigma_stated: float | None
    sigma_source: str
    sigma_fit: float
    ratio: float
    r2: float
    tic: float
    signal: float
    noise_floor: float
    lag1: float
    q: float
    q_lags: int
    q_99: float
    coloured: bool
    explained: bool
    reasons: tuple[str, ...] = ()
    single: bool = False

    @property
    def label(self) -> str:
        """`channel component` (the channel alone for a one-component channel; with
        the record for a joint fit's later records)."""
        rec = f" (record {self.record})" if self.record else ""
        comp = "" if self.single else f" {self.component}"
        return f"{self.channel}{comp}{rec}"

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["reasons"] = list(self.reasons)
        return d


@dataclasses.dataclass(frozen=True)
class Adequacy:
    """Adequacy of a whole fit: `rows` (one [`ChannelAdequacy`][] per record, channel
    and component), `misfit` (some component is not explained), `summary` (the
    verdict in words: empty when every channel is explained) and the `criteria`
    (thresholds) used."""

    rows: tuple[ChannelAdequacy, ...]
    misfit: bool
    summary: str
    criteria: dict

    def unexplained(self) -> list[ChannelAdequacy]:
        """The components that are not explained, worst first."""
        bad = [r for r in self.rows if not r.explained]
        return sorted(bad, key=_severity, reverse=True)

    def as_dict(self) -> dict:
        return dict(
            misfit=self.misfit,
            summary=self.summary,
            criteria=dict(self.criteria),
            channels=[r.as_dict() for r in self.rows],
        )


# ----------------------------------------------------------------------------------------
# Statistics of one component
# ----------------------------------------------------------------------------------------


def noise_floor(z: np.ndarray) -> float:
    """The white-noise level of a series from its own scatter: `RMS(second difference)
    / sqrt(6)` (exact for white noise on a signal that is linear over three samples;
    NaN for fewer than 3 samples)."""
    z = np.asarray(z, float)
    if z.shape[0] < 3:
        return math.nan
    d2 = z[2:] - 2.0 * z[1:-1] + z[:-2]
    return float(np.sqrt(np.mean(d2**2) / 6.0))


def whiteness(e: np.ndarray, lags: int = Q_LAGS) -> tuple[float, float, int]:
    """`(lag1, q, h)`: the lag-1 autocorrelation of the demeaned series `e` and its
    Ljung-Box statistic `q = n (n + 2) sum_{k=1}^{h} r_k^2 / (n - k)` over `h =
    min(lags, n // 5)` lags (NaN, NaN, 0 for a constant or too short series)."""
    e = np.asarray(e, float)
    n = e.shape[0]
    e = e - e.mean() if n else e
    c0 = float(e @ e)
    h = int(min(lags, n // 5))
    if n < 3 or not c0 > 0:
        return math.nan, math.nan, 0
    r = np.array([float(e[:-k] @ e[k:]) / c0 for k in range(1, max(h, 1) + 1)])
    q = float(n * (n + 2) * np.sum(r[:h] ** 2 / (n - np.arange(1, h + 1)))) if h else 0.0
    return float(r[0]), (q if h else math.nan), h


def chi2_99(h: int) -> float:
    """99 % point of the chi-square distribution with `h` degrees of freedom
    (Wilson-Hilferty; within 1 % for h >= 3)."""
    if h <= 0:
        return math.nan
    a = 2.0 / (9.0 * h)
    return float(h * (1.0 - a + 2.3263478740408408 * math.sqrt(a)) ** 3)


def _fmt(x: float, unit: str) -> str:
    return f"{x:.3g} {unit}".rstrip()


def _verdict(n, rms, stated, r2, signal, floor, lag1, unit) -> tuple[str, ...]:
    """The failed criteria of one component, in words (empty: explained)."""
    if n < MIN_SAMPLES or not math.isfinite(rms):
        return ()
    reasons = []
    small = math.isfinite(signal) and rms <= SMALL_FRACTION * signal
    if stated is not None and rms > RMS_FACTOR * stated and not small:
        reasons.append(f"RMS {_fmt(rms, unit)} against the stated {_fmt(stated, unit)}")
    ref = stated if stated is not None else floor
    has_signal = math.isfinite(ref) and signal > SIGNAL_FACTOR * ref
    if has_signal and math.isfinite(r2) and r2 < 0.0:
        reasons.append(f"R^2 {r2:.3g}: it explains less than the mean")
    if (
        stated is None
        and math.isfinite(lag1)
        and lag1 > LAG1_MAX
        and math.isfinite(floor)
        and rms > RMS_FACTOR * floor
        and not small
    ):
        reasons.append(
            f"residuals strongly coloured (lag-1 autocorrelation {lag1:.3f}; RMS "
            f"{_fmt(rms, unit)} against the data's own scatter {_fmt(floor, unit)}, "
            f"no stated sigma)"
        )
    return tuple(reasons)


def component_adequacy(z, y, e, w, *, stated, sigma_fit, **labels) -> ChannelAdequacy:
    """[`ChannelAdequacy`][] of one component.

    **Arguments:** `z` measured, `y` predicted, `e` residual (as the report computes
    it, e.g. wrapped angles), `w` the residual as the fit weighs it (whitened for a
    stated Gauss-Markov part), all (N,) with NaN at gaps; `stated` the stated sigma
    (or None), `sigma_fit` the fit's level; `labels`: `record`, `channel`,
    `component`, `unit`, `sigma_source` and optionally `single` (a one-component
    channel).
    """
    z, y, e, w = (np.asarray(a, float) for a in (z, y, e, w))
    ok = np.isfinite(z) & np.isfinite(y) & np.isfinite(e) & np.isfinite(w)
    zj, yj, ej, wj = z[ok], y[ok], e[ok], w[ok]
    n = int(ok.sum())
    nan = math.nan
    rms = float(np.sqrt(np.mean(ej**2))) if n else nan
    ss = float(np.sum((zj - zj.mean()) ** 2)) if n else 0.0
    r2 = 1.0 - float(np.sum(ej**2)) / ss if ss > 0 else nan
    den = float(np.sqrt(np.mean(zj**2)) + np.sqrt(np.mean(yj**2))) if n else 0.0
    tic = rms / den if den > 0 else nan
    signal = float(np.std(zj)) if n else nan
    floor = noise_floor(zj)
    lag1, q, h = whiteness(wj)
    ref = stated if stated is not None else floor
    ratio = rms / ref if ref is not None and ref > 0 else nan
    reasons = _verdict(n, rms, stated, r2, signal, floor, lag1, labels["unit"])
    return ChannelAdequacy(
        n=n,
        rms=rms,
        sigma_stated=stated,
        sigma_fit=float(sigma_fit),
        ratio=float(ratio),
        r2=r2,
        tic=tic,
        signal=signal,
        noise_floor=floor,
        lag1=lag1,
        q=q,
        q_lags=h,
        q_99=chi2_99(h),
        coloured=bool(math.isfinite(lag1) and lag1 > LAG1_MAX),
        explained=not reasons,
        reasons=reasons,
        **labels,
    )


# ----------------------------------------------------------------------------------------
# A whole fit
# ----------------------------------------------------------------------------------------


def stated_sigma(record, channel) -> tuple[np.ndarray | None, str]:
    """`(sigma (d,), source)`: the stated total noise standard deviation of a channel
    in a record (white and Gauss-Markov parts), from the record's `sigma` override
    (`"record"`) or the channel (`"channel"`); `(None, "none")` when neither states
    one."""
    d = channel.dim
    given = dict(record.sigma or {})
    if channel.name in given:
        white = np.broadcast_to(np.asarray(given[channel.name], float), (d,))
        source = "record"
    elif channel.sigma is not None:
        white = np.asarray(channel.sigma, float)
        source = "channel"
    else:
        return None, "none"
    markov = getattr(channel, "markov_sigma", None)
    total = white**2 + (0.0 if markov is None else np.asarray(markov, float) ** 2)
    return np.sqrt(total), source


def _weighted_rows(result) -> dict:
    """Per `(record, channel)` the (N, d) residual as the fit weighs it (whitened and
    scaled), or None when the result carries no weighted residual."""
    wr = result.extra.get("weighted_residual")
    if wr is None:
        return {}
    wr = np.asarray(wr)
    out = {}
    for k, c, off, N, d in result.residual_layout:
        if k >= 0 and not c.startswith("#"):
            out[(k, c)] = wr[off : off + N * d].reshape(N, d)
    return out


def adequacy(result) -> Adequacy:
    """The [`Adequacy`][] of a fit: every record, channel and component of a
    [`FitResult`][kitejax.FitResult] (see the module docstring for the criteria)."""
    weighted = _weighted_rows(result)
    rows = []
    for k, rec in enumerate(result.records):
        for c in result.channel_names[k]:
            ch = rec.log[c]
            stated, source = stated_sigma(rec, ch)
            e = np.asarray(result.residuals[k][c], float)
            y = np.asarray(result.predictions[k][c], float)
            w = weighted.get((k, c))
            w = e if w is None else np.where(ch.valid, w, np.nan)
            for j in range(ch.dim):
                rows.append(
                    component_adequacy(
                        ch.values[:, j],
                        y[:, j],
                        e[:, j],
                        w[:, j],
                        stated=None if stated is None else float(stated[j]),
                        sigma_fit=float(result.sigma[k][c][j]),
                        record=k,
                        channel=c,
                        component=ch.components[j],
                        unit=ch.units[j],
                        sigma_source=source,
                        single=ch.dim == 1,
                    )
                )
    bad = sorted((r for r in rows if not r.explained), key=_severity, reverse=True)
    return Adequacy(tuple(rows), bool(bad), _summary(bad), dict(CRITERIA))


def _severity(r: ChannelAdequacy) -> float:
    """How far a component is from being explained (its RMS over its reference,
    at least 1 + |R^2| for a negative R^2), for ordering."""
    s = r.ratio if math.isfinite(r.ratio) else 0.0
    if math.isfinite(r.r2) and r.r2 < 0:
        s = max(s, 1.0 - r.r2)
    return s


def _summary(bad: list[ChannelAdequacy]) -> str:
    """The verdict in words: the worst component with its reasons, then the others."""
    if not bad:
        return ""
    worst = bad[0]
    text = f"the model does not explain {worst.label}: {'; '.join(worst.reasons)}"
    if len(bad) > 1:
        others = [r.label for r in bad[1:4]]
        more = f" and {len(bad) - 4} more" if len(bad) > 4 else ""
        text += f" (nor {', '.join(others)}{more})"
    return text


def row_cells(r: ChannelAdequacy) -> tuple[str, str, str]:
    """The stated sigma, the RMS ratio (`*`: to the noise floor) and the verdict of one
    component, as the adequacy tables print them."""
    stated = "-" if r.sigma_stated is None else f"{r.sigma_stated:.3g}"
    ratio = f"{r.ratio:.3g}" + ("*" if r.sigma_stated is None else "")
    verdict = "explained" if r.explained else "NOT EXPLAINED"
    if r.coloured and r.explained:
        verdict += " (coloured)"
    return stated, ratio, verdict


def format_adequacy(adq: Adequacy) -> str:
    """The adequacy table printed by `kitejax fit`: per component the RMS, the stated
    and the fitted noise, RMS over the stated (or the noise floor, marked `*`), R^2,
    Theil's coefficient, the lag-1 autocorrelation and the verdict."""
    w = max([len(r.label) for r in adq.rows] + [9])
    head = (
        f"{'channel':<{w}}  {'RMS':>10}  {'stated':>10}  {'fitted':>10}  "
        f"{'RMS/stated':>10}  {'R^2':>8}  {'TIC':>6}  {'lag-1':>6}  verdict"
    )
    lines = [head, "-" * len(head)]
    for r in adq.rows:
        stated, ratio, verdict = row_cells(r)
        lines.append(
            f"{r.label:<{w}}  {r.rms:>10.3g}  {stated:>10}  {r.sigma_fit:>10.3g}  "
            f"{ratio:>10}  {r.r2:>8.3g}  {r.tic:>6.2g}  {r.lag1:>6.2f}  {verdict}"
        )
    if any(r.sigma_stated is None for r in adq.rows):
        lines.append(
            "* no stated sigma: RMS over the data's own sample-to-sample scatter"
        )
    return "\n".join(lines)
