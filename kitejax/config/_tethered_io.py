"""System files of the tethered kinds: `wind-kite`, `canopy-riser-payload`.

Both are configurations of [`TetheredBodies`][].

**Inertia: which point each table is about** (`docs/model/inertia-convention.md`).
Every body's dynamics are written about its koush O (the reference point of its
state), so each body's inertia ends up about O; the tables give it as follows:

- `[main.canopy] inertia = [J_xx, J_yy, J_zz, J_xy, J_xz, J_yz]`: about the **koush**
  O of the main canopy (body axes), with the centre of mass at `r_c`; used as given.
- `[main.payload] inertia_cm` and `[payload] inertia_cm`: about the payload's own
  **centre of mass**, moved to O by the parallel-axis theorem
  `J_O = J_cm + m [y^2 + z^2, x^2 + z^2, x^2 + y^2, x y, x z, y z]` (the last three
  are products of inertia `integral x y dm`, so they shift by `+ m x y`).
- `[brake] J_x_cm`, `J_3_cm` (or `J_x`, `J_3`): the braking parachute's axial and
  transverse moments about its **centre of mass** on its axis at `(-l_3, 0, 0)`,
  moved to its koush the same way (`J_xx = J_x`, `J_yy = J_zz = J_3 + m l_3^2`).

The main canopy's tables are those of the `canopy-payload` kind under `main.`
(`[main.canopy]`, `[main.payload]`, `[main.apparent_mass]`, `[main.aero]`, validated
by the same code), its parameter
names have no prefix; `[atmosphere]`, `[wind]`, `[controls]`, `[simulate]` are as for
`canopy-payload`. Every key is checked; errors name file:line, key and value.

```toml
[system]
kind = "wind-kite"              # or "canopy-riser-payload"
name = "..."; g = 9.80665

[main.canopy] / [main.payload] / [main.apparent_mass] / [main.aero]   # as canopy-payload
                                # [main.canopy] inertia: about the KOUSH O
                                # [main.payload] inertia_cm: about the payload's cm

[brake]                         # wind-kite: the braking parachute (axisymmetric)
mass = 2.0                      # kg
l_3 = 1.5                       # koush -> centre of mass = centre of pressure (m)
J_x_cm = 0.2; J_3_cm = 1.0      # axial and transverse inertia about its CENTRE OF
                                # MASS (kg m^2); `J_x`, `J_3` are the same keys
[brake.apparent_mass]           # about its koush: preset "axisymmetric" | "none" | ...
[brake.aero]                    # model "axisymmetric": S, C_T = [...], C_N, C_m
                                # (centre of pressure forced to (-l_3, 0, 0))

[payload]                       # canopy-riser-payload: the payload body
mass = 100.0; inertia_cm = [Jxx, Jyy, Jzz, Jxy, Jxz, Jyz]
l_cm = 0.4                      # riser attachment -> payload cm along its axis (m)
S = 0.5; C_D = 1.0              # drag area of the payload

[tether]                        # the tether (wind-kite) or riser (canopy-riser-payload)
model = "rigid" | "elastic" | "thread"
length = 30.0                   # unstretched (m)
EA = 2e5; c_d = 200.0           # elastic, thread (N; N s)
m_T0 = 0.05; d = 0.006; C_N = 1.1; C_f = 0.01; n_segments = 10   # thread
tension_width = 0.1             # width of the taut gate and softplus (N), elastic, thread
baumgarte_omega = 20.0          # rigid

[initial]                       # the main canopy as in canopy-payload, plus
direction_ned = [0, 0, 1]       # unit direction main koush -> other end (default down)
other_seed_angles_deg = [0, 0, 0]   # attitude of the second body (default: a trailing
                                    # brake's x axis at the main koush, a payload's
                                    # along direction_ned)
other_velocity_ned = [0, 19, 5]     # the second body's koush velocity (m/s, NED; or
                                    # other_v_body in its body axes); default: the main
                                    # koush's velocity
other_omega_body = [0, 0, 0]        # its angular velocity (rad/s, its body axes)
```
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import kitejax.config._canopy_io as cio

from .._toml import ConfigError, TomlDoc
from ..physics._aero import AxisymmetricAero
from ..physics._bodies import ApparentMass, MassProperties
from ..physics._frames import quat_to_dcm
from ..physics._payload import shift_inertia_to_point
from ..physics._tether import ElasticLink, LumpedThread, RigidLink
from ..systems._canopy import G0, canopy_initial_state
from ..systems._multibody import Body, BodyPoint, Link, TetheredBodies, euler321_along

__all__ = ["TetheredCase", "from_toml", "load_case"]

KINDS = ("wind-kite", "canopy-riser-payload")
_TOP = {
    "wind-kite": {"system", "main", "brake", "tether", "atmosphere", "wind", "initial",
                  "controls", "simulate", "fit"},
    "canopy-riser-payload": {"system", "main", "payload", "tether", "atmosphere", "wind",
                             "initial", "controls", "simulate", "fit"},
}  # fmt: skip


class _Nested:
    """A view of a TomlDoc whose tables live under `prefix` (`"main."`), so that the
    canopy-payload table readers validate `[main.canopy]` etc. with the right names."""

    def __init__(self, doc: TomlDoc, prefix: str):
        self._doc, self._prefix = doc, prefix

    def section(self, name, *, required=True):
        return self._doc.section(self._prefix + name, required=required)

    def error(self, message, table=None, key=None):
        return self._doc.error(
            message, None if table is None else self._prefix + table, key
        )


def _check_top(doc: TomlDoc, kind: str) -> None:
    doc.check_top_level(_TOP[kind], kind)
    main = doc.section("main")
    for k in main.keys():
        if k not in {"canopy", "payload", "apparent_mass", "aero"}:
            raise doc.error(f"unknown table [main.{k}]; allowed: canopy, payload, "
                            "apparent_mass, aero", f"main.{k}")  # fmt: skip


def _main_body(doc: TomlDoc) -> Body:
    view = _Nested(doc, "main.")
    body = cio._mass_properties(view)
    lam = cio._apparent_mass(view)
    aero = cio._aero(view)
    return Body(body, lam, aero, prefix="", controlled=True)


def _about_cm(sec, name: str) -> float:
    """A brake moment of inertia about its centre of mass: key `<name>_cm`, or its
    shorter spelling `<name>` (the same quantity; one of the two, not both)."""
    if name in sec and name + "_cm" in sec:
        raise sec.error(f"give '{name}_cm' or '{name}' (the same moment about the "
                        f"centre of mass), not both", name + "_cm")  # fmt: skip
    key = name + "_cm" if name + "_cm" in sec else name
    return sec.get_float(key, positive=True)


def _brake_body(doc: TomlDoc) -> Body:
    sec = doc.section("brake")
    m = sec.get_float("mass", positive=True)
    l3 = sec.get_float("l_3", nonnegative=True)
    jx = _about_cm(sec, "J_x")
    j3 = _about_cm(sec, "J_3")
    for k in list(sec.keys()):
        if k not in {"mass", "l_3", "J_x", "J_3", "J_x_cm", "J_3_cm", "apparent_mass",
                     "aero"}:  # fmt: skip
            raise sec.error(f"unknown key '{k}' in [brake]", k)
    r_c = jnp.array([-l3, 0.0, 0.0])
    inertia = shift_inertia_to_point(m, jnp.array([jx, j3, j3, 0.0, 0.0, 0.0]), r_c)
    body = cio._wrap(sec, "mass", MassProperties, m, r_c, inertia)
    view = _Nested(doc, "brake.")
    lam = cio._apparent_mass(view)
    asec = doc.section("brake.aero")
    model = asec.get_str("model", choices={"axisymmetric"})
    del model
    S = asec.get_float("S", positive=True)
    L = asec.get_float("L", None, positive=True)
    C_T = asec.get_floats("C_T")
    C_N = asec.get_floats("C_N", [])
    C_m = asec.get_floats("C_m", [])
    if not C_T:
        raise asec.error("C_T needs at least the constant term", "C_T")
    asec.finish()
    aero = cio._wrap(asec, None, AxisymmetricAero, S, C_T, C_N, C_m, L=L,
                     r_D=[-l3, 0.0, 0.0])  # fmt: skip
    return Body(body, lam, aero, prefix="bp.", controlled=False)


def _payload_body(doc: TomlDoc) -> tuple[Body, float]:
    sec = doc.section("payload")
    m = sec.get_float("mass", positive=True)
    icm = sec.get_floats("inertia_cm", length=6)
    if any(v <= 0 for v in icm[:3]):
        raise sec.error(f"principal moments must be > 0, got {icm[:3]}", "inertia_cm")
    l_cm = sec.get_float("l_cm", 0.0, nonnegative=True)
    S = sec.get_float("S", positive=True)
    C_D = sec.get_float("C_D", nonnegative=True)
    sec.finish()
    r_c = jnp.array([l_cm, 0.0, 0.0])
    inertia = shift_inertia_to_point(m, jnp.asarray(icm), r_c)
    body = cio._wrap(sec, "inertia_cm", MassProperties, m, r_c, inertia)
    aero = AxisymmetricAero.plain_drag(S, C_D, r_D=[l_cm, 0.0, 0.0])
    return Body(
        body, ApparentMass.zeros(), aero, prefix="payload.", controlled=False
    ), l_cm


def _tether(doc: TomlDoc):
    """The tether. Every key is validated whatever the model, and the model uses the
    ones it needs (so one line switches between rigid, elastic and thread)."""
    sec = doc.section("tether")
    model = sec.get_str("model", choices={"rigid", "elastic", "thread"})
    L = sec.get_float("length", positive=True)
    need = {"elastic": {"EA"}, "thread": {"EA", "m_T0"}}.get(model, set())
    for key in sorted(need):
        if key not in sec:
            raise sec.error(f"missing required key '{key}' for model '{model}'")
    EA = sec.get_float("EA", 1.0, positive=True)
    c_d = sec.get_float("c_d", 0.0, nonnegative=True)
    width = sec.get_float("tension_width", 0.1, positive=True)
    w = sec.get_float("baumgarte_omega", 20.0, positive=True)
    m_T0 = sec.get_float("m_T0", 1.0, positive=True)
    d = sec.get_float("d", 0.0, nonnegative=True)
    C_N = sec.get_float("C_N", 0.0, nonnegative=True)
    C_f = sec.get_float("C_f", 0.0, nonnegative=True)
    n = sec.get_int("n_segments", 10, minimum=1)
    sec.finish()
    if model == "rigid":
        return cio._wrap(sec, None, RigidLink, L, baumgarte_omega=w)
    if model == "elastic":
        return cio._wrap(sec, None, ElasticLink, L, EA, c_d, tension_width=width)
    return cio._wrap(sec, None, LumpedThread, L, EA, m_T0, d, C_N, C_f, c_d,
                     n_segments=n, tension_width=width)  # fmt: skip


class TetheredCase:
    """Everything a tethered system file defines: `system`, `y0`, `controls`, `t1`,
    `n_save`, `rtol`, `atol`, `max_steps`, `name`, `kind`."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _other_motion(ini, vel_main) -> dict:
    """The second body's velocity and rates from `[initial]`: `other_velocity_ned`
    (NED) or `other_v_body` (its body axes), default the main koush's velocity;
    `other_omega_body` (rad/s, its body axes), default zero."""
    if "other_velocity_ned" in ini and "other_v_body" in ini:
        raise ini.error("give other_velocity_ned or other_v_body, not both",
                        "other_v_body")  # fmt: skip
    kw = {}
    if "other_v_body" in ini:
        kw["v_body"] = ini.get_floats("other_v_body", length=3)
    else:
        kw["velocity_ned"] = ini.get_floats("other_velocity_ned", vel_main, length=3)
    kw["omega_body"] = ini.get_floats("other_omega_body", [0.0, 0.0, 0.0], length=3)
    return kw


