"""System files: `[system] kind = "..."` selects the loader for the rest of the file.

Each system family registers a loader `from_toml(doc: TomlDoc) -> system` here by kind
name (a lazy import path, so that loading one kind never imports the others).
"""

from __future__ import annotations

import importlib
import os
from typing import Any

from .._toml import TomlDoc, load_toml

__all__ = ["SYSTEM_KINDS", "load_system", "system_kind"]

# kind -> "module:function" taking a TomlDoc and returning the system object.
SYSTEM_KINDS: dict[str, str] = {
    "planar-parachute-load": "kitejax.config._planar_io:from_toml",
    "canopy-payload": "kitejax.config._canopy_io:from_toml",
    # tethered multi-body kinds
    "wind-kite": "kitejax.config._tethered_io:from_toml",
    "canopy-riser-payload": "kitejax.config._tethered_io:from_toml",
    # point-mass descent under recovery phases
    "point-mass-descent": "kitejax.config._descent_io:from_toml",
    # ground-tethered kite with its control unit on a winch tether
    "ground-kite": "kitejax.config._groundkite_io:from_toml",
}


def system_kind(doc: TomlDoc) -> str:
    sec = doc.section("system")
    kind = sec.get_str("kind", choices=set(SYSTEM_KINDS))
    return kind


def _resolve(spec: str) -> Any:
    module, func = spec.split(":")
    return getattr(importlib.import_module(module), func)


def load_system(path: str | os.PathLike | TomlDoc) -> Any:
    """Load a system file (TOML) into the kitejax system object its `kind` names.

    **Arguments:**

    - `path`: the file, or an already parsed [`TomlDoc`][].

    **Returns:** the system (an `equinox.Module`).

    **Raises:** [`ConfigError`][] naming the file, line, key and value for any unknown,
    missing, mistyped or non-physical entry.
    """
    doc = path if isinstance(path, TomlDoc) else load_toml(path)
    return _resolve(SYSTEM_KINDS[system_kind(doc)])(doc)
