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

[`fit`][] is a pipeline of named stages, each in the module of its concept:

1. `prepare_records` (`_records.py`): channels, measurement models, initial states;
   optionally an equation-error start (`_equation_error.py`).
2. `resolve_parameters` (`_parameters.py`): free names -> leaves and transforms.
3. `_set_up`: sample grids and weights (`record_grids`), the unknowns
   (`make_unknowns`) and the residual problem (`make_problem`, `_problem.py`).
4. `_start_noise`: the start evaluation and the start noise levels.
5. `_horizon_stages`: growing-horizon continuation (optional).
6. `_outer_iterations`: solver runs (`run_optimistix` / `run_adam`, `_solver.py`)
   alternating with noise re-estimation.
7. `_final_result`: the final tests, the Jacobian in physical units, the
   [`FitResult`][] and its uncertainty (`_uncertainty.py`).

What passes between stages is a `_Setup` (fixed for a fit) and a `_Progress` (the
iterate, noise levels, history and counters, replaced out of place by each stage).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..systems._base import AbstractSystem
from ._adequacy import Adequacy, adequacy
from ._equation_error import equation_error_start
from ._parameters import (
    ParameterSpec,
    _tie_text,
    bound_flags,
    initial_state_names,
    make_unknowns,
    resolve_parameters,
    resolve_ties,
)
from ._problem import (
    _LSQFn,
    _nonfinite_channels,
    _Problem,
    _SimConfig,
    _windowed,
    make_problem,
    make_root,
)
from ._records import (
    FitRecord,
    _initial_sigma,
    _noise_residual,
    _RecordSet,
    _rms,
    initial_state_warnings,
    prepare_records,
    record_grids,
    unpad,
)
from ._solver import (
    _N_MODEL_EVALUATIONS,
    _cosine,
    _decrement,
    _default_progress,
    _evaluate_jit,
    _jacobian_jit,
    _residual_jit,
    _Tolerances,
    run_adam,
    run_optimistix,
)

__all__ = [
    "FitError",
    "FitRecord",
    "FitResult",
    "FitWarning",
    "ParameterSpec",
    "equation_error_start",
    "fit",
    "resolve_parameters",
]


class FitWarning(UserWarning):
    """Something a fit noticed and went on with: a broken preset tie, an estimate on a
    bound, an initial state far from the log, a model that does not explain a channel
    (also in `FitResult.warnings`)."""


