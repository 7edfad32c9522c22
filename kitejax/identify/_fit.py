"""Output-error identification: fit named parameters of a system to flight logs.

The estimator is the output-error method of flight-test identification (Jategaonkar;
Morelli & Klein): simulate the system from its initial state, map the simulated state
to every logged channel with its measurement model, and minimise the weighted sum of
squares of measured minus predicted values over the free parameters,

$J(\\theta) = \\tfrac12 \\sum_c \\sum_i \\sum_j \\big((z_{c,ij} - y_{c,j}(t_{c,i};
\\theta)) / \\sigma_{c,j}\\big)^2$,

with Levenberg-Marquardt or Gauss-Newton from optimistix and exact forward-mode
Jacobians (diffrax `ForwardMode` through [`simulate`][]: residuals greatly outnumber
parameters). Between outer iterations the noise standard deviations `sigma_{c,j}` are
re-estimated from the residuals (the maximum-likelihood estimate of a diagonal noise
covariance), so that the final weights are the inverse measurement-noise covariance
that the Fisher information `J^T R^{-1} J` needs.

Design:

- Free parameters are chosen by name: any of `system.parameter_refs()`, any measurement
  parameter (`"<channel>.bias[i]"`, `"<channel>.dt"`, ...), and initial-state entries
  `"y0[i]"` or `"y0.<state>"` (state names from `system.state_names()`, without units).
  In a joint fit of several records, system parameters are shared while initial states
  and measurement parameters belong to each record (`"<name>#k"` for record `k`).
- Each unknown is optimised in a scaled, unconstrained coordinate `theta`: identity
  (`p = s theta`), log for positive parameters (`p = lo + (p0 - lo) exp(theta)`), or a
  logistic map into finite bounds. Gaussian priors add residuals `(p - mu) / sigma`.
- Each record is simulated ONCE at the sorted union of its channels' model times; each
  channel then gathers its own samples. NaN gaps get zero weight.
- Multiple shooting (Ribeiro et al. 2020): the record is cut into segments integrated
  as one vmapped batch; segment initial states are extra unknowns and the mismatch at
  every interior boundary is a (heavily weighted) residual.
- The optimistix solver is stepped interactively (init/step), so that every iteration
  is logged, non-finite or diverging iterates stop the fit with a clear message while the
  best iterate is kept, and convergence is declared on relative cost change, parameter
  change and the (scale-free) gradient together.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx
from jaxtyping import Array, Float

from ..analysis._simulate import simulate
from ..systems._base import AbstractSystem, ParamRef

__all__ = [
    "FitError",
    "FitRecord",
    "FitResult",
    "ParameterSpec",
    "equation_error_start",
    "fit",
    "resolve_parameters",
]


class FitError(RuntimeError):
    """A fit that could not go on. `result` holds the best iterate found so far."""

    def __init__(self, message: str, result: FitResult | None = None):
        super().__init__(message)
        self.result = result


# ----------------------------------------------------------------------------------------
# Parameters: names, transforms, priors
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """How one free parameter is estimated.

    - `name`: the parameter's name (see the module docstring).
    - `lower`, `upper`: bounds (physical units); `-inf`/`inf` for none.
    - `transform`: `"auto"` (log if the parameter is positive or has only a lower
      bound, logistic if it has two finite bounds, identity otherwise), `"log"`,
      `"logistic"` or `"identity"`.
    - `prior_mean`, `prior_sigma`: optional Gaussian prior (both or neither).
    - `scale`: the typical size used to scale an identity-transformed parameter
      (default `|start|`, or 1 if that is 0).
    """

    name: str
    lower: float = -math.inf
    upper: float = math.inf
    transform: Literal["auto", "log", "logistic", "identity"] = "auto"
    prior_mean: float | None = None
    prior_sigma: float | None = None
    scale: float | None = None

    def __post_init__(self):
        if not (self.lower < self.upper):
            raise ValueError(
                f"parameter {self.name!r}: need lower < upper, got lower={self.lower}, "
                f"upper={self.upper}"
            )
        if self.transform not in ("auto", "log", "logistic", "identity"):
            raise ValueError(
                f"parameter {self.name!r}: transform must be auto, log, logistic or "
                f"identity, got {self.transform!r}"
            )
        if (self.prior_mean is None) != (self.prior_sigma is None):
            raise ValueError(
                f"parameter {self.name!r}: give both prior_mean and prior_sigma "
                f"or neither"
            )
        if self.prior_sigma is not None and not (
            math.isfinite(self.prior_sigma) and self.prior_sigma > 0
        ):
            raise ValueError(
                f"parameter {self.name!r}: prior_sigma must be finite and > 0, "
                f"got {self.prior_sigma}"
            )
        if self.scale is not None and not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(
                f"parameter {self.name!r}: scale must be finite and > 0, got {self.scale}"
            )


@dataclasses.dataclass(frozen=True)
class _Unknown:
    """One scalar unknown of the fit after name resolution (static description)."""

    name: str  # display name ("C_x[a1]", "y0[3]#1", "seg1.y0[2]#0")
    # root -> leaf. Excluded from equality/hash (as is `start`), so that two fits of
    # the same structure (e.g. a batch of noise realisations) share one compilation.
    where: Callable[[Any], Array] = dataclasses.field(compare=False)
    index: tuple[int, ...]
    kind: str  # "system", "measurement", "y0", "segment"
    record: int  # -1 for shared
    transform: str  # "identity", "log", "upperlog", "logistic"
    lower: float = dataclasses.field(compare=False)
    upper: float = dataclasses.field(compare=False)
    start: float = dataclasses.field(compare=False)
    scale: float = dataclasses.field(compare=False, default=1.0)
    prior_mean: float | None = None
    prior_sigma: float | None = None

    # Constants (a, b) of the map theta -> physical value; they are passed to the
    # traced code as arrays (see `_Problem.tr_a/tr_b`), so that fits differing only in
    # start values or bounds share one compilation.
    def constants(self) -> tuple[float, float]:
        if self.transform == "log":
            return self.scale, self.lower
        if self.transform == "upperlog":
            return self.scale, self.upper
        if self.transform == "logistic":
            return self.upper - self.lower, self.lower
        return self.scale, 0.0

    def to_theta(self, p: float) -> float:
        if self.transform == "log":
            return math.log((p - self.lower) / self.scale)
        if self.transform == "upperlog":
            return math.log((self.upper - p) / self.scale)
        if self.transform == "logistic":
            u = (p - self.lower) / (self.upper - self.lower)
            return math.log(u / (1.0 - u))
        return p / self.scale


def _choose_transform(spec: ParameterSpec, positive: bool, start: float) -> tuple:
    """(transform, lower, upper, scale) for an unknown starting at `start`."""
    lo, hi = spec.lower, spec.upper
    if positive and lo < 0:
        lo = 0.0
    tr = spec.transform
    if tr == "auto":
        if math.isfinite(lo) and math.isfinite(hi):
            tr = "logistic"
        elif math.isfinite(lo):
            tr = "log"
        elif math.isfinite(hi):
            tr = "upperlog"
        else:
            tr = "identity"
    if tr == "log" and not math.isfinite(lo):
        raise ValueError(f"parameter {spec.name!r}: a log transform needs a lower bound")
    if tr == "logistic" and not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(
            f"parameter {spec.name!r}: a logistic transform needs two bounds"
        )
    if not (lo < start < hi) and tr != "identity":
        raise ValueError(
            f"parameter {spec.name!r}: start value {start:.6g} is not strictly inside "
            f"its bounds ({lo:.6g}, {hi:.6g})"
        )
    if tr == "identity" and not (lo <= start <= hi):
        raise ValueError(
            f"parameter {spec.name!r}: start value {start:.6g} is outside its bounds "
            f"[{lo:.6g}, {hi:.6g}]"
        )
    if tr == "log":
        scale = start - lo
    elif tr == "upperlog":
        scale = hi - start
    elif tr == "logistic":
        scale = 1.0
    else:
        scale = spec.scale if spec.scale is not None else (abs(start) or 1.0)
    return tr, lo, hi, float(scale)


_STATE_ALIAS = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)")


def _state_aliases(system: AbstractSystem) -> dict[str, int]:
    """`"y0.<name>"` aliases from the state names (the part before units / spaces)."""
    out = {}
    for i, s in enumerate(system.state_names()):
        m = _STATE_ALIAS.match(s.strip())
        if m:
            out.setdefault(m.group(1), i)
    return out


def _parse_y0(name: str, system: AbstractSystem, n: int) -> int | None:
    m = re.fullmatch(r"y0\[(\d+)\]", name)
    if m:
        i = int(m.group(1))
        if i >= n:
            raise ValueError(
                f"parameter {name!r}: the state has {n} entries (y0[0]..y0[{n - 1}])"
            )
        return i
    if name.startswith("y0."):
        aliases = _state_aliases(system)
        key = name[3:]
        if key not in aliases:
            raise ValueError(
                f"unknown initial-state name {name!r}; known: "
                f"{['y0.' + a for a in aliases]} or y0[0]..y0[{n - 1}]"
            )
        return aliases[key]
    return None


# ----------------------------------------------------------------------------------------
# Records: a log + its initial state, span, controls and measurement models
# ----------------------------------------------------------------------------------------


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


class _Root(eqx.Module):
    """Everything a fit can change: the system, the measurement models, initial states,
    and the multiple-shooting segment states of every record."""

    system: AbstractSystem
    measurements: tuple[dict, ...]
    y0s: tuple[Array, ...]
    seg_states: tuple[Array, ...]  # per record (segments - 1, n)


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


@dataclasses.dataclass(frozen=True)
class _SimConfig:
    rtol: float = 1e-7
    atol: float = 1e-9
    max_steps: int = 50_000
    adjoint: str = "forward"
    continuity_weight: float = 1e3
    solver: Any = None
    stop_at_ground: bool = False


def _set_unknowns(root: _Root, unknowns: Sequence[_Unknown], values) -> _Root:
    """Replace every unknown by its physical value (differentiable in `values`)."""
    for i, u in enumerate(unknowns):
        leaf = jnp.asarray(u.where(root))
        v = values[i].astype(leaf.dtype)
        new = leaf.at[u.index].set(v) if u.index else jnp.broadcast_to(v, leaf.shape)
        root = eqx.tree_at(u.where, root, new)
    return root


def _simulate_record(root: _Root, k: int, data: _RecordData, cfg: _SimConfig):
    """Simulate record `k` over its segments (one vmapped batch); returns
    (flattened states (K*L, n), segment end states (K, n), success flags (K,))."""
    system = root.system
    y0 = root.y0s[k]
    starts = jnp.concatenate([y0[None, :], root.seg_states[k]], axis=0)

    def one(s0, ta, tb, ts):
        sol = simulate(
            system,
            s0,
            ta,
            tb,
            ts=ts,
            controls=data.controls,
            solver=cfg.solver,
            rtol=cfg.rtol,
            atol=cfg.atol,
            max_steps=cfg.max_steps,
            adjoint=cfg.adjoint,
            jump_ts=data.jump_ts,
            stop_at_ground=cfg.stop_at_ground,
        )
        return sol.ys, sol.y_end, sol.success

    ys, yend, ok = jax.vmap(one)(starts, data.tb[:-1], data.tb[1:], data.tsave)
    return ys.reshape(-1, ys.shape[-1]), yend, ok


def _predict_channel(root, k, name, cd: _ChannelData, ys_flat, controls):
    """(prediction (N, d), raw residual `meas.residual(z, m)` (N, d), zero at gaps)."""
    meas = root.measurements[k][name]
    y = ys_flat[cd.idx]
    m = jax.vmap(lambda t, yy: meas(root.system, t, yy, controls))(cd.t, y)
    # The measurement's own residual: angles wrapped, quaternion hemisphere matched.
    r = jax.vmap(meas.residual)(cd.z, m)
    return m, jnp.where(cd.mask > 0, r, 0.0)


class _Problem(eqx.Module):
    """The residual function of a fit: `theta -> weighted residual vector`."""

    root: _Root
    data: tuple[_RecordData, ...]
    tr_a: Array  # (p,) transform constants (see _Unknown.constants)
    tr_b: Array
    unknowns: tuple[_Unknown, ...] = eqx.field(static=True)
    cfg: _SimConfig = eqx.field(static=True)

    def physical(self, theta):
        out = []
        for i, u in enumerate(self.unknowns):
            a, b, th = self.tr_a[i], self.tr_b[i], theta[i]
            if u.transform == "log":
                out.append(b + a * jnp.exp(th))
            elif u.transform == "upperlog":
                out.append(b - a * jnp.exp(th))
            elif u.transform == "logistic":
                out.append(b + a * jax.nn.sigmoid(th))
            else:
                out.append(a * th)
        return jnp.stack(out)

    def root_at(self, theta) -> _Root:
        return _set_unknowns(self.root, self.unknowns, self.physical(theta))

    def predictions(self, theta):
        """Per record: (list of predicted channel arrays, continuity mismatch (K-1, n),
        success flags)."""
        root = self.root_at(theta)
        out = []
        for k, data in enumerate(self.data):
            ys_flat, yend, ok = _simulate_record(root, k, data, self.cfg)
            preds = [
                _predict_channel(root, k, nm, cd, ys_flat, data.controls)
                for nm, cd in zip(data.names, data.channels, strict=True)
            ]
            cont = yend[:-1] - root.seg_states[k]
            out.append((preds, cont, ok))
        return out

    def __call__(self, theta, weights):
        """Weighted residuals. `weights`: per record, per channel (d,) 1/sigma."""
        return self.evaluate(theta, weights)[0]

    def evaluate(self, theta, weights):
        """(weighted residuals, predictions as [`_Problem.predictions`][])."""
        parts = []
        predictions = self.predictions(theta)
        for (preds, cont, _), data, w in zip(
            predictions, self.data, weights, strict=True
        ):
            for (_, raw), cd, wc in zip(preds, data.channels, w, strict=True):
                # Gaps: zero weight (jnp.where keeps NaN predictions there harmless).
                r = jnp.where(cd.mask > 0, raw, 0.0)
                if cd.white is not None:  # stated coloured noise: GLS whitening
                    r = _whiten(cd.white, r)
                    r = jnp.where(cd.mask > 0, r, 0.0)
                parts.append((r * wc[None, :]).reshape(-1))
            if cont.shape[0]:
                sc = self.cfg.continuity_weight / data.state_scale
                parts.append((cont * sc[None, :]).reshape(-1))
        p = self.physical(theta)
        pri = [
            (p[i] - u.prior_mean) / u.prior_sigma
            for i, u in enumerate(self.unknowns)
            if u.prior_sigma is not None
        ]
        if pri:
            parts.append(jnp.stack(pri))
        return jnp.concatenate(parts), predictions


# Finite-difference Jacobians (for comparison with the exact forward-mode ones): a
# custom_jvp whose tangent rule computes the whole central-difference Jacobian from the
# primal point (2p residual evaluations) and applies it to the tangent. The
# tangent map is then linear, so optimistix's linearisation evaluates the differences
# once per step, exactly like a classical finite-difference Levenberg-Marquardt.
def _fd_wrap(fn, h: float):
    @jax.custom_jvp
    def f(theta, weights):
        return fn(theta, weights)

    @f.defjvp
    def f_jvp(primals, tangents):
        theta, weights = primals
        dtheta, _ = tangents
        y = fn(theta, weights)
        # the 2p perturbed points one after another (lax.map), as classical finite
        # differences do: a vmapped batch of adaptive solves would run every member
        # for the slowest one's steps
        steps = h * jnp.eye(theta.shape[0], dtype=theta.dtype)
        pts = jnp.concatenate([theta[None, :] + steps, theta[None, :] - steps])
        vals = jax.lax.map(lambda th: fn(th, weights), pts)
        p = theta.shape[0]
        J = ((vals[:p] - vals[p:]) / (2 * h)).T  # (residuals, parameters)
        return y, J @ dtheta

    return f


class _LSQFn(eqx.Module):
    """optimistix-shaped residual function `(y, args) -> (residual, aux)`."""

    problem: _Problem
    fd_step: float | None = eqx.field(static=True, default=None)

    def __call__(self, theta, weights):
        # aux: the predictions (not differentiated), so that one solver step yields
        # residual, Jacobian and predictions at its accepted point.
        if self.fd_step is None:
            return self.problem.evaluate(theta, weights)
        r = _fd_wrap(self.problem, self.fd_step)(theta, weights)
        return r, self.problem.predictions(theta)


# ----------------------------------------------------------------------------------------
# Building a problem
# ----------------------------------------------------------------------------------------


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
    L = _bucket(max(1, max(len(p) for p in per)))
    tsave = np.empty((K, L))
    flat_index = {}
    for j, p in enumerate(per):
        tsave[j, : len(p)] = p
        tsave[j, len(p) :] = tb[j + 1]
        for i, tt in enumerate(p):
            flat_index[tt] = j * L + i
    cds = []
    for c in chans:
        # Padded to a bucketed length (zero-weight rows at the end, at the last
        # sample): logs of similar size (e.g. noise realisations with other gaps)
        # then share every compiled function.
        tm = c.model_times
        N = tm.shape[0]
        pad = _bucket(N) - N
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
    jump = None
    if rec.controls is not None and hasattr(type(rec.controls), "jump_times"):
        jt = rec.controls.jump_times()
        jump = None if jt is None else jnp.asarray(jt)
    data = _RecordData(
        tsave=jnp.asarray(tsave),
        tb=jnp.asarray(tb),
        channels=tuple(cds),
        controls=rec.controls,
        state_scale=jnp.asarray(sim_scale),
        names=tuple(names),
        jump_ts=jump,
    )
    return data, t0, t1


def resolve_parameters(
    system: AbstractSystem,
    records: Sequence[FitRecord],
    free: Sequence[str | ParameterSpec],
    *,
    measurements: Sequence[Mapping[str, Any]] | None = None,
) -> list[tuple[ParameterSpec, str, int, ParamRef | int, str]]:
    """Resolve free names into (spec, kind, record, ref-or-state-index, display name).

    Raises `ValueError` naming unknown or duplicated names and listing the known ones.
    """
    specs = [ParameterSpec(f) if isinstance(f, str) else f for f in free]
    if not specs:
        raise ValueError("no free parameters given")
    seen = set()
    for s in specs:
        if s.name in seen:
            raise ValueError(f"free parameter {s.name!r} given twice")
        seen.add(s.name)
    n = len(system.state_names())
    sys_refs = system.parameter_refs()
    multi = len(records) > 1
    out = []
    for s in specs:
        base, _, rec_s = s.name.partition("#")
        rec_ids = range(len(records))
        if rec_s:
            if not rec_s.isdigit() or int(rec_s) >= len(records):
                raise ValueError(
                    f"parameter {s.name!r}: record suffix #{rec_s} is not one of "
                    f"#0..#{len(records) - 1}"
                )
            rec_ids = [int(rec_s)]
        if base in sys_refs:
            if rec_s:
                raise ValueError(
                    f"parameter {s.name!r}: system parameters are shared by all records "
                    f"(no #k suffix)"
                )
            out.append((s, "system", -1, sys_refs[base], base))
            continue
        i = _parse_y0(base, system, n)
        if i is not None:
            for k in rec_ids:
                out.append((s, "y0", k, i, f"{base}#{k}" if multi else base))
            continue
        found = False
        if measurements is not None:
            for k in rec_ids:
                for ch, meas in measurements[k].items():
                    refs = meas.parameter_refs(
                        lambda r, k=k, ch=ch: r.measurements[k][ch]
                    )
                    if base in refs:
                        out.append(
                            (
                                s,
                                "measurement",
                                k,
                                refs[base],
                                f"{base}#{k}" if multi else base,
                            )
                        )
                        found = True
        if not found:
            meas_names = set()
            if measurements is not None:
                for m in measurements:
                    for meas in m.values():
                        meas_names |= set(meas.parameter_refs(lambda r: r))
            raise ValueError(
                f"unknown free parameter {s.name!r}. System parameters: "
                f"{sorted(sys_refs)}; measurement parameters: {sorted(meas_names)}; "
                f"initial state: y0[0]..y0[{n - 1}] or "
                f"{['y0.' + a for a in _state_aliases(system)]}"
            )
    return out


# ----------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class FitResult:
    """Outcome of [`fit`][].

    - `names`, `values`: free parameters (physical units) at the best iterate.
    - `start`: their start values.
    - `status`: `"converged"`, `"max_steps"`, `"diverged"`, `"stalled"`.
    - `message`: human-readable explanation of the status.
    - `cost`: `0.5 * sum(weighted residual^2)` at the best iterate (final weights).
    - `sigma`: per record, per channel, the (re-)estimated noise standard deviations.
    - `jacobian`: weighted residual Jacobian with respect to the PHYSICAL parameters
      (rows as `residuals`), at the best iterate with the final weights.
    - `residuals`: per record, per channel, raw residuals `z - y` (N, d) (NaN at gaps).
    - `predictions`: per record, per channel, the model outputs (N, d).
    - `system`, `y0s`, `measurements`: the fitted objects.
    - `history`: one dict per iteration (outer, step, cost, accepted, step norm, ...).
    - `n_iterations`, `n_evaluations` (model evaluations with Jacobian), `wall_time`.
    - `covariance`, `covariance_coloured`, ... are filled by
      `kitejax.identify.analyse` (called by `fit` unless `uncertainty=False`).
    """

    names: list[str]
    values: np.ndarray
    start: np.ndarray
    kinds: list[str]
    status: str
    message: str
    cost: float
    sigma: list[dict[str, np.ndarray]]
    jacobian: np.ndarray
    residual_layout: list[tuple[int, str, int, int, int]]
    residuals: list[dict[str, np.ndarray]]
    predictions: list[dict[str, np.ndarray]]
    system: Any
    y0s: list[np.ndarray]
    measurements: list[dict]
    history: list[dict]
    n_iterations: int
    n_evaluations: int
    wall_time: float
    records: list[FitRecord]
    channel_names: list[list[str]]
    n_physical: int
    gradient_cosine: float = float("nan")
    uncertainty: Any = None
    extra: dict = dataclasses.field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def as_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.values, strict=True)}


# ----------------------------------------------------------------------------------------
# The driver
# ----------------------------------------------------------------------------------------


_EVAL_MEMO: dict = {}


def _memo_key(fn, theta, weights):
    return (
        id(fn),
        np.asarray(theta).tobytes(),
        tuple(np.asarray(w).tobytes() for w in jax.tree_util.tree_leaves(weights)),
    )


def _evaluate_jit(fn, theta, weights):
    """(per-record predictions, weighted residuals, their Jacobian) at `theta`.

    Served by the solver step itself (one optimistix Levenberg-Marquardt step from a
    fresh state evaluates and linearises the problem at its start point): the driver
    then compiles the expensive simulation once, for `_solver_step`, instead of once
    more for a separate evaluation. Every solver step also memoises its accepted
    point, so the driver's convergence tests and noise re-estimation are free."""
    key = _memo_key(fn, theta, weights)
    if key not in _EVAL_MEMO:
        solver = _SOLVERS["lm"]
        options = dict(jac="fwd")
        state = _init_state(solver, fn, jnp.asarray(theta), weights, options)
        _solver_step(solver, fn, jnp.asarray(theta), weights, options, state)
        if key not in _EVAL_MEMO:  # (theta is the accepted point of a first step)
            raise RuntimeError("internal: the evaluation step did not memoise theta")
    return _EVAL_MEMO[key][1]


