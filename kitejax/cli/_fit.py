"""`kitejax fit LOG [LOG...] --system FILE [--free NAMES...] [--map MAP.toml] [--out DIR]
[--start given|equation-error] [--horizons T...] [--validate T0 T1] [--truth FILE...]
[--ties preset|none] [--untie NAME...] [--tie DRIVER=TERMS...]`.

Several LOGs make a joint fit (shared system parameters; per record initial state and
sensor calibration, names `"...#k"`). `--validate` and `--truth` are described in
`kitejax.cli._validation`; `--profile NAME... [--profile-levels L...]` adds
profile-likelihood intervals (see [`add_profile_arguments`][]).

Defaults that work:

- `LOG` is a CSV file or a virtual drop-test folder (`log.csv` + `map.toml`); the channel
  map is found beside the log when `--map` is omitted (`<stem>.map.toml`, else
  `map.toml` in the log's folder).
- The free parameters come from `--free`, else from the system file's `[fit]` table.
- The initial state comes from `[fit] y0` if given, else from the system file's own
  scenario (the planar system's `[initial]`, a canopy's scenario table), else, for
  rigid-body systems with `initial_state()`, from the first samples of the log
  (GNSS position, or altitude; GNSS velocity; attitude if logged; gyro rates).
- Controls are taken from a `control` channel of the log if there is one, else from the
  system file's scenario.
- A `point-mass-descent` system builds its record with
  `kitejax.identify.descent_record`: phase times from the log's phase column, the
  exclusion window after each phase change left out, the span from the end of the
  first window to the landing, the start from the log (or `[fit] y0`); it also writes
  `descent.json` (drag areas, identifiability notes, the landing prediction) and
  `descent.png`.
- Outputs go to `--out` (default `out/fit_<log name>/`, checked before any work, see
  `kitejax.cli._outdir`): the parameter table on stdout first, then `fit.json` and
  the figures; progress (iteration, cost, step) on stderr unless `--quiet`.
- `--t0`/`--t1` (or `[fit] t0`/`t1`) fit a window of the record: a sample is in it
  when its measured instant, the time stamp minus the channel's latency, is. A window
  that starts after the system file's scenario starts takes its initial state from
  the log's first samples in the window (rigid-body systems) unless `[fit] y0` is
  given.
- Ctrl-C stops the fit (exit code 130) and writes the best iterate so far to
  `best-iterate.json` in the output folder.

The `[fit]` table (validated here; the system loaders skip it):

```toml
[fit]
free = ["C_x[a0]", "lambda_11", "y0[7]"]   # names (see `kitejax.fit`)
method = "lm"              # "lm", "gn" or "adam"
max_steps = 60             # solver steps per outer iteration
outer_iterations = 4       # noise re-estimation rounds
segments = 1               # multiple-shooting segments
start = "given"            # or "equation-error" (aerodynamic weights; needs attitude)
horizons = [10.0, 30.0]    # optional growing-horizon continuation (s)
t0 = 0.0                   # optional span (s)
t1 = 60.0
channels = ["gnss_pos", "gyro"]   # optional subset of the log's channels
y0 = [...]                 # optional initial state (length of the state)
[fit.bounds]
"lambda_11" = [0.0, 50.0]
[fit.priors]
"C_x[a0]" = [0.8, 0.2]     # mean, standard deviation
```

Ties (`--ties`, `--untie`, `--tie`; the `ties=` argument of `kitejax.fit`, see
[`ties_option`][]): `--ties preset` (default) keeps the system's preset ties (an
axisymmetric apparent mass: `lambda_22 -> lambda_22, lambda_33`, ...), `--ties none`
drops them, `--untie NAME` drops one (a driving name its whole tie, a tied name only
itself, which then stays at its start value unless freed) with a note saying which
symmetry is lost, and `--tie 'lambda_26=-lambda_35'` adds or replaces one.

Exit code: 0 converged, 1 finished without convergence (the report is still written,
for the best iterate), 2 bad input or an operating-system error, 3 converged but the
model does not explain the data (a channel's residual far above its stated noise, see
`kitejax.identify._adequacy`, or a descent check's misfit; the report is written and the
verdict printed as one line; `--allow-misfit` makes it 0), 130 interrupted.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from typing import Any, NamedTuple

import numpy as np

from .._stages import stage
from .._toml import ConfigError, TomlDoc, load_toml

__all__ = [
    "add_profile_arguments",
    "fit_command",
    "parse_tie",
    "read_fit_table",
    "ties_option",
]


def read_fit_table(doc: TomlDoc, n_states: int) -> dict:
    """Validate the `[fit]` table of a system file (empty dict if absent)."""
    if "fit" not in doc.data:
        return {}
    sec = doc.section("fit")
    out: dict = {}
    if "free" in sec:
        free = sec.get_any("free")
        if (
            not isinstance(free, list)
            or not all(isinstance(f, str) for f in free)
            or not free
        ):
            raise sec.error(
                f"expected a non-empty list of parameter names, got {free!r}", "free"
            )
        out["free"] = list(free)
    out["method"] = sec.get_str("method", "lm", choices=("lm", "gn", "adam"))
    out["max_steps"] = sec.get_int("max_steps", 60, minimum=0)
    out["outer_iterations"] = sec.get_int("outer_iterations", 4, minimum=1)
    out["segments"] = sec.get_int("segments", 1, minimum=1)
    out["start"] = sec.get_str("start", "given", choices=("given", "equation-error"))
    if "horizons" in sec:
        hz = sec.get_floats("horizons")
        if not hz or not all(h > 0 for h in hz):
            raise sec.error(f"expected positive times (s), got {hz!r}", "horizons")
        out["horizons"] = list(hz)
    out["t0"] = sec.get_float("t0", None)
    out["t1"] = sec.get_float("t1", None)
    if out["t0"] is not None and out["t1"] is not None and not out["t1"] > out["t0"]:
        raise sec.error(f"t1 must be > t0, got t0={out['t0']}, t1={out['t1']}", "t1")
    if "channels" in sec:
        ch = sec.get_any("channels")
        if not isinstance(ch, list) or not all(isinstance(c, str) for c in ch) or not ch:
            raise sec.error(
                f"expected a non-empty list of channel names, got {ch!r}", "channels"
            )
        out["channels"] = list(ch)
    if "y0" in sec:
        out["y0"] = np.array(sec.get_floats("y0", length=n_states))
    bounds = {}
    b = sec.sub("bounds")
    for key in b.keys():
        v = b.get_any(key)
        if (
            not isinstance(v, list)
            or len(v) != 2
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            or not float(v[0]) < float(v[1])
        ):
            raise b.error(f"expected [lower, upper] with lower < upper, got {v!r}", key)
        bounds[key] = (float(v[0]), float(v[1]))
    b.finish()
    priors = {}
    p = sec.sub("priors")
    for key in p.keys():
        v = p.get_any(key)
        if (
            not isinstance(v, list)
            or len(v) != 2
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
            or not (math.isfinite(float(v[1])) and float(v[1]) > 0)
        ):
            raise p.error(f"expected [mean, sigma] with sigma > 0, got {v!r}", key)
        priors[key] = (float(v[0]), float(v[1]))
    p.finish()
    out["bounds"], out["priors"] = bounds, priors
    sec.finish()
    return out


def _y0_from_log(system, log) -> np.ndarray | None:
    """Initial state of a rigid-body system from the first samples of a log."""
    init = getattr(system, "initial_state", None)
    if init is None:
        return None
    kinds = {ch.kind: ch for ch in log}

    def first(kind):
        ch = kinds.get(kind)
        if ch is None:
            return None
        for i in range(ch.values.shape[0]):
            if np.all(np.isfinite(ch.values[i])):
                return ch.values[i]
        return None

    pos = first("position_ned")
    if pos is None:
        h = first("altitude")
        if h is None:
            return None
        pos = np.array([0.0, 0.0, -float(h[0])])
    kw = {}
    vel = first("velocity_ned")
    if vel is not None:
        kw["velocity_ned"] = vel
    eul = first("euler321")
    seed = first("seed_angles")
    if seed is not None:
        kw["seed_angles"] = seed
    elif eul is not None:
        kw["euler321"] = eul
    else:
        kw["seed_angles"] = np.zeros(3)
    om = first("angular_rate")
    if om is not None:
        kw["omega_body"] = om
    return np.asarray(init(np.asarray(pos), **kw))


def _scenario(system, doc):
    try:
        from ..config._scenario import scenario_from_doc

        return scenario_from_doc(system, doc)
    except (ConfigError, ValueError):  # no usable scenario: start from the log
        return None


def _controls_from_log(log):
    from ..logs._log_controls import controls_from_log

    return controls_from_log(log)


def load_log_arg(log_path, map_path=None):
    """(log, map path) of a LOG argument: a CSV or a virtual drop-test folder; the map
    is found beside the log when `map_path` is None."""
    log_path = os.fspath(log_path)
    if os.path.isdir(log_path) and not os.path.isfile(os.path.join(log_path, "log.csv")):
        raise FileNotFoundError(
            f"flight log {log_path!r} is a folder without a log.csv: give the CSV "
            f"file, or a virtual drop-test folder (log.csv + map.toml)"
        )
    if map_path is None:
        csv = os.path.join(log_path, "log.csv") if os.path.isdir(log_path) else log_path
        if not os.path.exists(csv):
            raise FileNotFoundError(f"flight log {log_path!r} not found")
        from ..logs._channel_map import find_map

        map_path = find_map(csv)
    from ..logs._channel_map import load_log

    return load_log(log_path, map_path), map_path


def _free_specs(system, table, free, system_path, free_initial=False):
    from ..identify._fit import ParameterSpec

    if not free and free_initial:
        free = []
    elif not free:
        names = list(system.parameter_refs())
        raise ValueError(
            f"no free parameters: give --free NAMES... or a [fit] table with "
            f"free = [...] in {system_path}; system parameters: {names[:40]}"
            + (" ..." if len(names) > 40 else "")
        )
    specs = []
    for name in free:
        lo, hi = table.get("bounds", {}).get(name, (-math.inf, math.inf))
        pm, ps = table.get("priors", {}).get(name, (None, None))
        specs.append(
            ParameterSpec(name, lower=lo, upper=hi, prior_mean=pm, prior_sigma=ps)
        )
    unknown = set(table.get("bounds", {})) | set(table.get("priors", {}))
    unknown -= set(free)
    if unknown:
        raise ConfigError(
            f"{system_path}: [fit.bounds]/[fit.priors] name parameters that are not "
            f"free: {sorted(unknown)}"
        )
    return specs


# -- --ties / --untie / --tie -> the `ties=` of kitejax.fit --
def parse_tie(text: str) -> tuple[str, dict[str, float]]:
    """`--tie` text `"DRIVER=TERM[,TERM...]"` (TERM: `NAME`, `-NAME` or `COEF*NAME`)
    as `(driver, {name: coefficient})`; the driver's own coefficient is 1."""
    driver, eq, rest = text.partition("=")
    driver = driver.strip()
    if not eq or not driver or not rest.strip():
        raise ValueError(
            f"--tie {text!r}: expected DRIVER=TERM[,TERM...] with TERM NAME, -NAME or "
            f"COEF*NAME (e.g. 'lambda_26=-lambda_35')"
        )
    terms = {driver: 1.0}
    for part in rest.split(","):
        term = part.strip()
        coef = 1.0
        try:
            if "*" in term:
                c, term = term.split("*", 1)
                coef = float(c)
            elif term[:1] in "+-":
                coef, term = (-1.0 if term[0] == "-" else 1.0), term[1:]
        except (ValueError, IndexError):
            term = ""
        term = term.strip()
        if not term or not math.isfinite(coef) or any(ch.isspace() for ch in term):
            raise ValueError(
                f"--tie {text!r}: cannot read the term {part.strip()!r} (NAME, -NAME or "
                f"COEF*NAME)"
            )
        terms[term] = coef
    return driver, terms


