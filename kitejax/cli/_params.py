"""`kitejax params FILE [--json]`: the names a fit can free for a system file.

Lists every system parameter (the names `kitejax fit --free` accepts) grouped by
body and table, with its value in the file, its unit and what it means, the preset
ties (a tied name moves with its driving name), the initial-state names and the
measurement parameters a log's channels add. The descriptions live with the names
(`kitejax.systems._parameter_info`, `kitejax.identify._free_names`).
"""

from __future__ import annotations

import argparse
import json

__all__ = ["add_params_parser", "params_command"]

EPILOG_EXAMPLES = (
    "kitejax params data/systems/axisym_canopy_48kg.toml",
    "kitejax params data/systems/descent_drop.toml --json",
)


def add_params_parser(sub, epilog) -> argparse.ArgumentParser:
    """The `params` verb (`epilog(examples, verb)` builds its help's epilog)."""
    pa = sub.add_parser(
        "params",
        help="list a system's parameter names, values, units and meanings",
        description="List the names `kitejax fit --free` accepts for a system file: "
        "every system parameter with its value, unit and meaning, grouped by body "
        "and table, its preset ties, the initial-state names and the measurement "
        "parameters a log adds.",
        epilog=epilog(EPILOG_EXAMPLES, "params"),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    pa.add_argument("file", help="system file (TOML)")
    pa.add_argument("--json", action="store_true", help="print one JSON object")
    return pa


def _tie_note(e) -> str:
    if e.tied_to is not None:
        d, c = e.tied_to
        return f"tied: = {_coef(c)}{d} when {d} is free"
    if e.drives:
        return "also sets " + ", ".join(f"{n} = {_coef(c)}{e.name}" for n, c in e.drives)
    return ""


def _coef(c: float) -> str:
    return "" if c == 1.0 else "-" if c == -1.0 else f"{c:g}*"


def _as_json(path: str, kind: str, names) -> dict:
    return {
        "file": path,
        "kind": kind,
        "parameters": [
            {
                "name": e.name,
                "group": e.group,
                "value": e.value,
                "unit": e.unit,
                "meaning": e.meaning,
                "tied_to": None
                if e.tied_to is None
                else {"name": e.tied_to[0], "coefficient": e.tied_to[1]},
                "sets": [{"name": n, "coefficient": c} for n, c in e.drives],
            }
            for e in names.parameters
        ],
        "initial_state": [s._asdict() for s in names.initial_state],
        "measurement_parameters": [
            {"name": n, "meaning": m} for n, m in names.measurements
        ],
    }


def _rows(entries) -> list[str]:
    """Aligned `name  value  unit  meaning` rows."""
    w_name = max(len(e[0]) for e in entries)
    w_val = max(len(e[1]) for e in entries)
    w_unit = max(len(e[2]) for e in entries)
    return [
        f"  {n:<{w_name}}  {v:>{w_val}}  {u:<{w_unit}}  {m}".rstrip()
        for n, v, u, m in entries
    ]


def format_names(path: str, kind: str, names) -> str:
    """The text listing: one block per group, then the initial state and the
    measurement parameters."""
    lines = [
        f"{path}: {kind}, {len(names.parameters)} system parameters "
        f"(names for kitejax fit --free)"
    ]
    groups: dict[str, list] = {}
    for e in names.parameters:
        note = _tie_note(e)
        meaning = f"{e.meaning} [{note}]" if note else e.meaning
        groups.setdefault(e.group, []).append((e.name, f"{e.value:.6g}", e.unit, meaning))
    for group, rows in groups.items():
        lines += ["", group, *_rows(rows)]
    lines += ["", "initial state (start value from the scenario, [fit] y0 or the log)"]
    lines += _rows([(s.name, "", s.unit, s.meaning) for s in names.initial_state])
    lines += ["", "measurement parameters (one set per channel of the log)"]
    lines += _rows([(n, "", "", m) for n, m in names.measurements])
    return "\n".join(lines)


def params_command(args: argparse.Namespace) -> int:
    from .._toml import load_toml
    from ..config._system_file import load_system, system_kind
    from ..identify._free_names import free_names

    doc = load_toml(args.file)
    kind = system_kind(doc)
    names = free_names(load_system(doc))
    if args.json:
        print(json.dumps(_as_json(args.file, kind, names), indent=1))
    else:
        print(format_names(args.file, kind, names))
    return 0