def _residual_jit(fn, theta, weights):
    return _evaluate_jit(fn, theta, weights)[1]


def _jacobian_jit(fn, theta, weights):
    J = _evaluate_jit(fn, theta, weights)[2]
    if not isinstance(J, jax.Array):  # materialised on demand from the step's state
        J = _state_jacobian(J)
        key = _memo_key(fn, theta, weights)
        _EVAL_MEMO[key] = (fn, _EVAL_MEMO[key][1][:2] + (J,))
    return J


@eqx.filter_jit
def _state_jacobian(state):
    """The Jacobian at a step's accepted point, from its linearisation (separately
    compiled: materialising it inside every step would double the step's cost)."""
    return state.f_info.jac.as_matrix()


_N_MODEL_EVALUATIONS = [0]  # simulations with Jacobian (= compiled solver steps) run


def _solver_step(solver, fn, y, args, options, state):
    """One optimistix step; returns (y, state, cost) at the accepted point and memoises
    (predictions, residual, Jacobian) there."""
    y, state, cost, r, aux = _solver_step_compiled(solver, fn, y, args, options, state)
    _N_MODEL_EVALUATIONS[0] += 1
    _EVAL_MEMO.clear()
    _EVAL_MEMO[_memo_key(fn, y, args)] = (fn, (aux, r, state))
    return y, state, cost