def ties_option(system, mode: str = "preset", untie=(), tie=()) -> tuple:
    """The `ties=` argument of [`kitejax.fit`][] from the CLI options.

    **Arguments:**

    - `mode`: `"preset"` (the system's preset ties, `ties=None`) or `"none"` (no preset
      ties, `ties=False`).
    - `untie`: names to untie: a driving name drops its whole preset tie
      (`ties={name: None}`), a tied name is dropped from its driver's tie (it then
      stays at its start value unless freed itself).
    - `tie`: `--tie` texts (see [`parse_tie`][]) adding or replacing ties.

    **Returns:** `(ties, notes)`: the `ties=` value and one note per preset tie an
    `--untie` breaks (what symmetry the fitted system loses). Raises `ValueError`
    naming an unknown tie or one that is in no preset tie.
    """
    from ..identify._parameters import _tie_text

    if mode not in ("preset", "none"):
        raise ValueError(f"--ties must be 'preset' or 'none', got {mode!r}")
    preset = {d: dict(t) for d, t in system.parameter_ties().items()}
    if mode == "none" and untie:
        raise ValueError("--untie with --ties none: there is no preset tie to untie")
    table = {} if mode == "none" else dict(preset)
    refs = system.parameter_refs()
    notes = []
    for name in untie:
        owners = [d for d, t in table.items() if name in t]
        if name not in refs:
            raise ValueError(
                f"--untie {name!r}: unknown tie (not a parameter of the "
                f"{type(system).__name__}); preset ties: "
                f"{[_tie_text(d, t) for d, t in preset.items()] or 'none'}"
            )
        if not owners:
            raise ValueError(
                f"--untie {name!r}: not in a preset tie of the {type(system).__name__}; "
                f"preset ties: {[_tie_text(d, t) for d, t in preset.items()] or 'none'}"
            )
        for d in owners:
            old = table[d]
            kept = {} if name == d else {n: c for n, c in old.items() if n != name}
            table[d] = kept if len(kept) > 1 else {}
            notes.append(
                f"--untie {name}: {_tie_text(d, old)} is not kept"
                + (
                    ""
                    if name == d
                    else f" ({name} stays at its start value unless freed)"
                )
                + ": the fitted system loses that preset symmetry"
            )
    custom = dict(parse_tie(t) for t in tie)
    table.update(custom)
    if mode == "preset" and not untie and not custom:
        return None, notes
    ties = {d: None for d in preset if not table.get(d)}
    ties.update({d: t for d, t in table.items() if t and t != preset.get(d)})
    return (ties if ties else None), notes


