"""System files of the `point-mass-descent` kind (rocket recovery, airdrop).

```toml
[system]
kind = "point-mass-descent"
name = "prometheus"
g = 9.80665
speed_width = 0.05        # m/s, width of the descending switch (optional)
height_width = 0.5        # m, width of the deployment-altitude switch (optional)

[body]
mass = 16.91              # kg under the devices
CdS = 0.0                 # m^2, drag area before the first deployment (optional)

[phases.drogue]           # one table per phase, in the order they open
CdS = 0.467               # m^2, total effective drag area in this phase
trigger = "apogee"        # "apogee" | "altitude" | "time" | "log"
delay = 0.0               # apogee: s after apogee (optional, default 0)
t_fill = 1.0              # s, inflation time (optional, default 0.5)
exclude = 5.0             # s after the change left out of a fit (optional)

[phases.main]
CdS = 5.78
trigger = "altitude"
altitude = 300.0          # m above ground, while descending
# trigger = "time":  time = 150.0  (s)
# trigger = "log":   label = "main" (the log's phase column, default: the name) and
#                    an optional time = ... (s) used when simulating without a log

[atmosphere]              # as canopy-payload: model = "isa" (h_ground_msl, ...) or
                          # "constant" (rho); default constant 1.225
[wind]                    # as canopy-payload (constant, power-law, log, table)

[initial]                 # optional (simulate, make-drop); a fit starts from the log
altitude = 3800.0         # m above ground (or position_ned = [x, y, z_D])
velocity_ned = [0.0, 0.0, 0.0]   # m/s (or sink_rate = ...)
t0 = 28.5                 # s (default 0)
time_since_apogee = 0.0   # s, the apogee clock at t0 (default 0)

[simulate]
t1 = 400.0; n_save = 801; rtol = 1e-8; atol = 1e-10; max_steps = 100000
```

Every key is checked; errors name file:line, key and value. The `[fit]` table is read by
`kitejax fit` (`kitejax.cli._fit`).
"""

from __future__ import annotations

import math

import numpy as np

from .._toml import ConfigError, Section, TomlDoc
from ..systems._descent import TRIGGERS, DescentPhase, PointMassDescent
from ._canopy_io import _atmosphere, _wind, _wrap

__all__ = ["DescentCase", "from_toml", "load_case"]

KIND = "point-mass-descent"
_TOP = {"system", "body", "phases", "atmosphere", "wind", "initial", "simulate", "fit",
        "montecarlo", "sensitivity"}  # fmt: skip
_G0 = 9.80665


def _check_top(doc: TomlDoc) -> None:
    doc.check_top_level(_TOP, KIND)


def _phase(doc: TomlDoc, name: str) -> DescentPhase:
    sec = doc.section(f"phases.{name}")
    if not isinstance(doc.data["phases"][name], dict):
        raise doc.error(f"phase '{name}' must be a table [phases.{name}]", "phases", name)
    cds = sec.get_float("CdS", nonnegative=True)
    trigger = sec.get_str("trigger", choices=set(TRIGGERS))
    key = TRIGGERS[trigger]
    for other in sorted(set(TRIGGERS.values()) - {key}):
        if other in sec:
            raise sec.error(f"'{other}' does not apply to trigger '{trigger}' (it takes "
                            f"'{key}')", other)  # fmt: skip
    if trigger == "log":
        at = sec.get_float("time", math.nan)
    elif trigger == "apogee":
        at = sec.get_float("delay", 0.0, nonnegative=True)
    elif trigger == "altitude":
        at = sec.get_float("altitude", positive=True)
    else:
        at = sec.get_float("time")
    label = sec.get_str("label", None)
    if label is not None and trigger != "log":
        raise sec.error("'label' applies to trigger 'log' only", "label")
    t_fill = sec.get_float("t_fill", 0.5, positive=True)
    exclude = sec.get_float("exclude", 0.0, nonnegative=True)
    sec.finish()
    return _wrap(sec, None, DescentPhase, name, cds, trigger, at, t_fill, label=label,
                 exclude=exclude)  # fmt: skip


def _phases(doc: TomlDoc) -> list[DescentPhase]:
    root = doc.section("phases")
    names = root.keys()
    if not names:
        raise root.error("define at least one phase: [phases.<name>] with CdS, trigger")
    return [_phase(doc, n) for n in names]


