"""Atomic output files: written to a temporary file beside the target, then renamed.

A crash or Ctrl-C never leaves a half-written output, and outputs may never replace an
input of the same run (`check_not_input`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_savefig", "check_not_input"]


@contextlib.contextmanager
def _atomic_path(path: str | os.PathLike):
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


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