def record_start(system, doc, table, log, system_path):
    """(y0, t0, t1, controls) of a record: `[fit] y0`, else the system file's
    scenario, else the log's first samples; controls from the log's `control`
    channel, else the scenario."""
    n = len(system.state_names())
    scen = None
    y0 = table.get("y0")
    controls = _controls_from_log(log)
    t0, t1 = table.get("t0"), table.get("t1")
    if y0 is None or controls is None:
        scen = _scenario(system, doc)
    late = (
        y0 is None
        and scen is not None
        and t0 is not None
        and float(t0) > float(scen[1]) + 1e-9
    )
    if late:  # the scenario's state is at its own start, not at the window's
        y0 = _y0_from_log(system, log)
        if y0 is None:
            raise ValueError(
                f"t0 = {t0:g} s is after the start of the scenario in {system_path} "
                f"(t = {float(scen[1]):g} s), whose initial state does not hold there: "
                f"give [fit] y0 = [...] ({n} values: {list(system.state_names())}) for "
                f"t0, or fit from {float(scen[1]):g} s"
            )
        print(
            f"kitejax fit: t0 = {t0:g} s is after the scenario's start "
            f"({float(scen[1]):g} s): the initial state comes from the log's first "
            f"samples at t0 (give [fit] y0 to set it)",
            file=sys.stderr,
        )
    if y0 is None and scen is not None:
        y0 = np.asarray(scen[0])
        if t0 is None:
            t0 = float(scen[1])
    if y0 is None:
        y0 = _y0_from_log(system, log)
    if y0 is None:
        raise ValueError(
            f"no initial state: give [fit] y0 = [...] ({n} values: "
            f"{list(system.state_names())}) in {system_path}"
        )
    if controls is None and scen is not None:
        controls = scen[3]
    return y0, t0, t1, controls


