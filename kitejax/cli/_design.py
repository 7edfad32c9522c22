"""`kitejax design SYSTEM --free NAMES... --sensors S.toml --duration T
[--criterion d|a|NAME] [--out DIR]`: design a drop test before the flight.

Optimises a control schedule (`delta` and `deltaDelta` at `--breakpoints` evenly
spaced times, linearly interpolated) for the identification of the `--free`
parameters with the sensors of `S.toml` (the `kitejax make-drop` sensor format)
over `--duration` seconds, within the actuator limits (`--delta-limits`,
`--delta-delta-limits`, `--delta-rate`, `--delta-delta-rate`: honoured by
construction) and the flight envelope (`--min-altitude`, `--airspeed`, `--alpha`,
`--bank`, `--tension`: penalties on the simulated trajectory). The release state and
the reference schedule are the system file's own scenario, with the sensor file's
`[scenario]` tables applied as `kitejax make-drop` does.

Writes into `--out` (default `out/design_<system name>/`, checked before any work):

- `controls.toml`: the designed schedule as a `[controls]` table (paste it into a
  system file or a sensor file's `[scenario.controls]`);
- `schedule.png`: the designed and the reference schedule, and the predicted
  standard errors of both;
- `design.json`: the predicted standard errors, covariances, envelope margins and weak
  combinations of both schedules, the criterion history and, with `--candidates`,
  the sensor table and the greedy choice.

Prints the table of predicted standard errors (designed beside reference) and the
parameter combinations the design still cannot determine (identifiability before the
flight). With `--candidates FILE --cost NAME=C... --budget B`: for the designed
schedule, which candidate sensor shrinks which bound, and a greedy choice under the
budget.

Exit codes: 0 success; 1 the best schedule found still leaves the flight envelope
(the margins say where; the files are written); 2 bad input or an operating-system
error; 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._toml import loads_toml

__all__ = ["add_design_parser", "design_command"]

OUTPUT_FILES = ("controls.toml", "schedule.png", "design.json")


def add_design_parser(sub) -> argparse.ArgumentParser:
    """The `design` verb's parser."""
    d = sub.add_parser("design", help="design a drop test: control schedule, sensors")
    d.add_argument("system", help="system file (TOML) with its release state")
    d.add_argument("--free", nargs="+", required=True, help="parameters to identify")
    d.add_argument("--sensors", required=True, help="sensor configuration (TOML)")
    d.add_argument("--duration", type=float, required=True, help="duration (s)")
    d.add_argument("--criterion", default="d", help="d, a or a free parameter's name")
    d.add_argument("--out", default=None, help="output folder")
    d.add_argument("--breakpoints", type=int, default=16, help="schedule breakpoints")
    d.add_argument("--steps", type=int, default=40, help="optimiser steps")
    d.add_argument("--learning-rate", type=float, default=0.1, help="Adam step")
    d.add_argument("--draws", type=int, default=0, help="prior draws (robust design)")
    d.add_argument("--spread", type=float, default=0.1, help="prior relative spread")
    d.add_argument("--seed", type=int, default=0, help="seed of the prior draws")
    d.add_argument(
        "--delta-limits",
        type=float,
        nargs=2,
        default=(0.0, 0.5),
        metavar=("MIN", "MAX"),
        help="brake amplitude limits",
    )
    d.add_argument(
        "--delta-delta-limits",
        type=float,
        nargs=2,
        default=(-0.15, 0.15),
        metavar=("MIN", "MAX"),
        help="steering amplitude limits",
    )
    d.add_argument(
        "--delta-rate", type=float, default=0.6, help="largest brake rate (per second)"
    )
    d.add_argument("--delta-delta-rate", type=float, default=0.3,
                   help="largest steering rate (per second)")  # fmt: skip
    d.add_argument("--min-altitude", type=float, default=50.0, help="m above ground")
    d.add_argument(
        "--airspeed",
        type=float,
        nargs=2,
        default=None,
        metavar=("MIN", "MAX"),
        help="airspeed limits (m/s)",
    )
    d.add_argument("--alpha", type=float, nargs=2, default=None,
                   metavar=("MIN", "MAX"), help="alpha1 limits (deg)")  # fmt: skip
    d.add_argument(
        "--bank", type=float, default=None, help="largest sideways swing |gamma| (deg)"
    )
    d.add_argument("--tension", type=float, nargs=2, default=None,
                   metavar=("MIN", "MAX"), help="tether tension limits (N)")  # fmt: skip
    d.add_argument("--candidates", default=None, help="candidate sensors (TOML)")
    d.add_argument("--cost", nargs="+", default=(), help="NAME=COST per candidate")
    d.add_argument("--budget", type=float, default=None, help="sensor budget")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    return d


