"""Channel-map unit conversions against their definitions and against kinematics.

Written to kill planted bugs the older tests missed (an inverted `ft/s` factor among
them): every expectation here comes from a unit's legal definition or from the
motion the log records, never from the conversion table itself.
"""

import math

import numpy as np
import pytest

from kitejax._toml import loads_toml
from kitejax.logs._channel_map import UNITS, read_csv_text, unit_factor

FT = 0.3048  # international foot (1959), exact
INCH = 0.0254
LB = 0.45359237  # international avoirdupois pound, exact
G0 = 9.80665  # standard gravity, exact by definition
NMI = 1852.0

# (unit, its definition in SI from first principles)
DEFINITIONS = {
    "ft": FT,
    "ft/s": FT / 1.0,
    "ft/s^2": FT / 1.0**2,
    "km/h": 1000.0 / 3600.0,
    "kn": NMI / 3600.0,
    "mph": 5280 * FT / 3600.0,
    "psi": LB * G0 / INCH**2,
    "lbf": LB * G0,
    "lb": LB * G0,
    "kgf": G0,
    "deg": math.pi / 180.0,
    "deg/s": math.pi / 180.0,
    "rpm": 2.0 * math.pi / 60.0,
    "ms": 1.0e-3,
    "min": 60.0,
    "hPa": 100.0,
    "mbar": 100.0,
    "%": 0.01,
    # the SI units themselves
    "m": 1.0,
    "m/s": 1.0,
    "m/s^2": 1.0,
    "rad": 1.0,
    "rad/s": 1.0,
    "Pa": 1.0,
    "N": 1.0,
    "kN": 1000.0,
    "s": 1.0,
    "1": 1.0,
}


@pytest.mark.parametrize("unit", sorted(DEFINITIONS))
def test_unit_factor_matches_its_definition(unit):
    family, factor = unit_factor(unit)
    assert factor == pytest.approx(DEFINITIONS[unit], rel=1e-12), (unit, family)


def test_compound_units_are_their_parts_divided():
    """`a/b` is the factor of `a` over that of `b`; `a/b^2` over the square."""
    checked = 0
    for unit, (_family, factor) in UNITS.items():
        if "/" not in unit:
            continue
        num, den = unit.split("/")
        power = 2 if den.endswith("^2") else 1
        den = den.removesuffix("^2")
        if num not in UNITS or den not in UNITS:
            continue
        expect = UNITS[num][1] / UNITS[den][1] ** power
        assert factor == pytest.approx(expect, rel=1e-12), unit
        checked += 1
    assert checked >= 4  # m/s, ft/s, m/s^2, ft/s^2, deg/s, ...


def test_standard_gravity_is_32_174_ft_per_s2():
    assert G0 / unit_factor("ft/s^2")[1] == pytest.approx(32.174049, rel=1e-7)
    assert unit_factor("g")[1] / unit_factor("ft/s^2")[1] == pytest.approx(32.174049)


MAP = """\
[time]
column = "t"
unit = "s"

[channels.baro]
kind = "altitude"
columns = ["alt"]
units = ["ft"]

[channels.vel]
kind = "velocity_ned"
frame = "ned"
columns = ["vn", "ve", "vd"]
units = "ft/s"

[channels.acc]
kind = "acceleration_ned"
frame = "ned"
columns = ["an", "ae", "ad"]
units = "ft/s^2"
"""


def _rocket_log():
    """A rocket log in feet: altitude, its rate and its second rate, all exact for a
    quadratic descent profile h(t) = h0 - v0 t - a t^2 / 2 (ft)."""
    t = np.linspace(0.0, 4.0, 41)
    h0, v0, a = 3000.0, 50.0, 6.0
    h = h0 - v0 * t - 0.5 * a * t**2
    vd = v0 + a * t  # down is positive in NED
    rows = ["t,alt,vn,ve,vd,an,ae,ad"]
    for ti, hi, vi in zip(t, h, vd, strict=True):
        rows.append(f"{float(ti)!r},{float(hi)!r},3.0,-4.0,{float(vi)!r},0,0,{a!r}")
    text = "\n".join(rows) + "\n"
    return t, read_csv_text(text, "rocket.csv", loads_toml(MAP, "rocket.map.toml"))


