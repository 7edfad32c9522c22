"""System files of kind `ground-kite`: a controlled kite with its suspended kite
control unit (KCU) on a tether to a ground winch (airborne wind energy;
docs/model/multibody.md).

A configuration of [`TetheredBodies`][]: one rigid body, the kite (the wing with its
mounted equipment and the KCU, body axes of every kitejax canopy with the origin O at
the bridle point where the KCU hangs and the tether is attached), and one link, the
tether, whose end `a` is the ground winch (a `GroundPoint` with a reel) and end `b` the
point O. So `tether_force` (the first link's tension at end `a`) is the tension at the
ground, where the log's load cell measures it. Controls: `delta` = depower,
`deltaDelta` = steering (fractions, as the Kitepower log's percentages / 100).

The KCU is a point mass at O, part of the kite's rigid body (the bridle is taken as
rigid), with its own drag at O (`KiteAero.CdA_kcu`). Why not its own body on a bridle
link: under flight loads the bridle lines carry the wing's lift (kilonewtons against
the KCU's 0.2 kN weight) and form a triangulated, nearly rigid structure, so the
KCU-wing relative swing is a small bridle deformation; a separate body would add 13
stiff states (a 22 kg point with tiny inertia) and a constraint for it. The kite as a
whole still pivots freely about the tether end at O (the tether applies no moment),
which is the swinging motion a suspended KCU gives a kite.

```toml
[system]
kind = "ground-kite"
name = "..."; g = 9.80665

[kite]                          # the wing with its mounted equipment (body axes about O)
wing_mass = 14.2                # kg
wing_cm = [-10.0, 0.0, 0.0]     # its centre of mass (m): x from the wing towards O
wing_inertia_cm = [Jxx, Jyy, Jzz, Jxy, Jxz, Jyz]   # about its own cm (kg m^2)

[kite.apparent_mass]            # about O, as canopy-payload's [apparent_mass]
[kite.aero]                     # model = "kite" (kitejax.physics._kite_aero.KiteAero)
model = "kite"
S = 19.75; L = 2.5              # reference area (m^2), moment reference length (m)
r_D = [-10.0, 0.0, 0.0]         # centre of pressure (m)
rate_damping = [m_p, m_q, m_r]  # per dimensionless rate w L / (2 V)
[kite.aero.C_L] / [kite.aero.C_D] / [kite.aero.C_z] / [kite.aero.m_x] / ... # monomials
                                # in (alpha_w, beta, delta, deltaDelta): "const", "a1",
                                # "d1", "dd1", "b1", ...

[kcu]
mass = 22.0                     # kg, a point mass at O
CdA = 0.25                      # drag area at O (m^2)

[tether]                        # as wind-kite's [tether]; model "thread" is the lumped-
model = "thread"                # mass tether, "elastic"/"rigid" also work
length = 250.0                  # unstretched length at t = 0 (m)

[ground]
position_ned = [0.0, 0.0, 0.0]  # the winch (m); named parameters tether.anchor_a[0..2]

[reel]                          # optional (default "fixed")
kind = "fixed" | "schedule" | "series"
ts = [...]; speed = [...]       # schedule: piecewise-linear speed (ReelSchedule)
ts = [...]; speed = [...]       # series (LoggedReel, smooth): or length = [...]

[atmosphere] / [wind] / [controls] / [simulate]       # as canopy-payload

[initial]                       # the kite's point O (the KCU), as canopy-payload's
position_ned = [...]; euler321_deg = [...] | seed_angles_deg = [...]
velocity_ned = [...] | v_body = [...]; omega_body = [...]
```

The tether starts straight from the winch to O, its nodes' velocities interpolated
linearly from zero at the winch to the kite's at O.
"""

from __future__ import annotations

import numpy as np

import kitejax.config._canopy_io as cio

from .._toml import TomlDoc
from ..physics._kite_aero import KITE_COEFFICIENTS, KiteAero
from ..physics._payload import compose_mass_properties, point_mass, rigid_payload
from ..physics._tether import FixedLength, LoggedReel, ReelSchedule
from ..systems._canopy import G0
from ..systems._multibody import Body, BodyPoint, GroundPoint, Link, TetheredBodies
from ._tethered_io import TetheredCase, _Nested, _simulate_options, _tether

__all__ = ["from_toml", "load_case"]

KIND = "ground-kite"
_TOP = {"system", "kite", "kcu", "tether", "ground", "reel", "atmosphere", "wind",
        "initial", "controls", "simulate", "fit"}  # fmt: skip


def _check_top(doc: TomlDoc) -> None:
    doc.check_top_level(_TOP, KIND)