def _scenario(args):
    """(system, y0, reference controls) of the system file with the sensor file's
    `[scenario]` tables applied."""
    from ..config._scenario import scenario_from_doc
    from ..config._system_file import load_system
    from ..identify._virtual import load_sensors
    from ._virtual import _with_overrides

    suite = load_sensors(args.sensors)
    with open(args.system, encoding="utf-8") as f:
        text = f.read()
    name = args.system
    if suite.scenario is not None:
        sc = suite.scenario
        overrides = {}
        for key in sc.keys():
            sc.get_any(key)
            if key != "t1" and isinstance(sc.data[key], dict):
                overrides[key] = sc.data[key]
        text = _with_overrides(text, args.system, overrides)
        name = f"{args.system} (with the [scenario] tables of {args.sensors})"
    doc = loads_toml(text, name)
    system = load_system(doc)
    y0, _, _, controls = scenario_from_doc(system, doc)
    return system, np.asarray(y0), controls, suite, text


def _envelope(args):
    from ..identify._design import Envelope

    rad = math.pi / 180.0
    return Envelope(
        airspeed=None if args.airspeed is None else tuple(args.airspeed),
        alpha1=None if args.alpha is None else tuple(a * rad for a in args.alpha),
        bank=None if args.bank is None else args.bank * rad,
        min_altitude=args.min_altitude,
        tension=None if args.tension is None else tuple(args.tension),
    )


def _check_args(args) -> None:
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be > 0 s, got {args.duration}")
    if args.breakpoints < 2:
        raise ValueError(f"--breakpoints must be >= 2, got {args.breakpoints}")
    if args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    for flag in ("delta_limits", "delta_delta_limits", "airspeed", "alpha", "tension"):
        lim = getattr(args, flag)
        if lim is not None and not lim[0] < lim[1]:
            raise ValueError(
                f"--{flag.replace('_', '-')} must be MIN MAX with MIN < MAX, got "
                f"{lim[0]:g} {lim[1]:g}"
            )
    if (args.candidates is None) != (args.budget is None):
        raise ValueError("--candidates and --budget go together")


def _costs(items) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ValueError(f"--cost takes NAME=COST, got {item!r}") from None
    return out


def _default_out(args) -> str:
    stem = os.path.splitext(os.path.basename(args.system))[0]
    return os.path.join("out", f"design_{stem}")


def _format_table(res) -> str:
    d, r = res.designed, res.reference
    lines = [
        f"{'parameter':<16} {'value':>11} {'SE designed':>12} {'SE reference':>13} "
        f"{'ratio':>7}"
    ]
    for i, nm in enumerate(d.names):
        ref = r.std[i] if r is not None else math.nan
        ratio = ref / d.std[i] if d.std[i] > 0 else math.nan
        lines.append(
            f"{nm:<16} {d.values[i]:>11.5g} {d.std[i]:>12.4g} {ref:>13.4g} {ratio:>6.2f}x"
        )
    return "\n".join(lines)


def _combination_lines(pred, label: str) -> list[str]:
    from ..identify._uncertainty import _combination_text

    if not pred.combinations:
        return [f"{label}: every combination of the free parameters is determined to "
                f"better than 30 % (relative standard deviation)"]  # fmt: skip
    return [f"{label}: {_combination_text(c)}" for c in pred.combinations]


def _plot(path, res, reference, t1: float) -> None:
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = np.linspace(0.0, t1, 801)
    des = np.asarray(jax.vmap(res.controls)(ts))
    fig, ax = plt.subplots(3, 1, figsize=(8, 8))
    for k, label in enumerate(("delta", "deltaDelta")):
        ax[k].plot(ts, des[:, k], label="designed")
        if reference is not None:
            ref = np.asarray(jax.vmap(reference)(ts))
            ax[k].plot(ts, ref[:, k], "--", label="reference")
        ax[k].set_ylabel(label)
        ax[k].grid(alpha=0.3)
    ax[0].legend()
    ax[1].set_xlabel("t (s)")
    names = res.designed.names
    x = np.arange(len(names))
    rel = res.designed.std / np.abs(np.where(res.designed.values != 0,
                                             res.designed.values, 1.0))  # fmt: skip
    ax[2].bar(x - 0.2, rel, 0.4, label="designed")
    if res.reference is not None:
        rel_r = res.reference.std / np.abs(
            np.where(res.reference.values != 0, res.reference.values, 1.0)
        )
        ax[2].bar(x + 0.2, rel_r, 0.4, label="reference")
    ax[2].set_yscale("log")
    ax[2].set_xticks(x, names, rotation=30, fontsize=8)
    ax[2].set_ylabel("predicted SE / |value|")
    ax[2].legend()
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _prediction_json(pred) -> dict | None:
    if pred is None:
        return None
    return dict(
        names=pred.names,
        values=pred.values.tolist(),
        std=pred.std.tolist(),
        covariance=pred.covariance.tolist(),
        margins=pred.margins,
        combinations=pred.combinations,
    )


