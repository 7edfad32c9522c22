"""`[wind]` given by its NED components (`north`, `east`, `down`) instead of a speed
and a from-direction: the `constant`, `power-law` and `log` models of every system
kind (`kitejax.physics._wind_ned.CartesianWind`).

```toml
[wind]
model = "power-law"
north = 0.0          # m/s at h_ref, the air's velocity (a wind towards the east:
east = 9.5           # east > 0); any sign, zero included
down = 0.0           # m/s, positive down, height-independent (optional)
h_ref = 10.0
exponent = 0.143
```
"""

from __future__ import annotations

from .._toml import Section
from ..physics._wind_ned import CartesianWind

__all__ = ["cartesian_wind", "is_cartesian"]

_COMPONENTS = ("north", "east", "down")
_POLAR = {"constant": ("speed", "direction_deg"),
          "power-law": ("speed_ref", "direction_deg"),
          "log": ("speed_ref", "direction_deg")}  # fmt: skip


def is_cartesian(sec: Section, model: str) -> bool:
    """Whether a `[wind]` table of `model` gives components; a table mixing them with
    the polar keys is an error naming both."""
    given = [k for k in _COMPONENTS if k in sec]
    if not given:
        return False
    polar = [k for k in _POLAR.get(model, ()) if k in sec]
    if model not in _POLAR:
        raise sec.error(
            f"{given[0]} (a wind component) is a key of the models 'constant', "
            f"'power-law' and 'log', not of {model!r}",
            given[0],
        )
    if polar:
        raise sec.error(
            f"give the wind as components (north, east, down) or as {polar[0]} and "
            f"direction_deg, not both",
            polar[0],
        )
    for k in ("north", "east"):
        if k not in sec:
            raise sec.error(f"a wind given by components needs '{k}' too", given[0])
    return True


def cartesian_wind(sec: Section, model: str, wrap) -> CartesianWind:
    """The `CartesianWind` of a `[wind]` table (`wrap`: the loaders' `_wrap`, which
    turns a constructor's `ValueError` into a located `ConfigError`)."""
    kw = dict(
        north=sec.get_float("north"),
        east=sec.get_float("east"),
        down=sec.get_float("down", 0.0),
        profile=model,
    )
    if model != "constant":
        kw["h_ref"] = sec.get_float("h_ref", 10.0, positive=True)
    if model == "power-law":
        kw["exponent"] = sec.get_float("exponent", 1.0 / 7.0, nonnegative=True)
    if model == "log":
        kw["z0"] = sec.get_float("z0", 0.03, positive=True)
    sec.finish()
    return wrap(sec, None, CartesianWind, **kw)
