"""The `--out` folder of a command: checked before any work.

[`check_out`][] makes sure the folder is one (not a file), that it can be written
(it exists and a file can be created in it, or it can be created), and that the
command would replace no file kitejax did not write there (see
`kitejax._atomic.OutputFolder`: the manifest `.kitejax-manifest.json`), unless
`--force`. Every failure is a `ValueError` naming `--out` (exit code 2).
"""

from __future__ import annotations

import contextlib
import os
import tempfile

from .._atomic import MANIFEST, OutputFolder

__all__ = ["BEST_ITERATE", "OUTPUTS", "check_out"]

BEST_ITERATE = "best-iterate.json"

# The files (shell globs) each verb may write into its output folder.
OUTPUTS: dict[str, tuple[str, ...]] = {
    "fit": ("fit.json", "fit*.png", "residuals*.png", "autocorr*.png",
            "correlation.png", "recovery.json", "validation*.json", "validation*.png",
            "descent.json", "descent.png", "report.html", BEST_ITERATE),
    "report": ("report.html",),
    "predict": ("validation*.json", "validation*.png"),
    "make-drop": ("log.csv", "map.toml", "truth.json", "system.toml", "README.md"),
    "simulate": ("trajectory.csv", "summary.json", "trajectory.png", "*_history.csv",
                 "*_history.png"),
    "montecarlo": ("members.csv", "summary.json", "footprint.png", "histograms.png"),
    "sensitivity": ("sensitivity.json", "tornado.png", "sobol.png"),
    "design": ("controls.toml", "schedule.png", "design.json"),
}  # fmt: skip


def _probe_dir(path: str) -> None:
    """Create and remove a file in the folder `path` (OSError if it cannot)."""
    fd, tmp = tempfile.mkstemp(dir=path, prefix=".tmp-kitejax-probe-")
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _existing_ancestor(path: str) -> str:
    p = os.path.abspath(path)
    while not os.path.lexists(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    return p


def check_out(path: str | os.PathLike, verb: str, force: bool = False) -> OutputFolder:
    """Check the output folder `path` of `verb` before any work (see the module
    docstring); returns its `OutputFolder`. Creates nothing."""
    path = os.fspath(path)
    if os.path.lexists(path) and not os.path.isdir(path):
        raise ValueError(
            f"--out {path!r} is a file: --out names a folder (kitejax writes "
            f"several files there); give a new or existing folder"
        )
    where = path if os.path.isdir(path) else _existing_ancestor(path)
    if not os.path.isdir(where):
        raise ValueError(
            f"--out {path!r}: {where!r} is a file, not a folder, so the output folder "
            f"cannot be created"
        )
    try:
        _probe_dir(where)
    except OSError as e:
        what = "the folder" if where == os.path.abspath(path) else f"its parent {where!r}"
        raise ValueError(
            f"--out {path!r}: {what} is not writable ({e.strerror or e}); choose "
            f"another output folder"
        ) from None
    folder = OutputFolder(path, force=force)
    foreign = folder.foreign(OUTPUTS.get(verb, ("*",)))
    if foreign:
        raise ValueError(
            f"--out {path!r} holds {', '.join(foreign)}, which kitejax did not write "
            f"(not in its {MANIFEST}, or changed since) and 'kitejax {verb}' would "
            f"replace: choose another folder, or give --force to replace them"
        )
    return folder