def test_feet_log_speed_is_the_rate_of_its_altitude_in_si():
    """Altitude (ft) and vertical speed (ft/s) of one descent, both converted: the
    converted speed must be the time derivative of the converted altitude. An inverted
    speed factor is off by 1 / 0.3048^2 = 10.8."""
    t, log = _rocket_log()
    h = log["baro"].values[:, 0]
    vd = log["vel"].values[:, 2]
    # central differences are exact for the quadratic profile
    dh = (h[2:] - h[:-2]) / (t[2:] - t[:-2])
    np.testing.assert_allclose(-dh, vd[1:-1], rtol=1e-9)
    # horizontal components: 3 ft/s north, -4 ft/s east, 5 ft/s in all
    np.testing.assert_allclose(np.hypot(*log["vel"].values[0, :2]), 5 * FT, rtol=1e-12)
    assert log["vel"].units == ("m/s", "m/s", "m/s")


def test_feet_log_acceleration_is_the_rate_of_its_speed_in_si():
    t, log = _rocket_log()
    vd = log["vel"].values[:, 2]
    ad = log["acc"].values[:, 2]
    np.testing.assert_allclose(np.gradient(vd, t), ad, rtol=1e-9)


FILTER_CSV = """\
t,state,alt
0.0,idle,100
0.5,2.0,110
1.0,3,120
1.5,idle,130
2.0,2,140
2.5,main,150
"""

FILTER_MAP = """\
[time]
column = "t"

[[filter]]
column = "state"
equals = {equals}

[channels.baro]
kind = "altitude"
columns = ["alt"]
units = ["m"]
"""


def _filtered_times(equals=None, minimum=None, maximum=None):
    if equals is not None:
        text = FILTER_MAP.format(equals=equals)
    else:
        bounds = "".join(
            f"{k} = {v}\n"
            for k, v in (("min", minimum), ("max", maximum))
            if v is not None
        )
        text = FILTER_MAP.replace('column = "state"\nequals = {equals}\n', "")
        text = text.replace("[[filter]]\n", '[[filter]]\ncolumn = "alt"\n' + bounds)
    log = read_csv_text(FILTER_CSV, "filter.csv", loads_toml(text, "filter.map.toml"))
    return log["baro"].t.tolist()


def test_numeric_filter_value_matches_the_cell_written_either_way():
    """`equals = ["idle", 2]`: the number 2 matches the cells "2" and "2.0"."""
    assert _filtered_times('["idle", 2]') == [0.0, 0.5, 1.5, 2.0]
    assert _filtered_times('["main"]') == [2.5]


def test_min_max_filters_keep_the_closed_interval():
    assert _filtered_times(minimum=120.0) == [1.0, 1.5, 2.0, 2.5]
    assert _filtered_times(maximum=120.0) == [0.0, 0.5, 1.0]
    assert _filtered_times(minimum=110.0, maximum=140.0) == [0.5, 1.0, 1.5, 2.0]


def test_header_without_data_rows_is_an_error_naming_the_file():
    from kitejax._toml import ConfigError

    with pytest.raises(ConfigError, match=r"empty\.csv: no header or no data rows"):
        read_csv_text(
            "t,state,alt\n", "empty.csv", loads_toml(FILTER_MAP.format(equals="[1]"))
        )
    with pytest.raises(ConfigError, match=r"empty\.csv: no header or no data rows"):
        read_csv_text("\n\n", "empty.csv", loads_toml(FILTER_MAP.format(equals="[1]")))


def test_time_stamps_are_unshifted_without_an_offset():
    """The documented default `offset = 0.0`: a map without one, and a map built in
    code with the defaults, keep the stamps as converted."""
    from kitejax.logs._channel_map import ChannelMap

    text = "ms,alt\n0,10\n250,9\n500,8\n"
    cmap = loads_toml(
        '[time]\ncolumn = "ms"\nunit = "ms"\n\n[channels.h]\nkind = "altitude"\n'
        'columns = ["alt"]\nunits = ["m"]\n',
        "ms.map.toml",
    )
    log = read_csv_text(text, "ms.csv", cmap)
    np.testing.assert_allclose(log["h"].t, [0.0, 0.25, 0.5])
    assert ChannelMap(path="x").time_offset == 0.0
    assert ChannelMap(path="x").time_unit == "s"


def test_missing_columns_message_names_the_time_column_first():
    from kitejax._toml import ConfigError

    cmap = loads_toml(
        '[time]\ncolumn = "clock"\n\n[channels.h]\nkind = "altitude"\n'
        'columns = ["height"]\nunits = ["m"]\n',
        "m.map.toml",
    )
    with pytest.raises(ConfigError) as err:
        read_csv_text("t,alt\n0,1\n1,2\n", "x.csv", cmap)
    msg = str(err.value)
    assert msg.index("'clock' (time") < msg.index("'height' (channel 'h'")