@eqx.filter_jit
def _solver_step_compiled(solver, fn, y, args, options, state):
    y, state, _ = solver.step(fn, y, args, options, state, frozenset())
    r = state.f_info.residual
    return y, state, 0.5 * jnp.sum(r**2), r, state.aux


# The solver state's static part holds closure-converted jaxprs, compared by identity.
# A fresh `init` for every fit would therefore recompile `_solver_step` even for a fit of
# identical structure (a batch of noise realisations, a profile likelihood). The static
# part is cached by the problem's structure (treedef, which includes every static field,
# and the shapes/dtypes of all leaves) and reused.
_STATE_STATIC: dict = {}


def _init_state(solver, fn, y, args, options):
    leaves, treedef = jax.tree_util.tree_flatten((solver, fn, y, args))
    key = (
        treedef,
        tuple(
            (getattr(x, "shape", None), str(getattr(x, "dtype", type(x)))) for x in leaves
        ),
        tuple(sorted(options.items())),
    )
    if key in _STATE_STATIC:
        # The Gauss-Newton-family initial state depends on the start point only through
        # `y_eval` (everything else is zeros and the trust-region defaults); reusing it
        # also skips re-tracing the problem in `init`'s eval_shape.
        return eqx.tree_at(lambda s: s.y_eval, _STATE_STATIC[key], y)
    f_struct, aux_struct = jax.eval_shape(lambda: fn(y, args))
    state = solver.init(fn, y, args, options, f_struct, aux_struct, frozenset())
    _STATE_STATIC[key] = state
    return state


