"""The `[montecarlo]` table: uncertain inputs of a system file, for `kitejax montecarlo`.

In the system file itself (the system loaders skip the table) or in a file of its own
that names the system file (`system = "..."`, relative to that file):

```toml
[montecarlo]
samples = 1000            # members (the CLI's --samples overrides)
seed = 1                  # numpy Generator seed (the CLI's --seed overrides)
chunk_size = 250          # members per compiled ensemble call
t1 = 300.0                # optional: end time, save points, tolerances (default:
n_save = 301              #   the system file's [simulate] / [simulation] values)
rtol = 1e-6
atol = 1e-8
correlations = [["C_T[const]", "wind.speed", 0.3]]   # pairs of variables, rho

[montecarlo.variables]    # system parameter names or release conditions
"C_T[const]" = { distribution = "normal", mean = 0.8, sigma = 0.04 }
"wind.speed" = { distribution = "truncated-normal", mean = 5.0, sigma = 1.5, low = 0.0 }
"wind.direction_deg" = { distribution = "uniform", low = 250.0, high = 290.0 }
"release.theta_deg" = { distribution = "normal", mean = 0.0, sigma = 10.0 }
"release.altitude" = { distribution = "log-normal", median = 1000.0, sigma_log = 0.02 }
```

Distributions and their keys: `normal` (`mean`, `sigma`), `log-normal` (`median`,
`sigma_log`), `uniform` (`low`, `high`), `truncated-normal` (`mean`, `sigma`, `low`
and/or `high`). Variable names are the system's parameter names
(`kitejax.AbstractSystem.parameter_names`) or its release conditions
(`kitejax.release_names`). Every error names the file, line, variable and key.

[`load_run_case`][] (shared with the `[sensitivity]` table) reads the system, its
nominal initial state, controls and simulation settings from either system kind.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any

import jax.numpy as jnp

from .._toml import ConfigError, Section, TomlDoc, load_toml
from ..analysis._release import release_names
from ..analysis._sampling import (
    LogNormal,
    Normal,
    TruncatedNormal,
    Uniform,
    Variable,
    correlation_matrix,
)
from ._system_file import load_system, system_kind

__all__ = ["MonteCarloConfig", "RunCase", "load_montecarlo", "load_run_case"]

DISTRIBUTIONS = {
    "normal": (Normal, ("mean", "sigma"), ()),
    "log-normal": (LogNormal, ("median", "sigma_log"), ()),
    "uniform": (Uniform, ("low", "high"), ()),
    "truncated-normal": (TruncatedNormal, ("mean", "sigma"), ("low", "high")),
}


@dataclasses.dataclass(frozen=True)
class RunCase:
    """A system file's nominal run: `system`, `y0`, `controls`, `t1`, `n_save`,
    `rtol`, `atol`, `max_steps`, `name`, and `doc` (the parsed system file)."""

    system: Any
    y0: Any
    controls: Any
    t1: float
    n_save: int
    rtol: float
    atol: float
    max_steps: int
    name: str
    doc: TomlDoc

    def ts(self):
        return jnp.linspace(0.0, self.t1, self.n_save)

    def simulate_kwargs(self) -> dict:
        return dict(ts=self.ts(), rtol=self.rtol, atol=self.atol,
                    max_steps=self.max_steps)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class MonteCarloConfig:
    """A parsed `[montecarlo]` table with its run case."""

    case: RunCase
    variables: tuple[Variable, ...]
    correlations: dict[tuple[str, str], float]
    samples: int
    seed: int
    chunk_size: int
    path: str


@dataclasses.dataclass
class _VariableSection(Section):
    """An inline variable table whose errors point at the variable's line in its
    parent table (`name`) and name the variable."""

    variable: str = ""

    def error(self, message: str, key: str | None = None) -> ConfigError:
        where = f" key '{key}'" if key else ""
        return self.doc.error(
            f"variable {self.variable!r}{where}: {message}", self.name, self.variable
        )


def system_doc(doc: TomlDoc, table: str) -> TomlDoc:
    """The system file: this document, or the one `[table] system` names."""
    if "system" in doc.data and isinstance(doc.data["system"], dict):
        return doc
    sec = doc.section(table)
    rel = sec.get_str("system")
    path = os.path.join(os.path.dirname(os.path.abspath(doc.path)), rel)
    if not os.path.isfile(path):
        raise sec.error(f"system file {rel!r} not found (looked for {path})", "system")
    return load_toml(path)


def open_study(path: str | os.PathLike | TomlDoc, table: str):
    """`(doc, run case, section)` of a study table (`[montecarlo]`, `[sensitivity]`)
    in a system file or in a file naming its system file."""
    doc = path if isinstance(path, TomlDoc) else load_toml(path)
    if table not in doc.data:
        raise doc.error(f"no [{table}] table in this file")
    sys_doc = system_doc(doc, table)
    case = load_run_case(sys_doc)
    sec = doc.section(table)
    if sys_doc is not doc:
        sec.get_str("system")
    return doc, case, sec


def load_run_case(doc: TomlDoc) -> RunCase:
    """The nominal run of a system file (either kind).

    **Raises:** [`ConfigError`][] for a bad file, or a planar file without `[initial]`
    or an end time.
    """
    kind = system_kind(doc)
    if kind == "canopy-payload":
        from ._canopy_io import load_case

        c = load_case(doc)
        return RunCase(c.system, c.y0, c.controls, c.t1, c.n_save, c.rtol, c.atol,
                       c.max_steps, c.name, doc)  # fmt: skip
    if kind == "point-mass-descent":
        from ._descent_io import load_case as load_descent

        c = load_descent(doc)
        if c.y0 is None or c.t0 != 0.0:
            raise doc.error("a Monte Carlo or sensitivity study needs an [initial] "
                            "table starting at t0 = 0")  # fmt: skip
        t1 = 3600.0 if c.t1 is None else c.t1
        return RunCase(c.system, c.y0, None, t1, c.n_save, c.rtol, c.atol,
                       c.max_steps, c.name, doc)  # fmt: skip
    from ._planar_io import read_planar_file

    load_system(doc)  # the loader's own error wrapping
    pf = read_planar_file(doc)
    if pf.initial is None:
        raise doc.error("a Monte Carlo or sensitivity study needs an [initial] table")
    alpha, beta, rate, speed = pf.initial
    y0 = pf.system.initial_state(alpha, beta, rate, speed * pf.system.v0())
    t1 = 30.0 * float(pf.system.time_scale()) if pf.t1 is None else pf.t1
    name = os.path.splitext(os.path.basename(doc.path))[0]
    return RunCase(pf.system, y0, None, t1, pf.n_save, pf.rtol, pf.atol, 100_000,
                   name, doc)  # fmt: skip


def apply_run_overrides(case: RunCase, sec: Section) -> RunCase:
    """`t1`, `n_save`, `rtol`, `atol`, `max_steps` of a study table override the
    system file's."""
    return dataclasses.replace(
        case,
        t1=sec.get_float("t1", case.t1, positive=True),
        n_save=sec.get_int("n_save", case.n_save, minimum=2),
        rtol=sec.get_float("rtol", case.rtol, positive=True),
        atol=sec.get_float("atol", case.atol, positive=True),
        max_steps=sec.get_int("max_steps", case.max_steps, minimum=1),
    )


