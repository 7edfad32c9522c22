"""Every name a fit accepts has a unit, a meaning and a group, for every system kind:
the descriptions cannot drift from the names (`kitejax.systems._parameter_info`)."""

import pathlib
import re
import tomllib

import pytest

from kitejax._toml import load_toml
from kitejax.cli._main import CLI_MODULES
from kitejax.config._system_file import load_system, system_kind
from kitejax.identify._free_names import free_names
from kitejax.systems._parameter_info import parameter_info, parameter_table

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _system_files() -> list[pathlib.Path]:
    """Every bundled file with a [system] table (systems, virtual drops, designs)."""
    out = []
    for path in sorted((ROOT / "data").rglob("*.toml")):
        with open(path, "rb") as f:
            if "system" in tomllib.load(f):
                out.append(path)
    return out


FILES = _system_files()


def _load(path):
    doc = load_toml(str(path))
    return system_kind(doc), load_system(doc)


def test_the_bundled_files_cover_every_system_kind():
    kinds = {_load(p)[0] for p in FILES}
    assert kinds == set(CLI_MODULES), set(CLI_MODULES) - kinds


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_fittable_name_has_a_unit_meaning_and_group(path):
    _, system = _load(path)
    refs = system.parameter_refs()
    table = parameter_table(system)
    assert [e.name for e in table] == list(refs)
    for e in table:
        assert e.unit and e.meaning and e.group, e
        assert "{" not in e.meaning, e  # every placeholder filled
    names = free_names(system)
    assert names.initial_state and all(s.unit and s.meaning for s in names.initial_state)


# units by dimensional analysis, independent of the rules' wording
@pytest.mark.parametrize(
    "name, unit",
    [
        ("mass", "kg"), ("J_xx", "kg m^2"), ("J_xz", "kg m^2"), ("r_c[0]", "m"),
        ("lambda_11", "kg"), ("lambda_23", "kg"), ("lambda_15", "kg m"),
        ("lambda_26", "kg m"), ("lambda_35", "kg m"), ("lambda_44", "kg m^2"),
        ("lambda_56", "kg m^2"), ("C_T[const]", "1"), ("C_T[a2]", "1"),
        ("S", "m^2"), ("L", "m"), ("r_D[0]", "m"), ("wind.speed", "m/s"),
        ("wind.direction_deg", "deg"), ("T0", "K"), ("p0", "Pa"), ("g", "m/s^2"),
    ],
)  # fmt: skip
def test_units_of_a_canopy(name, unit):
    _, system = _load(ROOT / "data/systems/axisym_canopy_48kg.toml")
    assert parameter_info(system, name).unit == unit


def test_tethered_and_descent_units_and_groups():
    _, kite = _load(ROOT / "data/systems/canopy_riser_payload.toml")
    assert parameter_info(kite, "riser.EA").unit == "N"
    assert parameter_info(kite, "riser.L0").unit == "m"
    assert parameter_info(kite, "payload.lambda_11").group.startswith("payload")
    assert parameter_info(kite, "lambda_11").group.startswith("canopy")
    _, descent = _load(ROOT / "data/systems/descent_drop.toml")
    assert parameter_info(descent, "main.CdS").unit == "m^2"
    assert parameter_info(descent, "main.altitude").unit == "m"
    assert "'main'" in parameter_info(descent, "main.altitude").group


def test_values_are_the_files_values():
    path = ROOT / "data/systems/planar_1964.toml"
    with open(path, "rb") as f:
        raw = tomllib.load(f)["parameters"]
    _, system = _load(path)
    values = {e.name: e.value for e in parameter_table(system)}
    for name in ("m_p", "m_L", "I_a", "dCN_dalpha", "C_T"):
        assert values[name] == pytest.approx(float(raw[name]), rel=1e-12)


def test_preset_ties_are_marked_both_ways():
    _, system = _load(ROOT / "data/systems/axisym_canopy_48kg.toml")
    rows = {e.name: e for e in parameter_table(system)}
    # the axisymmetric apparent mass: lambda_33 = lambda_22, lambda_35 = -lambda_26
    assert rows["lambda_33"].tied_to == ("lambda_22", 1.0)
    assert rows["lambda_35"].tied_to == ("lambda_26", -1.0)
    assert rows["lambda_22"].drives == (("lambda_33", 1.0),)
    assert rows["lambda_11"].tied_to is None and rows["lambda_11"].drives == ()
    assert rows["lambda_33"].value == rows["lambda_22"].value


def test_unknown_names_are_refused():
    _, system = _load(ROOT / "data/systems/axisym_canopy_48kg.toml")
    with pytest.raises(KeyError, match="no parameter 'lambda_77'"):
        parameter_info(system, "lambda_77")


def test_initial_state_names_are_the_ones_a_fit_accepts():
    from kitejax.identify._parameters import _parse_attitude, _parse_y0

    for path in (ROOT / "data/systems/canopy_payload.toml",
                 ROOT / "data/systems/wind_kite.toml",
                 ROOT / "data/systems/planar_1964.toml"):  # fmt: skip
        _, system = _load(path)
        n = len(system.state_names())
        for s in free_names(system).initial_state:
            att = _parse_attitude(s.name, system)
            idx = _parse_y0(s.name, system, n) if att is None else None
            assert att is not None or idx is not None, s
            if idx is not None:  # the named entry is the described state
                label = system.state_names()[idx]
                assert re.match(r"[\w.]+", label)
                assert s.unit == "1" or f"({s.unit})" in label, (s, label)


def _edited(tmp_path, source, old, new):
    text = (ROOT / source).read_text()
    assert old in text, old
    path = tmp_path / pathlib.Path(source).name
    path.write_text(text.replace(old, new, 1))
    return _load(path)[1]


@pytest.mark.parametrize(
    "source, old, new, expect",
    [
        ("data/systems/descent_drop.toml",
         'model = "isa"\nh_ground_msl = 600.0',
         'model = "constant"\nrho = 1.1', {"rho": "kg/m^3"}),
        ("data/systems/descent_drop.toml",
         'model = "constant"\nspeed = 5.0\ndirection_deg = 240.0',
         'model = "log"\nspeed_ref = 6.0\nh_ref = 10.0\nz0 = 0.03\n'
         'direction_deg = 240.0',
         {"wind.z0": "m", "wind.speed_ref": "m/s", "wind.h_ref": "m"}),
        ("data/systems/ground_kite_kitepower.toml", '[reel]\nkind = "fixed"',
         '[reel]\nkind = "schedule"\nts = [0.0, 5.0, 10.0]\nspeed = [0.0, 2.0, 2.0]',
         {"tether.reel_speed[0]": "m/s", "tether.reel_speed[2]": "m/s"}),
        ("data/systems/ground_kite_kitepower.toml", '[reel]\nkind = "fixed"',
         '[reel]\nkind = "series"\nts = [0.0, 0.1, 0.2]\n'
         'length = [223.4, 223.6, 223.8]',
         {"tether.reel_length[1]": "m"}),
    ],
)  # fmt: skip
def test_model_variants_are_described(tmp_path, source, old, new, expect):
    system = _edited(tmp_path, source, old, new)
    table = {e.name: e for e in parameter_table(system)}  # raises if one is not
    for name, unit in expect.items():
        assert table[name].unit == unit and table[name].meaning, name
