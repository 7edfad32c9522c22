"""The file-format reference (`docs/reference/*.md`) is held to the loaders.

Every loader reads its tables through `kitejax._toml.Section`, whose getters record
each key they are asked for (that record is what `Section.finish` uses to reject
unknown keys). This test records every table and key the loaders ask for while they
load the bundled system files and every TOML example on the reference pages (each
example replaces the tables it defines in its section's base file), and checks:

- every key a loader asks for is documented (a row of its table, or a documented
  sub-table);
- every documented key and table is one a loader asks for;
- the documented top-level tables of each kind are the ones its loader allows;
- every TOML example on the reference pages loads;
- the channel kinds and units tables list exactly the kinds and units the channel-map
  reader knows.
"""

from __future__ import annotations

import copy
import os
import re
import tomllib
from collections import defaultdict
from pathlib import Path

import pytest

import kitejax as kj
from kitejax._toml import Section, TomlDoc

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "docs" / "reference"
PAGES = ("system-files.md", "channel-map.md", "sensors.md", "fit-and-studies.md")


# --- the documentation ---------------------------------------------------------------
class DocSection:
    """One `<!-- kind: ... -->` section of a reference page."""

    def __init__(self, kind: str, text: str, page: str):
        self.kind, self.page = kind, page
        self.base = None
        m = re.search(r"<!-- base: (\S+) -->", text)
        if m:
            self.base = ROOT / m.group(1)
        self.same_as = re.findall(r"<!-- same as ([\w-]+): (.*?) -->", text)
        self.top_level = self._top_level(text)
        self.tables: dict[str, set[str]] = {}
        current = None
        for line in text.splitlines():
            h = re.match(r"^### `(\[\[?[^`\]]+\]\]?|\(top level\))`", line)
            if h:
                name = h.group(1).strip("[]")
                current = "" if name == "(top level)" else name
                self.tables.setdefault(current, set())
                continue
            if line.startswith("#"):
                current = None
            row = re.match(r"^\| `([^`]+)` \|", line)
            if row and current is not None:
                self.tables[current].add(row.group(1))
        self.examples = re.findall(r"```toml\n(.*?)```", text, re.DOTALL)

    @staticmethod
    def _top_level(text: str) -> set[str] | None:
        m = re.search(r"^Top-level tables: (.*?)\n\n", text, re.DOTALL | re.MULTILINE)
        if m is None:
            return None
        return {n.strip("[]") for n in re.findall(r"`([^`]+)`", m.group(1))}


def _sections() -> dict[str, DocSection]:
    out = {}
    for page in PAGES:
        text = (REFERENCE / page).read_text(encoding="utf-8")
        marks = list(re.finditer(r"<!-- kind: ([\w-]+) -->", text))
        for i, m in enumerate(marks):
            end = marks[i + 1].start() if i + 1 < len(marks) else len(text)
            chunk = text[m.end() : end]
            h2 = re.search(r"^## ", chunk, re.MULTILINE)
            if h2:
                chunk = chunk[: h2.start()]
            out[m.group(1)] = DocSection(m.group(1), chunk, page)
    return out


SECTIONS = _sections()


def documented_tables(kind: str) -> dict[str, set[str]]:
    """The kind's own documented tables plus those it shares with other kinds."""
    sec = SECTIONS[kind]
    tables = {k: set(v) for k, v in sec.tables.items()}
    for other, items in sec.same_as:
        theirs = documented_tables(other)
        for item in items.split():
            mine, _, src = item.partition("=")
            src = src or mine
            for t, keys in theirs.items():
                if t == src or t.startswith(src + "."):
                    tables.setdefault(mine + t[len(src) :], set()).update(keys)
    return tables


# --- recording the loaders -----------------------------------------------------------
class Recorder:
    def __init__(self):
        self.keys: set[tuple[str, str]] = set()
        self.tables: set[str] = set()
        self.allowed_top: set[str] = set()


def _table_name(section: Section) -> str:
    variable = getattr(section, "variable", "")
    # a variable name may hold dots ("wind.speed"): keep it one segment
    return f"{section.name}.<{variable.replace('.', '_')}>" if variable else section.name


