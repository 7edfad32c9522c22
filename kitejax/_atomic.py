"""Atomic output files: written to a temporary file beside the target, then renamed.

A crash or Ctrl-C never leaves a half-written output, and outputs may never replace an
input of the same run (`check_not_input`). New files get the permissions the process
umask allows (`0o666 & ~umask`, e.g. 0644 under umask 022), as `open()` would give
them (also when they replace an older file).

An [`OutputFolder`][] (used by the command line for its `--out` folder) lists the files
kitejax writes there in a manifest, `.kitejax-manifest.json`, with the SHA-256 of each
one's content. While outputs are guarded ([`guard_outputs`][], as every command line
verb does), a file that its folder's manifest does not list, or whose content changed
since kitejax wrote it, is the user's: it is never replaced unless `force=True`.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import os
import tempfile
import threading
from collections.abc import Iterable

__all__ = [
    "MANIFEST",
    "OutputFolder",
    "atomic_savefig",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_not_input",
    "guard_outputs",
]

MANIFEST = ".kitejax-manifest.json"

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class OutputFolder:
    """An output folder and the manifest of the files kitejax wrote there.

    **Arguments:**

    - `path`: the folder (need not exist yet).
    - `force`: replace files kitejax did not write (the user's) too.
    """

    def __init__(self, path: str | os.PathLike, force: bool = False):
        self.path = os.path.abspath(os.fspath(path))
        self.force = bool(force)
        self._lock = threading.Lock()

    @property
    def manifest_path(self) -> str:
        return os.path.join(self.path, MANIFEST)

    def manifest(self) -> dict[str, dict]:
        """name -> {"sha256", "bytes"} of the files kitejax wrote here ({} if none)."""
        try:
            with open(self.manifest_path, encoding="utf-8") as f:
                data = json.load(f)
            files = data.get("files", {}) if isinstance(data, dict) else {}
            return files if isinstance(files, dict) else {}
        except (OSError, ValueError):
            return {}

    def owns(self, name: str, manifest: dict | None = None) -> bool:
        """Whether the file `name` (relative to the folder) is one kitejax wrote and
        nobody changed since (its SHA-256 is the manifest's)."""
        entry = (self.manifest() if manifest is None else manifest).get(name)
        path = os.path.join(self.path, name)
        if not isinstance(entry, dict) or not os.path.isfile(path):
            return False
        try:
            return _sha256(path) == entry.get("sha256")
        except OSError:
            return False

    def foreign(self, patterns: Iterable[str]) -> list[str]:
        """The existing entries of the folder matching `patterns` (shell globs) that
        kitejax did not write (sorted); empty with `force`."""
        if self.force or not os.path.isdir(self.path):
            return []
        pats = list(patterns)
        manifest = self.manifest()
        out = []
        for name in sorted(os.listdir(self.path)):
            if name == MANIFEST or name.startswith(".tmp-"):
                continue
            if any(fnmatch.fnmatchcase(name, p) for p in pats) and not self.owns(
                name, manifest
            ):
                out.append(name)
        return out

    def allow(self, name: str) -> None:
        """Raise `FileExistsError` if `name` exists and is the user's (not `force`)."""
        path = os.path.join(self.path, name)
        if self.force or not os.path.lexists(path) or name == MANIFEST:
            return
        if not self.owns(name):
            raise FileExistsError(
                f"refusing to overwrite {path!r}: kitejax did not write it (it is not "
                f"in {MANIFEST}, or it changed since); choose another --out or give "
                f"--force"
            )

    def record(self, name: str, path: str) -> None:
        """Add the file just written at `path` as `name` to the manifest."""
        if name == MANIFEST:
            return
        with self._lock:
            files = self.manifest()
            files[name] = {"sha256": _sha256(path), "bytes": os.path.getsize(path)}
            doc = {
                "written_by": "kitejax",
                "note": "files kitejax wrote in this folder; kitejax replaces only "
                "these (unless --force)",
                "files": dict(sorted(files.items())),
            }
            text = json.dumps(doc, indent=1) + "\n"
            _write_plain(self.manifest_path, text.encode("utf-8"))


_POLICY: list[bool] = []  # while a command guards its outputs: its `force`
_FOLDERS: dict[str, OutputFolder] = {}


@contextlib.contextmanager
def guard_outputs(force: bool = False):
    """While active, every atomic write refuses to replace a file kitejax did not
    write (unless `force`) and records what it writes in the manifest of the file's
    folder (see [`OutputFolder`][])."""
    _POLICY.append(bool(force))
    try:
        yield
    finally:
        _POLICY.pop()
        if not _POLICY:
            _FOLDERS.clear()


def _guard_for(path: str) -> tuple[OutputFolder, str] | None:
    if not _POLICY:
        return None
    full = os.path.abspath(path)
    d = os.path.dirname(full)
    key = f"{d}\0{_POLICY[-1]}"
    if key not in _FOLDERS:
        _FOLDERS[key] = OutputFolder(d, force=_POLICY[-1])
    return _FOLDERS[key], os.path.basename(full)


def _new_mode() -> int:
    """The permissions of a written file: `0o666 & ~umask`, as `open()` gives."""
    return 0o666 & ~_umask()


@contextlib.contextmanager
def _atomic_path(path: str | os.PathLike, *, guarded: bool = True):
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    guard = _guard_for(path) if guarded else None
    if guard is not None:
        guard[0].allow(guard[1])
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=suffix)
    os.close(fd)
    try:
        os.chmod(tmp, _new_mode())  # mkstemp creates 0600 whatever the umask
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if guard is not None:
        guard[0].record(guard[1], path)


def _write_plain(path: str, data: bytes) -> None:
    with _atomic_path(path, guarded=False) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with _atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savefig(fig, path: str | os.PathLike, **kwargs) -> None:
    """`fig.savefig` through a temporary file (format taken from the target's suffix)."""
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".") or "png"
    with _atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, **kwargs)


def check_not_input(outputs: Iterable[str | os.PathLike], inputs: Iterable[str]) -> None:
    """Raise if any output path is one of the inputs (inputs are never overwritten)."""
    ins = {os.path.realpath(os.fspath(p)) for p in inputs}
    for out in outputs:
        if os.path.realpath(os.fspath(out)) in ins:
            raise ValueError(f"refusing to overwrite input file {os.fspath(out)!r}")