def _default_progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _cosine(J, r) -> float:
    """Largest |cos| between the residual and a Jacobian column (scale-free gradient)."""
    g = J.T @ r
    denom = np.linalg.norm(J, axis=0) * max(np.linalg.norm(r), 1e-300)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.where(denom > 0, np.abs(g) / denom, 0.0)
    return float(np.max(c)) if c.size else 0.0


def _decrement(J, r) -> float:
    """Cost decrease a full Gauss-Newton step would give: `0.5 |P_J r|^2`."""
    if J.shape[1] == 0:
        return 0.0
    norms = np.linalg.norm(J, axis=0)
    Jn = J / np.where(norms > 0, norms, 1.0)[None, :]
    U, sv, _ = np.linalg.svd(Jn, full_matrices=False)
    keep = sv > 1e-12 * max(sv[0], 1e-300)
    return float(0.5 * np.sum((U[:, keep].T @ r) ** 2))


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


def fit(
    system: AbstractSystem,
    records: FitRecord | Sequence[FitRecord],
    free: Sequence[str | ParameterSpec],
    *,
    method: Literal["lm", "gn", "adam"] = "lm",
    jac: Literal["fwd", "fd"] = "fwd",
    max_steps: int = 60,
    outer_iterations: int = 4,
    reestimate_noise: bool = True,
    cost_rtol: float = 1e-7,
    step_tol: float = 1e-6,
    grad_tol: float = 1e-4,
    decrement_tol: float = 1e-3,
    divergence_factor: float = 1e4,
    max_rejections: int = 25,
    rtol: float = 1e-7,
    atol: float = 1e-9,
    max_sim_steps: int = 50_000,
    solver=None,
    continuity_weight: float = 1e3,
    stop_at_ground: bool = False,
    horizons: Sequence[float] | None = None,
    learning_rate: float = 1e-2,
    fd_step: float | None = None,
    start: Literal["given", "equation-error"] = "given",
    uncertainty: bool = True,
    throw: bool = False,
    progress: Callable[[str], None] | bool | None = None,
) -> FitResult:
    """Fit free parameters of `system` to one or more flight logs by output error.

    **Arguments:**

    - `system`: any `AbstractSystem`; its current parameter values are the start values.
    - `records`: one [`FitRecord`][] or a list (joint fit sharing system parameters).
    - `free`: parameter names or [`ParameterSpec`][]s.
    - `method`: `"lm"` (optimistix Levenberg-Marquardt, default), `"gn"`
      (optimistix Gauss-Newton, undamped) or `"adam"` (optax first-order on the cost,
      reverse-mode gradients; for very many parameters).
    - `jac`: `"fwd"` exact forward-mode Jacobians (default) or `"fd"` central finite
      differences with step `fd_step` in the scaled parameters (for comparison;
      default `sqrt(rtol)`: the adaptive solver's own error, of order `rtol`, would
      swamp the difference quotient of a smaller step).
    - `max_steps`: solver steps per outer iteration.
    - `outer_iterations`, `reestimate_noise`: noise re-estimation rounds.
    - `cost_rtol`, `step_tol`, `grad_tol`: convergence on relative cost change, largest
      change of a scaled parameter, and the largest cosine between the residual vector
      and a Jacobian column (a scale-free gradient test). All three must hold (or the
      solver's own Cauchy test together with the gradient test).
    - `decrement_tol`: or, statistically: converged when the full Gauss-Newton step
      from the current iterate would lower the cost (chi-square/2 units with the noise
      weights) by less than this. A decrement `d` is a step of `sqrt(2 d)` in the
      metric of the Fisher information, i.e. the default 1e-3 stops once the remaining
      step is below 0.045 standard errors, so iterations that only polish digits far
      below the statistical uncertainty are skipped. The growing-horizon stages use
      0.5 (under one standard error of their window: they only need the basin).
    - `divergence_factor`: stop ("diverged") if the cost exceeds the best cost by this
      factor; `max_rejections`: stop ("stalled") after this many consecutive rejected
      Levenberg-Marquardt steps. Non-finite residuals stop the fit too. The best
      iterate is always kept.
    - `rtol`, `atol`, `max_sim_steps`, `solver`: ODE integration settings.
    - `continuity_weight`: weight of the multiple-shooting continuity residuals (per
      state, relative to the state's scale).
    - `stop_at_ground`: end the simulations at the system's termination height. Off by
      default: fitted records end above the ground, and the ground-impact event
      (a root find inside every step) roughly doubles the compile time.
    - `horizons`: growing-horizon continuation (single shooting): before the full
      record, fit the data up to each of these times (s) in turn, each from the
      previous estimate (the windowed problems share one compilation). For unstable
      systems whose simulation from a poor start diverges late in the record.
    - `start`: `"given"` (the system's values) or `"equation-error"`: replace the start
      values of the free parameters that enter the equations linearly (the
      aerodynamic weights) by an equation-error least-squares estimate from
      states reconstructed out of the logs (canopy systems with gyro, accelerometer,
      attitude, GNSS velocity and position or altitude channels; see
      `kitejax.identify._equation_error`). Apparent masses and other parameters keep their
      given start values.
    - `uncertainty`: run `kitejax.identify._uncertainty.analyse` on the result.
    - `throw`: raise [`FitError`][] (carrying the best result) instead of returning a
      result with a non-converged status.
    - `progress`: callable receiving one line per iteration, `True` for stderr, `None`/
      `False` for silence.

    **Returns:** a [`FitResult`][].
    """
    t_start = time.perf_counter()
    evals_start = _N_MODEL_EVALUATIONS[0]
    if isinstance(records, FitRecord):
        records = [records]
    records = list(records)
    if not records:
        raise ValueError("fit: no records given")
    if method not in ("lm", "gn", "adam"):
        raise ValueError(f"method must be 'lm', 'gn' or 'adam', got {method!r}")
    if jac not in ("fwd", "fd"):
        raise ValueError(f"jac must be 'fwd' or 'fd', got {jac!r}")
    say = _default_progress if progress is True else (progress or (lambda m: None))
    n = len(system.state_names())
    dtype = jnp.zeros(()).dtype

    # Measurement models and data.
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

    if start not in ("given", "equation-error"):
        raise ValueError(f"start must be 'given' or 'equation-error', got {start!r}")
    if start == "equation-error":
        from ._equation_error import equation_error_values

        ee = equation_error_values(
            system,
            records,
            [f if isinstance(f, str) else f.name for f in free],
            measurements=meas,
            say=say,
        )
        if ee:
            system = system.with_parameters(list(ee), np.array(list(ee.values())))
    resolved = resolve_parameters(system, records, free, measurements=meas)
    cfg = _SimConfig(
        rtol=rtol,
        atol=atol,
        max_steps=max_sim_steps,
        adjoint="forward",
        continuity_weight=continuity_weight,
        solver=solver,
        stop_at_ground=stop_at_ground,
    )

    # Data grids (segments need state scales from a start simulation: use 1 first).
    datas, spans = [], []
    for k, (r, nm) in enumerate(zip(records, chan_names, strict=True)):
        d, t0, t1 = _build_record_data(r, k, nm, n, np.ones(n))
        datas.append(d)
        spans.append((t0, t1))

    # Segment start states from a single-shooting simulation at the start values.
    seg_states = []
    for k, (r, d) in enumerate(zip(records, datas, strict=True)):
        K = int(r.segments)
        if K == 1:
            seg_states.append(jnp.zeros((0, n), dtype))
            continue
        tb = np.asarray(d.tb)
        sol = simulate(
            system,
            y0s[k],
            tb[0],
            tb[-1],
            ts=jnp.asarray(tb),
            controls=r.controls,
            rtol=rtol,
            atol=atol,
            max_steps=max_sim_steps,
        )
        ys = np.asarray(sol.ys)
        if not np.all(np.isfinite(ys)):
            raise ValueError(
                f"record {k}: the start simulation fails before t1 (cannot initialise "
                f"{K} shooting segments); result {sol.result}"
            )
        seg_states.append(jnp.asarray(ys[1:-1]))
        scale = np.std(ys, axis=0) + 1e-3 * (np.max(np.abs(ys), axis=0) + 1.0)
        datas[k] = eqx.tree_at(lambda dd: dd.state_scale, d, jnp.asarray(scale))

    root = _Root(
        system=system,
        measurements=tuple(meas),
        y0s=tuple(y0s),
        seg_states=tuple(seg_states),
    )
    # Canonical leaves (no weak types, numpy-backed values): two fits of the same
    # structure then trace identically and share every compiled function.
    root = jax.tree_util.tree_map(
        lambda x: jnp.asarray(np.asarray(x)) if eqx.is_array(x) else x, root
    )

    # Unknowns with transforms.
    unknowns: list[_Unknown] = []
    for spec, kind, k, ref, disp in resolved:
        if kind == "system":
            where = lambda r, ref=ref: ref.where(r.system)  # noqa: E731
            index, positive = ref.index, ref.positive
        elif kind == "measurement":
            where, index, positive = ref.where, ref.index, ref.positive
        else:
            where = lambda r, k=k: r.y0s[k]  # noqa: E731
            index, positive = (ref,), False
        leaf = np.asarray(where(root))
        start = float(leaf[index]) if index else float(leaf.reshape(-1)[0])
        tr, lo, hi, scale = _choose_transform(spec, positive, start)
        if kind == "y0" and spec.scale is None and tr == "identity":
            scale = max(abs(start), 1.0)
        unknowns.append(
            _Unknown(
                name=disp,
                where=where,
                index=tuple(index),
                kind=kind,
                record=k,
                transform=tr,
                lower=lo,
                upper=hi,
                start=start,
                scale=scale,
                prior_mean=spec.prior_mean,
                prior_sigma=spec.prior_sigma,
            )
        )
    n_phys = len(unknowns)
    for k, ss in enumerate(seg_states):
        sc = np.asarray(datas[k].state_scale)
        for j in range(ss.shape[0]):
            for i in range(n):
                v = float(ss[j, i])
                unknowns.append(
                    _Unknown(
                        name=f"seg{j + 1}.y0[{i}]#{k}",
                        where=lambda r, k=k: r.seg_states[k],
                        index=(j, i),
                        kind="segment",
                        record=k,
                        transform="identity",
                        lower=-math.inf,
                        upper=math.inf,
                        start=v,
                        scale=float(max(sc[i], 1e-6)),
                    )
                )
    unknowns_t = tuple(unknowns)
    consts = np.array([u.constants() for u in unknowns_t], dtype=float)
    problem = _Problem(
        root=root,
        data=tuple(datas),
        tr_a=jnp.asarray(consts[:, 0]),
        tr_b=jnp.asarray(consts[:, 1]),
        unknowns=unknowns_t,
        cfg=cfg,
    )
    theta0 = jnp.asarray([u.to_theta(u.start) for u in unknowns_t], dtype=dtype)

    # Start residuals and noise levels.
    def weights_of(sig):
        return tuple(tuple(jnp.asarray(1.0 / s) for s in sk) for sk in sig)

    if fd_step is None:
        fd_step = math.sqrt(max(rtol, 1e-16))
    lsq = _LSQFn(problem, fd_step=fd_step if jac == "fd" else None)
    horizons = sorted(float(h) for h in (horizons or ()))
    t_last = max(sp[1] for sp in spans)
    horizons = [h for h in horizons if h < t_last]
    lsq_start = lsq
    if horizons:
        lsq_start = _LSQFn(_windowed(problem, horizons[0]), fd_step=lsq.fd_step)
    ones = [
        [np.ones(r.log[c].dim) for c in nm]
        for r, nm in zip(records, chan_names, strict=True)
    ]
    n_samples = sum(
        int(np.sum(r.log[c].valid))
        for r, nm in zip(records, chan_names, strict=True)
        for c in nm
    )
    say(
        f"{len(unknowns_t)} unknowns, {n_samples} samples; compiling the simulation and "
        f"its Jacobian (first call only) ..."
    )
    preds0 = _evaluate_jit(lsq_start, theta0, weights_of(ones))[0]
    for k, (_, _, ok) in enumerate(preds0):
        if not bool(np.all(np.asarray(ok))):
            raise ValueError(
                f"record {k}: the simulation at the start values failed (e.g. ground "
                f"impact before t1={spans[k][1]:.6g} s or too many steps); check y0, "
                f"the span and the start parameters"
            )
    h0 = horizons[0] if horizons else math.inf
    sigmas = [
        _initial_sigma(
            r,
            nm,
            [
                np.where(
                    (r.log[c].model_times <= h0)[:, None],
                    _noise_residual(datas[k].channels[j], r.log[c], raw),
                    np.nan,
                )
                for j, (c, (_, raw)) in enumerate(zip(nm, preds0[k][0], strict=True))
            ],
            reestimate_noise,
        )
        for k, (r, nm) in enumerate(zip(records, chan_names, strict=True))
    ]

    r0 = np.asarray(_residual_jit(lsq_start, theta0, weights_of(sigmas)))
    if not np.all(np.isfinite(r0)):
        bad = _nonfinite_channels(problem, r0, records, chan_names)
        raise ValueError(
            f"the residuals are not finite at the start values ({bad}): the "
            f"simulation failed or reached the ground (termination height) before the "
            f"last sample; check y0, the span and the start parameters"
        )

    history: list[dict] = []
    n_eval = 1
    theta = theta0
    status, message = "max_steps", ""
    it_total = 0
    tol_state = dict(
        cost_rtol=cost_rtol,
        step_tol=step_tol,
        grad_tol=grad_tol,
        decrement_tol=decrement_tol,
    )
    # Horizon stages only have to bring the estimate into the full record's basin.
    tol_horizon = dict(tol_state, decrement_tol=max(decrement_tol, 0.5))

    def reestimate(theta, w, lsq_k, h=math.inf):
        """ML noise levels from the residuals (up to time h); (sigmas, change)."""
        preds = _evaluate_jit(lsq_k, theta, w)[0]
        new, change = [], 0.0
        for k, (r, nm) in enumerate(zip(records, chan_names, strict=True)):
            sk = []
            for j, c in enumerate(nm):
                res = _noise_residual(datas[k].channels[j], r.log[c], preds[k][0][j][1])
                res = np.where((r.log[c].model_times <= h)[:, None], res, np.nan)
                s = _rms(res)
                s = np.where(np.isfinite(s) & (s > 0), s, sigmas[k][j])
                change = max(change, float(np.max(np.abs(s / sigmas[k][j] - 1.0))))
                sk.append(s)
            new.append(sk)
        return new, change

    grad_cos = float("nan")
    # Growing-horizon continuation: fit the record up to each horizon in turn, each
    # from the previous estimate, before the full record (for unstable systems whose
    # simulation from a poor start diverges late in the record).
    for h in horizons if method != "adam" else ():
        say(f"horizon {h:g} s")
        lsq_h = _LSQFn(_windowed(problem, h), fd_step=lsq.fd_step)
        theta_h, st, msg, its, nev, _ = _run_optimistix(
            method,
            lsq_h,
            theta,
            weights_of(sigmas),
            min(max_steps, 30),
            tol_horizon,
            divergence_factor,
            max_rejections,
            history,
            -1,
            say,
            check_start=False,
        )
        it_total += its
        n_eval += nev
        history.append(dict(outer=-1, event="horizon", horizon=h, status=st))
        if st == "diverged":
            status, message = st, f"at horizon {h:g} s: {msg}"
            break
        theta = theta_h
        if reestimate_noise:  # the start levels are inflated by the start residuals
            sigmas, _ = reestimate(theta, weights_of(sigmas), lsq_h, h)
            n_eval += 1
    for outer in range(max(1, outer_iterations if reestimate_noise else 1)):
        if status == "diverged":
            break
        w = weights_of(sigmas)
        r_here = np.asarray(_residual_jit(lsq, theta, w))
        n_eval += 1
        if not np.all(np.isfinite(r_here)):
            raise ValueError("non-finite residuals after noise re-estimation")
        if method == "adam":
            # optax needs reverse-mode gradients: the same problem with diffrax's
            # recursive-checkpoint adjoint (evaluations keep the forward-mode one).
            lsq_rev = _LSQFn(
                dataclasses.replace(
                    problem, cfg=dataclasses.replace(cfg, adjoint="recursive")
                )
            )
            theta, st, msg, its, nev, gc = _run_adam(
                lsq_rev,
                theta,
                w,
                max_steps,
                learning_rate,
                tol_state,
                divergence_factor,
                history,
                outer,
                say,
            )
        else:
            theta, st, msg, its, nev, gc = _run_optimistix(
                method,
                lsq,
                theta,
                w,
                max_steps,
                tol_state,
                divergence_factor,
                max_rejections,
                history,
                outer,
                say,
            )
        it_total += its
        n_eval += nev
        status, message, grad_cos = st, msg, gc
        if status in ("diverged", "stalled") and not np.isfinite(gc):
            break
        if not reestimate_noise:
            break
        # Noise re-estimation: ML estimate of a diagonal covariance from the residuals.
        sigmas, change = reestimate(theta, w, lsq)
        say(f"outer {outer}: noise re-estimated, largest relative change {change:.3g}")
        history.append(dict(outer=outer, event="noise", sigma_change=change))
        if change < 0.02 and status == "converged":
            break
        if status in ("diverged", "stalled"):
            break

    # Final quantities at the best iterate with the final weights.
    w = weights_of(sigmas)
    J_theta = np.asarray(_jacobian_jit(lsq, theta, w))
    r_fin = np.asarray(_residual_jit(lsq, theta, w))
    n_eval += 2
    grad_cos = _cosine(J_theta, r_fin)
    decrement = _decrement(J_theta, r_fin)
    if status == "converged" and grad_cos > 10 * grad_tol and decrement > decrement_tol:
        status = "max_steps"
        message += (
            f"; after noise re-estimation the gradient cosine is {grad_cos:.2e} and a "
            f"Gauss-Newton step would lower the cost by {decrement:.2e}"
        )
    dp_diag = np.diag(np.asarray(jax.jacfwd(problem.physical)(theta)))
    J_phys = J_theta / np.where(dp_diag != 0, dp_diag, 1.0)[None, :]
    values_all = np.asarray(problem.physical(theta))
    root_fin = problem.root_at(theta)
    preds = _evaluate_jit(lsq, theta, w)[0]
    residuals, predictions, layout, keep = [], [], [], []
    off = poff = 0
    for k, (r, nm) in enumerate(zip(records, chan_names, strict=True)):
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
    if poff < r_fin.shape[0]:
        layout.append((-1, "#prior", off, r_fin.shape[0] - poff, 1))
        keep.append(np.arange(poff, r_fin.shape[0]))
    keep = np.concatenate(keep)
    J_phys, r_fin = J_phys[keep], r_fin[keep]
    result = FitResult(
        names=[u.name for u in unknowns_t],
        values=values_all,
        start=np.array([u.start for u in unknowns_t]),
        kinds=[u.kind for u in unknowns_t],
        status=status,
        message=message,
        cost=0.5 * float(r_fin @ r_fin),
        sigma=[
            dict(zip(nm, s, strict=True))
            for nm, s in zip(chan_names, sigmas, strict=True)
        ],
        jacobian=J_phys,
        residual_layout=layout,
        residuals=residuals,
        predictions=predictions,
        system=root_fin.system,
        y0s=[np.asarray(y) for y in root_fin.y0s],
        measurements=list(root_fin.measurements),
        history=history,
        n_iterations=it_total,
        # every model evaluation (simulation with its Jacobian) is one solver step
        # (optax: plus its gradient evaluations)
        n_evaluations=_N_MODEL_EVALUATIONS[0]
        - evals_start
        + (n_eval if method == "adam" else 0),
        wall_time=0.0,
        records=records,
        channel_names=chan_names,
        n_physical=n_phys,
        gradient_cosine=grad_cos,
    )
    result.extra["weighted_residual"] = r_fin
    result.extra["problem"] = problem
    result.extra["weights"] = w
    result.extra["theta"] = np.asarray(theta)
    result.extra["free_specs"] = [
        ParameterSpec(f) if isinstance(f, str) else f for f in free
    ]
    if uncertainty:
        from ._uncertainty import analyse

        result.uncertainty = analyse(result)
    result.wall_time = time.perf_counter() - t_start
    if throw and status != "converged":
        raise FitError(f"fit did not converge: {status}: {message}", result)
    return result


