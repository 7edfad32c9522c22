"""`kitejax make-drop SYSTEM --out DIR [--seed N] [--t1 T] [--sensors FILE]`.

Simulates the system file's own scenario (its initial state and controls, as
`kitejax simulate` reads them) and records it with virtual sensors
(`kitejax.make_virtual_log`). A `[scenario]` table in the sensor file changes the
scenario without editing the system file: its `t1` sets the end time and each of
its sub-tables (e.g. `[scenario.initial]`, `[scenario.controls]`, in the system file's
own syntax) replaces the system file's table of that name. The written `system.toml`
is the system file with those replacements, so a fit of the record simulates exactly
what generated it. `--t1` overrides the end time.
Default sensors: the presets `gnss-10hz`, `imu-100hz` and `baro-20hz` (rigid-body
systems); systems without rigid-body outputs (the planar system) need a `--sensors` file
with `output:` channels.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shlex
import sys
import tomllib

from .._atomic import check_not_input
from .._stages import stage
from .._toml import ConfigError, loads_toml
from ..config._scenario import scenario_from_doc
from ..config._system_file import load_system

__all__ = ["make_drop_command"]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {v!r} to TOML")


def _with_overrides(text: str, path: str, overrides: dict[str, dict]) -> str:
    """The system file's text with whole tables replaced by the scenario's.

    Each table named in `overrides` (and its sub-tables) is cut from the text and
    written anew at its end; the result is parsed back and checked table by table.
    """
    header = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-]+)\s*\]")
    names = set(overrides)
    out, skipping = [], False
    for line in text.splitlines():
        m = header.match(line)
        if m:
            skipping = m.group(1).split(".")[0] in names
        if not skipping:
            out.append(line)
    out.append("")
    out.append("# --- replaced by the [scenario] of the make-drop sensor file ---")
    for name, table in overrides.items():
        out.append(f"[{name}]")
        for k, v in table.items():
            if isinstance(v, dict):
                raise ConfigError(
                    f"{path}: [scenario.{name}.{k}]: nested tables are not supported"
                )
            out.append(f"{k} = {_toml_value(v)}")
        out.append("")
    new_text = "\n".join(out)
    new = tomllib.loads(new_text)
    old = tomllib.loads(text)
    for k in set(old) | set(new):
        want = overrides[k] if k in overrides else old.get(k)
        if new.get(k) != want:
            raise ConfigError(
                f"{path}: could not replace table [{k}] by the scenario's (the file's "
                f"layout is unusual); edit the system file instead"
            )
    return new_text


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
    from ..identify._virtual import load_sensors, make_virtual_log

    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    sensors = load_sensors(args.sensors)
    with open(args.system, encoding="utf-8") as f:
        system_text = f.read()
    t1_override = None
    if sensors.scenario is not None:
        sc = sensors.scenario
        t1_override = sc.get_float("t1", None, positive=True)
        overrides = {}
        for key in sc.keys():
            if key == "t1":
                continue
            if not isinstance(sc.data[key], dict):
                raise sc.error(
                    f"[scenario] holds t1 and tables that replace the system file's "
                    f"tables (e.g. [scenario.initial], [scenario.controls]); got "
                    f"{key} = {sc.data[key]!r}",
                    key,
                )
            sc.get_any(key)
            overrides[key] = sc.data[key]
        sc.finish()
        system_text = _with_overrides(system_text, args.system, overrides)
        doc_name = f"{args.system} (with the [scenario] tables of {args.sensors})"
    else:
        doc_name = args.system
    with stage("loading files"):
        doc = loads_toml(system_text, doc_name)
        system = load_system(doc)
        y0, t0, t1, controls = scenario_from_doc(system, doc)
    if t1_override is not None:
        t1 = t1_override
    if args.t1 is not None:
        t1 = float(args.t1)
        if not (math.isfinite(t1) and t1 > t0):
            raise ValueError(
                f"--t1 must be a time after the start t0 = {t0:g} s, got {t1}"
            )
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
    command = _command_line(args)
    with stage("simulating and recording the log"):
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
            force=bool(getattr(args, "force", False)),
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
