"""The documentation site builds with `mkdocs build --strict`: a broken link, a missing
page, an unresolved cross-reference in a docstring or a page missing from the
navigation fails the build, and so this test."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("mkdocs") is None
    or importlib.util.find_spec("mkdocstrings_handlers") is None,
    reason="mkdocs / mkdocstrings-python not installed (the test extra installs them)",
)


def test_mkdocs_build_strict(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["NO_MKDOCS_2_WARNING"] = "1"
    site = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-8000:]
    assert (site / "index.html").is_file()
    # the generated pages carry generated content
    cli = (site / "cli" / "index.html").read_text(encoding="utf-8")
    assert "kitejax fit" in cli and "--free" in cli
    api = (site / "api" / "physics" / "index.html").read_text(encoding="utf-8")
    assert "kirchhoff_accelerations" in api
