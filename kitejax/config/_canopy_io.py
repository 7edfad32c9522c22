"""System files of kind `canopy-payload` (a 6-DOF canopy with payload).

Tables (all keys checked; unknown keys and tables are errors naming file:line; a
top-level `[fit]` table is reserved for the identification module and skipped, as are
`[montecarlo]` and `[sensitivity]`, read by `kitejax.config._montecarlo`):

```toml
[system]
kind = "canopy-payload"
name = "..."                 # optional, used for output folders
g = 9.80665                  # optional

[canopy]                     # canopy (fabric, lines) alone, about the koush, body axes
mass = 6.0                   # kg
r_c = [-4.5, 0.0, 0.0]       # m (x from the canopy towards the koush)
inertia = [Jxx, Jyy, Jzz, Jxy, Jxz, Jyz]   # kg m^2 about the koush; products of
                                           # inertia J_xy = integral x y dm

[payload]                    # optional
kind = "point" | "rigid"
mass = 100.0
position = [0.4, 0.0, 0.0]   # its centre of mass (m, body axes)
inertia_cm = [...]           # rigid only: about its own centre of mass

[apparent_mass]
preset = "one-plane" | "two-plane" | "axisymmetric" | "general" | "none"
lambda_11 = ...              # entries allowed by the preset (axisymmetric: lambda_11,
                             # lambda_22, lambda_26, lambda_44, lambda_55)

[aero]
model = "seed" | "polynomial" | "axisymmetric"
S = 30.0                     # m^2
L = 6.18                     # optional (default: nominal diameter sqrt(4 S / pi))
l_D = 5.8                    # seed: koush -> centre of pressure (m); others: r_D = [...]
beta = "smooth" | "seed"     # seed and polynomial
C_z0 = 0.4                   # seed: C_z = (C_z0 + C_z1 alpha1)(beta + deltaDelta)
C_z1 = 0.0
C_T = [...]; C_N = [...]; C_m = [...]     # axisymmetric
[aero.C_x]                   # seed/polynomial: monomial name -> weight ("a1d2" =
const = 1.66                 # alpha delta^2, see kitejax._aero); seed: only the
a1 = -1.0                    # the paper's monomials (a0..3 x d0..3 and b2 for C_x,
                             # a0..4 x d0..4 for C_y)
[aero.C_y] / [aero.C_z] (polynomial) / [aero.m_x] / [aero.m_y] / [aero.m_z]

[atmosphere]
model = "constant" | "isa"
rho = 1.225                  # constant
h_ground_msl = 0.0           # isa (also T0, p0, lapse)

[wind]                       # optional (default none)
model = "none" | "constant" | "power-law" | "log" | "table"
speed = 5.0; direction_deg = 270.0                 # constant (FROM direction)
speed_ref, h_ref, exponent | z0, direction_deg     # power-law | log
heights = [...]; speeds = [...]; directions_deg = [...]   # table

[initial]
position_ned = [0.0, 0.0, -1000.0]
seed_angles_deg = [theta, gamma, phi]   # or euler321_deg = [yaw, pitch, roll]
v_body = [u, v, w]                      # or velocity_ned = [...]
omega_body = [p, q, r]                  # rad/s

[controls]                   # optional (default none)
kind = "none" | "constant" | "schedule"
delta = 0.0; delta_delta = 0.0            # constant
ts = [...]; delta = [...]; delta_delta = [...]; interpolation = "linear"|"previous"

[simulate]                   # optional
t1 = 120.0; n_save = 601; rtol = 1e-8; atol = 1e-10; max_steps = 100000

[trim]                       # optional: the trim/stability guess
position_ned, seed_angles_deg, v_body, omega_body (as in [initial]; default: [initial])
delta = 0.0; delta_delta = 0.0            # constant controls of the trim
```
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._toml import Section, TomlDoc
from ..physics._aero import (
    AxisymmetricAero,
    PolynomialAero,
    parse_monomial,
    seed_main_canopy_aero,
)
from ..physics._atmosphere import ISA, ConstantDensity
from ..physics._bodies import LAMBDA_NAMES, ApparentMass, MassProperties
from ..physics._controls import ConstantControl, ControlSchedule
from ..physics._payload import compose_mass_properties, point_mass, rigid_payload
from ..physics._wind import ConstantWind, LogWind, NoWind, PowerLawWind, TabulatedWind
from ..systems._canopy import G0, CanopyPayload, canopy_initial_state

__all__ = ["CanopyCase", "from_toml", "load_case"]

_TOP = {"system", "canopy", "payload", "apparent_mass", "aero", "atmosphere", "wind",
        "initial", "controls", "simulate", "trim", "fit",
        "montecarlo", "sensitivity"}  # fmt: skip


def _wrap(sec: Section, key: str | None, fn, *args, **kwargs):
    """Call a constructor, turning its ValueError into a ConfigError at `key`."""
    try:
        return fn(*args, **kwargs)
    except ValueError as e:
        if e.__class__.__name__ == "ConfigError":
            raise
        raise sec.error(str(e), key) from None


def _check_top(doc: TomlDoc) -> None:
    doc.check_top_level(_TOP, "canopy-payload")


def _mass_properties(doc: TomlDoc):
    sec = doc.section("canopy")
    mass = sec.get_float("mass", positive=True)
    r_c = sec.get_floats("r_c", length=3)
    inertia = sec.get_floats("inertia", length=6)
    sec.finish()
    canopy = _wrap(sec, "inertia", MassProperties, mass, r_c, inertia)
    parts = [canopy]
    pay = doc.section("payload", required=False)
    if pay.present:
        kind = pay.get_str("kind", choices={"point", "rigid"})
        pm = pay.get_float("mass", positive=True)
        pos = pay.get_floats("position", [0.0, 0.0, 0.0], length=3)
        if kind == "rigid":
            icm = pay.get_floats("inertia_cm", length=6)
            if any(v <= 0 for v in icm[:3]):
                raise pay.error(f"principal moments must be > 0, got {icm[:3]}",
                                "inertia_cm")  # fmt: skip
            parts.append(rigid_payload(pm, pos, icm))
        else:
            parts.append(point_mass(pm, pos))
        pay.finish()
    return _wrap(sec, None, compose_mass_properties, *parts)


def _apparent_mass(doc: TomlDoc) -> ApparentMass:
    sec = doc.section("apparent_mass")
    preset = sec.get_str(
        "preset", choices={"one-plane", "two-plane", "axisymmetric", "general", "none"}
    )
    entries = {}
    for k in list(sec.keys()):
        if k == "preset":
            continue
        if k not in LAMBDA_NAMES:
            raise sec.error(
                f"unknown key '{k}': apparent-mass entries are lambda_ij with "
                f"1 <= i <= j <= 6",
                k,
            )
        entries[k] = sec.get_float(k)
    sec.finish()
    if preset == "none":
        if entries:
            k = next(iter(entries))
            raise sec.error("preset 'none' takes no entries", k)
        return ApparentMass.zeros()
    if preset == "axisymmetric":
        allowed = {"lambda_11", "lambda_22", "lambda_26", "lambda_44", "lambda_55"}
        bad = [k for k in entries if k not in allowed]
        if bad:
            raise sec.error(
                f"{bad[0]} is set by symmetry in the axisymmetric preset (give "
                f"{sorted(allowed)})",
                bad[0],
            )
        for req in ("lambda_11", "lambda_22", "lambda_55"):
            if req not in entries:
                raise sec.error(f"missing required key '{req}' for the axisymmetric "
                                f"preset")  # fmt: skip
        return ApparentMass.axisymmetric(**entries)
    fn = {"one-plane": ApparentMass.one_plane, "two-plane": ApparentMass.two_plane,
          "general": ApparentMass.from_entries}[preset]  # fmt: skip
    key = next(iter(entries), None)
    return _wrap(sec, key, fn, **entries)


def _terms(sec: Section, key: str) -> dict[str, float] | None:
    if key not in sec:
        return None
    sub = sec.sub(key)
    out = {}
    for name in sub.keys():
        try:
            parse_monomial(name)
        except ValueError as e:
            raise sub.error(str(e), name) from None
        out[name] = sub.get_float(name)
    sub.finish()
    return out


def _aero(doc: TomlDoc):
    sec = doc.section("aero")
    model = sec.get_str("model", choices={"seed", "polynomial", "axisymmetric"})
    S = sec.get_float("S", positive=True)
    L = sec.get_float("L", None, positive=True)
    if model == "seed":
        l_D = sec.get_float("l_D", nonnegative=True)
        beta = sec.get_str("beta", "smooth", choices={"seed", "smooth"})
        Cx, Cy = np.zeros((4, 4)), np.zeros((5, 5))
        C_x4 = 0.0
        for key, arr, n in (("C_x", Cx, 4), ("C_y", Cy, 5)):
            terms = _terms(sec, key) or {}
            for name, w in terms.items():
                i, j, k, l_ = parse_monomial(name)
                if key == "C_x" and (i, j, k, l_) == (0, 2, 0, 0):
                    C_x4 = w
                elif j == 0 and l_ == 0 and i < n and k < n:
                    arr[i, k] = w
                else:
                    raise doc.error(
                        f"monomial '{name}' is not in the wind-kite paper's {key} "
                        f"structure (alpha powers 0..{n - 1} times delta powers "
                        f"0..{n - 1}"
                        + (", plus b2" if key == "C_x" else "")
                        + '); use model = "polynomial" for other terms',
                        f"aero.{key}",
                        name,
                    )
        C_z0 = sec.get_float("C_z0", 0.0)
        C_z1 = sec.get_float("C_z1", 0.0)
        moments = {k: _terms(sec, k) for k in ("m_x", "m_y", "m_z")}
        sec.finish()
        return _wrap(sec, None, seed_main_canopy_aero, S, L=L, l_D=l_D, C_x=Cx,
                     C_x4=C_x4, C_y=Cy, C_z0=C_z0, C_z1=C_z1, beta=beta,
                     **moments)  # fmt: skip
    r_D = sec.get_floats("r_D", [0.0, 0.0, 0.0], length=3)
    if model == "polynomial":
        beta = sec.get_str("beta", "smooth", choices={"seed", "smooth"})
        coeffs = {k: _terms(sec, k) for k in ("C_x", "C_y", "C_z", "m_x", "m_y", "m_z")}
        sec.finish()
        return _wrap(sec, None, PolynomialAero, S, L=L, r_D=r_D, beta=beta, **coeffs)
    C_T = sec.get_floats("C_T")
    C_N = sec.get_floats("C_N", [])
    C_m = sec.get_floats("C_m", [])
    if not C_T:
        raise sec.error("C_T needs at least the constant term", "C_T")
    sec.finish()
    return _wrap(sec, None, AxisymmetricAero, S, C_T, C_N, C_m, L=L, r_D=r_D)


def _atmosphere(doc: TomlDoc):
    sec = doc.section("atmosphere", required=False)
    if not sec.present:
        return ConstantDensity(1.225)
    model = sec.get_str("model", choices={"constant", "isa"})
    if model == "constant":
        rho = sec.get_float("rho", 1.225, positive=True)
        sec.finish()
        return ConstantDensity(rho)
    kw = dict(
        h_ground_msl=sec.get_float("h_ground_msl", 0.0),
        T0=sec.get_float("T0", 288.15, positive=True),
        p0=sec.get_float("p0", 101325.0, positive=True),
        lapse=sec.get_float("lapse", 0.0065, positive=True),
    )
    sec.finish()
    return _wrap(sec, None, ISA, **kw)


def _wind(doc: TomlDoc):
    sec = doc.section("wind", required=False)
    if not sec.present:
        return NoWind()
    model = sec.get_str(
        "model", choices={"none", "constant", "power-law", "log", "table"}
    )
    if model == "none":
        sec.finish()
        return NoWind()
    from ._wind_io import cartesian_wind, is_cartesian

    if is_cartesian(sec, model):
        return cartesian_wind(sec, model, _wrap)
    if model == "constant":
        w = (
            sec.get_float("speed", nonnegative=True),
            sec.get_float("direction_deg", 0.0),
        )
        sec.finish()
        return _wrap(sec, None, ConstantWind, *w)
    if model == "power-law":
        kw = dict(speed_ref=sec.get_float("speed_ref", nonnegative=True),
                  h_ref=sec.get_float("h_ref", 10.0, positive=True),
                  exponent=sec.get_float("exponent", 1.0 / 7.0, positive=True),
                  direction_deg=sec.get_float("direction_deg", 0.0))  # fmt: skip
        sec.finish()
        return _wrap(sec, None, PowerLawWind, **kw)
    if model == "log":
        kw = dict(speed_ref=sec.get_float("speed_ref", nonnegative=True),
                  h_ref=sec.get_float("h_ref", 10.0, positive=True),
                  z0=sec.get_float("z0", 0.03, positive=True),
                  direction_deg=sec.get_float("direction_deg", 0.0))  # fmt: skip
        sec.finish()
        return _wrap(sec, None, LogWind, **kw)
    heights = sec.get_floats("heights")
    speeds = sec.get_floats("speeds", length=len(heights))
    dirs = sec.get_floats("directions_deg", length=len(heights))
    sec.finish()
    return _wrap(sec, "heights", TabulatedWind, heights, speeds, dirs)


def _state(sec: Section, defaults: dict | None = None):
    d = defaults or {}
    pos = sec.get_floats("position_ned", d.get("position_ned", _MISSING_POS), length=3)
    if pos is _MISSING_POS:
        raise sec.error("missing required key 'position_ned'")
    if pos[2] >= 0:
        raise sec.error(f"the koush must start above the ground (z_D < 0), got "
                        f"{pos[2]!r}", "position_ned")  # fmt: skip
    has_seed, has_eul = "seed_angles_deg" in sec, "euler321_deg" in sec
    if has_seed and has_eul:
        raise sec.error("give seed_angles_deg or euler321_deg, not both", "euler321_deg")
    kw: dict[str, Any] = {}
    if has_eul:
        kw["euler321"] = np.deg2rad(sec.get_floats("euler321_deg", length=3))
    elif has_seed:
        kw["seed_angles"] = np.deg2rad(sec.get_floats("seed_angles_deg", length=3))
    elif "seed_angles" in d:
        kw["seed_angles"] = d["seed_angles"]
    elif "euler321" in d:
        kw["euler321"] = d["euler321"]
    else:
        kw["seed_angles"] = np.zeros(3)
    if "v_body" in sec and "velocity_ned" in sec:
        raise sec.error("give v_body or velocity_ned, not both", "velocity_ned")
    if "velocity_ned" in sec:
        kw["velocity_ned"] = sec.get_floats("velocity_ned", length=3)
    elif "v_body" not in sec and "velocity_ned" in d:
        kw["velocity_ned"] = d["velocity_ned"]
    else:
        kw["v_body"] = sec.get_floats(
            "v_body", d.get("v_body", [0.0, 0.0, 0.0]), length=3
        )
    kw["omega_body"] = sec.get_floats("omega_body", d.get("omega_body", [0.0, 0.0, 0.0]),
                                      length=3)  # fmt: skip
    return canopy_initial_state(pos, **kw), dict(position_ned=pos, **kw)


_MISSING_POS: Any = object()


def _controls(doc: TomlDoc, name="controls"):
    sec = doc.section(name, required=False)
    if not sec.present:
        return None
    kind = sec.get_str("kind", choices={"none", "constant", "schedule"})
    if kind == "none":
        sec.finish()
        return None
    if kind == "constant":
        c = (sec.get_float("delta", 0.0), sec.get_float("delta_delta", 0.0))
        sec.finish()
        return ConstantControl(*c)
    ts = sec.get_floats("ts")
    delta = sec.get_floats("delta", length=len(ts))
    dd = sec.get_floats("delta_delta", [0.0] * len(ts), length=len(ts))
    interp = sec.get_str("interpolation", "linear", choices={"linear", "previous"})
    sec.finish()
    return _wrap(sec, "ts", ControlSchedule, ts, delta, dd, interp)


class CanopyCase:
    """Everything a canopy-payload system file defines besides the system.

    - `system`: the [`CanopyPayload`][].
    - `y0`: initial state from `[initial]`; `controls`: from `[controls]` (or None).
    - `t1`, `n_save`, `rtol`, `atol`, `max_steps`: from `[simulate]`.
    - `trim_guess`: state guess for trim/stability; `trim_controls`: constant
      controls of the trim.
    - `name`: the system's name.
    """

    def __init__(self, **kw):
        self.__dict__.update(kw)


def load_case(doc: TomlDoc) -> CanopyCase:
    """Parse a canopy-payload system file completely (system, initial state, controls,
    simulation options, trim guess)."""
    _check_top(doc)
    top = doc.section("system")
    top.get_str("kind", choices={"canopy-payload"})
    name = top.get_str("name", "canopy_payload")
    g = top.get_float("g", G0, nonnegative=True)
    top.finish()
    body = _mass_properties(doc)
    lam = _apparent_mass(doc)
    aero = _aero(doc)
    atmosphere = _atmosphere(doc)
    wind = _wind(doc)
    am_sec = doc.section("apparent_mass")
    system = _wrap(am_sec, None, CanopyPayload, body, lam, aero, atmosphere, wind, g)
    ini = doc.section("initial")
    y0, ini_kw = _state(ini)
    ini.finish()
    controls = _controls(doc)
    sim = doc.section("simulate", required=False)
    t1 = sim.get_float("t1", 120.0, positive=True)
    n_save = sim.get_int("n_save", 601, minimum=2)
    rtol = sim.get_float("rtol", 1e-8, positive=True)
    atol = sim.get_float("atol", 1e-10, positive=True)
    max_steps = sim.get_int("max_steps", 100_000, minimum=1)
    sim.finish()
    tr = doc.section("trim", required=False)
    trim_delta = tr.get_float("delta", 0.0)
    trim_dd = tr.get_float("delta_delta", 0.0)
    d = dict(ini_kw)
    d["position_ned"] = list(ini_kw["position_ned"])
    guess, _ = _state(tr, d) if tr.present else (y0, None)
    tr.finish()
    return CanopyCase(
        system=system, y0=y0, controls=controls, t1=t1, n_save=n_save, rtol=rtol,
        atol=atol, max_steps=max_steps, trim_guess=guess,
        trim_controls=ConstantControl(trim_delta, trim_dd), name=name,
    )  # fmt: skip


def from_toml(doc: TomlDoc) -> CanopyPayload:
    """Load a `canopy-payload` system file (registered as
    `"kitejax.config._canopy_io:from_toml"`).

    **Arguments:**

    - `doc`: the parsed file ([`TomlDoc`][]).

    **Returns:** the [`CanopyPayload`][] system. The whole file is validated
    (including `[initial]`, `[controls]`, `[simulate]` and `[trim]`), so a bad file
    fails here with a [`ConfigError`][] naming file:line, key and value.
    """
    return load_case(doc).system