# -- point-mass descent ------------------------------------------------


def _is_descent(system) -> bool:
    from ..systems._descent import PointMassDescent

    return isinstance(system, PointMassDescent)


def _descent_record(system, table, log, n_logs):
    """A descent record: log phase times, exclusion windows, start from the log (or
    `[fit] y0`); one log only when phases come from a log's phase column."""
    from ..identify._descent import descent_record

    if n_logs > 1 and any(p.trigger == "log" for p in system.phases):
        raise ValueError("joint descent fits with phases from a log's phase column are "
                         "not supported: fit one log at a time")  # fmt: skip
    return descent_record(system, log, y0=table.get("y0"), t0=table.get("t0"),
                          t1=table.get("t1"), channels=table.get("channels"),
                          segments=table.get("segments", 1))  # fmt: skip


def _check_channels(table, log, system_path, log_path) -> None:
    """`[fit] channels` names that the log lacks: an error naming them."""
    missing = [c for c in table.get("channels") or () if c not in log]
    if missing:
        raise ConfigError(
            f"{system_path}: [fit] channels names {missing}, which the log "
            f"{log.source or log_path} does not have (its channels: {list(log.names())})"
        )


def window_log(log, t0, t1, where=""):
    """The samples of `log` whose measured instant (time stamp minus the channel's
    latency) lies in `[t0, t1]` (None: open); channels left empty are dropped.

    The simulation is compared with a channel at its stamps minus its latency, so the
    window is cut there, not at the stamps. Raises `ValueError` naming the window and
    the log's span when nothing is left."""
    import dataclasses

    lo = -math.inf if t0 is None else float(t0)
    hi = math.inf if t1 is None else float(t1)
    if not hi > lo:
        raise ValueError(f"the fit window needs t1 > t0, got t0 = {t0}, t1 = {t1}")
    out = {}
    for name, ch in log.channels.items():
        r = ch.restrict(lo + ch.latency, hi + ch.latency)
        if r is not None:
            out[name] = r
    if not out:
        spans = [(float(c.model_times[0]), float(c.model_times[-1])) for c in log]
        first, last = min(a for a, _ in spans), max(b for _, b in spans)
        raise ValueError(
            f"the fit window [{lo:g}, {hi:g}] s holds no samples of "
            f"{log.source or where}: the log spans [{first:.6g}, {last:.6g}] s "
            f"(measured instants: time stamps minus each channel's latency)"
        )
    return dataclasses.replace(log, channels=out)


