"""`kitejax make-drop SYSTEM --out DIR [--seed N] [--t1 T] [--sensors FILE]`.

Simulates the system file's own scenario (initial state, controls and end time, as
`kitejax simulate` reads them) and records it with virtual sensors
(`kitejax._virtual.make_virtual_log`). Default sensors: the presets `gnss-10hz`,
`imu-100hz` and `baro-20hz` (rigid-body systems); systems without rigid-body outputs
(the planar system) need a `--sensors` file with `output:` channels.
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
from ._toml import ConfigError, TomlDoc, load_toml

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
            f"{doc.path}: this kitejax build cannot read the canopy scenario "
            f"(kitejax._canopy_io.read_scenario is missing)"
        )
    sc = reader(system, doc)
    return sc.y0, float(getattr(sc, "t0", 0.0)), sc.t1, sc.controls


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
    sensors = load_sensors(args.sensors)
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
