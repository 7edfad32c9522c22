"""What each named system parameter is: its unit, a one-line meaning and its group.

Every system's `parameter_refs()` names (the names `kitejax fit --free` accepts) are
described here, so that a listing of a system's parameters (`kitejax params FILE`,
[`parameter_table`][]) says what each one is without reading the code. A name the
rules below do not know raises `KeyError`: a new parameter must be described here
before it can be listed (a test walks every system kind).

The description follows the way the names are composed: a body's parameters (`mass`,
`r_c[k]`, `J_xx`, `lambda_ij`, aerodynamic weights `C_x[a1d2]`, `S`, `L`, `r_D[k]`)
carry the body's prefix (`""`, `"bp."`, `"payload."`), a link's the link's
(`"tether."`, `"riser."`), the wind's `"wind."`, a descent phase's its name
(`"drogue."`, `"main."`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from ..physics._aero import parse_monomial
from ._base import AbstractSystem
from ._canopy import CanopyPayload
from ._descent import PointMassDescent
from ._multibody import TetheredBodies
from ._planar import PlanarParachuteLoad

__all__ = ["ParameterEntry", "ParameterInfo", "parameter_info", "parameter_table"]


class ParameterInfo(NamedTuple):
    """The unit (`"1"` for a dimensionless number), a one-line meaning and the group
    (body, table) of one named parameter."""

    unit: str
    meaning: str
    group: str


class ParameterEntry(NamedTuple):
    """One row of a system's parameter listing.

    - `name`: the name `fit --free` accepts; `value`: its value in the system;
    - `unit`, `meaning`, `group`: as [`ParameterInfo`][];
    - `tied_to`: for a parameter set by a preset tie, `(driving name, coefficient)`
      (freeing the driving name moves it too); `drives`: for a driving name, the
      `(name, coefficient)` of the others it sets; both empty otherwise.
    """

    name: str
    value: float
    unit: str
    meaning: str
    group: str
    tied_to: tuple[str, float] | None
    drives: tuple[tuple[str, float], ...]


# ------------------------------------------------------------ shared tables

_AXES = "xyz"
_NED = ("north", "east", "down")
_DOF = ("u", "v", "w", "p", "q", "r")

_ATMOSPHERE = {
    "rho": ("kg/m^3", "air density (constant atmosphere)"),
    "h_ground_msl": ("m", "altitude of the ground (h = 0) above mean sea level"),
    "T0": ("K", "sea-level temperature of the standard atmosphere"),
    "p0": ("Pa", "sea-level pressure of the standard atmosphere (QNH)"),
    "lapse": ("K/m", "tropospheric temperature lapse rate"),
}

_WIND = {
    "speed": ("m/s", "wind speed (constant wind)"),
    "direction_deg": ("deg", "direction the wind blows from, clockwise from north"),
    "speed_ref": ("m/s", "wind speed at the reference height"),
    "h_ref": ("m", "reference height of the wind profile above ground"),
    "exponent": ("1", "power-law exponent of the wind profile"),
    "z0": ("m", "roughness length of the logarithmic wind profile"),
}

_WIND_TABLE = {
    "speeds": ("m/s", "wind speed at row {i} of the wind table's heights"),
    "directions_deg": ("deg", "wind from-direction at row {i} of the wind table"),
}

_GEOMETRY = {
    "S": ("m^2", "aerodynamic reference area"),
    "L": ("m", "reference length of the aerodynamic moments"),
}

_KITE_EXTRA = {
    "m_p": ("1", "roll-rate damping: moment coefficient per dimensionless roll rate"),
    "m_q": ("1", "pitch-rate damping: moment coefficient per dimensionless pitch rate"),
    "m_r": ("1", "yaw-rate damping: moment coefficient per dimensionless yaw rate"),
    "kcu.CdA": ("m^2", "drag area of the kite control unit (at the koush)"),
}

_TETHER = {
    "L0": ("m", "unstretched length"),
    "EA": ("N", "axial stiffness (Young's modulus times cross-section)"),
    "c_d": ("N s", "axial damping per unit strain rate"),
    "m_T0": ("kg/m", "mass per unit unstretched length"),
    "d": ("m", "diameter (cross-flow drag)"),
    "C_N": ("1", "cross-flow (normal) drag coefficient"),
    "C_f": ("1", "skin-friction (tangential) drag coefficient"),
}

_TETHER_TABLE = {
    "reel_speed": ("m/s", "reel-out speed at node {i} of the reel schedule"),
    "reel_length": ("m", "logged tether length at sample {i} of the reel"),
}

_PLANAR = {
    "m_p": "parachute (canopy) mass, in units of pi rho r^3",
    "m_ax": "axial apparent mass of the canopy, in units of pi rho r^3",
    "m_ay": "lateral apparent mass of the canopy, in units of pi rho r^3",
    "m_L": "load mass, in units of pi rho r^3",
    "I_cm": "moment of inertia about the centre of mass, in units of pi rho r^5",
    "I_a": "apparent moment of inertia of the canopy, in units of pi rho r^5",
    "L1": "distance from the centre of mass to the centre of pressure, in units of r",
    "L2": "distance from the centre of mass to the centre of volume, in units of r",
    "dCN_dalpha": "normal-force slope dC_N/dalpha (per rad)",
    "C_T": "tangential-force coefficient",
}

_DESCENT_PHASE = {
    "CdS": ("m^2", "drag area of phase '{p}' once open"),
    "t_fill": ("s", "inflation (fill) time of phase '{p}'"),
    "time": ("s", "time at which phase '{p}' opens"),
    "delay": ("s", "delay after apogee at which phase '{p}' opens"),
    "altitude": ("m", "height above ground at which phase '{p}' opens"),
}

_COEFFICIENT = {
    "C_x": "force coefficient along -x (body axes)",
    "C_y": "force coefficient along -y (body axes)",
    "C_z": "force coefficient along -z (body axes)",
    "m_x": "moment coefficient about body x",
    "m_y": "moment coefficient about body y",
    "m_z": "moment coefficient about body z",
    "C_T": "tangential (axial) force coefficient, in powers of the total angle",
    "C_N": "normal force coefficient, in powers of the total angle",
    "C_m": "moment coefficient, in powers of the total angle",
    "C_L": "lift coefficient",
    "C_D": "drag coefficient",
}

_INDEXED = re.compile(r"^(?P<base>[A-Za-z_][A-Za-z0-9_]*)\[(?P<i>\d+)\]$")
_WEIGHT = re.compile(r"^(?P<coef>[A-Za-z_]+)\[(?P<mono>[a-z0-9]+)\]$")


def _monomial_text(mono: str) -> str:
    """`"a1d2"` -> `"alpha * delta^2"`, `"const"` -> `"constant term"`."""
    exps = parse_monomial(mono)
    parts = []
    for var, e in zip(("alpha", "beta", "delta", "delta_delta"), exps, strict=True):
        if e:
            parts.append(var if e == 1 else f"{var}^{e}")
    return "term in " + " * ".join(parts) if parts else "constant term"


# ------------------------------------------------------------ rules per kind


def _rigid_body(leaf: str, body: str) -> ParameterInfo | None:
    """A rigid body's own parameters (mass properties, apparent mass, aerodynamics)."""
    if leaf == "mass":
        return ParameterInfo("kg", f"mass of the {body}", f"{body}: mass properties")
    m = _INDEXED.match(leaf)
    if m and m["base"] in ("r_c", "r_D") and int(m["i"]) < 3:
        axis = _AXES[int(m["i"])]
        if m["base"] == "r_c":
            what = "centre of mass"
            group = f"{body}: mass properties"
        else:
            what = "centre of pressure"
            group = f"{body}: aerodynamics"
        return ParameterInfo(
            "m", f"{what} relative to the koush, body {axis} component", group
        )
    if re.fullmatch(r"J_(xx|yy|zz)", leaf):
        return ParameterInfo(
            "kg m^2",
            f"moment of inertia about body {leaf[2]} through the koush",
            f"{body}: mass properties",
        )
    if re.fullmatch(r"J_(xy|xz|yz)", leaf):
        return ParameterInfo(
            "kg m^2",
            f"product of inertia {leaf[2:]} about the koush",
            f"{body}: mass properties",
        )
    m = re.fullmatch(r"lambda_([1-6])([1-6])", leaf)
    if m:
        i, j = int(m[1]), int(m[2])
        lin = (i <= 3) + (j <= 3)
        unit = {2: "kg", 1: "kg m", 0: "kg m^2"}[lin]
        return ParameterInfo(
            unit,
            f"apparent mass entry ({_DOF[i - 1]}, {_DOF[j - 1]}) about the koush",
            f"{body}: apparent mass",
        )
    if leaf in _GEOMETRY:
        unit, text = _GEOMETRY[leaf]
        return ParameterInfo(unit, text, f"{body}: aerodynamics")
    m = _WEIGHT.match(leaf)
    if m and m["coef"] in _COEFFICIENT:
        try:
            term = _monomial_text(m["mono"])
        except ValueError:
            return None
        return ParameterInfo(
            "1", f"{_COEFFICIENT[m['coef']]}: {term}", f"{body}: aerodynamics"
        )
    if leaf in _KITE_EXTRA:
        unit, text = _KITE_EXTRA[leaf]
        return ParameterInfo(unit, text, f"{body}: aerodynamics")
    return None