class FitError(RuntimeError):
    """A fit that could not go on. `result` holds the best iterate found so far."""

    def __init__(self, message: str, result: FitResult | None = None):
        super().__init__(message)
        self.result = result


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
    - `ties`: per free parameter that drives tied ones, the tie as text
      (`"lambda_22 -> lambda_22, lambda_33"`).
    - `on_bound`: per free parameter `"lower"`, `"upper"` or None: the estimate sits
      on that bound (within 0.1 standard errors, or 1e-3 of its start distance).
    - `warnings`: what the fit noticed beyond identifiability: broken ties, estimates
      on a bound, an initial state far from the log, a model that does not explain a
      channel.
    - `adequacy`: the model-adequacy table ([`Adequacy`][kitejax.identify.Adequacy]):
      per record, channel and component the residual RMS against the *stated* noise
      and the fitted one, R^2, Theil's coefficient and the whiteness of the
      residuals, with the verdict. `misfit` is True when some channel is not
      explained; `status` stays the optimiser's (`"converged"` means the optimiser
      converged), `verdict` combines the two (`"misfit"` for a converged fit whose
      model does not explain the data), and `message` then ends with the adequacy
      summary ("...; but the model does not explain gnss_pos N: RMS 91.6 m against
      the stated 0.854 m; ...").
    - `fixed`: the system parameters the fit held at their given values (neither
      free nor tied to a free one): the standard errors and every spread derived
      from them leave their uncertainty out.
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
    ties: dict[str, str] = dataclasses.field(default_factory=dict)
    on_bound: list = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)
    adequacy: Adequacy | None = None
    fixed: list[str] = dataclasses.field(default_factory=list)

    @property
    def converged(self) -> bool:
        """The optimiser converged (whether or not the model explains the data)."""
        return self.status == "converged"

    @property
    def misfit(self) -> bool:
        """The model does not explain some channel (see `adequacy`)."""
        return self.adequacy is not None and self.adequacy.misfit

    @property
    def verdict(self) -> str:
        """`status`, except `"misfit"` for a converged fit whose model does not
        explain the data (a fit that did not converge keeps its status)."""
        return "misfit" if self.converged and self.misfit else self.status

    def value(self, name: str) -> float:
        return float(self.values[self.names.index(name)])

    def as_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.values, strict=True)}

    def __getstate__(self) -> dict:
        """Pickle without `extra["problem"]`: the compiled residual problem holds
        local functions (parameter accessors) and is rebuilt by a new [`fit`][]
        when needed; everything else (values, covariance, residuals, the fitted
        system, `free_specs`, so [`profile_interval`][] too) survives a round trip."""
        state = dict(self.__dict__)
        state["extra"] = {k: v for k, v in self.extra.items() if k != "problem"}
        return state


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
    ties: bool | Mapping[str, Mapping[str, float] | None] | None = None,
    free_initial: bool = False,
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
      result with a non-converged status. A converged fit whose model does not
      explain the data (`FitResult.misfit`, see `kitejax.identify._adequacy`) is not
      an error: it always warns ([`FitWarning`][], with or without `throw`), says so
      in `message` and `warnings`, and is returned; check `result.misfit` or
      `result.verdict` in scripts (turn the warning into an error with
      `warnings.simplefilter("error", kitejax.FitWarning)`).
    - `ties`: preset ties between system parameters (see
      `kitejax.identify._parameters.resolve_ties`): `None` (default) keeps the
      system's (freeing `lambda_22` of an axisymmetric apparent mass moves
      `lambda_33` with it), `False` drops them, a mapping `name -> {name: coefficient}`
      adds or replaces ties and `name -> None` removes one. Freeing a tied parameter
      separately unties it; every broken preset tie is a warning.
    - `free_initial`: also free the whole initial state of every record (position,
      velocity, rates, and the attitude as `y0.attitude[0..2]`: a rotation about the
      body axes from the given start attitude) where the free list does not name it.
    - `progress`: callable receiving one line per iteration, `True` for stderr, `None`/
      `False` for silence.

    **Returns:** a [`FitResult`][].
    """
    t_start = time.perf_counter()
    evals_start = _N_MODEL_EVALUATIONS[0]
    records = _check_records(records)
    opts = _FitOptions.make(
        method=method,
        jac=jac,
        max_steps=max_steps,
        outer_iterations=outer_iterations,
        reestimate_noise=reestimate_noise,
        tol=_Tolerances(cost_rtol, step_tol, grad_tol, decrement_tol),
        divergence_factor=divergence_factor,
        max_rejections=max_rejections,
        learning_rate=learning_rate,
        fd_step=fd_step,
        horizons=horizons,
        start=start,
        uncertainty=uncertainty,
        throw=throw,
    )
    cfg = _SimConfig(
        rtol=rtol,
        atol=atol,
        max_steps=max_sim_steps,
        adjoint="forward",
        continuity_weight=continuity_weight,
        solver=solver,
        stop_at_ground=stop_at_ground,
    )
    say = _default_progress if progress is True else (progress or (lambda m: None))
    prep = _prepare(system, records, free, ties, free_initial, opts, say)
    for msg in prep.notes:
        warnings.warn(msg, FitWarning, stacklevel=2)
    setup = _set_up(prep.system, prep.rs, prep.resolved, prep.links, cfg, opts)
    progress_ = _estimate(setup, opts, say)
    result = _final_result(setup, progress_, opts, prep.free)
    return _finish(result, progress_, opts, prep.notes, evals_start, t_start)


# ----------------------------------------------------------------------------------------
# What passes between the stages
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _FitOptions:
    """The solver options of a fit (checked), as given to [`fit`][]."""

    method: str
    jac: str
    max_steps: int
    outer_iterations: int
    reestimate_noise: bool
    tol: _Tolerances
    divergence_factor: float
    max_rejections: int
    learning_rate: float
    fd_step: float | None
    horizons: tuple[float, ...]
    start: str
    uncertainty: bool
    throw: bool

    @classmethod
    def make(cls, *, horizons, **kw) -> _FitOptions:
        if kw["method"] not in ("lm", "gn", "adam"):
            raise ValueError(f"method must be 'lm', 'gn' or 'adam', got {kw['method']!r}")
        if kw["jac"] not in ("fwd", "fd"):
            raise ValueError(f"jac must be 'fwd' or 'fd', got {kw['jac']!r}")
        if kw["start"] not in ("given", "equation-error"):
            raise ValueError(
                f"start must be 'given' or 'equation-error', got {kw['start']!r}"
            )
        hs = tuple(sorted(float(h) for h in (horizons or ())))
        return cls(horizons=hs, **kw)


@dataclasses.dataclass(frozen=True)
class _Setup:
    """What a fit keeps fixed: the records, their data, the residual problem.

    - `rs`: the `_RecordSet`; `datas`, `spans`: per record the `_RecordData` and the
      simulated span `(t0, t1)`.
    - `problem`, `theta0`: the `_Problem` and the scaled start values.
    - `lsq`: the solver's residual function (`_LSQFn`, with finite differences when
      `jac="fd"`).
    - `horizons`: the growing-horizon times before the end of the records.
    - `n_phys`: the number of named (not segment) unknowns.
    """

    rs: _RecordSet
    datas: list
    spans: list
    problem: _Problem
    theta0: Any
    lsq: _LSQFn
    horizons: list[float]
    n_phys: int


@dataclasses.dataclass(frozen=True)
class _Progress:
    """Where a fit stands after a stage: the scaled iterate `theta`, the noise levels
    `sigmas` (per record, per channel), the history, the status and message, the
    iterations, the driver's evaluation count and the last gradient cosine."""

    theta: Any
    sigmas: list
    history: list
    status: str = "max_steps"
    message: str = ""
    iterations: int = 0
    n_eval: int = 1
    grad_cos: float = float("nan")