class _Records(NamedTuple):
    system: Any  # the system (a descent fit may rebuild it from the log's phases)
    records: list  # FitRecord per log
    held: list  # held-out part of each log (validation), or None
    inputs: dict  # input files for the report
    descent: Any  # the descent fit's phase information, or None


def _fit_records(args, system, doc, table, log_paths, loaded) -> _Records:
    """One FitRecord per log (start state, span and controls from the system file's
    fit table and the log), with the held-out validation parts and the input files."""
    from ..identify._fit import FitRecord
    from ._validation import split_for_validation

    records, held, inputs = [], [], {"system": args.system}
    descent = None
    for k, (log_path, (log, map_path)) in enumerate(zip(log_paths, loaded, strict=True)):
        _check_channels(table, log, args.system, log_path)
        log, held_log = split_for_validation(log, getattr(args, "validate", None))
        if _is_descent(system):  # point-mass descent: phases from the log
            system, rec, descent = _descent_record(system, table, log, len(log_paths))
        else:
            if table.get("t0") is not None or table.get("t1") is not None:
                log = window_log(log, table.get("t0"), table.get("t1"), log_path)
                empty = [c for c in table.get("channels") or () if c not in log]
                if empty:
                    raise ValueError(
                        f"[fit] channels {empty} of {args.system} have no samples in "
                        f"the fit window [{table.get('t0')}, {table.get('t1')}] s of "
                        f"{log.source or log_path}"
                    )
            y0, t0, t1, controls = record_start(system, doc, table, log, args.system)
            rec = FitRecord(
                log=log,
                y0=y0,
                t0=t0,
                t1=t1,
                controls=controls,
                channels=table.get("channels"),
                segments=table.get("segments", 1),
            )
        records.append(rec)
        held.append(held_log)
        sfx = "" if k == 0 else f"#{k}"
        inputs[f"log{sfx}"] = log.source or log_path
        inputs[f"map{sfx}"] = map_path
    return _Records(system, records, held, inputs, descent)


def _check_tie_conflicts(args, specs) -> None:
    """A `--tie` makes its terms follow the driver: a term that is also free is a
    contradiction (bad input), not a tie to break."""
    free = {s.name for s in specs}
    for text in getattr(args, "tie", None) or ():
        driver, terms = parse_tie(text)
        both = sorted(n for n in terms if n != driver and n in free)
        if both:
            raise ValueError(
                f"--tie {text!r} fixes {', '.join(both)} to follow {driver}, but "
                f"{'it is' if len(both) == 1 else 'they are'} also free: drop "
                f"{'it' if len(both) == 1 else 'them'} from the free names or drop "
                f"the --tie"
            )