def check_names(sec: Section, system, names, what: str = "variable") -> None:
    """Every name must be a parameter or release condition of the system."""
    known = set(system.parameter_names()) | set(release_names(system))
    for n in names:
        if n not in known:
            close = sorted(k for k in known if k.split("[")[0] == n.split("[")[0])
            hint = f"; did you mean one of {close}?" if close else ""
            raise sec.error(
                f"unknown {what} {n!r}: not a parameter or release condition of "
                f"{type(system).__name__}{hint} (parameters: "
                f"system.parameter_names(); release: {list(release_names(system))})",
                n,
            )


def _variable(doc: TomlDoc, table: str, name: str, spec: Any) -> Variable:
    if not isinstance(spec, dict):
        raise doc.error(
            f"variable {name!r} must be an inline table such as "
            f'{{ distribution = "normal", mean = 1.0, sigma = 0.1 }}, got {spec!r}',
            table,
            name,
        )
    sec = _VariableSection(doc, table, spec, variable=name)
    kind = sec.get_str("distribution", choices=set(DISTRIBUTIONS))
    cls, required, optional = DISTRIBUTIONS[kind]
    kw = {k: sec.get_float(k) for k in required}
    for k in optional:
        if k in sec:
            kw[k] = sec.get_float(k)
    sec.finish()
    if kind == "truncated-normal" and "low" not in kw and "high" not in kw:
        raise sec.error("truncated-normal needs low and/or high")
    try:
        return Variable(name, cls(**kw))
    except ValueError as e:
        raise sec.error(str(e).split(": ", 1)[-1]) from None


