"""The `[sensitivity]` table: inputs, ranges and quantities of `kitejax sensitivity`.

In the system file (the system loaders skip it) or in a file naming the system file
(`system = "..."`, relative to that file):

```toml
[sensitivity]
samples = 64              # Sobol base sample n: n (k + 2) runs (0: no Sobol indices)
seed = 2
local = true              # autodiff derivatives at the nominal point
tornado = true            # one-at-a-time runs at each range's ends
quantities = ["landing_y_E", "time_of_flight", "swing_amplitude_deg"]  # default: all
chunk_size = 250
t1 = 300.0                # optional overrides of the system file's run settings
n_save = 601
rtol = 1e-6
atol = 1e-8

[sensitivity.parameters]  # name = [low, high]: uniform ranges (Sobol inputs, the
"C_T[const]" = [0.72, 0.88]   # tornado's swings, the scale of the local derivatives)
"wind.speed_ref" = [3.0, 7.0]
"release.theta_deg" = [-15.0, 15.0]
```
"""

from __future__ import annotations

import dataclasses
import os

from .._toml import TomlDoc
from ..analysis._quantities import quantity_names
from ._montecarlo import (
    RunCase,
    apply_run_overrides,
    check_names,
    open_study,
)

__all__ = ["SensitivityConfig", "load_sensitivity"]


@dataclasses.dataclass(frozen=True)
class SensitivityConfig:
    """A parsed `[sensitivity]` table with its run case."""

    case: RunCase
    names: tuple[str, ...]
    lows: tuple[float, ...]
    highs: tuple[float, ...]
    quantities: tuple[str, ...]
    samples: int
    seed: int
    local: bool
    tornado: bool
    chunk_size: int
    path: str


def load_sensitivity(path: str | os.PathLike | TomlDoc) -> SensitivityConfig:
    """Read a `[sensitivity]` table and the system file it applies to.

    **Raises:** [`ConfigError`][] naming file, line and key for unknown names,
    ranges that are not `[low, high]` with `low < high`, unknown quantities.
    """
    doc, case, sec = open_study(path, "sensitivity")
    samples = sec.get_int("samples", 64, minimum=0)
    if samples == 1:
        raise sec.error("samples must be 0 (no Sobol indices) or >= 2", "samples")
    seed = sec.get_int("seed", 0, minimum=0)
    local = sec.get_bool("local", True)
    tornado = sec.get_bool("tornado", True)
    chunk = sec.get_int("chunk_size", 250, minimum=1)
    known_q = quantity_names(case.system)
    qs = sec.get_any("quantities", list(known_q))
    if not (isinstance(qs, list) and qs and all(isinstance(q, str) for q in qs)):
        raise sec.error(f"expected a non-empty list of names, got {qs!r}", "quantities")
    bad = [q for q in qs if q not in known_q]
    if bad:
        raise sec.error(f"unknown quantity {bad[0]!r}; known for "
                        f"{type(case.system).__name__}: {list(known_q)}",
                        "quantities")  # fmt: skip
    case = apply_run_overrides(case, sec)
    psec = sec.sub("parameters", required=True)
    names = list(psec.keys())
    if not names:
        raise psec.error("no parameters: give at least one name = [low, high]")
    check_names(psec, case.system, names, what="parameter")
    lows, highs = [], []
    for n in names:
        lo, hi = psec.get_floats(n, length=2)
        if not lo < hi:
            raise psec.error(f"range must be [low, high] with low < high, got "
                             f"[{lo}, {hi}]", n)  # fmt: skip
        lows.append(lo)
        highs.append(hi)
    psec.finish()
    sec.finish()
    return SensitivityConfig(case, tuple(names), tuple(lows), tuple(highs), tuple(qs),
                             samples, seed, local, tornado, chunk, doc.path)  # fmt: skip