@pytest.fixture
def record(monkeypatch):
    rec = Recorder()
    raw, contains, sub = Section._raw, Section.__contains__, Section.sub
    doc_section, top = TomlDoc.section, TomlDoc.check_top_level

    def _raw(self, key, default):
        rec.keys.add((_table_name(self), key))
        return raw(self, key, default)

    def _contains(self, key):
        rec.keys.add((_table_name(self), key))
        return contains(self, key)

    def _sub(self, key, *, required=False):
        out = sub(self, key, required=required)
        rec.tables.add(out.name)
        return out

    def _doc_section(self, name, *, required=True):
        out = doc_section(self, name, required=required)
        rec.tables.add(name)
        return out

    def _top(self, allowed, kind):
        rec.allowed_top |= set(allowed)
        return top(self, allowed, kind)

    monkeypatch.setattr(Section, "_raw", _raw)
    monkeypatch.setattr(Section, "__contains__", _contains)
    monkeypatch.setattr(Section, "sub", _sub)
    monkeypatch.setattr(TomlDoc, "section", _doc_section)
    monkeypatch.setattr(TomlDoc, "check_top_level", _top)
    return rec


def _load_system_file(doc: TomlDoc):
    kj.load_system(doc)  # every kind's loader validates the whole file


def _load_sensors(doc: TomlDoc):
    from kitejax.identify._virtual import parse_sensors

    suite = parse_sensors(doc)
    if suite.scenario is not None:  # as `kitejax make-drop` reads it
        suite.scenario.get_float("t1", None)
        for key in suite.scenario.keys():
            if key != "t1":
                suite.scenario.get_any(key)


def _load_fit(doc: TomlDoc):
    from kitejax.cli._fit import read_fit_table

    read_fit_table(doc, 13)


def _load_channel_map(doc: TomlDoc):
    from kitejax.logs._channel_map import parse_channel_map

    parse_channel_map(doc)


LOADERS = {
    "canopy-payload": _load_system_file,
    "planar-parachute-load": _load_system_file,
    "wind-kite": _load_system_file,
    "canopy-riser-payload": _load_system_file,
    "ground-kite": _load_system_file,
    "point-mass-descent": _load_system_file,
    "channel-map": _load_channel_map,
    "sensors": _load_sensors,
    "fit": _load_fit,
    "montecarlo": kj.load_montecarlo,
    "sensitivity": kj.load_sensitivity,
}


STUDIES = ("fit", "montecarlo", "sensitivity")


def _own(kind: str, table: str) -> bool:
    return table == kind or table.startswith(kind + ".")


def _documents(sec: DocSection) -> list[tuple[str, TomlDoc]]:
    """The section's base file and each example merged into it (an example replaces
    the base's top-level tables it defines; a whole file, with its `[system]` table,
    and a study table naming its system file stand alone beside the base)."""
    docs = []
    base: dict = {}
    where = ROOT / "docs" / "reference" / "example.toml"
    if sec.base is not None:
        base = tomllib.loads(sec.base.read_text(encoding="utf-8"))
        where = sec.base.parent / "docs_example.toml"
        docs.append((str(sec.base), TomlDoc(str(sec.base), base, ())))
    for i, text in enumerate(sec.examples):
        block = tomllib.loads(text)
        standalone = any(
            isinstance(v, dict) and isinstance(v.get("system"), str)
            for k, v in block.items()
            if k in ("montecarlo", "sensitivity")
        )
        if standalone or not base or "system" in block:  # a whole file
            data = block
        else:
            data = copy.deepcopy(base)
            data.update(block)
        docs.append((f"example {i + 1}", TomlDoc(os.fspath(where), data, ())))
    return docs


# --- matching ------------------------------------------------------------------------
def _pattern(name: str, segment: bool) -> re.Pattern:
    parts = re.split(r"(<[^>]+>)", name)
    any_ = r"[^.]+" if segment else r".+"
    return re.compile(
        "".join(any_ if p.startswith("<") else re.escape(p) for p in parts) + r"\Z"
    )


def _find(names, actual: str, segment: bool) -> str | None:
    """The documented name matching `actual`: itself, else a `<name>` pattern."""
    if actual in names:
        return actual
    for n in names:
        if "<" in n and _pattern(n, segment).match(actual):
            return n
    return None


def _check_recorded_documented(kind, rec, tables):
    missing = []
    for t in sorted(rec.tables):
        if _find(tables, t, True) is None:
            missing.append(f"table [{t}]")
    for t, k in sorted(rec.keys):
        full = f"{t}.{k}" if t else k
        if _find(tables, full, True) is not None:
            continue  # a documented (sub-)table
        doc_t = _find(tables, t, True)
        if doc_t is not None and _find(tables[doc_t], k, False) is not None:
            continue
        if t == "" and k in (SECTIONS[kind].top_level or set()):
            continue
        missing.append(f"key '{k}' of [{t}]" if t else f"top-level '{k}'")
    return missing