def _weights(sigmas):
    """Per record, per channel the weights 1/sigma (as arrays)."""
    return tuple(tuple(jnp.asarray(1.0 / s) for s in sk) for sk in sigmas)


# ----------------------------------------------------------------------------------------
# The stages
# ----------------------------------------------------------------------------------------


def _check_records(records) -> list[FitRecord]:
    if isinstance(records, FitRecord):
        records = [records]
    records = list(records)
    if not records:
        raise ValueError("fit: no records given")
    return records


def _equation_error_system(system, rs: _RecordSet, free, say) -> AbstractSystem:
    """Stage (optional): the system with the equation-error estimates of the free
    parameters that enter the equations linearly as start values."""
    from ._equation_error import equation_error_values

    ee = equation_error_values(
        system,
        rs.records,
        [f if isinstance(f, str) else f.name for f in free],
        measurements=rs.measurements,
        say=say,
    )
    if ee:
        system = system.with_parameters(list(ee), np.array(list(ee.values())))
    return system


class _Prepared(NamedTuple):
    """What [`_prepare`][] hands on: the `system` at the start values, the
    `_RecordSet` `rs`, the `free` list (with the initial state for `free_initial`),
    the `resolved` unknowns, the tie `links` and the `notes` to warn about."""

    system: AbstractSystem
    rs: _RecordSet
    free: list
    resolved: Any
    links: Any
    notes: list


def _prepare(system, records, free, ties, free_initial: bool, opts, say) -> _Prepared:
    """Stage: the free list, the record data, the equation-error start values
    (optional), the unknowns and their ties, and the notes (broken ties, initial
    states) that [`fit`][] warns about."""
    free = _free_list(system, free, free_initial)
    rs = prepare_records(system, records)
    if opts.start == "equation-error":
        system = _equation_error_system(system, rs, free, say)
    resolved = resolve_parameters(system, records, free, measurements=rs.measurements)
    links, notes = resolve_ties(system, resolved, ties)
    notes += initial_state_warnings(system, rs, free=free_initial, resolved=resolved)
    return _Prepared(system, rs, free, resolved, links, notes)


