"""Shared pieces of kitejax's figures: names and units of what is plotted, the
conversions people read (altitude up, angles in degrees), the controls panel and the
shading of a held-out span.

Every axis label reads `what (unit)`; `(-)` marks a quantity without a unit (a
correlation, a Sobol index); axes of names (parameters, inputs) carry none. Channels and
outputs logged in radians are shown in degrees (`deg`, `deg/s`), measured and predicted
values alike, and the label says so. A position's down component `D` is shown as
altitude `h = -D`.

Only numpy is imported here; matplotlib is imported by the functions that draw.
"""

from __future__ import annotations

import math
import os

import numpy as np

__all__ = [
    "CATEGORY_LABELS",
    "CONTROLS_YLABEL",
    "INPUT_LABEL",
    "PARAMETER_LABEL",
    "TIME_LABEL",
    "UNITLESS",
    "axis_label",
    "body_name",
    "channel_display",
    "controls_panel",
    "display_unit",
    "quantity_label",
    "record_title",
    "shade_span",
    "widen_3d",
]

UNITLESS = "-"
"""The unit shown for a quantity without one."""

TIME_LABEL = "time t (s)"

INPUT_LABEL = "input (varied over its range)"
PARAMETER_LABEL = "parameter"
CATEGORY_LABELS = frozenset({INPUT_LABEL, PARAMETER_LABEL})
"""Axis labels of categorical axes (names, not numbers): they carry no unit."""

_DEG = 180.0 / math.pi
_TO_DEG = {"rad": ("deg", _DEG), "rad/s": ("deg/s", _DEG), "rad/s^2": ("deg/s^2", _DEG)}


def display_unit(unit: str) -> tuple[str, float]:
    """(unit shown, factor) for values in `unit`: radians become degrees, `"1"` and
    `""` become `"-"`."""
    if unit in _TO_DEG:
        return _TO_DEG[unit]
    if unit in ("", "1", None):
        return UNITLESS, 1.0
    return unit, 1.0


def axis_label(what: str, unit: str) -> str:
    """`"what (unit)"`."""
    return f"{what} ({unit})"


# Human names of the channel kinds' components (kitejax.logs KINDS).
_COMPONENT_NAMES: dict[str, dict[str, str]] = {
    "position_ned": {"N": "position north", "E": "position east", "D": "altitude h = -D"},
    "velocity_ned": {"vN": "velocity north", "vE": "velocity east",
                     "vD": "descent rate v_D (velocity down)"},
    "acceleration_ned": {"aN": "acceleration north", "aE": "acceleration east",
                         "aD": "acceleration down"},
    "altitude": {"h": "altitude h"},
    "pressure": {"p": "static pressure"},
    "angular_rate": {"p": "roll rate p (gyro x)", "q": "pitch rate q (gyro y)",
                     "r": "yaw rate r (gyro z)"},
    "specific_force": {"fx": "specific force f_x (accelerometer x)",
                       "fy": "specific force f_y (accelerometer y)",
                       "fz": "specific force f_z (accelerometer z)"},
    "attitude_quat": {c: f"attitude quaternion {c}" for c in ("q0", "q1", "q2", "q3")},
    "euler321": {"yaw": "yaw angle psi", "pitch": "pitch angle", "roll": "roll angle"},
    "seed_angles": {"theta": "swing theta (in the glide plane)",
                    "gamma": "lateral swing gamma", "phi": "heading phi"},
    "tether_force": {"F": "tether tension"},
    "control": {"delta": "delta (symmetric stroke)",
                "delta_delta": "deltaDelta (differential stroke)"},
    "reel_speed": {"v_reel": "reel-out speed"},
}  # fmt: skip

# Human names of system outputs (channel kinds "output:<key>").
OUTPUT_NAMES: dict[str, str] = {
    "alpha_plus_beta": "alpha + beta (axis from the vertical)",
    "alpha": "alpha (velocity from the axis)",
    "beta": "beta (velocity from the vertical)",
    "alpha_p": "alpha_p (angle of attack at the canopy)",
    "omega": "pitch rate omega",
    "theta": "pitch angle theta",
    "descent_rate": "descent rate",
    "horizontal_speed": "horizontal speed",
    "speed": "speed",
    "altitude": "altitude",
    "sink_rate": "sink rate",
    "airspeed": "airspeed",
    "drag_area": "drag area C_D S",
    "load_factor": "load factor",
    "dynamic_pressure": "dynamic pressure",
    "alpha1": "angle of attack alpha_1",
    "sideslip": "sideslip angle",
    "tether_force": "tether tension at the ground",
}


def _output_name(key: str, component: str) -> str:
    """`"omega"` -> `"pitch rate omega"`; a body's output `"bp.alpha1"` ->
    `"angle of attack alpha_1 of the braking parachute (bp)"`."""
    prefix, _, base = key.rpartition(".")
    name = OUTPUT_NAMES.get(base, base.replace("_", " "))
    if prefix:
        name = f"{name} of the {body_name(prefix + '.')}"
    if component in (key, base, ""):
        return name
    return f"{name} {component.replace(key, base)}"