def _initial(doc: TomlDoc, system: TetheredBodies, L: float, trailing: bool):
    ini = doc.section("initial")
    direction = np.asarray(ini.get_floats("direction_ned", [0.0, 0.0, 1.0], length=3))
    if not np.linalg.norm(direction) > 0:
        raise ini.error(f"direction_ned must be nonzero, got {direction.tolist()}",
                        "direction_ned")  # fmt: skip
    direction = direction / np.linalg.norm(direction)
    other = ini.get_floats("other_seed_angles_deg", None, length=3)
    y_main, _ = cio._state(ini)
    vel = quat_to_dcm(y_main[3:7] / jnp.linalg.norm(y_main[3:7])) @ y_main[7:10]
    motion = _other_motion(ini, np.asarray(vel).tolist())
    ini.finish()
    p_other = y_main[:3] + L * jnp.asarray(direction)
    if other is not None:
        y_other = canopy_initial_state(p_other, seed_angles=np.deg2rad(other),
                                       **motion)  # fmt: skip
    else:
        # a trailing braking parachute points its x axis (canopy -> koush) at the main
        # koush; a hanging payload points it away from the canopy
        axis = -direction if trailing else direction
        y_other = canopy_initial_state(p_other, euler321=euler321_along(axis),
                                       **motion)  # fmt: skip
    return system.assemble_state([y_main, y_other])


