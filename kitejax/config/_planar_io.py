"""System files (TOML) for the planar parachute-load system.

Dimensionless form (the report's eq 62; the issue's file format)::

    [system]
    kind = "planar-parachute-load"
    [parameters]          # dimensionless (eq 35)
    m_p = 0.475
    m_ax = 0.1257
    m_ay = 0.1257
    m_L = 93.204
    I_cm = 4.36
    I_a = 2.13
    L1 = 2.94
    L2 = 2.94
    dCN_dalpha = -0.676   # per rad
    C_T = 1.08

optionally followed by `[reference]` with `r` (m), `rho` (kg/m^3), `g` (m/s^2) to work
in SI. Dimensional form: instead of `[parameters]`, a table `[dimensional]` with
`m_p, m_ax, m_ay, m_L` (kg), `I_cm, I_a` (kg m^2, about the system's centre of mass),
`L1, L2` (m), `dCN_dalpha` (1/rad), `C_T`, `r` (m), `rho` (kg/m^3), `g` (m/s^2).

Optional tables:

- `[initial]`: `alpha_deg` (required in the table), `beta_deg` (0),
  `theta_rate_deg` (0; `alpha' + beta'` in deg per unit of the system's time: per
  second in SI, per `tau` otherwise), `speed_ratio` (1; speed / v_0).
- `[simulation]`: `t1` (s, SI only) or `tau1` (dimensionless end time, either form),
  `n_save` (301), `rtol` (1e-9), `atol` (1e-11).
- `[fit]` is reserved for the identification module and skipped here.

Everything else is rejected with a [`ConfigError`][] naming file, line, key and value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .._toml import ConfigError, Section, TomlDoc
from ..systems._planar import PLANAR_PARAMETER_NAMES, PlanarParachuteLoad

__all__ = ["PlanarFile", "from_toml", "read_planar_file"]

_ALLOWED_TABLES = (
    "system",
    "parameters",
    "dimensional",
    "reference",
    "initial",
    "simulation",
    "fit",
    "montecarlo",  # studies, read by kitejax.config._montecarlo / _sensitivity
    "sensitivity",
)

# Per-key checks shared by both forms: (positive, nonnegative).
_CHECKS = {
    "m_p": (False, True),
    "m_ax": (False, True),
    "m_ay": (False, True),
    "m_L": (True, False),
    "I_cm": (True, False),
    "I_a": (False, True),
    "L1": (False, False),
    "L2": (False, False),
    "dCN_dalpha": (False, False),
    "C_T": (True, False),
}


@dataclass(frozen=True)
class PlanarFile:
    """A parsed planar system file.

    - `system`: the [`PlanarParachuteLoad`][];
    - `initial`: `(alpha, beta, theta_rate, speed_ratio)` in rad, rad per system time
      unit, or `None` when the file has no `[initial]` table;
    - `t1`: end time in the system's time unit, or `None`;
    - `n_save`, `rtol`, `atol`: simulation settings.
    """

    system: PlanarParachuteLoad
    initial: tuple[float, float, float, float] | None
    t1: float | None
    n_save: int
    rtol: float
    atol: float


def _read_params(sec: Section) -> dict[str, float]:
    out = {}
    for name in PLANAR_PARAMETER_NAMES:
        positive, nonnegative = _CHECKS[name]
        out[name] = sec.get_float(name, positive=positive, nonnegative=nonnegative)
    return out


def _read_scales(sec: Section) -> dict[str, float]:
    return {k: sec.get_float(k, positive=True) for k in ("r", "rho", "g")}


def read_planar_file(doc: TomlDoc) -> PlanarFile:
    """Parse and validate a whole planar system file.

    **Arguments:**

    - `doc`: a parsed [`TomlDoc`][] whose `[system] kind` is `planar-parachute-load`.

    **Returns:** a [`PlanarFile`][].

    **Raises:** [`ConfigError`][] (file:line, key and value) for unknown tables or
    keys, missing keys, wrong types and non-physical values.
    """
    root = doc.root()
    _check_tables(doc, root)
    system_sec = doc.section("system")
    system_sec.get_str("kind", choices={"planar-parachute-load"})
    system_sec.finish()
    system = _read_system(doc, root)
    initial = _read_initial(doc) if "initial" in root else None
    t1, n_save, rtol, atol = None, 301, 1e-9, 1e-11
    if "simulation" in root:
        t1, n_save, rtol, atol = _read_simulation(doc, system)
    return PlanarFile(
        system=system, initial=initial, t1=t1, n_save=n_save, rtol=rtol, atol=atol
    )


def _check_tables(doc: TomlDoc, root: Section) -> None:
    """Stage: only the allowed top-level tables, and tables only."""
    for table in root.keys():
        is_table = isinstance(root.data[table], dict)
        if table not in _ALLOWED_TABLES:
            what = f"table [{table}]" if is_table else f"top-level key '{table}'"
            raise doc.error(
                f"unknown {what} for kind 'planar-parachute-load'; allowed tables: "
                f"{sorted(_ALLOWED_TABLES)}",
                *((table,) if is_table else (None, table)),
            )
        if not is_table:
            raise doc.error(
                f"'{table}' must be a table, got {root.data[table]!r}", None, table
            )


def _read_system(doc: TomlDoc, root: Section) -> PlanarParachuteLoad:
    """Stage: the system from exactly one of `[parameters]` (dimensionless, with
    optional `[reference]` scales) and `[dimensional]` (SI)."""
    has_dimless = "parameters" in root
    has_dim = "dimensional" in root
    if has_dimless == has_dim:
        raise doc.error(
            "give exactly one of [parameters] (dimensionless, eq 35) and [dimensional] "
            f"(SI); found {'both' if has_dim else 'neither'}"
        )
    if has_dimless:
        sec = doc.section("parameters")
        params = _read_params(sec)
        sec.finish()
        if "reference" not in root:
            return PlanarParachuteLoad(**params)
        ref = doc.section("reference")
        scales = _read_scales(ref)
        ref.finish()
        return PlanarParachuteLoad(**params, **scales)
    if "reference" in root:
        raise doc.error(
            "[reference] goes with [parameters]; [dimensional] carries r, rho, g itself",
            "reference",
        )
    sec = doc.section("dimensional")
    params = _read_params(sec)
    scales = _read_scales(sec)
    sec.finish()
    return PlanarParachuteLoad.from_si(**params, **scales)


def _read_initial(doc: TomlDoc) -> tuple[float, float, float, float]:
    """Stage: `[initial]` as `(alpha, beta (rad), theta rate (rad/s), speed ratio)`."""
    ini = doc.section("initial")
    alpha = ini.get_float("alpha_deg", lower=-90.0, upper=90.0)
    beta = ini.get_float("beta_deg", 0.0, lower=-90.0, upper=90.0)
    rate = ini.get_float("theta_rate_deg", 0.0)
    speed = ini.get_float("speed_ratio", 1.0, positive=True)
    ini.finish()
    return (math.radians(alpha), math.radians(beta), math.radians(rate), speed)


def _read_simulation(doc: TomlDoc, system: PlanarParachuteLoad):
    """Stage: `[simulation]` as `(t1 (s) or None, n_save, rtol, atol)`; `t1` in
    seconds needs SI scales, `tau1` is dimensionless."""
    sim = doc.section("simulation")
    if "t1" in sim and "tau1" in sim:
        raise sim.error("give t1 (s) or tau1 (dimensionless), not both", "tau1")
    t1 = None
    if "t1" in sim:
        if not system.is_dimensional:
            raise sim.error(
                "t1 is in seconds and needs SI scales ([reference] or "
                "[dimensional]); use tau1 for a dimensionless system",
                "t1",
            )
        t1 = sim.get_float("t1", positive=True)
    elif "tau1" in sim:
        t1 = sim.get_float("tau1", positive=True) * float(system.time_scale())
    n_save = sim.get_int("n_save", 301, minimum=2)
    rtol = sim.get_float("rtol", 1e-9, positive=True)
    atol = sim.get_float("atol", 1e-11, positive=True)
    sim.finish()
    return t1, n_save, rtol, atol


def from_toml(doc: TomlDoc) -> PlanarParachuteLoad:
    """Load a [`PlanarParachuteLoad`][] from a system file (see module docs).

    **Arguments:**

    - `doc`: a parsed [`TomlDoc`][].

    **Returns:** the system (dimensionless, or SI when `[reference]` or
    `[dimensional]` is given). The whole file is validated, `[initial]` and
    `[simulation]` included.
    """
    try:
        return read_planar_file(doc).system
    except ConfigError:
        raise
    except ValueError as e:  # from the model's own checks: name the file
        raise ConfigError(f"{doc.path}: {e}") from None
