"""The scenario a system file describes: its initial state, start and end time and
controls, as `kitejax simulate`, `kitejax make-drop` and `kitejax fit` read them (one
reader per system kind, from that kind's loader)."""

from __future__ import annotations

from typing import Any

from .._toml import ConfigError, TomlDoc
from ._system_file import system_kind

__all__ = ["scenario_from_doc"]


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
    # The canopy module reads the file's [initial], [controls] and [simulate] tables;
    # using its reader keeps make-drop and `kitejax simulate` on the same scenario.
    from ._canopy_io import load_case

    case = load_case(doc)
    return case.y0, 0.0, case.t1, case.controls


def _tethered_scenario(system, doc: TomlDoc):
    from ._tethered_io import load_case as load_tethered

    case = load_tethered(doc)
    return case.y0, 0.0, case.t1, case.controls


def _descent_scenario(system, doc: TomlDoc):
    from ._descent_io import scenario

    return scenario(system, doc)


def _groundkite_scenario(system, doc: TomlDoc):
    from ._groundkite_io import load_case as load_groundkite

    case = load_groundkite(doc)
    return case.y0, 0.0, case.t1, case.controls


_SCENARIOS = {
    "planar-parachute-load": _planar_scenario,
    "canopy-payload": _canopy_scenario,
    # tethered multi-body kinds
    "wind-kite": _tethered_scenario,
    "canopy-riser-payload": _tethered_scenario,
    # point-mass descent
    "point-mass-descent": _descent_scenario,
    "ground-kite": _groundkite_scenario,  # -kite
}


def scenario_from_doc(system, doc: TomlDoc) -> tuple[Any, float, float | None, Any]:
    """`(y0, t0, t1 or None, controls)` of a system file's own scenario."""
    kind = system_kind(doc)
    if kind not in _SCENARIOS:
        raise ConfigError(
            f"{doc.path}: no scenario (initial state, controls) for system kind {kind!r}"
        )
    return _SCENARIOS[kind](system, doc)