def _windowed(problem: _Problem, h: float) -> _Problem:
    """The problem with every record cut at time `h`: simulation end `min(h, t1)`,
    save times clipped to it and later samples given zero weight. All shapes are kept,
    so the windowed problems share the full problem's compilation."""
    datas = []
    for d in problem.data:
        if d.tb.shape[0] != 2:
            raise ValueError("horizons: only single-shooting records (segments = 1)")
        end = jnp.minimum(d.tb[-1], h)
        d = eqx.tree_at(lambda dd: dd.tb, d, d.tb.at[-1].set(end))
        d = eqx.tree_at(lambda dd: dd.tsave, d, jnp.minimum(d.tsave, end))
        chans = tuple(
            eqx.tree_at(
                lambda c: c.mask, c, c.mask * (c.t <= h).astype(c.mask.dtype)[:, None]
            )
            for c in d.channels
        )
        datas.append(eqx.tree_at(lambda dd: dd.channels, d, chans))
    return eqx.tree_at(lambda p: p.data, problem, tuple(datas))


def _nonfinite_channels(problem, r, records, chan_names) -> str:
    bad, off = [], 0
    for k, (rec, nm) in enumerate(zip(records, chan_names, strict=True)):
        for j, c in enumerate(nm):
            N, d = problem.data[k].channels[j].mask.shape
            if not np.all(np.isfinite(r[off : off + N * d])):
                bad.append(f"record {k} channel {c!r}")
            off += N * d
        if rec.segments > 1:
            off += (rec.segments - 1) * len(problem.root.y0s[k])
    return ", ".join(bad) or "priors"


