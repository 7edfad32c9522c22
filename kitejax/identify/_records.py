"""The records of a fit: logs with their initial states, the sample grids and weights.

Each record is simulated ONCE at the sorted union of its channels' model times; each
channel then gathers its own samples. NaN gaps get zero weight. Channels that state a
coloured (Gauss-Markov) noise part are whitened in innovation form (generalised least
squares). For multiple shooting (Ribeiro et al. 2020) the record is cut into segments
integrated as one vmapped batch; their start states come from a start simulation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..analysis._simulate import simulate
from ..systems._base import AbstractSystem

__all__ = ["FitRecord"]


@dataclasses.dataclass(frozen=True)
class FitRecord:
    """One record (drop, flight segment) to fit.

    - `log`: a `FlightLog`.
    - `y0`: initial state at `t0` (start values of free initial-state entries).
    - `t0`, `t1`: simulated span (default: the span of the channels' model times).
    - `controls`: an `AbstractControl` (known inputs) or `None`.
    - `channels`: names of the channels to fit (default: every channel whose kind is not
      `"control"`: controls are inputs, not outputs).
    - `measurements`: optional mapping channel name -> `AbstractMeasurement` overriding
      `measurement_for(channel, system)`.
    - `sigma`: optional mapping channel name -> (d,) start noise levels overriding the
      channel's own `sigma`.
    - `segments`: number of multiple-shooting segments (1 = single shooting).
    """

    log: Any
    y0: Any
    t0: float | None = None
    t1: float | None = None
    controls: Any = None
    channels: Sequence[str] | None = None
    measurements: Mapping[str, Any] | None = None
    sigma: Mapping[str, Any] | None = None
    segments: int = 1


class _ChannelData(eqx.Module):
    idx: Array  # (N,) int: row in the flattened (segments * L) save grid
    t: Array  # (N,) model times (s)
    z: Array  # (N, d) data with NaN replaced by 0
    mask: Array  # (N, d) 1.0 present, 0.0 gap or padding
    # Innovation-form whitening of a stated coloured noise (Channel.markov_sigma):
    # (3, N, d) coefficients (phi, gain, 1/sqrt(S)) of `_whiten`, or None (white).
    white: Array | None = None


class _RecordData(eqx.Module):
    tsave: Array  # (K, L) save times per segment (padded with the segment end)
    tb: Array  # (K + 1,) segment boundaries
    channels: tuple[_ChannelData, ...]
    controls: Any
    state_scale: Array  # (n,) scale of each state for continuity residuals
    names: tuple[str, ...] = eqx.field(static=True)
    jump_ts: Any = None


def _measurement_models(rec: FitRecord, names, system) -> dict:
    from ._measurement import measurement_for

    out = {}
    given = dict(rec.measurements or {})
    for nm in names:
        out[nm] = given[nm] if nm in given else measurement_for(rec.log[nm], system)
    return out


def _record_channels(rec: FitRecord) -> list[str]:
    if rec.channels is not None:
        names = list(rec.channels)
        for nm in names:
            rec.log[nm]  # raises KeyError naming the channels
        return names
    return [ch.name for ch in rec.log if ch.kind != "control"]


def _bucket(n: int) -> int:
    """Round a sample count up to one of a few sizes per octave (at most 12.5% more)."""
    if n <= 64:
        return int(n)
    step = 1 << (int(math.floor(math.log2(n))) - 3)
    return int(-(-n // step) * step)


def _missing_times(tm: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """The samples a regularly sampled channel misses on `[t0, t1]`: the points of its
    nominal grid (its first time plus multiples of its median interval) with no sample.

    Logs drop the rows of an outage (a CSV row with empty fields), so the sample count
    of one nominal channel varies with its gaps; the nominal grid does not. Empty for
    fewer than 2 samples, and for a channel whose grid would more than double its count
    (irregular sampling, or a channel covering a small part of the record): padding is
    then to its own count."""
    if tm.shape[0] < 2:
        return tm[:0]
    dt = float(np.median(np.diff(tm)))
    if not dt > 0:
        return tm[:0]
    k = np.round((tm - tm[0]) / dt).astype(np.int64)
    lo = -math.floor((tm[0] - t0) / dt + 1e-6)
    hi = int(k[-1]) + math.floor((t1 - tm[-1]) / dt + 1e-6)
    if hi - lo + 1 > 2 * tm.shape[0]:
        return tm[:0]
    grid = np.arange(min(lo, 0), max(hi, int(k[-1])) + 1)
    return tm[0] + dt * np.setdiff1d(grid, k)


def _nominal_count(tm: np.ndarray, t0: float, t1: float) -> int:
    """Padded length of a channel: its nominal sample count on `[t0, t1]`, bucketed.
    Records of the same nominal channel (other gaps, e.g. noise realisations) then
    share every compiled function; padded rows carry zero weight."""
    return _bucket(tm.shape[0] + _missing_times(tm, t0, t1).shape[0])


def _nominal_union(union: np.ndarray, times, t0: float, t1: float) -> np.ndarray:
    """`union` (sorted model times of all channels) plus the missing samples of each
    channel that no other channel has (within a microsecond fraction of the smallest
    interval): the union a gapless log of the same channels would have, for padding."""
    extra = [_missing_times(tm, t0, t1) for tm in times]
    extra = np.concatenate([union[:0], *extra])
    if extra.size == 0:
        return union
    steps = [np.median(np.diff(tm)) for tm in times if tm.shape[0] > 1]
    tol = 1e-6 * float(min(steps)) if steps else 0.0
    extra = np.unique(extra)
    near = np.searchsorted(union, extra)
    lo = np.abs(extra - union[np.clip(near - 1, 0, union.size - 1)])
    hi = np.abs(extra - union[np.clip(near, 0, union.size - 1)])
    new = extra[np.minimum(lo, hi) > tol]
    if new.size > 1:
        new = new[np.concatenate([[True], np.diff(new) > tol])]
    return np.sort(np.concatenate([union, new]))


def _whitening(ch, t: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """Whitening coefficients of a channel with a stated Gauss-Markov noise part, or
    None: (3, N, d) arrays `(phi, gain, 1/sqrt(S))` of [`_whiten`][].

    Component j's noise covariance is `sigma_j^2 R_j` with `R_j = I + (s_j/sigma_j)^2
    exp(-|t_a - t_b| / tau)` (white `sigma`, Gauss-Markov `markov_sigma` = s, `markov_tau`
    = tau), restricted to the present samples. Its whitening `L_j^{-1} r` (`L_j` the
    Cholesky factor, rows in time order) is the innovation sequence of the scalar
    Kalman filter of that state-space noise model, `nu_k / sqrt(S_k)`: O(N) time and
    memory instead of an N x N factor, and the whitened residual up to any time depends
    only on the data up to that time (horizon windows stay consistent). The gains and
    innovation variances depend only on the times and the gaps, so they are computed
    here once; gap and padding rows get no update and a zero output."""
    ms = getattr(ch, "markov_sigma", None)
    if ms is None or not np.any(np.asarray(ms) > 0):
        return None
    N, d = mask.shape
    q = (np.asarray(ms, float) / np.asarray(ch.sigma, float)) ** 2  # (d,) GM variance
    dt = np.diff(t, append=t[-1])
    phi_k = np.exp(-np.maximum(dt, 0.0) / float(ch.markov_tau))  # k -> k + 1
    phi = np.empty((N, d))
    gain = np.empty((N, d))
    isq = np.empty((N, d))
    P = q.copy()  # prior variance of the Gauss-Markov state (stationary start)
    for k in range(N):
        m = mask[k] > 0
        S = P + 1.0
        K = np.where(m, P / S, 0.0)
        isq[k] = np.where(m, 1.0 / np.sqrt(S), 0.0)
        gain[k] = K
        phi[k] = phi_k[k]
        P_post = P * (1.0 - K)
        P = phi_k[k] ** 2 * P_post + q * (1.0 - phi_k[k] ** 2)
    return np.stack([phi, gain, isq])


def _whiten(white, r):
    """Whitened residuals (N, d) from raw ones (zero at gaps), a `lax.scan` of the
    innovation recursion `nu_k = r_k - x_k`, `x_{k+1} = phi_k (x_k + K_k nu_k)`."""
    phi, gain, isq = white[0], white[1], white[2]

    def step(x, inp):
        rk, ph, K, s = inp
        nu = rk - x
        return ph * (x + K * nu), nu * s

    _, e = jax.lax.scan(step, jnp.zeros(r.shape[1], r.dtype), (r, phi, gain, isq))
    return e


def _whiten_np(cd: _ChannelData, raw: np.ndarray) -> np.ndarray:
    """numpy: whitened raw residuals (N, d) of one channel (NaN/gaps as 0), unweighted."""
    raw = np.where(np.isfinite(raw), raw, 0.0)
    if cd.white is None:
        return raw
    return np.asarray(_whiten(jnp.asarray(cd.white), jnp.asarray(raw)))


def _jump_times(controls):
    """Known discontinuities of the controls, as the fit passes them to the solver."""
    if controls is None or not hasattr(type(controls), "jump_times"):
        return None
    jt = controls.jump_times()
    return None if jt is None else jnp.asarray(jt)


def _build_record_data(
    rec: FitRecord, k: int, names: list[str], n: int, sim_scale
) -> tuple[_RecordData, float, float]:
    log = rec.log
    chans = [log[nm] for nm in names]
    if not chans:
        raise ValueError(f"record {k}: no channels to fit")
    tm_all = np.concatenate([c.model_times for c in chans])
    t0 = float(np.min(tm_all)) if rec.t0 is None else float(rec.t0)
    t1 = float(np.max(tm_all)) if rec.t1 is None else float(rec.t1)
    if not t1 > t0:
        raise ValueError(f"record {k}: need t1 > t0, got t0={t0}, t1={t1}")
    log.select(names).check_within(t0, t1)
    K = int(rec.segments)
    if K < 1:
        raise ValueError(f"record {k}: segments must be >= 1, got {rec.segments}")
    union = np.unique(tm_all)
    tb = np.linspace(t0, t1, K + 1)
    # Segment of each union time: [tb_j, tb_{j+1}) with the last segment closed.
    seg = np.clip(np.searchsorted(tb, union, side="right") - 1, 0, K - 1)
    per = [union[seg == j] for j in range(K)]
    # Save grid padded to the nominal union (a gapless log's) per segment, bucketed.
    nom = _nominal_union(union, [c.model_times for c in chans], t0, t1)
    nseg = np.bincount(np.clip(np.searchsorted(tb, nom, side="right") - 1, 0, K - 1))
    L = _bucket(max(1, int(nseg.max()), max(len(p) for p in per)))
    tsave = np.empty((K, L))
    flat_index = {}
    for j, p in enumerate(per):
        tsave[j, : len(p)] = p
        tsave[j, len(p) :] = tb[j + 1]
        for i, tt in enumerate(p):
            flat_index[tt] = j * L + i
    cds = []
    for c in chans:
        # Padded to the bucketed nominal length (zero-weight rows at the end, at the
        # last sample): logs of the same channels (e.g. noise realisations with other
        # gaps) then share every compiled function.
        tm = c.model_times
        N = tm.shape[0]
        pad = _nominal_count(tm, t0, t1) - N
        idx = np.array([flat_index[tt] for tt in tm], dtype=np.int32)
        idx = np.concatenate([idx, np.full(pad, idx[-1], np.int32)])
        mask = (~np.isnan(c.values)).astype(np.float64)
        mask = np.concatenate([mask, np.zeros((pad, mask.shape[1]))])
        z = np.where(mask[:N] > 0, c.values, 0.0)
        z = np.concatenate([z, np.zeros((pad, z.shape[1]))])
        tp = np.concatenate([tm, np.full(pad, tm[-1])])
        white = _whitening(c, tp, mask)
        cds.append(
            _ChannelData(
                idx=jnp.asarray(idx),
                t=jnp.asarray(tp),
                z=jnp.asarray(z),
                mask=jnp.asarray(mask),
                white=None if white is None else jnp.asarray(white),
            )
        )
    data = _RecordData(
        tsave=jnp.asarray(tsave),
        tb=jnp.asarray(tb),
        channels=tuple(cds),
        controls=rec.controls,
        state_scale=jnp.asarray(sim_scale),
        names=tuple(names),
        jump_ts=_jump_times(rec.controls),
    )
    return data, t0, t1


def _rms(r: np.ndarray) -> np.ndarray:
    """RMS over the finite entries of each column (NaN where a column has none)."""
    ok = np.isfinite(r)
    n = ok.sum(axis=0)
    ss = np.where(ok, r, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(ss.sum(axis=0) / n)


def _noise_residual(cd: _ChannelData, ch, raw) -> np.ndarray:
    """Residuals of one channel as the noise model sees them: whitened when the
    channel states a coloured part, unpadded, NaN at gaps (for noise levels)."""
    N = ch.values.shape[0]
    r = _whiten_np(cd, np.asarray(raw))[:N]
    return np.where(ch.valid, r, np.nan)


def _initial_sigma(rec, names, preds_k, reestimate: bool):
    """Start noise levels: record override, else channel sigma, else RMS of the start
    residuals. When the noise is re-estimated anyway, the start level is at least the
    RMS of the start residuals: far from the optimum this keeps `J^T R^-1 J` of the
    size of the number of samples, so that Levenberg-Marquardt's (identity) damping
    acts from the first step instead of after many rejected ones."""
    out = []
    given = dict(rec.sigma or {})
    for nm, pred in zip(names, preds_k, strict=True):
        ch = rec.log[nm]
        rms = _rms(np.asarray(pred))
        rms = np.where(np.isfinite(rms) & (rms > 0), rms, 0.0)
        if nm in given:
            s = np.broadcast_to(np.asarray(given[nm], float), (ch.dim,)).copy()
        elif ch.sigma is not None:
            s = np.array(ch.sigma, float)
            if reestimate:
                s = np.maximum(s, rms)
        else:
            s = np.where(rms > 0, rms, 1.0)
        if not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError(
                f"channel {nm!r}: noise sigma must be finite and > 0, got {s}"
            )
        out.append(s)
    return out


@dataclasses.dataclass(frozen=True)
class _RecordSet:
    """The records of a fit after checking: channels fitted, measurement models and
    initial states (float arrays of the state's shape), one entry per record."""

    records: list[FitRecord]
    channel_names: list[list[str]]
    measurements: list[dict]
    y0s: list[Array]


def prepare_records(system: AbstractSystem, records: list[FitRecord]) -> _RecordSet:
    """Stage: the channels, measurement models and checked initial states of each
    record.

    **Arguments:**

    - `system`: the system being fitted (measurement models are built for it).
    - `records`: the [`FitRecord`][]s.

    **Returns:** a `_RecordSet`. Raises `ValueError` for an initial state of the wrong
    shape or with non-finite entries, naming the record.
    """
    n = len(system.state_names())
    dtype = jnp.zeros(()).dtype
    chan_names = [_record_channels(r) for r in records]
    meas = [
        _measurement_models(r, nm, system)
        for r, nm in zip(records, chan_names, strict=True)
    ]
    y0s = []
    for k, r in enumerate(records):
        y0 = jnp.asarray(r.y0, dtype=dtype)
        if y0.shape != (n,):
            raise ValueError(
                f"record {k}: y0 must have shape ({n},) for {type(system).__name__} "
                f"(states {system.state_names()}), got {y0.shape}"
            )
        if not bool(jnp.all(jnp.isfinite(y0))):
            raise ValueError(f"record {k}: y0 is not finite: {np.asarray(y0)}")
        y0s.append(y0)
    return _RecordSet(records, chan_names, meas, y0s)


def record_grids(system: AbstractSystem, rs: _RecordSet, cfg) -> tuple:
    """Stage: the sample grids of every record and its multiple-shooting start states.

    **Arguments:**

    - `system`: the system at the start values.
    - `rs`: the `_RecordSet`.
    - `cfg`: the `_SimConfig` (tolerances of the start simulation).

    **Returns:** `(datas, spans, seg_states)`: per record the `_RecordData`, the
    simulated span `(t0, t1)` and the (segments - 1, n) segment start states (taken
    from a single-shooting simulation at the start values; empty for one segment).
    """
    n = len(system.state_names())
    # Data grids (segments need state scales from a start simulation: use 1 first).
    datas, spans = [], []
    for k, (r, nm) in enumerate(zip(rs.records, rs.channel_names, strict=True)):
        d, t0, t1 = _build_record_data(r, k, nm, n, np.ones(n))
        datas.append(d)
        spans.append((t0, t1))
    seg_states = []
    for k, (r, d) in enumerate(zip(rs.records, datas, strict=True)):
        ss, scale = _segment_starts(system, r, k, d, rs.y0s[k], cfg)
        seg_states.append(ss)
        if scale is not None:
            datas[k] = eqx.tree_at(lambda dd: dd.state_scale, d, jnp.asarray(scale))
    return datas, spans, seg_states


def _segment_starts(system, r: FitRecord, k: int, d: _RecordData, y0, cfg):
    """(segment start states (K - 1, n), state scales or None) of record `k` from a
    single-shooting simulation at the start values."""
    n = y0.shape[0]
    K = int(r.segments)
    if K == 1:
        return jnp.zeros((0, n), y0.dtype), None
    tb = np.asarray(d.tb)
    sol = simulate(
        system,
        y0,
        tb[0],
        tb[-1],
        ts=jnp.asarray(tb),
        controls=r.controls,
        rtol=cfg.rtol,
        atol=cfg.atol,
        max_steps=cfg.max_steps,
        throw=False,
    )
    ys = np.asarray(sol.ys)
    if not np.all(np.isfinite(ys)):
        raise ValueError(
            f"record {k}: the start simulation fails before t1 (cannot initialise "
            f"{K} shooting segments); result {sol.result}"
        )
    scale = np.std(ys, axis=0) + 1e-3 * (np.max(np.abs(ys), axis=0) + 1.0)
    return jnp.asarray(ys[1:-1]), scale


# Kinds checked against the initial state, with the smallest offset worth a warning.
_START_CHECKS = {
    "position_ned": ("position", 1.0, "m"),
    "velocity_ned": ("velocity", 0.5, "m/s"),
}


def _free_states(resolved, n_records: int) -> list[list[int]]:
    """Per record, the state indices freed by name (`y0[i]`, `y0.<alias>`)."""
    out: list[list[int]] = [[] for _ in range(n_records)]
    for _, kind, k, ref, _ in resolved or ():
        if kind == "y0":
            out[k].append(int(ref))
    return out


def _absorbed(meas, system, t, y0, controls, m0, idx) -> bool:
    """Whether the free initial-state entries `idx` can move the measurement (`m0` at
    `y0`) in every direction: its sensitivity to them (central differences, the
    measurement's own evaluation) has full row rank, so the fit removes the offset."""
    if not idx:
        return False
    y = np.asarray(y0, dtype=float)
    cols = []
    for i in idx:
        h = 1e-4 * max(1.0, abs(float(y[i])))
        yp = y.copy()
        yp[i] += h
        mp = np.asarray(meas(system, t, jnp.asarray(yp), controls))
        cols.append((mp - m0).reshape(-1) / h)
    S = np.stack(cols, axis=1)
    return (
        int(np.linalg.matrix_rank(S, tol=1e-6 * max(np.abs(S).max(), 1e-300)))
        >= S.shape[0]
    )


def initial_state_warnings(
    system: AbstractSystem, rs: _RecordSet, free: bool = False, resolved=None
) -> list[str]:
    """Stage: compare every record's initial state with its log's first GNSS samples.

    The position and velocity the measurement models predict from `y0` at the start
    are compared with the first valid sample within 1 s of it.

    **Arguments:** the system (at the start values), the `_RecordSet`, whether the
    fit frees the whole initial state anyway, and the resolved free names (output of
    `resolve_parameters`; the free `y0` entries).

    **Returns:** one message per record and quantity where the two differ by more
    than 3 noise standard deviations (and at least 1 m or 0.5 m/s), unless the
    fit frees the entries of the initial state that determine that quantity.
    """
    out = []
    if free:
        return out
    freed = _free_states(resolved, len(rs.records))
    for k, (r, names) in enumerate(zip(rs.records, rs.channel_names, strict=True)):
        for nm in names:
            ch = r.log[nm]
            if ch.kind not in _START_CHECKS:
                continue
            what, floor, unit = _START_CHECKS[ch.kind]
            tm = np.asarray(ch.model_times)
            t0 = float(tm[0]) if r.t0 is None else float(r.t0)
            ok = np.flatnonzero(ch.valid.all(axis=1) & (tm >= t0) & (tm <= t0 + 1.0))
            if ok.size == 0:
                continue
            i = int(ok[0])
            meas = rs.measurements[k][nm]
            m = np.asarray(meas(system, tm[i], rs.y0s[k], r.controls))
            off = float(np.linalg.norm(np.asarray(ch.values[i]) - m))
            sig = 0.0 if ch.sigma is None else float(np.linalg.norm(ch.sigma))
            if ch.markov_sigma is not None:
                sig = math.hypot(sig, float(np.linalg.norm(ch.markov_sigma)))
            if off > max(3.0 * sig, floor) and not _absorbed(
                meas, system, tm[i], rs.y0s[k], r.controls, m, freed[k]
            ):
                out.append(
                    f"record {k}: the initial {what} is {off:.3g} {unit} from the "
                    f"log's first {nm!r} sample (t = {tm[i]:.6g} s; noise {sig:.3g} "
                    f"{unit}): check y0 or free_initial=True"
                )
    return out


def unpad(rs: _RecordSet, datas, n: int, preds, n_rows: int):
    """Per record, per channel the raw residuals (NaN at gaps) and predictions without
    the padding rows, the residual layout `(record, channel, offset, N, d)` and the
    rows of the (padded) weighted residual vector to keep (`n`: the state size,
    `n_rows`: the length of that vector)."""
    residuals, predictions, layout, keep = [], [], [], []
    off = poff = 0
    for k, (r, nm) in enumerate(zip(rs.records, rs.channel_names, strict=True)):
        rk, pk = {}, {}
        for j, c in enumerate(nm):
            ch = r.log[c]
            N, d = ch.values.shape
            p, raw = (np.asarray(a)[:N] for a in preds[k][0][j])
            pk[c] = p
            rk[c] = np.where(ch.valid, raw, np.nan)
            layout.append((k, c, off, N, d))
            off += N * d
            # The padding rows (zero weight, after the channel's samples) are dropped.
            keep.append(poff + np.arange(N * d))
            poff += datas[k].channels[j].mask.shape[0] * d
        K = int(r.segments)
        if K > 1:
            layout.append((k, "#continuity", off, K - 1, n))
            off += (K - 1) * n
            keep.append(poff + np.arange((K - 1) * n))
            poff += (K - 1) * n
        residuals.append(rk)
        predictions.append(pk)
    if poff < n_rows:
        layout.append((-1, "#prior", off, n_rows - poff, 1))
        keep.append(np.arange(poff, n_rows))
    return residuals, predictions, layout, np.concatenate(keep)