def _fit_ties(args, system, specs=()) -> tuple:
    """The `--ties/--untie/--tie` options resolved (notes printed to stderr)."""
    _check_tie_conflicts(args, specs)
    ties, tie_notes = ties_option(
        system,
        getattr(args, "ties", None) or "preset",
        getattr(args, "untie", None) or (),
        getattr(args, "tie", None) or (),
    )
    for note in tie_notes:
        print(f"kitejax fit: {note}", file=sys.stderr)
    return ties


def _default_out(args, log_paths) -> str:
    """`--out`, or `out/fit_<first log's stem>`."""
    if args.out is not None:
        return args.out
    stem = os.path.basename(os.path.normpath(log_paths[0]))
    stem = os.path.splitext(stem)[0]
    return os.path.join("out", f"fit_{stem}")


def _window_options(args, table) -> None:
    """`--t0`/`--t1` override `[fit] t0`/`t1` (checked: finite, t1 > t0)."""
    for key in ("t0", "t1"):
        v = getattr(args, key, None)
        if v is None:
            continue
        if not math.isfinite(v):
            raise ValueError(f"--{key} must be a finite time (s), got {v}")
        table[key] = float(v)
    t0, t1 = table.get("t0"), table.get("t1")
    if t0 is not None and t1 is not None and not t1 > t0:
        raise ValueError(f"the fit window needs t1 > t0, got t0 = {t0:g}, t1 = {t1:g}")


def _keep_best(out: str):
    """A rescue for Ctrl-C: the best iterate so far to `best-iterate.json`."""
    import json

    from .._atomic import atomic_write_text
    from ..identify._solver import best_iterate
    from ._outdir import BEST_ITERATE

    def keep() -> str:
        best = best_iterate()
        if best is None:
            return "no iterate yet, nothing written"
        path = os.path.join(out, BEST_ITERATE)
        doc = {
            "status": "interrupted",
            "note": "the best iterate of the solver stage that was running when the "
            "fit was interrupted (not a converged fit; no uncertainty)",
            "outer_iteration": best.outer,
            "iteration": best.iteration,
            "cost": best.cost,
            "parameters": {
                n: float(v) for n, v in zip(best.names, best.values, strict=True)
            },
        }
        atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
        return f"best iterate so far (iteration {best.iteration}) written to {path}"

    return keep


def _drop_stale_best(out: str) -> None:
    """A finished fit: remove a `best-iterate.json` an earlier interrupted fit wrote."""
    from .._atomic import OutputFolder
    from ._outdir import BEST_ITERATE

    if OutputFolder(out).owns(BEST_ITERATE):
        os.unlink(os.path.join(out, BEST_ITERATE))


def _run_fit(system, records, specs, table, args, ties, quiet, out):
    """`kitejax.fit` with Ctrl-C kept (the best iterate) and the fit's warnings
    collected (they are printed once, with the result)."""
    import warnings

    from ..identify._fit import fit
    from ..identify._solver import clear_best_iterate
    from ._interrupt import Interrupted, interrupted_line, rescue

    clear_best_iterate()
    failure = None
    with warnings.catch_warnings(record=True) as caught, rescue(_keep_best(out)):
        warnings.simplefilter("always")
        try:
            result = fit(
                system,
                records if len(records) > 1 else records[0],
                specs,
                method=table.get("method", "lm"),
                max_steps=table.get("max_steps", 60),
                outer_iterations=table.get("outer_iterations", 4),
                start=getattr(args, "start", None) or table.get("start", "given"),
                horizons=getattr(args, "horizons", None) or table.get("horizons"),
                free_initial=bool(getattr(args, "free_initial", False)),
                ties=ties,
                progress=None if quiet else True,
            )
        except KeyboardInterrupt:  # keep the best iterate while the rescue is set
            failure = Interrupted(interrupted_line())
        except BaseException as e:
            failure = e
    if failure is not None:
        _reissue(caught, ())
        raise failure
    shown = set(result.warnings)
    if result.uncertainty is not None:
        shown |= set(result.uncertainty.warnings)
    if getattr(result, "misfit", False):  # printed by the table and the exit line
        shown.add(f"{result.status}, but {result.adequacy.summary}")
    _reissue(caught, shown)
    return result