# One solver instance per method: jit caches key on the solver's static fields, and a
# fresh instance per fit would recompile every step function.
_SOLVERS = {
    "lm": optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12),
    "gn": optx.GaussNewton(rtol=1e-10, atol=1e-12),
}


def _run_optimistix(
    method,
    lsq,
    theta,
    w,
    max_steps,
    tol,
    div,
    max_rej,
    history,
    outer,
    say,
    check_start=True,
):
    """Step an optimistix least-squares solver; returns (best theta, status, message,
    iterations, evaluations, gradient cosine).

    Besides the cost/step/gradient tests, the Gauss-Newton decrement (the cost decrease
    a full step would give) is tested at the start (`check_start`), after accepted
    steps with a small decrease, and at the best point when a step is first rejected:
    Levenberg-Marquardt steps that are rejected at a point that is already
    statistically converged are then not paid for."""
    solver = _SOLVERS[method]
    options = dict(jac="fwd")
    state = _init_state(solver, lsq, theta, w, options)
    y = theta
    best_theta, best_cost = theta, math.inf
    prev_cost = math.inf
    prev_theta = np.asarray(theta)
    rejections = 0
    n_eval = 0
    grad_cos = float("nan")
    t_iter = time.perf_counter()
    checked = None  # the best point whose decrement was last tested

    def converged_at(th):
        nonlocal n_eval, grad_cos
        J = np.asarray(_jacobian_jit(lsq, th, w))
        r = np.asarray(_residual_jit(lsq, th, w))
        n_eval += 2
        grad_cos = _cosine(J, r)
        dec = _decrement(J, r)
        history[-1]["gradient_cosine"] = grad_cos
        history[-1]["decrement"] = dec
        return dec, dec < tol["decrement_tol"]

    for step in range(max_steps + 1):
        y, state, cost = _solver_step(solver, lsq, y, w, options, state)
        n_eval += 1
        cost = float(cost)
        accepted = int(state.num_steps_since_acceptance) == 0
        y_np = np.asarray(y)
        dstep = float(np.max(np.abs(y_np - prev_theta))) if step else float("nan")
        trial_nonfinite = False
        if step == 0:
            # The first step only evaluates the start point.
            accepted = True
        elif accepted and dstep == 0.0:
            accepted = False  # a collapsed trust region: no progress
        now = time.perf_counter()
        history.append(
            dict(
                outer=outer,
                step=step,
                cost=cost,
                accepted=accepted,
                step_norm=dstep,
                time=now - t_iter,
            )
        )
        if accepted:
            say(
                f"  outer {outer} iter {step:3d}  cost {cost:.8e}  step {dstep:.3e}"
                + ("" if step else "  (start)")
            )
        if not math.isfinite(cost):
            trial_nonfinite = True
        if accepted and math.isfinite(cost) and cost < best_cost:
            best_theta, best_cost = y, cost
        if (step == 0 and check_start and math.isfinite(cost)) or (
            not accepted and rejections == 0 and checked is not best_theta
        ):
            checked = best_theta
            dec, ok = converged_at(best_theta)
            if ok:
                where = "the start" if step == 0 else f"iteration {step}"
                return (
                    best_theta,
                    "converged",
                    f"converged at {where}: a Gauss-Newton step would lower the cost "
                    f"by {dec:.2e} (a step of {math.sqrt(2 * dec):.2g} standard errors)",
                    step,
                    n_eval,
                    grad_cos,
                )
        if trial_nonfinite or (math.isfinite(best_cost) and cost > div * best_cost):
            return (
                best_theta,
                "diverged",
                f"the cost became {'non-finite' if trial_nonfinite else f'{cost:.3e}'} "
                f"at iteration {step} (best {best_cost:.6e}); stopped and kept the best "
                f"iterate",
                step,
                n_eval,
                grad_cos,
            )
        if method == "gn" and step and cost > prev_cost * (1 + 1e-12) and accepted:
            # Undamped Gauss-Newton increased the cost: count as a failed step.
            rejections += 1
        elif not accepted:
            rejections += 1
        else:
            rejections = 0
        if rejections >= max_rej:
            J = np.asarray(_jacobian_jit(lsq, best_theta, w))
            r = np.asarray(_residual_jit(lsq, best_theta, w))
            n_eval += 2
            grad_cos = _cosine(J, r)
            dec = _decrement(J, r)
            # The cost of an adaptive ODE solution is not smooth below roughly rtol
            # relative: there the predicted decrease cannot be realised any more.
            if grad_cos < tol["grad_tol"] or dec < 10 * tol["decrement_tol"]:
                return (
                    best_theta,
                    "converged",
                    (
                        f"no further decrease after {step} iterations (the numerical "
                        f"floor of the cost); the gradient cosine is {grad_cos:.2e} "
                        f"and a Gauss-Newton step would lower the cost by {dec:.2e} "
                        f"(a step of {math.sqrt(2 * dec):.2g} standard errors)"
                    ),
                    step,
                    n_eval,
                    grad_cos,
                )
            return (
                best_theta,
                "stalled",
                f"{rejections} consecutive rejected steps at iteration {step} "
                f"(gradient cosine {grad_cos:.2e}); kept the best iterate",
                step,
                n_eval,
                grad_cos,
            )
        if accepted and step:
            rel = (prev_cost - cost) / max(abs(prev_cost), 1e-300)
            small = abs(rel) < tol["cost_rtol"] and dstep < tol["step_tol"]
            # A small accepted decrease: test the Gauss-Newton decrement (one Jacobian).
            near = prev_cost - cost < 10 * tol["decrement_tol"]
            if small or near or bool(state.terminate):
                dec, ok = converged_at(y)
                checked = y if y is best_theta else checked
                if ok:
                    return (
                        y,
                        "converged",
                        (
                            f"converged after {step} iterations: a Gauss-Newton step "
                            f"would lower the cost by {dec:.2e} (a step of "
                            f"{math.sqrt(2 * dec):.2g} standard errors)"
                        ),
                        step,
                        n_eval,
                        grad_cos,
                    )
                if (small or bool(state.terminate)) and grad_cos < tol["grad_tol"]:
                    return (
                        best_theta,
                        "converged",
                        (
                            f"converged after {step} iterations: relative cost change "
                            f"{rel:.2e}, step {dstep:.2e}, gradient cosine {grad_cos:.2e}"
                        ),
                        step,
                        n_eval,
                        grad_cos,
                    )
        if accepted:
            prev_cost = cost
            prev_theta = y_np
    return (
        best_theta,
        "max_steps",
        (f"reached max_steps={max_steps} without meeting the convergence tests"),
        max_steps,
        n_eval,
        grad_cos,
    )