def channel_display(channel: str, kind: str, component: str, unit: str):
    """How one channel component is shown.

    **Returns:** `(title, ylabel, factor)`: the panel title (the human name and the
    channel's name in the log), the y label with its unit (radians shown in degrees,
    saying so) and the factor to multiply measured and predicted values by (`-1` turns
    a position's down component into altitude).
    """
    if kind.startswith("output:"):
        name = _output_name(kind.split(":", 1)[1], component)
    else:
        name = _COMPONENT_NAMES.get(kind, {}).get(component, f"{kind} {component}")
    shown, factor = display_unit(unit)
    if kind == "position_ned" and component == "D":
        factor = -factor
    title = name if channel in (component, name) else f"{name} [{channel}]"
    ylab = axis_label(name.split(" (")[0], shown)
    if shown != unit and unit in _TO_DEG:
        ylab = axis_label(name.split(" (")[0], f"{shown}, logged in {unit}")
    return title, ylab, factor


# Quantities of interest of Monte Carlo and sensitivity studies (kitejax.analysis).
_QUANTITIES: dict[str, tuple[str, str]] = {
    "landing_x_N": ("landing point north", "m"),
    "landing_y_E": ("landing point east", "m"),
    "time_of_flight": ("time of flight", "s"),
    "descent_rate_mean": ("mean descent rate", "m/s"),
    "descent_rate_final": ("final descent rate", "m/s"),
    "load_factor_peak": ("peak load factor", "g"),
    "swing_max_deg": ("largest swing angle", "deg"),
    "swing_amplitude_deg": ("swing amplitude", "deg"),
    "tangent_force_peak": ("peak tangential force", "N"),
    "normal_force_peak": ("peak normal force", "N"),
    "t_end": ("end time", "s"),
}


# Units of a dimensionless planar system (speed v0, force pi rho r^2 v0^2, time tau).
_DIMENSIONLESS = {"m/s": "v0", "N": "pi rho r^2 v0^2", "s": "tau"}


def quantity_label(key: str, dimensional: bool = True) -> str:
    """Axis label of a quantity of interest, e.g. `"time of flight (s)"`. For a
    dimensionless planar system (`dimensional=False`) the speeds, forces and times are
    in its reference units."""
    what, unit = _QUANTITIES.get(key, (key.replace("_", " "), UNITLESS))
    if not dimensional and unit in _DIMENSIONLESS:
        unit = _DIMENSIONLESS[unit]
    return axis_label(what, unit)


_BODIES = {
    "": "main canopy",
    "bp.": "braking parachute (bp)",
    "payload.": "payload",
    "tether.": "tether",
}


def body_name(prefix: str) -> str:
    """Human name of a body of a tethered system from its output prefix."""
    return _BODIES.get(prefix, prefix.rstrip("."))


def record_title(source: str, k: int, n_records: int = 1) -> str:
    """A record's figure title: the log's file name with its folder (`"drop_3/log.csv"`)
    and the record number when a fit has several."""
    parent = os.path.basename(os.path.dirname(os.path.abspath(source))) if source else ""
    name = os.path.basename(source) if source else f"record {k}"
    name = f"{parent}/{name}" if parent else name
    return name if n_records == 1 or not source else f"{name} (record {k})"


def shade_span(ax, span, label: str | None = "held out (--validate)") -> None:
    """Shade the time span `span = (t0, t1)` on `ax` (a held-out validation span)."""
    if span is None:
        return
    ax.axvspan(float(span[0]), float(span[1]), color="C2", alpha=0.12, lw=0,
               label=label)  # fmt: skip


CONTROLS_YLABEL = axis_label("stroke", "aero-model units")
"""y label of the controls panel: the controls are in the units the aerodynamic
model's coefficients were identified in (commonly the stroke as a fraction of its
maximum, or metres)."""


def controls_panel(ax, t, delta, delta_delta, *, reel_speed=None, names=None) -> None:
    """Draw the controls against time on `ax`: `delta` (symmetric stroke: brake, or
    depower of a ground kite) and `delta_delta` (differential stroke: steering), and
    on a right-hand axis the reel-out speed when given.

    `names`: optional `(delta name, deltaDelta name)` in words (default: brake and
    steering).
    """
    n1, n2 = names or ("delta: brake (symmetric)", "deltaDelta: steering (differential)")
    t = np.asarray(t)
    ax.plot(t, np.asarray(delta), color="C0", label=n1)
    ax.plot(t, np.asarray(delta_delta), color="C3", label=n2)
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(CONTROLS_YLABEL)
    ax.set_title("controls", fontsize=9)
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    top = ax
    if reel_speed is not None:
        top = ax.twinx()  # drawn over `ax`: the legend goes on it
        top.plot(t, np.asarray(reel_speed), color="C2", ls="--", label="reel-out speed")
        top.set_ylabel(axis_label("reel-out speed", "m/s"))
        h2, l2 = top.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    top.legend(handles, labels, fontsize=7, loc="best", framealpha=0.9)


def widen_3d(ax, min_span: float = 2.0) -> None:
    """Give each axis of a 3-D path plot at least `min_span` metres (a path straight
    down would otherwise show a round-off-sized axis with an offset label)."""
    for get, set_ in ((ax.get_xlim, ax.set_xlim), (ax.get_ylim, ax.set_ylim),
                      (ax.get_zlim, ax.set_zlim)):  # fmt: skip
        lo, hi = get()
        if hi - lo < min_span:
            mid = 0.5 * (lo + hi)
            set_(mid - 0.5 * min_span, mid + 0.5 * min_span)
