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


def _bench_common():
    import importlib.util as iu

    spec = iu.spec_from_file_location(
        "_bench_common", ROOT / "experiments" / "_bench_common.py"
    )
    module = iu.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_benchmark_script_has_one_table_on_the_benchmarks_page():
    page = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    for script in sorted((ROOT / "experiments").glob("bench_*.py")):
        name = script.stem
        assert page.count(f"<!-- bench: {name} -->") == 1, name
        assert page.count(f"<!-- /bench: {name} -->") == 1, name
        block = page.split(f"<!-- bench: {name} -->")[1].split("<!-- /bench:")[0]
        assert "|---|" in block and "Machine:" in block and "Command:" in block, name


def test_write_docs_replaces_only_its_block(tmp_path):
    bc = _bench_common()
    page = tmp_path / "benchmarks.md"
    original = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    page.write_text(original, encoding="utf-8")
    table = "| a | b |\n|---|---|\n| 1 | 2 |"
    bc.write_docs("bench_tether", table, "python experiments/bench_tether.py", str(page))
    text = page.read_text(encoding="utf-8")
    block = text.split("<!-- bench: bench_tether -->")[1].split("<!-- /bench:")[0]
    assert "| 1 | 2 |" in block and "Python" in block
    assert "`python experiments/bench_tether.py`" in block
    assert "| 10 | 1e6 | Dopri5 |" not in text  # the old table is gone
    # everything outside the block is unchanged
    before, after = original.split("<!-- bench: bench_tether -->")
    assert text.startswith(before)
    assert text.endswith(after.split("<!-- /bench: bench_tether -->")[1])
    with pytest.raises(ValueError, match="no block"):
        bc.write_docs("bench_nothing", table, "cmd", str(page))