def _environment(name: str) -> ParameterInfo | None:
    """Atmosphere, wind and gravity (the same in every kind but the planar one)."""
    if name in _ATMOSPHERE:
        return ParameterInfo(*_ATMOSPHERE[name], "atmosphere")
    if name == "g":
        return ParameterInfo("m/s^2", "acceleration of gravity", "gravity")
    if name.startswith("wind."):
        leaf = name[5:]
        if leaf in _WIND:
            return ParameterInfo(*_WIND[leaf], "wind")
        m = _INDEXED.match(leaf)
        if m and m["base"] in _WIND_TABLE:
            unit, text = _WIND_TABLE[m["base"]]
            return ParameterInfo(unit, text.format(i=m["i"]), "wind")
    return None


def _link(leaf: str, link: str) -> ParameterInfo | None:
    """A tether link's parameters (its tether, reel and ground anchor)."""
    group = f"link {link!r}"
    if leaf in _TETHER:
        unit, text = _TETHER[leaf]
        return ParameterInfo(unit, f"tether {text}", group)
    m = _INDEXED.match(leaf)
    if m and m["base"] in _TETHER_TABLE:
        unit, text = _TETHER_TABLE[m["base"]]
        return ParameterInfo(unit, text.format(i=m["i"]), group)
    m = re.fullmatch(r"anchor_([ab])\[([0-2])\]", leaf)
    if m:
        return ParameterInfo(
            "m",
            f"ground point of end {m[1]} (winch), {_NED[int(m[2])]} coordinate",
            group,
        )
    return None