def _reissue(caught, shown) -> None:
    """Show (through the command line's printer) what `caught` recorded, less the
    texts in `shown` (the parameter table prints those)."""
    import warnings

    for w in caught:
        if str(w.message) not in shown:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def fit_command(args: argparse.Namespace) -> int:
    """Run `kitejax fit` (see the module docstring); returns the exit code."""
    from ..config._system_file import load_system
    from ..identify._report import format_table, write_report
    from ._validation import after_fit, load_truths

    log_paths = args.log if isinstance(args.log, list) else [args.log]
    out = _default_out(args, log_paths)
    with stage("loading files"):
        loaded = [load_log_arg(p, args.map) for p in log_paths]
        truths = load_truths(args, log_paths)
        doc = load_toml(args.system)
        system = load_system(doc)
    table = read_fit_table(doc, len(system.state_names()))
    _window_options(args, table)
    free_initial = bool(getattr(args, "free_initial", False))
    specs = _free_specs(
        system, table, args.free or table.get("free"), args.system, free_initial
    )
    _check_profile_names(args, specs)
    with stage("preparing the records"):
        system, records, held, inputs, descent = _fit_records(
            args, system, doc, table, log_paths, loaded
        )
    quiet = bool(getattr(args, "quiet", False))
    ties = _fit_ties(args, system, specs)
    if not quiet:
        log = records[0].log
        print(
            f"kitejax fit: {len(specs)} free parameters, channels "
            f"{[c.name for c in log if c.kind != 'control']}, from "
            f"{', '.join(map(str, log_paths))}",
            file=sys.stderr,
        )
    with stage("fitting"):
        result, descent = _fit_all(
            system, records, specs, table, args, ties, quiet, out, descent
        )
    print(format_table(result), flush=True)  # the result first, then the files
    with stage("report: fit.json and figures"):
        paths = write_report(result, out, inputs=inputs, plots=not args.no_plot,
                             validate_span=getattr(args, "validate", None))  # fmt: skip
    _drop_stale_best(out)
    if descent is not None:
        from ..identify._descent import write_descent_summary

        with stage("report: descent summary"):
            paths.update(write_descent_summary(result, records[0], descent, out,
                                               plots=not args.no_plot))  # fmt: skip
    with stage("checks after the fit"):
        paths.update(after_fit(result, args, truths, held, out, inputs))
        _profile_after_fit(result, args, truths, paths["fit.json"], ties, table)
    if getattr(args, "html", False):
        with stage("report: HTML"):
            paths["report"] = _html_after_fit(args, paths["fit.json"], out, system)
    print(f"wrote {', '.join(sorted(paths.values()))}")
    descent_misfit = descent is not None and descent.get("status") == "misfit"
    allow = bool(getattr(args, "allow_misfit", False))
    return _exit_code(result, allow, descent_misfit)


def _fit_all(system, records, specs, table, args, ties, quiet, out, descent):
    """The fit, and for a descent record with event changes, the refits that
    follow the fitted changes (`records[0]` replaced). Returns `(result, descent)`."""
    result = _run_fit(system, records, specs, table, args, ties, quiet, out)
    if descent is not None and len(records) == 1:  # event changes: the fitted ones
        from ..identify._descent import follow_fitted_changes

        result, records[0], descent = follow_fitted_changes(
            result,
            records[0],
            descent,
            lambda s, r: _run_fit(s, [r], specs, table, args, ties, quiet, out),
        )
    return result, descent


def _exit_code(result, allow_misfit: bool, descent_misfit: bool = False) -> int:
    """0 converged and adequate, 1 not converged, 3 converged but the model does not
    explain the data (0 with `--allow-misfit`); the misfit as one line on stderr."""
    if not result.converged:
        return 1
    if not (result.misfit or descent_misfit):
        return 0
    what = (
        "accepted (--allow-misfit)"
        if allow_misfit
        else "exit code 3; --allow-misfit accepts it"
    )
    why = (
        result.adequacy.summary
        if result.misfit
        else "the descent checks find a misfit (the 'misfit:' lines above)"
    )
    print(f"kitejax fit: {result.status}, but {why} ({what})", file=sys.stderr)
    return 0 if allow_misfit else 3