def _sensor_part(args, problem_kw, controls) -> dict | None:
    """The candidate-sensor table and the greedy choice (or None)."""
    if args.candidates is None:
        return None
    from ..identify._design import design_problem
    from ..identify._design_sensors import choose_sensors, sensor_table

    cand = design_problem(sensors=args.candidates, **problem_kw)
    table = sensor_table(cand, controls)
    choice = choose_sensors(
        cand, controls, _costs(args.cost), args.budget, criterion=args.criterion
    )
    choice = dict(chosen=choice.chosen, cost=choice.cost, steps=choice.steps,
                  std=choice.std)  # fmt: skip
    return dict(table=table, choice=choice, budget=args.budget)


def _print_sensors(part: dict) -> None:
    t = part["table"]
    print("\nsensor table (predicted SE with every candidate / without each one):")
    print(f"{'sensor':<16}" + "".join(f" {n:>12}" for n in t["names"]))
    print(f"{'(all)':<16}" + "".join(f" {v:>12.4g}" for v in t["all"]))
    for s in t["sensors"]:
        row = "".join(f" {v:>12.4g}" for v in t["without"][s])
        print(f"{'- ' + s:<16}{row}")
    c = part["choice"]
    print(f"greedy choice (cost {c['cost']:g} of {part.get('budget', '')}): "
          f"{', '.join(c['chosen']) or 'none'}")  # fmt: skip


def design_command(args: argparse.Namespace) -> int:
    """Run `kitejax design` (see the module docstring); returns the exit code."""
    from ..identify._design import ScheduleSpace, design_problem, optimise_schedule

    _check_args(args)
    out = args.out or _default_out(args)
    inputs = [args.system, args.sensors] + ([args.candidates] if args.candidates else [])
    check_not_input([os.path.join(out, f) for f in OUTPUT_FILES], inputs)
    system, y0, reference, suite, _ = _scenario(args)
    problem_kw = dict(
        system=system, y0=y0, t1=args.duration, free=args.free, envelope=_envelope(args)
    )
    problem = design_problem(sensors=suite, **problem_kw)
    start = (0.0, 0.0) if reference is None else tuple(float(v) for v in reference(0.0))
    space = ScheduleSpace.uniform(
        args.duration,
        args.breakpoints,
        delta_limits=tuple(args.delta_limits),
        delta_delta_limits=tuple(args.delta_delta_limits),
        delta_rate=args.delta_rate,
        delta_delta_rate=args.delta_delta_rate,
        start=start,
    )
    say = None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    res = optimise_schedule(
        problem,
        space,
        criterion=args.criterion,
        reference=reference,
        steps=args.steps,
        learning_rate=args.learning_rate,
        draws=args.draws,
        spread=args.spread,
        seed=args.seed,
        progress=say,
    )
    sensors = _sensor_part(args, problem_kw, res.controls)
    os.makedirs(out, exist_ok=True)
    comment = (
        f"designed by kitejax design for {', '.join(args.free)} over "
        f"{args.duration:g} s (criterion {args.criterion})"
    )
    atomic_write_text(
        os.path.join(out, "controls.toml"), space.to_toml(res.u, comment=comment)
    )
    _plot(os.path.join(out, "schedule.png"), res, reference, args.duration)
    doc = dict(
        criterion=args.criterion,
        duration=args.duration,
        draws=res.draws.tolist(),
        history=res.history,
        designed=_prediction_json(res.designed),
        reference=_prediction_json(res.reference),
        sensors=sensors,
    )
    atomic_write_text(os.path.join(out, "design.json"), json.dumps(doc, indent=1))
    print(_format_table(res))
    for line in _combination_lines(res.designed, "designed"):
        print(line)
    if res.reference is not None:
        for line in _combination_lines(res.reference, "reference"):
            print(line)
    margins = ", ".join(f"{k} {v:.4g}" for k, v in res.designed.margins.items())
    print(f"envelope margins (designed): {margins or 'none constrained'}")
    if sensors is not None:
        _print_sensors(sensors)
    print(f"kitejax design: wrote {out}/ ({', '.join(OUTPUT_FILES)})", file=sys.stderr)
    bad = [k for k, v in res.designed.margins.items() if v < 0]
    if bad:
        print(
            f"kitejax design: the designed schedule leaves the envelope "
            f"({', '.join(bad)}); raise --steps, relax the limits or shorten --duration",
            file=sys.stderr,
        )
        return 1
    return 0
