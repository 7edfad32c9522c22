"""`kitejax make-drop SYSTEM --out DIR [--seed N] [--t1 T] [--sensors FILE]`.

Simulates a scenario and records it with virtual sensors
(`kitejax._virtual.make_virtual_log`). The scenario (release state, controls, end time)
is the sensor file's `[scenario]` table if it has one (rigid-body systems with
`initial_state`, such as the canopy with payload), else the system file's own (the
planar system's `[initial]` and `[simulation]`). `--t1` overrides the end time.
Default sensors: the presets `gnss-10hz`, `imu-100hz` and `baro-20hz` (rigid-body
systems); systems without rigid-body outputs (the planar system) need a `--sensors` file
with `output:` channels.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
from typing import Any

from ._atomic import check_not_input
from ._system_file import load_system, system_kind
from ._toml import ConfigError, Section, TomlDoc, load_toml

__all__ = ["make_drop_command", "scenario_from_doc"]


def _planar_scenario(system, doc: TomlDoc):
    from ._planar_io import read_planar_file

    pf = read_planar_file(doc)
    if not system.is_dimensional:
        raise doc.error(
            "make-drop needs an SI planar system (give [reference] r, rho, g or use "
            "[dimensional]): virtual sensors measure in SI units"
        )
    if pf.initial is None:
        raise doc.error("make-drop needs an [initial] table (alpha_deg, ...)")
    alpha, beta, rate, speed = pf.initial
    y0 = system.initial_state(alpha, beta, rate, speed * float(system.v0()))
    return y0, 0.0, pf.t1, None


def _canopy_scenario(system, doc: TomlDoc):
    # Helper B's canopy module reads the system file's initial state, controls and
    # end time; use its reader so that make-drop and `kitejax simulate` agree.
    from . import _canopy_io

    reader = getattr(_canopy_io, "read_scenario", None)
    if reader is None:
        raise ConfigError(
            f"{doc.path}: give the release state and controls in a [scenario] table "
            f"of the --sensors file (see README, virtual drop tests)"
        )
    sc = reader(system, doc)
    return sc.y0, float(getattr(sc, "t0", 0.0)), sc.t1, sc.controls


def _rigid_scenario(system, sec: Section):
    """`[scenario]` of a sensor file for rigid-body systems with `initial_state`:
    `position_ned` (m), `seed_angles_deg` or `euler321_deg`, `v_body` or
    `velocity_ned` (m/s), `omega_body_deg` (deg/s), `t1` (s) and
    `[scenario.controls]` with breakpoints `t`, `delta`, `delta_delta` and
    `interpolation` ("previous": steps, default; or "linear")."""
    import numpy as np

    from ._controls import ControlSchedule

    init = getattr(system, "initial_state", None)
    if init is None:
        raise sec.error(
            f"[scenario] needs a rigid-body system with initial_state(); "
            f"{type(system).__name__} takes its initial state from its system file"
        )
    pos = sec.get_floats("position_ned", [0.0, 0.0, -1000.0], length=3)
    if "seed_angles_deg" in sec and "euler321_deg" in sec:
        raise sec.error("give seed_angles_deg or euler321_deg, not both")
    kw: dict[str, Any] = {}
    if "euler321_deg" in sec:
        kw["euler321"] = np.radians(sec.get_floats("euler321_deg", length=3))
        sec.get_any("seed_angles_deg", None)
    else:
        kw["seed_angles"] = np.radians(
            sec.get_floats("seed_angles_deg", [0.0, 0.0, 0.0], length=3)
        )
        sec.get_any("euler321_deg", None)
    if "v_body" in sec and "velocity_ned" in sec:
        raise sec.error("give v_body or velocity_ned, not both")
    if "v_body" in sec:
        kw["v_body"] = sec.get_floats("v_body", length=3)
    if "velocity_ned" in sec:
        kw["velocity_ned"] = sec.get_floats("velocity_ned", length=3)
    sec.get_any("v_body", None)
    sec.get_any("velocity_ned", None)
    kw["omega_body"] = np.radians(
        sec.get_floats("omega_body_deg", [0.0, 0.0, 0.0], length=3)
    )
    t1 = sec.get_float("t1", None, positive=True)
    controls = None
    if "controls" in sec:
        c = sec.sub("controls")
        ts = c.get_floats("t")
        delta = c.get_floats("delta", length=len(ts))
        dd = c.get_floats("delta_delta", [0.0] * len(ts), length=len(ts))
        interp = c.get_str("interpolation", "previous", choices=("previous", "linear"))
        c.finish()
        try:
            controls = ControlSchedule(ts, delta, dd, interpolation=interp)
        except ValueError as e:
            raise c.error(str(e)) from None
    else:
        sec.get_any("controls", None)
    sec.finish()
    try:
        y0 = init(pos, **kw)
    except ValueError as e:
        raise sec.error(str(e)) from None
    return y0, 0.0, t1, controls


_SCENARIOS = {
    "planar-parachute-load": _planar_scenario,
    "canopy-payload": _canopy_scenario,
}


def scenario_from_doc(system, doc: TomlDoc) -> tuple[Any, float, float | None, Any]:
    """`(y0, t0, t1 or None, controls)` of a system file's own scenario."""
    kind = system_kind(doc)
    if kind not in _SCENARIOS:
        raise ConfigError(f"{doc.path}: make-drop does not support system kind {kind!r}")
    return _SCENARIOS[kind](system, doc)