def _initial(ini: Section, system: PointMassDescent):
    if "altitude" in ini and "position_ned" in ini:
        raise ini.error("give altitude or position_ned, not both", "position_ned")
    if "position_ned" in ini:
        pos = ini.get_floats("position_ned", length=3)
    else:
        pos = [0.0, 0.0, -ini.get_float("altitude", positive=True)]
    if not pos[2] < 0:
        raise ini.error(f"the start must be above the ground (z_D < 0), got {pos[2]!r}",
                        "position_ned")  # fmt: skip
    if "velocity_ned" in ini and "sink_rate" in ini:
        raise ini.error("give velocity_ned or sink_rate, not both", "sink_rate")
    if "sink_rate" in ini:
        vel = [0.0, 0.0, ini.get_float("sink_rate")]
    else:
        vel = ini.get_floats("velocity_ned", [0.0, 0.0, 0.0], length=3)
    t0 = ini.get_float("t0", 0.0)
    apo = ini.get_float("time_since_apogee", None, nonnegative=True)
    ini.finish()
    for p in system.phases:
        if p.trigger == "log" and not np.isfinite(float(p.at)):
            raise ini.doc.error(
                f"phase '{p.name}' takes its time from a log's phase column; give "
                f"time = ... (s) to simulate it without a log",
                f"phases.{p.name}",
            )
    _check_above_apogee(ini, system, -pos[2], vel[2])
    y0 = system.initial_state(pos, velocity_ned=vel, t0=t0, time_since_apogee=apo)
    return y0, t0


def _check_above_apogee(ini: Section, system: PointMassDescent, h, v_down) -> None:
    """A start at apogee (sink rate under 1 m/s) below an altitude trigger: that phase
    would open at apogee, with or before the phases listed ahead of it."""
    if not abs(v_down) < 1.0:
        return
    for p in system.phases:
        if p.trigger == "altitude" and float(p.at) >= h:
            raise ini.doc.error(
                f"phase '{p.name}': deployment altitude {float(p.at):g} m is at or above "
                f"the start at apogee ({h:g} m above ground), so '{p.name}' would open "
                "at apogee: check its altitude (m above ground) and the start",
                f"phases.{p.name}",
                "altitude",
            )


class DescentCase:
    """Everything a descent system file defines: `system`, `y0` (None without an
    `[initial]` table), `t0`, `t1`, `n_save`, `rtol`, `atol`, `max_steps`, `name`."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def load_case(doc) -> DescentCase:
    """Parse a `point-mass-descent` system file completely.

    **Arguments:**

    - `doc`: a path or a parsed [`TomlDoc`][].

    **Returns:** a [`DescentCase`][].

    **Raises:** [`ConfigError`][] naming file:line, key and value.
    """
    if not isinstance(doc, TomlDoc):
        from .._toml import load_toml

        doc = load_toml(doc)
    _check_top(doc)
    top = doc.section("system")
    top.get_str("kind", choices={KIND})
    name = top.get_str("name", "descent")
    g = top.get_float("g", _G0, nonnegative=True)
    widths = dict(
        speed_width=top.get_float("speed_width", 0.05, positive=True),
        height_width=top.get_float("height_width", 0.5, positive=True),
    )
    top.finish()
    body = doc.section("body")
    mass = body.get_float("mass", positive=True)
    body_cds = body.get_float("CdS", 0.0, nonnegative=True)
    body.finish()
    phases = _phases(doc)
    system = _wrap(doc.section("phases"), None, PointMassDescent, mass, phases, body_cds,
                   _atmosphere(doc), _wind(doc), g, **widths)  # fmt: skip
    ini = doc.section("initial", required=False)
    y0, t0 = _initial(ini, system) if ini.present else (None, 0.0)
    sim = doc.section("simulate", required=False)
    opts = dict(
        t1=sim.get_float("t1", None),
        n_save=sim.get_int("n_save", 801, minimum=2),
        rtol=sim.get_float("rtol", 1e-8, positive=True),
        atol=sim.get_float("atol", 1e-10, positive=True),
        max_steps=sim.get_int("max_steps", 100_000, minimum=1),
    )
    if opts["t1"] is not None and not opts["t1"] > t0:
        raise sim.error(f"t1 must be > the start time t0 = {t0}, got {opts['t1']}", "t1")
    sim.finish()
    return DescentCase(system=system, y0=y0, t0=t0, name=name, kind=KIND, **opts)


def scenario(system, doc: TomlDoc):
    """`(y0, t0, t1, controls)` of the file's `[initial]` (for make-drop, fit)."""
    case = load_case(doc)
    if case.y0 is None:
        raise ConfigError(f"{doc.path}: no [initial] table (start altitude, velocity)")
    t1 = case.t1 if case.t1 is not None else case.t0 + 3600.0
    return case.y0, case.t0, t1, None


def from_toml(doc: TomlDoc) -> PointMassDescent:
    """Load a `point-mass-descent` system file (registered in `SYSTEM_KINDS`); the
    whole file is validated."""
    return load_case(doc).system
