"""Strict TOML loading with errors that name the file, line, key and value.

Every system file, channel map and fit configuration in kitejax goes through
[`load_toml`][]. A [`Section`][] hands out typed, validated values and remembers which
keys were read, so that [`Section.finish`][] can reject unknown keys (typos are the most
common error in hand-written system files).
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ConfigError", "Section", "TomlDoc", "load_toml", "loads_toml"]

_MISSING: Any = object()
_HEADER_RE = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")


class ConfigError(ValueError):
    """A bad input file: the message names the file, line, key and offending value."""


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


@dataclass(frozen=True)
class TomlDoc:
    """A parsed TOML document that remembers its source for error messages."""

    path: str
    data: dict[str, Any]
    lines: tuple[str, ...]

    def line_of(self, table: str | None, key: str | None = None) -> int | None:
        """1-based line of `key` inside `[table]` (or of the table header), if found.

        A key that is itself a table (`[table.key]`), or a table given only through
        its sub-tables (`[name.sub]` without `[name]`), is found at the first such
        header; a key given as a dotted key (`key.sub = 1`) at that line."""
        current = ""
        headers = []
        key_re = None
        if key is not None:
            key_re = re.compile(r"^\s*[\"']?" + re.escape(key) + r"[\"']?\s*[=.]")
        for i, raw in enumerate(self.lines, start=1):
            m = _HEADER_RE.match(raw)
            if m:
                current = m.group(1).replace(" ", "")
                headers.append((i, current))
                if key is None and table is not None and current == table:
                    return i
                continue
            if key_re is not None and (table or "") == current and key_re.match(raw):
                return i
        full = ".".join(p for p in (table, key) if p)
        for i, h in headers:
            if h == full or h.startswith(full + "."):
                return i
        if key is not None and table is not None and "." in table:
            # Dotted keys / inline tables: fall back to the parent table.
            return self.line_of(table.rsplit(".", 1)[0], table.rsplit(".", 1)[1])
        return None

    def where(self, table: str | None, key: str | None = None) -> str:
        line = self.line_of(table, key)
        loc = self.path if line is None else f"{self.path}:{line}"
        if key is None:
            return f"{loc} [{table}]" if table else loc
        name = f"{table}.{key}" if table else key
        return f"{loc} key '{name}'"

    def error(self, message: str, table: str | None = None, key: str | None = None):
        return ConfigError(f"{self.where(table, key)}: {message}")

    def check_top_level(self, allowed, kind: str) -> None:
        """Reject top-level tables and keys not in `allowed` (a [`ConfigError`][]
        naming the table or key, its file:line, the `kind` and the allowed names)."""
        for k in self.data:
            if k not in allowed:
                # a table is located by its (first) header line, a plain key or an
                # inline table by its own
                table = isinstance(self.data[k], dict) and self.line_of(k) is not None
                where = (k, None) if table else (None, k)
                raise self.error(
                    f"unknown top-level table or key '{k}' for kind {kind}; allowed: "
                    f"{sorted(allowed)}",
                    *where,
                )

    def section(self, name: str, *, required: bool = True) -> Section:
        """The table `[name]` (dotted names for nested tables)."""
        node: Any = self.data
        for part in name.split("."):
            if not isinstance(node, dict) or part not in node:
                if required:
                    raise self.error(f"missing table [{name}]")
                return Section(self, name, {})
            node = node[part]
        if not isinstance(node, dict):
            raise self.error(f"'{name}' must be a table, got {node!r}", None, name)
        return Section(self, name, node)

    def root(self) -> Section:
        return Section(self, "", self.data)


@dataclass
class Section:
    """One TOML table with typed getters; tracks the keys it has handed out."""

    doc: TomlDoc
    name: str
    data: dict[str, Any]
    _used: set[str] = field(default_factory=set)

    @property
    def present(self) -> bool:
        return bool(self.data)

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def keys(self) -> list[str]:
        return list(self.data)

    def error(self, message: str, key: str | None = None) -> ConfigError:
        return self.doc.error(message, self.name or None, key)

    def _raw(self, key: str, default: Any) -> Any:
        self._used.add(key)
        if key not in self.data:
            if default is _MISSING:
                table = f"[{self.name}]" if self.name else "the top level"
                raise self.doc.error(
                    f"missing required key '{key}' in {table}", self.name
                )
            return default
        return self.data[key]

    def get_float(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        lower: float | None = None,
        upper: float | None = None,
    ) -> float:
        value = self._raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not _is_number(value):
            raise self.error(f"expected a number, got {value!r}", key)
        value = float(value)
        if not math.isfinite(value):
            raise self.error(f"must be finite, got {value!r}", key)
        if positive and not value > 0:
            raise self.error(f"must be > 0, got {value!r}", key)
        if nonnegative and not value >= 0:
            raise self.error(f"must be >= 0, got {value!r}", key)
        if lower is not None and value < lower:
            raise self.error(f"must be >= {lower}, got {value!r}", key)
        if upper is not None and value > upper:
            raise self.error(f"must be <= {upper}, got {value!r}", key)
        return value

    def get_int(self, key: str, default: Any = _MISSING, *, minimum: int | None = None):
        value = self._raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, int) or isinstance(value, bool):
            raise self.error(f"expected an integer, got {value!r}", key)
        if minimum is not None and value < minimum:
            raise self.error(f"must be >= {minimum}, got {value!r}", key)
        return value

    def get_bool(self, key: str, default: Any = _MISSING) -> bool:
        value = self._raw(key, default)
        if not isinstance(value, bool):
            raise self.error(f"expected true or false, got {value!r}", key)
        return value

    def get_str(self, key: str, default: Any = _MISSING, *, choices=None) -> str:
        value = self._raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, str):
            raise self.error(f"expected a string, got {value!r}", key)
        if choices is not None and value not in choices:
            raise self.error(f"must be one of {sorted(choices)}, got {value!r}", key)
        return value

    def get_floats(
        self, key: str, default: Any = _MISSING, *, length: int | None = None
    ) -> list[float]:
        value = self._raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, list) or not all(_is_number(v) for v in value):
            raise self.error(f"expected a list of numbers, got {value!r}", key)
        if length is not None and len(value) != length:
            raise self.error(
                f"expected {length} numbers, got {len(value)}: {value!r}", key
            )
        out = [float(v) for v in value]
        if not all(math.isfinite(v) for v in out):
            raise self.error(f"all values must be finite, got {value!r}", key)
        return out

    def get_any(self, key: str, default: Any = _MISSING) -> Any:
        return self._raw(key, default)

    def sub(self, key: str, *, required: bool = False) -> Section:
        value = self._raw(key, _MISSING if required else {})
        if not isinstance(value, dict):
            raise self.error(f"expected a table, got {value!r}", key)
        name = f"{self.name}.{key}" if self.name else key
        return Section(self.doc, name, value)

    def finish(self) -> None:
        """Reject keys that were never read (unknown or misspelt)."""
        unknown = [k for k in self.data if k not in self._used]
        if unknown:
            k = unknown[0]
            raise self.error(
                f"unknown key '{k}' (value {self.data[k]!r}); allowed keys here are "
                f"{sorted(self._used)}",
                k,
            )


def loads_toml(text: str, path: str = "<string>") -> TomlDoc:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None
    return TomlDoc(path=path, data=data, lines=tuple(text.splitlines()))


def load_toml(path: str | os.PathLike) -> TomlDoc:
    """Parse a TOML file; syntax errors become [`ConfigError`][] naming the file."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read file: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})"
        ) from None
    return loads_toml(text, path)