def _aero(doc: TomlDoc, kcu_cda: float) -> KiteAero:
    sec = doc.section("kite.aero")
    sec.get_str("model", choices={"kite"})
    S = sec.get_float("S", positive=True)
    L = sec.get_float("L", None, positive=True)
    r_D = sec.get_floats("r_D", [0.0, 0.0, 0.0], length=3)
    damping = sec.get_floats("rate_damping", [0.0, 0.0, 0.0], length=3)
    coeffs = {k: cio._terms(sec, k) for k in KITE_COEFFICIENTS}
    sec.finish()
    return cio._wrap(sec, None, KiteAero, S, L=L, r_D=r_D, rate_damping=damping,
                     CdA_kcu=kcu_cda, **coeffs)  # fmt: skip


def _kite_body(doc: TomlDoc) -> Body:
    sec = doc.section("kite")
    m = sec.get_float("wing_mass", positive=True)
    r = sec.get_floats("wing_cm", length=3)
    icm = sec.get_floats("wing_inertia_cm", length=6)
    if any(v <= 0 for v in icm[:3]):
        raise sec.error(f"principal moments must be > 0, got {icm[:3]}",
                        "wing_inertia_cm")  # fmt: skip
    allowed = {"wing_mass", "wing_cm", "wing_inertia_cm", "apparent_mass", "aero"}
    for k in sec.keys():
        if k not in allowed:
            raise sec.error(f"unknown key '{k}' in [kite]; allowed: {sorted(allowed)}", k)
    kcu = doc.section("kcu")
    m_kcu = kcu.get_float("mass", positive=True)
    cda = kcu.get_float("CdA", 0.0, nonnegative=True)
    kcu.finish()
    body = cio._wrap(sec, "wing_inertia_cm", compose_mass_properties,
                     rigid_payload(m, r, icm), point_mass(m_kcu))  # fmt: skip
    lam = cio._apparent_mass(_Nested(doc, "kite."))
    return Body(body, lam, _aero(doc, cda), prefix="", controlled=True)


def _reel(doc: TomlDoc):
    sec = doc.section("reel", required=False)
    if not sec.present:
        return FixedLength()
    kind = sec.get_str("kind", choices={"fixed", "schedule", "series"})
    if kind == "fixed":
        sec.finish()
        return FixedLength()
    ts = sec.get_floats("ts")
    if kind == "schedule":
        speed = sec.get_floats("speed", length=len(ts))
        sec.finish()
        return cio._wrap(sec, "ts", ReelSchedule, ts, speed)
    if ("speed" in sec) == ("length" in sec):
        raise sec.error("a 'series' reel needs exactly one of 'speed' or 'length'",
                        "ts")  # fmt: skip
    mode = "speed" if "speed" in sec else "length"
    values = sec.get_floats(mode, length=len(ts))
    sec.finish()
    return cio._wrap(sec, "ts", LoggedReel, ts, values, mode=mode)


def load_case(doc) -> TetheredCase:
    """Parse a `ground-kite` system file completely (system, initial state, controls,
    simulation options).

    **Arguments:**

    - `doc`: a path or a parsed [`TomlDoc`][].

    **Returns:** a [`TetheredCase`][] (`system`, `y0`, `controls`, `t1`, ...).

    **Raises:** [`ConfigError`][] naming file:line, key and value for any unknown,
    missing, mistyped or non-physical entry.
    """
    if not isinstance(doc, TomlDoc):
        from .._toml import load_toml

        doc = load_toml(doc)
    top = doc.section("system")
    top.get_str("kind", choices={KIND})
    _check_top(doc)
    name = top.get_str("name", "ground_kite")
    g = top.get_float("g", G0, nonnegative=True)
    top.finish()
    kite = _kite_body(doc)
    tether = _tether(doc)
    ground = doc.section("ground")
    pos = ground.get_floats("position_ned", [0.0, 0.0, 0.0], length=3)
    ground.finish()
    winch = GroundPoint(pos, _reel(doc))
    tsec = doc.section("tether")
    link = cio._wrap(tsec, "model", Link, tether, winch, BodyPoint(0), prefix="tether.")
    system = cio._wrap(tsec, None, TetheredBodies, [kite], [link], cio._atmosphere(doc),
                       cio._wind(doc), g)  # fmt: skip
    ini = doc.section("initial")
    y_kite, _ = cio._state(ini)
    ini.finish()
    if not np.linalg.norm(np.asarray(y_kite[:3]) - np.asarray(pos)) > 0:
        raise ini.error("the kite must not start at the winch", "position_ned")
    y0 = system.assemble_state([y_kite])
    controls = cio._controls(doc)
    return TetheredCase(system=system, y0=y0, controls=controls, name=name, kind=KIND,
                        **_simulate_options(doc, 1e-6, 1e-8, 400_000))  # fmt: skip


def from_toml(doc: TomlDoc) -> TetheredBodies:
    """Load a `ground-kite` system file (registered in `SYSTEM_KINDS`). The whole file
    is validated; a bad file fails with a [`ConfigError`][] naming file:line, key and
    value."""
    return load_case(doc).system
