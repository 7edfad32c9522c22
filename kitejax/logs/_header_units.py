"""Units and altitude datums written in CSV column headers.

Loggers often write the unit into the column name: `Altitude (Ft-AGL)`, `height (m)`,
`rate [deg/s]`, `t_ms`, `gyro_x_dps`, `baro_alt_ft`. [`header_unit`][] reads such a unit
for one quantity family (`"length"`, `"time"`, ...; see `kitejax.logs.UNITS`), so that
the loader can reject a map whose declared unit contradicts the header and the
channel-map starter can use it. Only explicit marks count: a bracketed unit, or a unit
word after the last separator (`_ms`, `-ft`), or a name that is nothing but a time unit
word (`millis`). [`header_datum`][] reads `AGL` / `MSL` from a header.
"""

from __future__ import annotations

import re

from ._units import UNITS

__all__ = ["UNIT_WORDS", "header_datum", "header_unit", "name_tokens"]

# Unit words in column names -> kitejax unit, per quantity family.
UNIT_WORDS: dict[str, dict[str, str]] = {
    "time": {
        "s": "s",
        "sec": "s",
        "secs": "s",
        "seconds": "s",
        "ms": "ms",
        "msec": "ms",
        "millis": "ms",
        "milliseconds": "ms",
        "us": "us",
        "usec": "us",
        "micros": "us",
        "microseconds": "us",
        "min": "min",
    },
    "length": {
        "m": "m",
        "meters": "m",
        "metres": "m",
        "km": "km",
        "cm": "cm",
        "mm": "mm",
        "ft": "ft",
        "feet": "ft",
    },
    "speed": {
        "ms": "m/s",
        "mps": "m/s",
        "kmh": "km/h",
        "kph": "km/h",
        "fps": "ft/s",
        "fts": "ft/s",
        "kn": "kn",
        "kt": "kn",
        "kts": "kn",
        "knots": "kn",
        "mph": "mph",
    },
    "acceleration": {
        "mss": "m/s^2",
        "ms2": "m/s^2",
        "mps2": "m/s^2",
        "g": "g",
        "fss": "ft/s^2",
        "fts2": "ft/s^2",
    },
    "angle": {"deg": "deg", "degrees": "deg", "rad": "rad", "radians": "rad"},
    "angular_rate": {
        "dps": "deg/s",
        "degs": "deg/s",
        "degps": "deg/s",
        "rads": "rad/s",
        "radps": "rad/s",
        "rps": "rad/s",
        "rpm": "rpm",
    },
    "pressure": {
        "pa": "Pa",
        "hpa": "hPa",
        "kpa": "kPa",
        "mbar": "mbar",
        "mb": "mbar",
        "bar": "bar",
        "psi": "psi",
    },
    "force": {"n": "N", "kn": "kN", "kg": "kg", "kgf": "kgf", "lbf": "lbf", "lb": "lb"},
}

# Spellings inside brackets that are not kitejax unit names.
_BRACKET_ALIASES = {
    "m/s/s": "m/s^2",
    "m/s2": "m/s^2",
    "m/s²": "m/s^2",
    "ft/s/s": "ft/s^2",
    "ft/s2": "ft/s^2",
    "ft/s²": "ft/s^2",
    "degrees": "deg",
    "degree": "deg",
    "°": "deg",
    "dps": "deg/s",
    "°/s": "deg/s",
    "deg/sec": "deg/s",
    "rad/sec": "rad/s",
    "sec": "s",
    "secs": "s",
    "seconds": "s",
    "msec": "ms",
    "millis": "ms",
    "usec": "us",
    "µs": "us",
    "feet": "ft",
    "meters": "m",
    "metres": "m",
    "mps": "m/s",
    "fps": "ft/s",
    "kts": "kn",
    "kt": "kn",
    "knots": "kn",
    "kmh": "km/h",
    "kph": "km/h",
    "mb": "mbar",
    "millibar": "mbar",
}
_BRACKET = re.compile(r"[\[(]([^\])]+)[\])]")
_DATUMS = {"agl": "ground", "msl": "msl", "asl": "msl", "amsl": "msl"}


def name_tokens(name: str) -> list[str]:
    """Lower-case word tokens of a column name (camelCase split): `gyroX_dps` ->
    `['gyro', 'x', 'dps']`."""
    s = re.sub(r"([a-z])([A-Z])", r"\1_\2", name)
    return [t for t in re.split(r"[^a-z0-9]+", s.lower()) if t]


def _family_unit(word: str, family: str) -> str | None:
    """`word` as a unit of `family`: a kitejax unit name (any case) or an alias."""
    w = _BRACKET_ALIASES.get(word.lower(), word)
    hits = [k for k in UNITS if k.lower() == w.lower() and UNITS[k][0] == family]
    if len(hits) > 1:  # "g" vs "G"-like clashes: the exact spelling wins
        hits = [k for k in hits if k == w] or hits[:1]
    return hits[0] if hits else None


def _bracket_unit(name: str, family: str) -> str | None:
    for m in _BRACKET.finditer(name):
        content = m.group(1).strip()
        u = _family_unit(content.replace(" ", ""), family)
        if u is not None:
            return u
        # "Ft-AGL", "m MSL", "deg/s, body"
        for piece in re.split(r"[\s,;_-]+", content):
            if piece and piece.lower() not in _DATUMS:
                u = _family_unit(piece, family)
                if u is not None:
                    return u
    return None


def header_unit(name: str, family: str) -> str | None:
    """The unit of `family` that a column header states explicitly, else None.

    Explicit marks: a bracketed unit (`height (m)`, `rate [deg/s]`, `Altitude
    (Ft-AGL)`), a unit word as the last token of a name of two or more tokens (`t_ms`,
    `baro_alt_ft`, `gyro_x_dps`; two last tokens joined: `rate_deg_s`), or a name that
    is only a time-unit word other than `s` (`millis`, `ms`).
    """
    u = _bracket_unit(name, family)
    if u is not None:
        return u
    toks = name_tokens(_BRACKET.sub(" ", name))
    while len(toks) > 1 and toks[-1] in _DATUMS:  # "alt_ft_msl"
        toks = toks[:-1]
    words = UNIT_WORDS.get(family, {})
    if len(toks) == 1:
        t = toks[0]
        return words[t] if family == "time" and t in words and t != "s" else None
    if not toks:
        return None
    if toks[-1] in words:
        return words[toks[-1]]
    if len(toks) >= 3:
        return words.get(toks[-2] + toks[-1])
    return None


def header_datum(name: str) -> str | None:
    """`"ground"` for a header that says AGL, `"msl"` for MSL/ASL/AMSL, else None."""
    found = {_DATUMS[t] for t in name_tokens(name) if t in _DATUMS}
    return found.pop() if len(found) == 1 else None
