"""The unit vocabulary of channel maps: each unit's quantity family and its factor to
SI (exact by definition: 1 ft = 0.3048 m, 1 lbf = 4.4482216152605 N, ...)."""

from __future__ import annotations

import math

__all__ = ["UNITS"]

# unit -> (family, factor to SI). Temperatures and other affine units are not channel
# kinds; a column offset covers zero shifts.
_G0 = 9.80665
UNITS: dict[str, tuple[str, float]] = {
    # length
    "m": ("length", 1.0),
    "km": ("length", 1000.0),
    "cm": ("length", 0.01),
    "mm": ("length", 0.001),
    "ft": ("length", 0.3048),
    # speed
    "m/s": ("speed", 1.0),
    "km/h": ("speed", 1000.0 / 3600.0),
    "ft/s": ("speed", 0.3048),
    "kn": ("speed", 1852.0 / 3600.0),
    "mph": ("speed", 0.44704),
    # acceleration
    "m/s^2": ("acceleration", 1.0),
    "ft/s^2": ("acceleration", 0.3048),
    "g": ("acceleration", _G0),
    # angle
    "rad": ("angle", 1.0),
    "deg": ("angle", math.pi / 180.0),
    # angular rate
    "rad/s": ("angular_rate", 1.0),
    "deg/s": ("angular_rate", math.pi / 180.0),
    "rpm": ("angular_rate", 2.0 * math.pi / 60.0),
    # pressure
    "Pa": ("pressure", 1.0),
    "hPa": ("pressure", 100.0),
    "kPa": ("pressure", 1000.0),
    "mbar": ("pressure", 100.0),
    "bar": ("pressure", 1.0e5),
    "psi": ("pressure", 6894.757293168361),
    # force (kg and lb read as kilogram-force and pound-force, as load cells log them)
    "N": ("force", 1.0),
    "kN": ("force", 1000.0),
    "kg": ("force", _G0),
    "kgf": ("force", _G0),
    "lbf": ("force", 4.4482216152605),
    "lb": ("force", 4.4482216152605),
    # time
    "s": ("time", 1.0),
    "ms": ("time", 1.0e-3),
    "us": ("time", 1.0e-6),
    "min": ("time", 60.0),
    # dimensionless
    "1": ("dimensionless", 1.0),
    "-": ("dimensionless", 1.0),
    "%": ("dimensionless", 0.01),
}
_SI = {
    "length": "m",
    "speed": "m/s",
    "acceleration": "m/s^2",
    "angle": "rad",
    "angular_rate": "rad/s",
    "pressure": "Pa",
    "force": "N",
    "time": "s",
    "dimensionless": "1",
}