# --(lambda_--profile NAME... ------------------------------------
def add_profile_arguments(p: argparse.ArgumentParser) -> None:
    """`--profile NAME...` and `--profile-levels L...` of `kitejax fit`.

    After the fit, each named free system parameter is profiled
    ([`kitejax.profile_interval`][]: the others refitted with it held, noise levels
    fixed at the fit's) until `delta_chi2` crosses each level on both sides; the
    intervals go to stdout and into `fit.json` under `"profile"` (per name: estimate,
    linearised std, per level the bounds and their distance in std, with a known
    truth whether the interval holds it, the profile points). Levels are chi-square
    quantiles with one degree of freedom (default 1 and 9: the one- and three-sigma
    intervals; 3.84 for 95 %).
    """
    p.add_argument(
        "--profile",
        nargs="+",
        default=None,
        metavar="NAME",
        help="after the fit, profile-likelihood intervals of these free system "
        "parameters (refits with each held; written to fit.json under 'profile')",
    )
    p.add_argument(
        "--profile-levels",
        nargs="+",
        type=float,
        default=[1.0, 9.0],
        metavar="DCHI2",
        help="delta chi-square levels of the intervals (default 1 9: one and three "
        "sigma; 3.84: 95%%)",
    )


def _check_profile_names(args, specs) -> None:
    """`--profile` names that are not free: an error before the fit, not after it."""
    bad = sorted(set(getattr(args, "profile", None) or ()) - {s.name for s in specs})
    if bad:
        raise ValueError(
            f"--profile {' '.join(bad)}: not free in this fit (free: "
            f"{[s.name for s in specs]})"
        )


def _profile_after_fit(result, args, truths, fit_json, ties, table) -> None:
    """Profile intervals for `--profile` (printed, and added to `fit.json`)."""
    names = getattr(args, "profile", None)
    if not names:
        return
    import json

    from .._atomic import atomic_write_text
    from ..identify._profile import format_interval, interval_record, profile_interval
    from ..identify._validate import truth_comparison

    levels = sorted(getattr(args, "profile_levels", None) or [1.0, 9.0])
    true = {r["name"]: r["truth"] for r in truth_comparison(result, truths)}
    quiet = bool(getattr(args, "quiet", False))
    out = {}
    for name in names:
        if not quiet:
            print(f"kitejax fit: profiling {name} ...", file=sys.stderr)
        prof = profile_interval(result, name, levels=levels, ties=ties,
                                method=table.get("method", "lm"),
                                max_steps=table.get("max_steps", 60))  # fmt: skip
        print(format_interval(prof))
        out[name] = interval_record(prof, true.get(name))
    with open(fit_json) as f:
        summary = json.load(f)
    summary["profile"] = out
    atomic_write_text(fit_json, json.dumps(summary, indent=1) + "\n")


# -- --html: the self-contained report -------------------------------------------
def _command_text(args: argparse.Namespace) -> str | None:
    import shlex

    argv = getattr(args, "command_line", None)
    return shlex.join(argv) if argv else None


def _html_after_fit(args, fit_json: str, out: str, system) -> str:
    """Keep the command line in `fit.json` (so that `kitejax report` can rebuild
    the page) and write `report.html`; returns its path."""
    import json

    from .._atomic import atomic_write_text
    from ..identify._html import write_html_report

    command = _command_text(args)
    with open(fit_json) as f:
        summary = json.load(f)
    summary["command"] = command
    atomic_write_text(fit_json, json.dumps(summary, indent=1) + "\n")
    return write_html_report(out, command=command, system=system)


def report_command(args: argparse.Namespace) -> int:
    """Run `kitejax report OUTDIR [--html]`: `report.html` from a fit folder."""
    import json

    from ..identify._html import write_html_report

    path = os.path.join(args.out, "fit.json")
    if not os.path.isfile(path):
        raise ValueError(f"{args.out}: no fit.json here (not a kitejax fit folder)")
    with open(path) as f:
        try:
            command = json.load(f).get("command")
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
    print(f"wrote {write_html_report(args.out, command=command)}")
    return 0