def _command_line(args: argparse.Namespace) -> str:
    parts = [
        "kitejax",
        "make-drop",
        args.system,
        "--out",
        args.out,
        "--seed",
        str(args.seed),
    ]
    if args.t1 is not None:
        parts += ["--t1", repr(float(args.t1))]
    if args.sensors is not None:
        parts += ["--sensors", args.sensors]
    return shlex.join(parts)


def make_drop_command(args: argparse.Namespace) -> int:
    """Run `kitejax make-drop` (see the module docstring); returns the exit code."""
    from ._virtual import load_sensors, make_virtual_log

    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    doc = load_toml(args.system)
    system = load_system(doc)
    sensors = load_sensors(args.sensors)
    if sensors.scenario is not None:
        y0, t0, t1, controls = _rigid_scenario(system, sensors.scenario)
    else:
        y0, t0, t1, controls = scenario_from_doc(system, doc)
    if args.t1 is not None:
        t1 = float(args.t1)
    if t1 is None or not math.isfinite(t1) or not t1 > t0:
        raise ValueError(
            f"end time: give --t1 (> {t0}) or a [simulation] t1 in {args.system}; "
            f"got {t1}"
        )
    inputs = [args.system] + ([args.sensors] if args.sensors else [])
    outs = [
        os.path.join(args.out, f)
        for f in ("log.csv", "map.toml", "truth.json", "system.toml", "README.md")
    ]
    check_not_input(outs, inputs)
    with open(args.system, encoding="utf-8") as f:
        system_text = f.read()
    command = _command_line(args)
    log, truth = make_virtual_log(
        system,
        y0,
        t0,
        t1,
        sensors,
        controls=controls,
        seed=int(args.seed),
        out_dir=args.out,
        system_toml=system_text,
        command=command,
        description=os.path.basename(os.path.normpath(args.out)),
    )
    print(
        f"kitejax make-drop: wrote {args.out}/ (log.csv, map.toml, truth.json, "
        f"system.toml, README.md)",
        file=sys.stderr,
    )
    end = f"{truth['t_end']:.6g} s" + (" (ground impact)" if truth["impacted"] else "")
    print(f"simulated {truth['t0']:g} .. {end}; channels:")
    for ch in log:
        n = ch.t.shape[0]
        print(f"  {ch.name:<18} {ch.kind:<24} {n:>6} samples")
    return 0