def _planar_info(system, name: str) -> ParameterInfo | None:
    if name not in _PLANAR:
        return None
    return ParameterInfo("1", _PLANAR[name], "parachute-load system (dimensionless)")


def _descent_info(system, name: str) -> ParameterInfo | None:
    if name == "mass":
        return ParameterInfo("kg", "mass of the descending vehicle", "vehicle")
    if name == "body.CdS":
        return ParameterInfo("m^2", "drag area of the vehicle itself", "vehicle")
    phase, _, leaf = name.partition(".")
    if phase in system.phase_names() and leaf in _DESCENT_PHASE:
        unit, text = _DESCENT_PHASE[leaf]
        return ParameterInfo(unit, text.format(p=phase), f"phase {phase!r}")
    return _environment(name)


def _canopy_info(system, name: str) -> ParameterInfo | None:
    return _rigid_body(name, "canopy") or _environment(name)


def _multibody_info(system, name: str) -> ParameterInfo | None:
    env = _environment(name)
    if env is not None:
        return env
    # the longest matching prefix wins ("" is the main body's)
    for b in sorted(system.bodies, key=lambda b: -len(b.prefix)):
        if name.startswith(b.prefix):
            body = b.prefix.rstrip(".") or "canopy"
            info = _rigid_body(name[len(b.prefix) :], body)
            if info is not None:
                return info
    for lk in system.links:
        if lk.prefix and name.startswith(lk.prefix):
            info = _link(name[len(lk.prefix) :], lk.prefix.rstrip("."))
            if info is not None:
                return info
    return None


def _rules(system: AbstractSystem) -> Callable[[AbstractSystem, str], ParameterInfo]:
    for cls, rule in (
        (PlanarParachuteLoad, _planar_info),
        (PointMassDescent, _descent_info),
        (TetheredBodies, _multibody_info),
        (CanopyPayload, _canopy_info),
    ):
        if isinstance(system, cls):
            return rule
    raise KeyError(f"no parameter descriptions for {type(system).__name__}")


def parameter_info(system: AbstractSystem, name: str) -> ParameterInfo:
    """The unit, meaning and group of one of `system.parameter_refs()`'s names.

    Raises `KeyError` for a name the system does not have or that is not described.
    """
    if name not in system.parameter_refs():
        raise KeyError(f"{type(system).__name__} has no parameter {name!r}")
    info = _rules(system)(system, name)
    if info is None:
        raise KeyError(f"parameter {name!r} of {type(system).__name__} is undescribed")
    return info


def parameter_table(system: AbstractSystem) -> list[ParameterEntry]:
    """Every named parameter of `system` with its value, unit, meaning, group and
    ties, in the order of `system.parameter_refs()`."""
    ties = system.parameter_ties()
    tied_to: dict[str, tuple[str, float]] = {}
    for driver, t in ties.items():
        for n, c in t.items():
            if n != driver:
                tied_to[n] = (driver, float(c))
    out = []
    for name, ref in system.parameter_refs().items():
        leaf = np.asarray(ref.where(system), dtype=float)
        value = float(leaf[ref.index]) if ref.index else float(leaf.reshape(-1)[0])
        info = parameter_info(system, name)
        drives = tuple((n, float(c)) for n, c in ties.get(name, {}).items() if n != name)
        out.append(
            ParameterEntry(
                name, value, info.unit, info.meaning, info.group,
                tied_to.get(name), drives,
            )
        )  # fmt: skip
    return out
