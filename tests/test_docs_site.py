"""The documentation site builds with `mkdocs build --strict`: a broken link, a missing
page, an unresolved cross-reference in a docstring or a page missing from the
navigation fails the build, and so this test."""

from __future__ import annotations

import importlib.util
import os
import re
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


def test_every_benchmark_script_can_write_its_table():
    """Each `bench_*.py` takes `--write-docs` and writes its own block, so no table on
    the benchmarks page is maintained by hand."""
    for script in sorted((ROOT / "experiments").glob("bench_*.py")):
        src = script.read_text(encoding="utf-8")
        assert '"--write-docs"' in src, script.name
        assert any(f"write_docs({q}{script.stem}{q}" in src for q in "\"'"), script.name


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


RUNNABLE_RE = re.compile(r"<!-- runnable -->\n```(\w+)\n(.*?)```", re.DOTALL)


def _runnable_blocks():
    out = []
    for page in sorted((ROOT / "docs").rglob("*.md")):
        text = page.read_text(encoding="utf-8")
        for i, m in enumerate(RUNNABLE_RE.finditer(text)):
            out.append(pytest.param(m.group(1), m.group(2), id=f"{page.stem}-{i}"))
    return out


def _numbers(text: str) -> set[str]:
    return set(re.findall(r"-?\d+\.\d{3,}", text))


@pytest.mark.parametrize("language, code", _runnable_blocks())
def test_runnable_blocks(language, code, tmp_path):
    """Code blocks marked `<!-- runnable -->` run from the repository root: Python
    blocks as scripts, console blocks as `kitejax` commands whose printed numbers must
    all appear in the real output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["KITEJAX_CACHE_DIR"] = str(tmp_path / "cache")
    if language == "python":
        script = tmp_path / "block.py"
        script.write_text(code, encoding="utf-8")
        proc = subprocess.run([sys.executable, str(script)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=1200)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-4000:]
        return
    assert language == "console", language
    commands = [line[2:] for line in code.splitlines() if line.startswith("$ ")]
    expected = "\n".join(line for line in code.splitlines() if not line.startswith("$ "))
    output = ""
    for command in commands:
        args = command.split()
        assert args[0] == "kitejax", command
        cmd = [sys.executable, "-m", "kitejax.cli", *args[1:]]
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=1200)  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-4000:]
        output += proc.stdout
    missing = _numbers(expected) - _numbers(output)
    assert not missing, f"documented numbers not printed: {sorted(missing)}"