def _set_up(system, rs: _RecordSet, resolved, links, cfg: _SimConfig, opts) -> _Setup:
    """Stage: the record data and weights, the unknowns and the residual problem.

    **Arguments:**

    - `system`: the system at the start values; `rs`: the `_RecordSet`.
    - `resolved`: the output of [`resolve_parameters`][]; `links`: the ties of the
      free system parameters (from `resolve_ties`).
    - `cfg`: the `_SimConfig`; `opts`: the `_FitOptions`.

    **Returns:** the `_Setup`. Raises `ValueError` when the start values describe an
    inadmissible system (`AbstractSystem.admissible`).
    """
    adm = system.admissible()
    if adm is not None and not bool(adm):
        parts = getattr(system, "inadmissible_bodies", lambda: [])()
        which = "".join(f", body {p.rstrip('.') or 'main'!r}" for p in parts)
        raise ValueError(
            f"the start values describe an inadmissible {type(system).__name__}"
            f"{which} (a "
            f"non-positive mass or inertia, a negative apparent-mass diagonal or a "
            f"total mass matrix that is not positive definite); fix the start values"
        )
    datas, spans, seg_states = record_grids(system, rs, cfg)
    att = [
        any(kind == "attitude" and k == j for _, kind, k, _, _ in resolved)
        for j in range(len(rs.records))
    ]
    root = make_root(system, rs.measurements, rs.y0s, seg_states, att)
    unknowns = make_unknowns(resolved, root, seg_states, datas, links)
    problem, theta0 = make_problem(root, datas, unknowns, cfg)
    fd_step = opts.fd_step
    if fd_step is None:
        fd_step = math.sqrt(max(cfg.rtol, 1e-16))
    lsq = _LSQFn(problem, fd_step=fd_step if opts.jac == "fd" else None)
    t_last = max(sp[1] for sp in spans)
    horizons = [h for h in opts.horizons if h < t_last]
    return _Setup(rs, datas, spans, problem, theta0, lsq, horizons, len(resolved))


def _start_noise(setup: _Setup, opts: _FitOptions, say) -> _Progress:
    """Stage: evaluate the start point and choose the start noise levels.

    **Arguments:** the `_Setup`, the `_FitOptions`, the progress callback.

    **Returns:** the `_Progress` at the start values. Raises `ValueError` when the
    start simulation fails or its residuals are not finite.
    """
    rs, theta0 = setup.rs, setup.theta0
    lsq_start = setup.lsq
    if setup.horizons:
        lsq_start = _LSQFn(
            _windowed(setup.problem, setup.horizons[0]), fd_step=setup.lsq.fd_step
        )
    pairs = list(zip(rs.records, rs.channel_names, strict=True))
    ones = [[np.ones(r.log[c].dim) for c in nm] for r, nm in pairs]
    n_samples = sum(int(np.sum(r.log[c].valid)) for r, nm in pairs for c in nm)
    say(
        f"{setup.theta0.shape[0]} unknowns, {n_samples} samples; compiling the "
        f"simulation and its Jacobian (first call only) ..."
    )
    preds0 = _evaluate_jit(lsq_start, theta0, _weights(ones))[0]
    for k, (_, _, ok) in enumerate(preds0):
        if not bool(np.all(np.asarray(ok))):
            raise ValueError(
                f"record {k}: the simulation at the start values failed (e.g. ground "
                f"impact before t1={setup.spans[k][1]:.6g} s or too many steps); check "
                f"y0, the span and the start parameters"
            )
    h0 = setup.horizons[0] if setup.horizons else math.inf
    sigmas = [
        _initial_sigma(
            r,
            nm,
            _windowed_noise(setup, k, preds0, h0),
            opts.reestimate_noise,
        )
        for k, (r, nm) in enumerate(pairs)
    ]
    r0 = np.asarray(_residual_jit(lsq_start, theta0, _weights(sigmas)))
    if not np.all(np.isfinite(r0)):
        bad = _nonfinite_channels(setup.problem, r0, rs.records, rs.channel_names)
        raise ValueError(
            f"the residuals are not finite at the start values ({bad}): the "
            f"simulation failed or reached the ground (termination height) before the "
            f"last sample; check y0, the span and the start parameters"
        )
    return _Progress(theta=theta0, sigmas=sigmas, history=[])


def _windowed_noise(setup: _Setup, k: int, preds, h: float) -> list:
    """Per channel of record `k`, its residuals in the evaluation `preds` as the noise
    model sees them (whitened, unpadded), NaN at gaps and after time `h`."""
    r = setup.rs.records[k]
    out = []
    for j, c in enumerate(setup.rs.channel_names[k]):
        ch = r.log[c]
        res = _noise_residual(setup.datas[k].channels[j], ch, preds[k][0][j][1])
        out.append(np.where((ch.model_times <= h)[:, None], res, np.nan))
    return out


