"""The practitioner's verbs and options around a fit.

- `kitejax fit LOG [LOG...] ... [--validate T0 T1] [--truth FILE...]`: several LOGs make
  a joint fit (shared system parameters; per-record initial states and sensor
  calibration); `--validate T0 T1` holds that span of every record out of the fit
  and reports the fitted model's prediction there (`validation.json`,
  `validation.png`); the recovery against `truth.json` (beside a log, or `--truth`) is
  printed beside the parameter table and written to `recovery.json`.
- `kitejax predict LOG --system FILE --fit fit.json [--span T0 T1] [--out DIR]`:
  rebuild the fitted system from `fit.json` and simulate it over a record (the fitted
  one, or a second record) or a span of it: per-channel RMS, R^2, TIC, and a figure.
  Without `--fit` the system file's own values are simulated (`kitejax.cli._replay`),
  each channel judged against its stated noise.
- `kitejax map-template LOG.csv [--out MAP.toml] [--force]`: a commented channel map
  from the CSV header for the user to edit.
"""

from __future__ import annotations

import argparse
import json
import os

__all__ = [
    "map_template_command",
    "predict_command",
    "register",
]


def register(sub) -> None:
    """Add the `predict` and `map-template` verbs and the practice options of `fit`."""
    fi = sub.choices["fit"]
    fi.add_argument(
        "--validate",
        nargs=2,
        type=float,
        metavar=("T0", "T1"),
        default=None,
        help="hold the span [T0, T1] (s) of every record out of the fit and report "
        "the fitted model's prediction there (validation.json, validation.png)",
    )
    fi.add_argument(
        "--truth",
        nargs="+",
        default=None,
        help="truth.json per LOG (default: a truth.json beside each log) for the "
        "recovery table: estimate, truth, error in standard errors",
    )

    pr = sub.add_parser(
        "predict",
        help="simulate a fitted system (--fit) or a system file's own values over a "
        "record and compare",
    )
    pr.add_argument("log", help="flight log (CSV) or virtual drop test folder")
    pr.add_argument("--system", required=True, help="the fit's system file (TOML)")
    pr.add_argument(
        "--fit",
        default=None,
        help="fit.json written by `kitejax fit` (without it: the system file's own "
        "values, judged channel by channel against the stated noise)",
    )
    pr.add_argument("--map", default=None, help="channel map (TOML) for the CSV")
    pr.add_argument(
        "--span",
        nargs=2,
        type=float,
        metavar=("T0", "T1"),
        default=None,
        help="compare only this span (s); the simulation starts at the initial state",
    )
    pr.add_argument(
        "--record", type=int, default=0, help="record of a joint fit (default 0)"
    )
    pr.add_argument(
        "--initial",
        choices=("auto", "fit", "system", "log"),
        default="auto",
        help="initial state: the fit's (default when LOG is the fitted record), the "
        "system file's scenario (default otherwise), or the log's first samples",
    )
    pr.add_argument(
        "--no-calibration",
        action="store_true",
        help="ignore the fitted sensor calibration (biases, ...)",
    )
    pr.add_argument("--out", default=None, help="output folder")
    pr.add_argument("--no-plot", action="store_true", help="skip the figure")

    mt = sub.add_parser(
        "map-template", help="write a commented channel map from a CSV header"
    )
    mt.add_argument("csv", help="the logger's CSV file")
    mt.add_argument(
        "--out", default=None, help="output map (default: <csv stem>.map.toml beside it)"
    )
    mt.add_argument("--force", action="store_true", help="overwrite an existing map")
    mt.add_argument("--delimiter", default=None, help="CSV delimiter (default: guess)")


# ----------------------------------------------------------------------------------------
# predict
# ----------------------------------------------------------------------------------------


def _same_file(a, b) -> bool:
    try:
        return bool(a) and bool(b) and os.path.samefile(a, b)
    except OSError:
        return False


def predict_command(args: argparse.Namespace) -> int:
    """Run `kitejax predict`; returns the exit code (0 ok, 1 simulation failed)."""
    from .._toml import load_toml
    from ..config._system_file import load_system
    from ..identify._validate import fitted_from_summary, validate, write_validation
    from ._fit import _controls_from_log, _scenario, _y0_from_log, load_log_arg

    if args.fit is None:
        from ._replay import replay_command

        return replay_command(args)
    if not os.path.exists(args.fit):
        raise FileNotFoundError(f"--fit: {args.fit!r} not found")
    with open(args.fit) as f:
        try:
            summary = json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{args.fit}: not valid JSON ({e})") from None
    log, map_path = load_log_arg(args.log, args.map)
    doc = load_toml(args.system)
    base = load_system(doc)
    if hasattr(base, "with_phase_times"):  # point-mass descent
        from ..identify._descent import bind_log_phases

        base = bind_log_phases(base, log)
    system, y0, t0, meas = fitted_from_summary(
        summary, base, log, record=args.record, where=args.fit
    )
    recs = summary.get("records", [])
    fitted_src = recs[args.record].get("source") if args.record < len(recs) else None
    initial = args.initial
    if initial == "auto":
        initial = "fit" if _same_file(log.source, fitted_src) else "system"
    scen = _scenario(system, doc)
    if initial == "system":
        if scen is None:
            raise ValueError(
                f"--initial system: {args.system} has no scenario (initial state)"
            )
        y0, t0 = scen[0], float(scen[1])
    elif initial == "log":
        y0 = _y0_from_log(system, log)
        if y0 is None:
            raise ValueError(f"--initial log: no initial state from {log.source}")
        t0 = log.span()[0]
    controls = _controls_from_log(log)
    if controls is None and scen is not None:
        controls = scen[3]
    val = validate(
        system,
        log,
        span=args.span,
        y0=y0,
        t0=t0,
        controls=controls,
        measurements=None if args.no_calibration else meas,
    )
    val.calibrated = [] if args.no_calibration else sorted(meas)
    out = args.out
    if out is None:
        stem = os.path.splitext(os.path.basename(os.path.normpath(args.log)))[0]
        out = os.path.join("out", f"predict_{stem}")
    inputs = {"log": log.source, "map": map_path, "system": args.system, "fit": args.fit}
    print(val.table())  # the result first, then the files
    print(f"initial state: {initial}; calibration: {', '.join(val.calibrated) or 'none'}")
    paths = write_validation(val, out, inputs=inputs, plots=not args.no_plot)
    print(f"wrote {', '.join(sorted(paths.values()))}")
    return 0 if val.success else 1


# ----------------------------------------------------------------------------------------
# map-template
# ----------------------------------------------------------------------------------------


def map_template_command(args: argparse.Namespace) -> int:
    """Run `kitejax map-template`; returns the exit code."""
    from ..logs._map_template import write_map_template

    path, tmpl = write_map_template(
        args.csv, args.out, force=args.force, delimiter=args.delimiter
    )
    print(
        f"wrote {path}: {len(tmpl.channels)} channel(s) from {len(tmpl.columns)} columns"
    )
    for line in tmpl.notes():
        print(f"  {line}")
    print(tmpl.summary(path))
    return 0


def dispatch(command: str, args: argparse.Namespace) -> int | None:
    """Run a verb of this module; None if the verb is not one of its."""
    if command == "predict":
        return predict_command(args)
    if command == "map-template":
        return map_template_command(args)
    return None