@eqx.filter_jit
def _adam_step(lsq, theta, w, opt_state, optimiser):
    def loss(th):
        r = lsq(th, w)[0]
        return 0.5 * jnp.sum(r**2)

    cost, g = jax.value_and_grad(loss)(theta)
    updates, opt_state = optimiser.update(g, opt_state, theta)
    return optax.apply_updates(theta, updates), opt_state, cost, g


def _run_adam(lsq, theta, w, max_steps, lr, tol, div, history, outer, say):
    optimiser = optax.adam(lr)
    opt_state = optimiser.init(theta)
    best_theta, best_cost = theta, math.inf
    prev = math.inf
    grad_cos = float("nan")
    for step in range(max_steps):
        new_theta, opt_state, cost, g = _adam_step(lsq, theta, w, opt_state, optimiser)
        cost = float(cost)
        history.append(dict(outer=outer, step=step, cost=cost, accepted=True))
        if step % 10 == 0:
            say(f"  outer {outer} adam {step:4d}  cost {cost:.8e}")
        if not math.isfinite(cost) or (
            math.isfinite(best_cost) and cost > div * best_cost
        ):
            return (
                best_theta,
                "diverged",
                (
                    f"the cost became {cost:.3e} at iteration {step} "
                    f"(best {best_cost:.6e}); stopped and kept the best iterate"
                ),
                step,
                step + 1,
                grad_cos,
            )
        if cost < best_cost:
            best_theta, best_cost = theta, cost
        if step and abs(prev - cost) < tol["cost_rtol"] * abs(prev):
            return (
                best_theta,
                "converged",
                (f"relative cost change below {tol['cost_rtol']:g} after {step} steps"),
                step,
                step + 1,
                grad_cos,
            )
        prev = cost
        theta = new_theta
    return (
        best_theta,
        "max_steps",
        f"reached max_steps={max_steps}",
        max_steps,
        max_steps,
        grad_cos,
    )