def _reestimate(setup: _Setup, sigmas, theta, w, lsq_k, h=math.inf):
    """ML noise levels from the residuals at `theta` (up to time `h`).

    **Returns:** `(sigmas, change)`: the new levels (the old ones where a channel has
    no residual) and the largest relative change."""
    preds = _evaluate_jit(lsq_k, theta, w)[0]
    new, change = [], 0.0
    for k in range(len(setup.rs.records)):
        sk = []
        for j, res in enumerate(_windowed_noise(setup, k, preds, h)):
            s = _rms(res)
            s = np.where(np.isfinite(s) & (s > 0), s, sigmas[k][j])
            change = max(change, float(np.max(np.abs(s / sigmas[k][j] - 1.0))))
            sk.append(s)
        new.append(sk)
    return new, change


def _horizon_stages(setup: _Setup, st: _Progress, opts: _FitOptions, say) -> _Progress:
    """Stage: growing-horizon continuation.

    Fit the records up to each horizon in turn, each from the previous estimate, before
    the full record (for unstable systems whose simulation from a poor start diverges
    late in the record). The windowed problems share the full problem's compilation.
    Horizon stages only have to bring the estimate into the full record's basin: their
    decrement tolerance is at least 0.5.

    **Arguments:** the `_Setup`, the `_Progress` at the start, the `_FitOptions`, the
    progress callback.

    **Returns:** the `_Progress` after the last horizon (status `"diverged"` if a
    horizon diverged).
    """
    if opts.method == "adam":
        return st
    tol = dataclasses.replace(opts.tol, decrement_tol=max(opts.tol.decrement_tol, 0.5))
    theta, sigmas = st.theta, st.sigmas
    iterations, n_eval = st.iterations, st.n_eval
    for h in setup.horizons:
        say(f"horizon {h:g} s")
        lsq_h = _LSQFn(_windowed(setup.problem, h), fd_step=setup.lsq.fd_step)
        out = run_optimistix(
            opts.method,
            lsq_h,
            theta,
            _weights(sigmas),
            min(opts.max_steps, 30),
            tol,
            opts.divergence_factor,
            opts.max_rejections,
            st.history,
            -1,
            say,
            check_start=False,
        )
        iterations += out.iterations
        n_eval += out.evaluations
        st.history.append(dict(outer=-1, event="horizon", horizon=h, status=out.status))
        if out.status == "diverged":
            message = f"at horizon {h:g} s: {out.message}"
            return dataclasses.replace(
                st,
                theta=theta,
                sigmas=sigmas,
                status=out.status,
                message=message,
                iterations=iterations,
                n_eval=n_eval,
            )
        theta = out.theta
        if opts.reestimate_noise:  # the start levels are inflated by the start residuals
            sigmas, _ = _reestimate(setup, sigmas, theta, _weights(sigmas), lsq_h, h)
            n_eval += 1
    return dataclasses.replace(
        st, theta=theta, sigmas=sigmas, iterations=iterations, n_eval=n_eval
    )


def _outer_iterations(setup: _Setup, st: _Progress, opts: _FitOptions, say) -> _Progress:
    """Stage: solver runs on the full records alternating with noise re-estimation.

    Each outer iteration runs the solver to convergence with the current weights, then
    re-estimates the noise levels from the residuals (the maximum-likelihood estimate
    of a diagonal covariance). It ends when the levels change by under 2 % after a
    converged run, after `outer_iterations` rounds, or when the solver diverges or
    stalls.

    **Arguments:** the `_Setup`, the `_Progress` after the horizon stages, the
    `_FitOptions`, the progress callback.

    **Returns:** the `_Progress` at the best iterate of the last solver run.
    """
    rounds = max(1, opts.outer_iterations if opts.reestimate_noise else 1)
    for outer in range(rounds):
        if st.status == "diverged":
            break
        st, stop = _outer_step(setup, st, opts, outer, say)
        if stop:
            break
    return st


