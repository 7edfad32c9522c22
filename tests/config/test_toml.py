import pytest

from kitejax._toml import ConfigError, loads_toml

TEXT = """\
[system]
kind = "x"

[parameters]
a = 1.0
b = -2.0   # negative
name = 3
"""


def test_line_numbers_and_messages():
    doc = loads_toml(TEXT, "sys.toml")
    sec = doc.section("parameters")
    assert sec.get_float("a", positive=True) == 1.0
    with pytest.raises(ConfigError, match=r"sys.toml:6 key 'parameters.b'.*> 0.*-2.0"):
        sec.get_float("b", positive=True)
    with pytest.raises(ConfigError, match=r"sys.toml:7 key 'parameters.name'.*string"):
        sec.get_str("name")


def test_unknown_and_missing_keys():
    doc = loads_toml(TEXT, "sys.toml")
    sec = doc.section("parameters")
    sec.get_float("a")
    with pytest.raises(
        ConfigError, match=r"sys.toml:6 key 'parameters.b'.*unknown key 'b'"
    ):
        sec.finish()
    with pytest.raises(
        ConfigError, match=r"missing required key 'zzz' in \[parameters\]"
    ):
        sec.get_float("zzz")
    with pytest.raises(ConfigError, match=r"missing table \[nothere\]"):
        doc.section("nothere")


def test_syntax_error_names_file():
    with pytest.raises(ConfigError, match=r"bad.toml: invalid TOML"):
        loads_toml("[a\nb=", "bad.toml")


def test_atomic_write(tmp_path):
    from kitejax._atomic import atomic_write_text, check_not_input

    p = tmp_path / "o" / "x.txt"
    atomic_write_text(p, "hello")
    assert p.read_text() == "hello"
    assert [q.name for q in p.parent.iterdir()] == ["x.txt"]
    with pytest.raises(ValueError, match="refusing to overwrite input"):
        check_not_input([p], [str(p)])


def test_tables_given_through_sub_tables_or_dotted_keys_have_a_line():
    text = "top = 1\nwire.len = 2.0\n\n[a.b]\nx = 1\n[a.c]\ny = 2\n[[runs]]\nz = 3\n"
    doc = loads_toml(text, "t.toml")
    assert doc.line_of("a") == 4  # no [a] header: its first sub-table
    assert doc.line_of(None, "a") == 4  # the same, asked as a top-level key
    assert doc.line_of("a", "c") == 6  # a key that is itself a table
    assert doc.line_of(None, "wire") == 2  # a dotted key
    assert doc.line_of("runs") == 8  # an array of tables
    assert doc.line_of(None, "top") == 1 and doc.line_of("nothere") is None
    with pytest.raises(ConfigError, match=r"t.toml:4 \[a\]: unknown top-level .*'a'"):
        doc.check_top_level({"top", "wire", "runs"}, "demo")
    with pytest.raises(ConfigError, match=r"t.toml:2 key 'wire': unknown top-level"):
        doc.check_top_level({"top", "a", "runs"}, "demo")
    inline = loads_toml("[system]\nk = 1\n\nextra = { a = 1 }\n", "i.toml")
    sec = inline.section("system")
    sec.get_int("k")
    with pytest.raises(ConfigError, match=r"i.toml:4 key 'system.extra'"):
        sec.finish()