# ----------------------------------------------------------------------------------------
# Equation error: a linear least-squares start for parameters that enter linearly
# ----------------------------------------------------------------------------------------


def equation_error_start(
    system: AbstractSystem,
    names: Sequence[str],
    ts: Float[Array, " N"],
    ys: Float[Array, "N n"],
    ydots: Float[Array, "N n"],
    *,
    rows: Sequence[int] | None = None,
    controls=None,
    weights: Float[Array, " n"] | None = None,
    check_linear: bool = True,
) -> np.ndarray:
    """Equation-error estimate of parameters that enter the vector field linearly.

    The aerodynamic weights enter the force and moment linearly (coefficient =
    `features @ weights`), and the momentum equations are solved linearly for the
    accelerations, so `y' = f(t, y; w)` is affine in those weights for fixed states:
    `y' = b(t, y) + A(t, y) w` with `A = df/dw` (forward mode) and `b = f(t, y; 0)`.
    Given state estimates `ys` and their derivatives `ydots` (from the data), the
    weights follow from one linear least-squares problem over all samples and rows.

    **Arguments:**

    - `system`, `names`: the system and the names of the linear parameters.
    - `ts`, `ys`, `ydots`: times, states and state derivatives (from measurements).
    - `rows`: state rows to use (default: all rows on which the parameters act).
    - `controls`: the known inputs.
    - `weights`: (n,) row weights (e.g. 1/noise of each derivative).
    - `check_linear`: verify that `f` is affine in the parameters (ValueError if not).

    **Returns:** the estimates (numpy, in the order of `names`).
    """
    names = list(names)
    ts, ys, ydots = jnp.asarray(ts), jnp.asarray(ys), jnp.asarray(ydots)
    if ys.ndim != 2 or ydots.shape != ys.shape or ts.shape != (ys.shape[0],):
        raise ValueError(
            f"equation_error_start: need ts (N,), ys and ydots (N, n); got {ts.shape}, "
            f"{ys.shape}, {ydots.shape}"
        )
    w0 = system.get_parameters(names)

    def field(w, t, y):
        return system.with_parameters(names, w).vector_field(t, y, controls)

    A = jax.vmap(lambda t, y: jax.jacfwd(field)(w0, t, y))(ts, ys)  # (N, n, p)
    b = jax.vmap(lambda t, y: field(jnp.zeros_like(w0), t, y))(ts, ys)  # (N, n)
    if check_linear:
        w1 = w0 + 0.37 * (jnp.abs(w0) + 1.0)
        A1 = jax.vmap(lambda t, y: jax.jacfwd(field)(w1, t, y))(ts[:5], ys[:5])
        err = jnp.max(jnp.abs(A1 - A[:5])) / (jnp.max(jnp.abs(A[:5])) + 1e-300)
        if float(err) > 1e-6:
            raise ValueError(
                f"equation_error_start: the vector field is not linear in {names} "
                f"(relative change of df/dw {float(err):.2e}); use the output-error fit"
            )
    A, b = np.asarray(A), np.asarray(b)
    active = np.flatnonzero(np.any(np.abs(A) > 0, axis=(0, 2)))
    use = active if rows is None else np.asarray(rows)
    wt = np.ones(ys.shape[1]) if weights is None else np.asarray(weights)
    lhs = (A[:, use, :] * wt[use][None, :, None]).reshape(-1, len(names))
    rhs = ((np.asarray(ydots) - b)[:, use] * wt[use][None, :]).reshape(-1)
    ok = np.all(np.isfinite(lhs), axis=1) & np.isfinite(rhs)
    if ok.sum() < len(names):
        raise ValueError("equation_error_start: not enough finite samples")
    sol, *_ = np.linalg.lstsq(lhs[ok], rhs[ok], rcond=None)
    return sol