def _check_documented_accepted(kind, rec):
    by_table = defaultdict(set)
    for t, k in rec.keys:
        by_table[t].add(k)
    unknown = []
    for t, keys in SECTIONS[kind].tables.items():
        rec_tables = [r for r in rec.tables | set(by_table) if _pattern(t, True).match(r)]
        if (
            t
            and not rec_tables
            and not any(
                _pattern(t, True).match(f"{a}.{b}" if a else b) for a, b in rec.keys
            )
        ):
            unknown.append(f"table [{t}]")
            continue
        for k in keys:
            ok = False
            for r in rec_tables or [""]:
                seen = by_table[r] | {
                    s.split(".")[-1] for s in rec.tables if s.startswith(r + ".")
                }
                if "<" in k:
                    ok |= any(_pattern(k, False).match(x) and x not in keys for x in seen)
                else:
                    ok |= k in seen
            if not ok:
                unknown.append(f"key '{k}' of [{t}]")
    return unknown


# --- the tests -----------------------------------------------------------------------
def test_reference_pages_have_every_kind():
    assert set(SECTIONS) == set(LOADERS)
    assert set(kj.config._system_file.SYSTEM_KINDS) <= set(SECTIONS)


@pytest.mark.parametrize("kind", sorted(LOADERS))
def test_reference_is_held_to_the_loader(kind, record):
    sec = SECTIONS[kind]
    docs = _documents(sec)
    assert len(docs) >= 1, f"no base file or example for {kind}"
    for label, doc in docs:
        try:
            LOADERS[kind](doc)
        except Exception as e:  # an example on the page must load
            raise AssertionError(f"{sec.page} [{kind}] {label} does not load: {e}") from e
    if kind in STUDIES:  # only the study's own table, not the system file's
        record.keys = {(t, k) for t, k in record.keys if _own(kind, t)}
        record.tables = {t for t in record.tables if _own(kind, t)}
    tables = documented_tables(kind)
    missing = _check_recorded_documented(kind, record, tables)
    assert not missing, f"{sec.page} [{kind}]: undocumented: {missing}"
    unknown = _check_documented_accepted(kind, record)
    assert not unknown, f"{sec.page} [{kind}]: documented but not read: {unknown}"


@pytest.mark.parametrize(
    "kind",
    [k for k in sorted(LOADERS) if k not in ("fit", "montecarlo", "sensitivity")],
)
def test_top_level_tables(kind, record):
    sec = SECTIONS[kind]
    for _, doc in _documents(sec)[:1]:
        LOADERS[kind](doc)
    if kind == "planar-parachute-load":
        from kitejax.config._planar_io import _ALLOWED_TABLES

        allowed = set(_ALLOWED_TABLES)
    elif record.allowed_top:
        allowed = record.allowed_top
    else:  # readers that take their top-level names one by one
        allowed = {k for t, k in record.keys if t == ""}
    assert sec.top_level == allowed


def _column(page: str, heading: str) -> list[str]:
    text = (REFERENCE / page).read_text(encoding="utf-8")
    part = text.split(heading, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `([^`]+)` \|", part, re.MULTILINE)


def test_channel_kinds_table():
    from kitejax.logs._flightlog import KINDS

    assert set(_column("channel-map.md", "## Channel kinds")) == set(KINDS) | {
        "output:<key>"
    }


def test_units_table():
    from kitejax.logs._channel_map import UNITS

    text = (REFERENCE / "channel-map.md").read_text(encoding="utf-8")
    part = text.split("## Units", 1)[1]
    documented = set()
    for line in part.splitlines():
        if line.startswith("| ") and not line.startswith("| quantity"):
            cells = line.split("|")
            if len(cells) > 2:
                documented |= set(re.findall(r"`([^`]+)`", cells[2]))
    assert documented == set(UNITS)


def test_the_check_can_fail(record):
    """An undocumented key is found, and a documented key no loader reads is found."""
    sec = SECTIONS["canopy-payload"]
    LOADERS["canopy-payload"](_documents(sec)[0][1])
    tables = documented_tables("canopy-payload")
    tables["canopy"] = tables["canopy"] - {"r_c"}
    assert "key 'r_c' of [canopy]" in _check_recorded_documented(
        "canopy-payload", record, tables
    )
    sec.tables["canopy"].add("colour")
    try:
        assert "key 'colour' of [canopy]" in _check_documented_accepted(
            "canopy-payload", record
        )
    finally:
        sec.tables["canopy"].discard("colour")
