"""`kitejax predict LOG --system FILE` without `--fit`: a system file's own values
simulated against a flight log.

The simulation starts from the file's scenario (`[initial]`, `--initial system`, the
default) or from the log's first samples (`--initial log`, the rigid-body kinds),
with the log's control channel as its inputs (read as the channel map's
`interpolation` says) or else the file's `[controls]`, and the integration settings
of its `[simulate]` table. Every channel of the log is predicted by its measurement
model and judged as a fit's channels are (`kitejax.identify._prediction`): RMS against
the stated noise, `R^2`, Theil's coefficient, residual colour, and a verdict. A
failed simulation says why (the reason, the time reached, for a run out of steps on a
stiff tether the steps it needs). Writes `validation.json` (with the adequacy) and
`validation.png`. Exit code 0, or 1 when the simulation failed.
"""

from __future__ import annotations

import argparse
import os

__all__ = ["replay_command"]


def _simulate_settings(doc) -> dict:
    """`rtol`, `atol`, `max_steps` of the file's `[simulate]` table (its kind's loader
    has validated them), for the keys it gives."""
    sim = doc.data.get("simulate", {})
    out = {}
    for key in ("rtol", "atol", "max_steps"):
        v = sim.get(key) if isinstance(sim, dict) else None
        if isinstance(v, int | float) and not isinstance(v, bool):
            out[key] = int(v) if key == "max_steps" else float(v)
    return out


def _start(args, system, doc, log):
    """`(initial, y0, t0, scenario controls)` of the replay."""
    from ._fit import _scenario, _y0_from_log

    if args.initial == "fit":
        raise ValueError("--initial fit needs --fit fit.json")
    scen = _scenario(system, doc)
    initial = args.initial
    if initial == "auto":
        initial = "system" if scen is not None else "log"
    if initial == "system":
        if scen is None:
            raise ValueError(
                f"--initial system: {args.system} has no scenario (initial state)"
            )
        return initial, scen[0], float(scen[1]), scen[3]
    y0 = _y0_from_log(system, log)
    if y0 is None:
        raise ValueError(
            f"--initial log: no initial state of {type(system).__name__} from the "
            f"first samples of {log.source}; give the system file's [initial] "
            f"(--initial system)"
        )
    return initial, y0, float(log.span()[0]), None if scen is None else scen[3]


def replay_command(args: argparse.Namespace) -> int:
    """Run `kitejax predict LOG --system FILE` (no `--fit`); returns the exit code."""
    from .._toml import load_toml
    from ..config._system_file import load_system
    from ..identify._prediction import format_prediction_adequacy, prediction_adequacy
    from ..identify._validate import validate, write_validation
    from ._fit import _controls_from_log, load_log_arg

    log, map_path = load_log_arg(args.log, args.map)
    doc = load_toml(args.system)
    system = load_system(doc)
    if hasattr(system, "with_phase_times"):  # point-mass descent
        from ..identify._descent import bind_log_phases

        system = bind_log_phases(system, log)
    initial, y0, t0, scen_controls = _start(args, system, doc, log)
    controls = _controls_from_log(log)
    source = "log" if controls is not None else "system file"
    if controls is None:
        controls = scen_controls
    val = validate(system, log, span=args.span, y0=y0, t0=t0, controls=controls,
                   **_simulate_settings(doc))  # fmt: skip
    adq = prediction_adequacy(val)
    out = args.out
    if out is None:
        stem = os.path.splitext(os.path.basename(os.path.normpath(args.log)))[0]
        out = os.path.join("out", f"predict_{stem}")
    inputs = {"log": log.source, "map": map_path, "system": args.system}
    print(val.table())  # the result first, then the files
    print()
    print(format_prediction_adequacy(adq))
    print(
        f"system file's own values; initial state: {initial}; controls: "
        f"{source if controls is not None else 'none'}"
    )
    extra = {"adequacy": adq.as_dict(), "initial": initial}
    paths = write_validation(val, out, inputs=inputs, plots=not args.no_plot,
                             extra=extra)  # fmt: skip
    print(f"wrote {', '.join(sorted(paths.values()))}")
    return 0 if val.success else 1
