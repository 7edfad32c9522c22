"""The free parameters of a fit: names, bounds, transforms and priors.

A fit's unknowns are chosen by name: any of `system.parameter_refs()`, any measurement
parameter (`"<channel>.bias[i]"`, `"<channel>.dt"`, ...), and initial-state entries
`"y0[i]"` or `"y0.<state>"` (state names from `system.state_names()`, without units).
In a joint fit of several records, system parameters are shared while initial states
and measurement parameters belong to each record (`"<name>#k"` for record `k`).

Each unknown is optimised in a scaled, unconstrained coordinate `theta`: identity
(`p = s theta`), log for positive parameters (`p = lo + (p0 - lo) exp(theta)`), or a
logistic map into finite bounds. Gaussian priors add residuals `(p - mu) / sigma`.

This module resolves the names ([`resolve_parameters`][]) and turns them into the
static descriptions `_Unknown` that the residual problem (`_problem.py`) maps from
`theta` to physical values.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np
from jaxtyping import Array

from ..systems._base import AbstractSystem, ParamRef
from ._records import FitRecord

__all__ = ["ParameterSpec", "resolve_parameters", "resolve_ties"]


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
    kind: str  # "system", "measurement", "y0", "attitude", "segment"
    record: int  # -1 for shared
    transform: str  # "identity", "log", "upperlog", "logistic"
    lower: float = dataclasses.field(compare=False)
    upper: float = dataclasses.field(compare=False)
    start: float = dataclasses.field(compare=False)
    scale: float = dataclasses.field(compare=False, default=1.0)
    prior_mean: float | None = None
    prior_sigma: float | None = None
    # Ties: the other parameters this unknown sets, `(name, coefficient)` (compared),
    # and their `(where, index)` in the root (not compared, as `where`).
    tied: tuple[tuple[str, float], ...] = ()
    tied_refs: tuple = dataclasses.field(compare=False, default=())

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


_STATE_ALIAS = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*)")
# The grouped names of a rigid body's 13-entry state `[x_N, y_E, z_D, q0..q3, u, v, w,
# p, q, r]`: the offset of each group's first entry from the quaternion's first entry.
_BODY_GROUPS = {"position": -3, "v_body": 4, "omega": 7}


def _state_aliases(system: AbstractSystem, groups: bool = True) -> dict[str, int]:
    """`"y0.<name>"` aliases from the state names (the part before units / spaces:
    `x_N`, `u`, `bp.u`, `tether.slack_impulse`) and, with `groups`, every rigid body's
    grouped names `<prefix>position[i]`, `<prefix>v_body[i]`, `<prefix>omega[i]`."""
    out = {}
    for i, s in enumerate(system.state_names()):
        m = _STATE_ALIAS.match(s.strip())
        if m:
            out.setdefault(m.group(1).rstrip("."), i)
    if groups:
        for p, qs in system.attitude_slices().items():
            for g, off in _BODY_GROUPS.items():
                for j in range(3):
                    out.setdefault(f"{p}{g}[{j}]", qs.start + off + j)
    return out


def _quaternion_entries(system: AbstractSystem) -> dict[int, str]:
    """State index -> body prefix of every attitude-quaternion entry."""
    return {
        i: p
        for p, qs in system.attitude_slices().items()
        for i in range(qs.start, qs.stop)
    }


def _attitude_names(system: AbstractSystem) -> list[str]:
    return [f"y0.{p}attitude[{j}]" for p in system.attitude_slices() for j in range(3)]


def _known_initial_names(system: AbstractSystem, n: int) -> str:
    """The valid initial-state names, for error messages (long lists shortened)."""
    quats = _quaternion_entries(system)
    names = _attitude_names(system) + [
        "y0." + a for a, i in _state_aliases(system).items() if i not in quats
    ]
    more = f" ... ({len(names) - 60} more)" if len(names) > 60 else ""
    return f"{names[:60]}{more} or y0[0]..y0[{n - 1}]"


def _parse_y0(name: str, system: AbstractSystem, n: int) -> int | None:
    """The state index of an initial-state name (`"y0[i]"`, `"y0.<state>"`), or None
    for another name. Raw attitude-quaternion entries are refused (their norm and sign
    are not identifiable): the initial attitude is freed as `"y0.attitude[i]"`
    (`"y0.bp.attitude[i]"` for the body with prefix `bp.`)."""
    i = None
    m = re.fullmatch(r"y0\[(\d+)\]", name)
    if m:
        i = int(m.group(1))
        if i >= n:
            raise ValueError(
                f"parameter {name!r}: the state has {n} entries (y0[0]..y0[{n - 1}])"
            )
    elif name.startswith("y0."):
        aliases = _state_aliases(system)
        key = name[3:]
        if key not in aliases:
            raise ValueError(
                f"unknown initial-state name {name!r}; known: "
                f"{_known_initial_names(system, n)}"
            )
        i = aliases[key]
    quats = _quaternion_entries(system)
    if i is not None and i in quats:
        p = quats[i]
        raise ValueError(
            f"parameter {name!r} is an entry of the attitude quaternion: free the "
            f"initial attitude as 'y0.{p}attitude[0]', 'y0.{p}attitude[1]', "
            f"'y0.{p}attitude[2]' (a rotation from the start attitude about the body "
            f"axes, rad; the table shows degrees) instead of raw quaternion entries"
        )
    return i


def _parse_attitude(name: str, system: AbstractSystem) -> int | None:
    """The index of an initial-attitude name `"y0.<prefix>attitude[i]"` in the
    record's rotation vector (`3 b + i` for the `b`-th body of
    `system.attitude_slices()`), or None for another name."""
    m = re.fullmatch(r"y0\.(.*)attitude\[(\d+)\]", name)
    if not m:
        return None
    slices = list(system.attitude_slices())
    if not slices:
        raise ValueError(
            f"parameter {name!r}: {type(system).__name__} has no attitude quaternion"
        )
    prefix = m.group(1)
    if prefix not in slices:
        raise ValueError(
            f"parameter {name!r}: no body with prefix {prefix!r}; the initial "
            f"attitudes are {_attitude_names(system)}"
        )
    i = int(m.group(2))
    if i > 2:
        raise ValueError(f"parameter {name!r}: the axes are y0.{prefix}attitude[0..2]")
    return 3 * slices.index(prefix) + i


def initial_state_names(system: AbstractSystem) -> list[str]:
    """The free names of the whole initial state: every state entry by its alias
    (position, velocity, rates, ...) with each attitude quaternion replaced by the
    three rotation angles `y0.<prefix>attitude[0..2]`. For a system of rigid bodies
    joined by tethers these are the bodies' states; a tether's own state (a rigid
    link's slack impulse, a thread's nodes) follows from the bodies' and is freed
    only by name."""
    slices = system.attitude_slices()
    starts = {qs.start: p for p, qs in slices.items()}
    quats = _quaternion_entries(system)
    blocks = [range(qs.start - 3, qs.start + 10) for qs in slices.values()]
    out = []
    for a, i in _state_aliases(system, groups=False).items():
        if i in quats:
            if i in starts:
                out += [f"y0.{starts[i]}attitude[{j}]" for j in range(3)]
            continue
        if blocks and not any(i in b for b in blocks):
            continue
        out.append(f"y0.{a}")
    return out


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
        a = _parse_attitude(base, system)
        if a is not None:
            for k in rec_ids:
                out.append((s, "attitude", k, a, f"{base}#{k}" if multi else base))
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
                f"initial state: {_known_initial_names(system, n)}"
            )
    return out


def make_unknowns(resolved, root, seg_states, datas, links=None) -> tuple[_Unknown, ...]:
    """Stage: the unknowns of a fit, with their transforms and start values.

    **Arguments:**

    - `resolved`: the output of [`resolve_parameters`][].
    - `root`: the `_Root` (system, measurement models, initial states) at the start
      values; the start value of each unknown is read from it.
    - `seg_states`: per record, the (segments - 1, n) multiple-shooting start states.
    - `datas`: per record, the `_RecordData` (its `state_scale` scales the segment
      unknowns).
    - `links`: the ties of the free system parameters (from [`resolve_ties`][]).

    **Returns:** the `_Unknown`s: first the named (physical) parameters in the order of
    `resolved`, then the segment states of every record (kind `"segment"`).
    """
    links = links or {}
    unknowns: list[_Unknown] = []
    for spec, kind, k, ref, disp in resolved:
        if kind == "system":
            where = lambda r, ref=ref: ref.where(r.system)  # noqa: E731
            index, positive = ref.index, ref.positive
        elif kind == "measurement":
            where, index, positive = ref.where, ref.index, ref.positive
        elif kind == "attitude":
            where = lambda r, k=k: r.attitudes[k]  # noqa: E731
            index, positive = (ref,), False
        else:
            where = lambda r, k=k: r.y0s[k]  # noqa: E731
            index, positive = (ref,), False
        leaf = np.asarray(where(root))
        start = float(leaf[index]) if index else float(leaf.reshape(-1)[0])
        tr, lo, hi, scale = _choose_transform(spec, positive, start)
        if kind in ("y0", "attitude") and spec.scale is None and tr == "identity":
            scale = max(abs(start), 1.0)
        tied = links.get(disp, ()) if kind == "system" else ()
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
                tied=tuple((nm, c) for nm, c, _ in tied),
                tied_refs=tuple(
                    (lambda r, ref=ref: ref.where(r.system), ref.index)
                    for _, _, ref in tied
                ),
            )
        )
    for k, ss in enumerate(seg_states):
        unknowns.extend(_segment_unknowns(k, np.asarray(ss), datas[k].state_scale))
    return tuple(unknowns)


def _segment_unknowns(k: int, ss: np.ndarray, state_scale) -> list[_Unknown]:
    """The multiple-shooting segment start states of record `k` as unknowns
    (identity transform, scaled by the state's scale)."""
    sc = np.asarray(state_scale)
    out = []
    for j in range(ss.shape[0]):
        for i in range(ss.shape[1]):
            out.append(
                _Unknown(
                    name=f"seg{j + 1}.y0[{i}]#{k}",
                    where=lambda r, k=k: r.seg_states[k],
                    index=(j, i),
                    kind="segment",
                    record=k,
                    transform="identity",
                    lower=-math.inf,
                    upper=math.inf,
                    start=float(ss[j, i]),
                    scale=float(max(sc[i], 1e-6)),
                )
            )
    return out


def resolve_ties(
    system: AbstractSystem,
    resolved,
    ties: bool | Mapping[str, Mapping[str, float] | None] | None = None,
) -> tuple[dict, list[str]]:
    """Stage: the ties of the free system parameters.

    A tie makes one named parameter a linear map onto several leaves: freeing its
    driving name sets every tied parameter to `coefficient * value` (the system's
    presets, e.g. the axisymmetric apparent mass `lambda_22 -> lambda_22, lambda_33`,
    see `AbstractSystem.parameter_ties`).

    **Arguments:**

    - `system`: the system; `resolved`: the output of [`resolve_parameters`][].
    - `ties`: `None`/`True`: the system's preset ties; `False`: none; a mapping
      `name -> {tied name: coefficient}` adds or replaces ties (the driving name's own
      coefficient is 1 and may be left out), `name -> None` removes a preset tie.

    **Returns:** `(links, warnings)`: per free system parameter (display name) the
    `(name, coefficient, ParamRef)` of every other parameter it sets, and one message
    per preset tie the free list or `ties` breaks (freeing a tied parameter separately
    unties it on purpose, with a warning saying which symmetry is lost).
    Raises `ValueError` for a tie naming an unknown parameter or removing none.
    """
    refs = system.parameter_refs()
    preset = {d: dict(t) for d, t in system.parameter_ties().items()}
    table = _tie_table(preset, refs, ties)
    free = {disp for _, kind, _, _, disp in resolved if kind == "system"}
    links: dict[str, list] = {}
    warns: list[str] = []
    for d in sorted(free):
        if d in preset and d not in table:
            how = "ties=False" if ties is False else f"ties[{d!r}]=None"
            warns.append(f"{how}: {_tie_text(d, preset[d])} is not kept")
        for t, c in table.get(d, {}).items():
            if t == d:
                continue
            if t in free:
                warns.append(
                    f"{t!r} is free separately: this unties {_tie_text(d, table[d])}, "
                    f"so the fitted system no longer has that preset symmetry"
                )
                continue
            links.setdefault(d, []).append((t, float(c), refs[t]))
    for d, t in table.items():
        for name in set(t) & free - {d}:
            if d not in free:
                warns.append(
                    f"{name!r} is free while {d!r} stays fixed: this breaks "
                    f"{_tie_text(d, t)}"
                )
    return {d: tuple(v) for d, v in links.items()}, warns


def _tie_table(preset: dict, refs: Mapping, ties) -> dict:
    """The ties in force: the system's presets updated by `ties` (checked)."""
    if ties is None or ties is True:
        return preset
    if ties is False:
        return {}
    table = dict(preset)
    for d, t in dict(ties).items():
        if d not in refs:
            raise ValueError(
                f"unknown tie {d!r}: not a parameter of the system; parameters: "
                f"{sorted(refs)[:40]}"
            )
        if t is None:
            if d not in preset:
                raise ValueError(
                    f"tie {d!r}: the system has no preset tie to remove; preset ties: "
                    f"{sorted(preset)}"
                )
            del table[d]
            continue
        bad = [n for n in t if n not in refs]
        if bad:
            raise ValueError(
                f"tie {d!r}: unknown tied parameter(s) {bad}; parameters: "
                f"{sorted(refs)[:40]}"
            )
        if float(t.get(d, 1.0)) != 1.0:
            raise ValueError(f"tie {d!r}: the driving parameter's own coefficient is 1")
        nonfinite = {n: c for n, c in t.items() if not math.isfinite(float(c))}
        if nonfinite:
            raise ValueError(f"tie {d!r}: coefficients must be finite, got {nonfinite}")
        table[d] = {d: 1.0, **{n: float(c) for n, c in t.items()}}
    return table


def _tie_text(d: str, t: Mapping[str, float]) -> str:
    """`"lambda_26 -> lambda_26, -lambda_35"`."""
    parts = []
    for n, c in t.items():
        parts.append(n if c == 1.0 else f"-{n}" if c == -1.0 else f"{c:g}*{n}")
    return f"{d} -> {', '.join(parts)}"


def bound_flags(unknowns, values, std) -> tuple[list, list[str]]:
    """Which estimates sit on a bound.

    On a bound: within a tenth of a standard error of it, or within 1e-3 of the
    start's distance from it (a log or logistic transform approaches a bound only as its
    coordinate runs away, so the estimate is then set by the bound, not the data).

    **Arguments:** the physical `_Unknown`s, their estimates and standard errors (or
    None).

    **Returns:** `(on_bound, warnings)`: per unknown `"lower"`, `"upper"` or None, and
    one message per flagged estimate.
    """
    on_bound: list = [None] * len(unknowns)
    out = []
    for i, u in enumerate(unknowns):
        v = float(values[i])
        se = float(std[i]) if std is not None else 0.0
        for side, b in (("lower", u.lower), ("upper", u.upper)):
            if not math.isfinite(b):
                continue
            dist, d0 = abs(v - b), abs(u.start - b)
            if dist <= 1e-3 * d0 or (math.isfinite(se) and dist <= 0.1 * se):
                on_bound[i] = side
                out.append(
                    f"{u.name!r} = {v:.6g} sits on its {side} bound {b:.6g} (standard "
                    f"error {se:.3g}): the bound, not the data, sets it"
                )
    return on_bound, out
