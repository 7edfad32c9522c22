"""Every name a fit can free for a system, with its unit and meaning.

The system's own parameters come from `kitejax.systems._parameter_info`; this module
adds the initial-state names a fit accepts (`"y0.<state>"`, `"y0[i]"`,
`"y0.attitude[0..2]"`, see `_parameters.py`) and the measurement parameters, which
depend on the log's channels and sensors.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from ..systems._base import AbstractSystem
from ..systems._parameter_info import ParameterEntry, parameter_table
from ._parameters import _state_aliases

__all__ = [
    "FreeNames",
    "InitialStateEntry",
    "MEASUREMENT_NAMES",
    "free_names",
    "state_units",
]

#: The measurement parameters a fit can free, per channel of the log (the
#: channel's name replaces `<channel>`).
MEASUREMENT_NAMES: tuple[tuple[str, str], ...] = (
    ("<channel>.bias[i]", "additive bias of component i, in the channel's unit"),
    ("<channel>.scale", "scale factor (1 = none), where the sensor file enables it"),
    ("<channel>.dt", "time offset (s), where the sensor file enables it"),
)

# what the common state names are (others are described by their label)
_STATE_TEXT = {
    "x_N": "north position", "y_E": "east position", "z_D": "down position",
    "u": "velocity along body x", "v": "velocity along body y",
    "w": "velocity along body z", "p": "roll rate (about body x)",
    "q": "pitch rate (about body y)", "r": "yaw rate (about body z)",
    "v_N": "north velocity", "v_E": "east velocity", "v_D": "down velocity",
    "v_x": "velocity along the parachute axis", "v_y": "velocity normal to the axis",
    "omega": "angular velocity of the parachute axis",
    "theta": "angle of the parachute axis from the vertical",
    "q0": "attitude quaternion, scalar part", "q1": "attitude quaternion, x part",
    "q2": "attitude quaternion, y part", "q3": "attitude quaternion, z part",
}  # fmt: skip

_LABEL = re.compile(r"^(?P<name>.*?)\s*(?:\((?P<unit>[^()]*)\))?\s*$")


class InitialStateEntry(NamedTuple):
    """One initial-state name a fit accepts: `name`, `unit` and `meaning`."""

    name: str
    unit: str
    meaning: str


class FreeNames(NamedTuple):
    """The names of [`free_names`][]: the system's parameters (with values and ties),
    the initial state's and the per-channel measurement parameters'."""

    parameters: list[ParameterEntry]
    initial_state: list[InitialStateEntry]
    measurements: tuple[tuple[str, str], ...]


def initial_state_entries(system: AbstractSystem) -> list[InitialStateEntry]:
    """The initial-state names of `system` in state order: `"y0.<state>"` where the
    state has its own name, `"y0[i]"` otherwise, and each rigid body's start attitude
    as the three rotation angles `"y0.<prefix>attitude[0..2]"` in place of its
    quaternion (`"y0.attitude[k]"` for the main body, `"y0.bp.attitude[k]"` for a
    braking parachute)."""
    aliases = {i: a for a, i in _state_aliases(system).items()}
    quats = {qs.start: (prefix, qs) for prefix, qs in system.attitude_slices().items()}
    in_quat = {i for _, qs in quats.values() for i in range(qs.start, qs.stop)}
    out = []
    for i, label in enumerate(system.state_names()):
        if i in quats:
            out += _attitude_entries(quats[i][0])
        if i in in_quat:
            continue
        m = _LABEL.match(label.strip())
        what, unit = m["name"], m["unit"] or "1"
        name = f"y0.{aliases[i]}" if aliases.get(i) == what else f"y0[{i}]"
        prefix, _, leaf = what.rpartition(".")
        text = _STATE_TEXT.get(leaf, what)
        if prefix and leaf in _STATE_TEXT:
            text = f"{prefix}: {text}"
        out.append(InitialStateEntry(name, unit, f"initial {text}"))
    return out


def _attitude_entries(prefix: str) -> list[InitialStateEntry]:
    body = f"{prefix.rstrip('.')}: " if prefix else ""
    return [
        InitialStateEntry(
            f"y0.{prefix}attitude[{k}]",
            "rad",
            f"{body}start attitude: rotation about body {'xyz'[k]} from the "
            f"scenario's attitude",
        )
        for k in range(3)
    ]


def state_units(system: AbstractSystem) -> dict[str, str]:
    """The unit of every initial-state name a fit accepts, `"y0[i]"` and
    `"y0.<state>"` alike."""
    out = {}
    for i, label in enumerate(system.state_names()):
        out[f"y0[{i}]"] = _LABEL.match(label.strip())["unit"] or "1"
    out.update({s.name: s.unit for s in initial_state_entries(system)})
    return out


def free_names(system: AbstractSystem) -> FreeNames:
    """Every name `kitejax.fit` (and `kitejax fit --free`) accepts for `system`."""
    return FreeNames(
        parameter_table(system), initial_state_entries(system), MEASUREMENT_NAMES
    )