def _outer_step(setup: _Setup, st: _Progress, opts: _FitOptions, outer: int, say):
    """One outer iteration: `(new _Progress, whether to stop)`."""
    w = _weights(st.sigmas)
    r_here = np.asarray(_residual_jit(setup.lsq, st.theta, w))
    n_eval = st.n_eval + 1
    if not np.all(np.isfinite(r_here)):
        raise ValueError("non-finite residuals after noise re-estimation")
    out = _solve(setup, st.theta, w, opts, st.history, outer, say)
    st = dataclasses.replace(
        st,
        theta=out.theta,
        status=out.status,
        message=out.message,
        grad_cos=out.gradient_cosine,
        iterations=st.iterations + out.iterations,
        n_eval=n_eval + out.evaluations,
    )
    if st.status in ("diverged", "stalled") and not np.isfinite(st.grad_cos):
        return st, True
    if not opts.reestimate_noise:
        return st, True
    sigmas, change = _reestimate(setup, st.sigmas, st.theta, w, setup.lsq)
    say(f"outer {outer}: noise re-estimated, largest relative change {change:.3g}")
    st.history.append(dict(outer=outer, event="noise", sigma_change=change))
    st = dataclasses.replace(st, sigmas=sigmas)
    stop = (change < 0.02 and st.status == "converged") or st.status in (
        "diverged",
        "stalled",
    )
    return st, stop


def _solve(setup: _Setup, theta, w, opts: _FitOptions, history, outer, say):
    """One solver run with fixed weights (`run_optimistix` or `run_adam`)."""
    if opts.method == "adam":
        # optax needs reverse-mode gradients: the same problem with diffrax's
        # recursive-checkpoint adjoint (evaluations keep the forward-mode one).
        problem = setup.problem
        lsq_rev = _LSQFn(
            dataclasses.replace(
                problem, cfg=dataclasses.replace(problem.cfg, adjoint="recursive")
            )
        )
        return run_adam(
            lsq_rev,
            theta,
            w,
            opts.max_steps,
            opts.learning_rate,
            opts.tol,
            opts.divergence_factor,
            history,
            outer,
            say,
        )
    return run_optimistix(
        opts.method,
        setup.lsq,
        theta,
        w,
        opts.max_steps,
        opts.tol,
        opts.divergence_factor,
        opts.max_rejections,
        history,
        outer,
        say,
    )


def _estimate(setup: _Setup, opts: _FitOptions, say) -> _Progress:
    """Stage: the noise levels at the start, the growing-horizon stages (optional) and
    the outer iterations (solver runs with noise re-estimation)."""
    st = _start_noise(setup, opts, say)
    st = _horizon_stages(setup, st, opts, say)
    return _outer_iterations(setup, st, opts, say)


