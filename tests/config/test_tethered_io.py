"""Unknown top-level tables and keys in every system-file kind (the tethered kinds
`wind-kite`, `canopy-riser-payload` and `ground-kite` especially) name the table or key
and its file:line, also for a table given only through its sub-tables."""

import pathlib

import pytest

import kitejax as kj
from kitejax._toml import loads_toml

ROOT = pathlib.Path(__file__).resolve().parents[2]
FILES = {
    "wind-kite": "wind_kite.toml",
    "canopy-riser-payload": "canopy_riser_payload.toml",
    "ground-kite": "ground_kite_kitepower.toml",
    "canopy-payload": "canopy_payload.toml",
    "point-mass-descent": "descent_drop.toml",
}
TETHERED = ("wind-kite", "canopy-riser-payload")


def _load(text):
    return kj.load_system(loads_toml(text, "bad.toml"))


@pytest.mark.parametrize("kind", list(FILES))
@pytest.mark.parametrize(
    "extra, name", [("[winch]\nkind = 1\n", "winch"), ("[reels.a]\nn = 1\n", "reels")]
)
def test_unknown_top_level_table_names_it_and_its_line(kind, extra, name):
    text = (ROOT / "data/systems" / FILES[kind]).read_text()
    line = len(text.splitlines()) + 2
    with pytest.raises(kj.ConfigError, match=rf"^bad\.toml:{line} \[{name}\]: unknown "
                       rf"top-level table or key '{name}' for kind {kind}"):  # fmt: skip
        _load(text + "\n" + extra)


@pytest.mark.parametrize("kind", list(FILES))
def test_unknown_top_level_key_names_it_and_its_line(kind):
    text = (ROOT / "data/systems" / FILES[kind]).read_text()
    with pytest.raises(kj.ConfigError, match=rf"^bad\.toml:2 key 'colour': unknown "
                       rf"top-level table or key 'colour' for kind {kind}"):  # fmt: skip
        _load("# a key before the first table\ncolour = 3\n" + text)


@pytest.mark.parametrize("kind", TETHERED)
def test_unknown_main_sub_table_names_it_and_its_line(kind):
    text = (ROOT / "data/systems" / FILES[kind]).read_text()
    line = len(text.splitlines()) + 2
    match = rf"^bad\.toml:{line} \[main\.wing\]: unknown table \[main\.wing\]"
    with pytest.raises(kj.ConfigError, match=match):
        _load(text + "\n[main.wing]\nspan = 8.0\n")