def _correlations(sec: Section, names) -> dict[tuple[str, str], float]:
    raw = sec.get_any("correlations", [])
    if not isinstance(raw, list):
        raise sec.error(f"expected a list of [name, name, rho], got {raw!r}",
                        "correlations")  # fmt: skip
    out: dict[tuple[str, str], float] = {}
    for item in raw:
        ok = (isinstance(item, list) and len(item) == 3 and isinstance(item[0], str)
              and isinstance(item[1], str) and isinstance(item[2], int | float)
              and not isinstance(item[2], bool))  # fmt: skip
        if not ok:
            raise sec.error(f"each correlation is [name, name, rho], got {item!r}",
                            "correlations")  # fmt: skip
        a, b, rho = item[0], item[1], float(item[2])
        for n in (a, b):
            if n not in names:
                raise sec.error(f"correlation {item!r} names {n!r}, which is not a "
                                f"variable of [montecarlo.variables]",
                                "correlations")  # fmt: skip
        if not (math.isfinite(rho) and -1.0 <= rho <= 1.0):
            raise sec.error(f"correlation of {a!r} and {b!r} must be in [-1, 1], got "
                            f"{rho!r}", "correlations")  # fmt: skip
        out[(a, b)] = rho
    try:
        correlation_matrix(list(names), out)
    except ValueError as e:
        raise sec.error(str(e), "correlations") from None
    return out


def load_montecarlo(path: str | os.PathLike | TomlDoc) -> MonteCarloConfig:
    """Read a `[montecarlo]` table and the system file it applies to.

    **Arguments:**

    - `path`: a system file with a `[montecarlo]` table, or a Monte Carlo file whose
      `[montecarlo] system` names the system file.

    **Returns:** a [`MonteCarloConfig`][]. **Raises:** [`ConfigError`][] naming the
    file, line, variable and key of any unknown distribution, bad parameter (e.g.
    `sigma <= 0`), unknown parameter name or correlation outside [-1, 1].
    """
    doc, case, sec = open_study(path, "montecarlo")
    samples = sec.get_int("samples", 1000, minimum=1)
    seed = sec.get_int("seed", 0, minimum=0)
    chunk = sec.get_int("chunk_size", 250, minimum=1)
    case = apply_run_overrides(case, sec)
    vsec = sec.sub("variables", required=True)
    if not vsec.data:
        raise vsec.error("no variables: give at least one name = { distribution ... }")
    names = list(vsec.keys())
    check_names(vsec, case.system, names)
    variables = tuple(_variable(doc, vsec.name, n, vsec.get_any(n)) for n in names)
    vsec.finish()
    corr = _correlations(sec, names)
    sec.finish()
    return MonteCarloConfig(case, variables, corr, samples, seed, chunk, doc.path)