def _simulate_options(doc: TomlDoc, rtol=1e-7, atol=1e-9, max_steps=200_000) -> dict:
    """`t1`, `n_save`, `rtol`, `atol`, `max_steps` of the `[simulate]` table."""
    sim = doc.section("simulate", required=False)
    opts = dict(
        t1=sim.get_float("t1", 60.0, positive=True),
        n_save=sim.get_int("n_save", 601, minimum=2),
        rtol=sim.get_float("rtol", rtol, positive=True),
        atol=sim.get_float("atol", atol, positive=True),
        max_steps=sim.get_int("max_steps", max_steps, minimum=1),
    )
    sim.finish()
    return opts


def load_case(doc) -> TetheredCase:
    """Parse a tethered system file completely (system, initial state, controls,
    simulation options).

    **Arguments:**

    - `doc`: a path or a parsed [`TomlDoc`][].

    **Returns:** a [`TetheredCase`][] (`system`, `y0`, `controls`, `t1`, ...).
    """
    if not isinstance(doc, TomlDoc):
        from .._toml import load_toml

        doc = load_toml(doc)
    top = doc.section("system")
    kind = top.get_str("kind", choices=set(KINDS))
    _check_top(doc, kind)
    name = top.get_str("name", kind.replace("-", "_"))
    g = top.get_float("g", G0, nonnegative=True)
    top.finish()
    main = _main_body(doc)
    if kind == "wind-kite":
        other = _brake_body(doc)
        prefix = "tether."
    else:
        other, _ = _payload_body(doc)
        prefix = "riser."
    tether = _tether(doc)
    link = Link(tether, BodyPoint(0), BodyPoint(1), prefix=prefix)
    system = cio._wrap(doc.section("tether"), None, TetheredBodies, [main, other], [link],
                       cio._atmosphere(doc), cio._wind(doc), g)  # fmt: skip
    y0 = _initial(doc, system, float(tether.L0), kind == "wind-kite")
    controls = cio._controls(doc)
    opts = _simulate_options(doc)
    return TetheredCase(
        system=system, y0=y0, controls=controls, name=name, kind=kind, **opts
    )


def from_toml(doc: TomlDoc) -> TetheredBodies:
    """Load a `wind-kite` or `canopy-riser-payload` system file (registered in
    `SYSTEM_KINDS`). The whole file is validated; a bad file fails with a
    [`ConfigError`][] naming file:line, key and value."""
    try:
        return load_case(doc).system
    except ConfigError:
        raise