def _final_result(setup: _Setup, st: _Progress, opts: _FitOptions, free) -> FitResult:
    """Stage: the final tests, Jacobian and result at the best iterate.

    With the final weights: the gradient cosine and Gauss-Newton decrement (a
    `"converged"` status that noise re-estimation left far from the optimum becomes
    `"max_steps"`), the weighted Jacobian with respect to the physical parameters and
    the unpadded residuals and predictions of every channel.

    **Arguments:** the `_Setup`, the `_Progress` after the outer iterations, the
    `_FitOptions`, the free list as given.

    **Returns:** the [`FitResult`][] (without uncertainty, evaluation count and wall
    time, which [`fit`][] fills in).
    """
    problem, lsq, theta = setup.problem, setup.lsq, st.theta
    w = _weights(st.sigmas)
    J_theta = np.asarray(_jacobian_jit(lsq, theta, w))
    r_fin = np.asarray(_residual_jit(lsq, theta, w))
    grad_cos = _cosine(J_theta, r_fin)
    decrement = _decrement(J_theta, r_fin)
    status, message = st.status, st.message
    tol = opts.tol
    if (
        status == "converged"
        and grad_cos > 10 * tol.grad_tol
        and decrement > tol.decrement_tol
    ):
        status = "max_steps"
        message += (
            f"; after noise re-estimation the gradient cosine is {grad_cos:.2e} and a "
            f"Gauss-Newton step would lower the cost by {decrement:.2e}"
        )
    dp_diag = np.diag(np.asarray(jax.jacfwd(problem.physical)(theta)))
    J_phys = J_theta / np.where(dp_diag != 0, dp_diag, 1.0)[None, :]
    root_fin = problem.root_at(theta)
    preds = _evaluate_jit(lsq, theta, w)[0]
    n = problem.root.y0s[0].shape[0]
    residuals, predictions, layout, keep = unpad(
        setup.rs, setup.datas, n, preds, r_fin.shape[0]
    )
    J_phys, r_fin = J_phys[keep], r_fin[keep]
    rs, unknowns = setup.rs, problem.unknowns
    result = FitResult(
        names=[u.name for u in unknowns],
        values=np.asarray(problem.physical(theta)),
        start=np.array([u.start for u in unknowns]),
        kinds=[u.kind for u in unknowns],
        status=status,
        message=message,
        cost=0.5 * float(r_fin @ r_fin),
        sigma=[
            dict(zip(nm, s, strict=True))
            for nm, s in zip(rs.channel_names, st.sigmas, strict=True)
        ],
        jacobian=J_phys,
        residual_layout=layout,
        residuals=residuals,
        predictions=predictions,
        system=root_fin.system,
        y0s=[np.asarray(root_fin.initial_state(k)) for k in range(len(rs.records))],
        measurements=list(root_fin.measurements),
        history=st.history,
        n_iterations=st.iterations,
        n_evaluations=0,
        wall_time=0.0,
        records=rs.records,
        channel_names=rs.channel_names,
        n_physical=setup.n_phys,
        gradient_cosine=grad_cos,
    )
    result.extra["weighted_residual"] = r_fin
    result.extra["problem"] = problem
    result.extra["weights"] = w
    result.extra["theta"] = np.asarray(theta)
    result.extra["free_specs"] = [
        ParameterSpec(f) if isinstance(f, str) else f for f in free
    ]
    result.ties = {
        u.name: _tie_text(u.name, {u.name: 1.0, **dict(u.tied)})
        for u in unknowns
        if u.tied
    }
    result.fixed = _fixed_names(root_fin.system, unknowns)
    return result


def _fixed_names(system, unknowns) -> list[str]:
    """The system parameters that are neither free nor tied to a free one."""
    moved = {u.name for u in unknowns} | {n for u in unknowns for n in dict(u.tied)}
    refs = getattr(system, "parameter_refs", None)
    names = list(refs()) if refs is not None else []
    return [n for n in names if n not in moved]


def _finish(result: FitResult, st: _Progress, opts: _FitOptions, notes, evals_start,
            t_start) -> FitResult:  # fmt: skip
    """Stage: the evaluation count, the uncertainty analysis (optional), the bound
    flags, the warnings and the wall time; raises [`FitError`][] for `throw=True` and
    a fit that did not converge."""
    # every model evaluation (simulation with its Jacobian) is one solver step
    # (optax: plus its gradient evaluations and the final Jacobian and residual)
    result.n_evaluations = (
        _N_MODEL_EVALUATIONS[0]
        - evals_start
        + (st.n_eval + 2 if opts.method == "adam" else 0)
    )
    if opts.uncertainty:
        from ._uncertainty import analyse

        result.uncertainty = analyse(result)
    u_std = result.uncertainty.std if result.uncertainty is not None else None
    physical = result.extra["problem"].unknowns[: result.n_physical]
    result.on_bound, bound_notes = bound_flags(physical, result.values, u_std)
    result.warnings = notes + bound_notes
    _judge_adequacy(result)
    result.wall_time = time.perf_counter() - t_start
    if opts.throw and result.status != "converged":
        raise FitError(f"fit did not converge: {result.status}: {result.message}", result)
    return result


def _judge_adequacy(result: FitResult) -> None:
    """Stage: the adequacy table and verdict (`kitejax.identify._adequacy`). The misfit
    of a converged fit is added to the message and the warnings and warned about as a
    [`FitWarning`][] (a fit that did not converge says so already)."""
    result.adequacy = adequacy(result)
    if not (result.adequacy.misfit and result.converged):
        return
    text = result.adequacy.summary
    result.message = f"{result.message}; but {text}"
    result.warnings.append(text)
    warnings.warn(f"{result.status}, but {text}", FitWarning, stacklevel=4)


def _free_list(system, free, free_initial: bool) -> list:
    """The free list, with the whole initial state added for `free_initial`."""
    free = list(free)
    if not free_initial:
        return free
    given = {f if isinstance(f, str) else f.name for f in free}
    return free + [n for n in initial_state_names(system) if n not in given]
