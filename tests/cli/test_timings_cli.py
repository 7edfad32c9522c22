"""`kitejax --timings`: the table of where a command's time went adds up to the
command's wall time measured from outside the process."""

import os
import re
import subprocess
import sys
import time

import pytest

from kitejax.cli import main

ROW = re.compile(r"^  (.+?)\s+(\d+\.\d\d)\s+(\d+\.\d) %$")


def _table(stderr: str) -> dict[str, float]:
    head = stderr.index("timings (wall s; CPU ")
    rows = {}
    for line in stderr[head:].splitlines()[1:]:
        m = ROW.match(line)
        if m:
            rows[m.group(1)] = float(m.group(2))
    return rows


def test_timings_add_up_to_the_wall_time_of_the_process(repo_root, tmp_path):
    env = dict(os.environ, PYTHONPATH=str(repo_root), KITEJAX_CACHE_DIR=str(tmp_path))
    argv = [sys.executable, "-m", "kitejax.cli", "--timings", "trim",
            "data/systems/planar_1964.toml"]  # fmt: skip
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=repo_root, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr
    rows = _table(p.stderr)
    for name in ("start-up (Python, imports)", "loading files", "trimming", "other"):
        assert name in rows, p.stderr
    assert any(k.startswith("compiling or cache load (XLA)") for k in rows)
    total = rows.pop("total")
    assert sum(rows.values()) == pytest.approx(total, abs=0.01 * len(rows))
    assert total == pytest.approx(wall, rel=0.05), (wall, p.stderr)
    assert "equilibrium descent" in p.stdout  # the command's own output is unchanged


@pytest.mark.parametrize("where", ["after", "env"])
def test_timings_after_the_verb_or_from_the_environment(
    where, capsys, monkeypatch, repo_root
):
    argv = ["stability", str(repo_root / "data/systems/planar_1964.toml"), "--no-cache"]
    if where == "after":
        argv.append("--timings")
    else:
        monkeypatch.setenv("KITEJAX_TIMINGS", "1")
    assert main(argv) == 0
    err = capsys.readouterr().err
    rows = _table(err)
    assert "stability analysis" in rows and "loading files" in rows
    assert "start-up (Python, imports)" not in rows  # in-process: from main() on


def test_no_table_without_the_flag(capsys, monkeypatch, repo_root):
    monkeypatch.delenv("KITEJAX_TIMINGS", raising=False)
    system = str(repo_root / "data/systems/planar_1964.toml")
    assert main(["trim", system, "--no-cache"]) == 0
    assert "timings (" not in capsys.readouterr().err


def test_import_kitejax_does_not_import_matplotlib(repo_root):
    code = "import sys, kitejax, kitejax.cli; print('matplotlib' in sys.modules)"
    env = dict(os.environ, PYTHONPATH=str(repo_root))
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                       text=True, check=True)  # fmt: skip
    assert p.stdout.strip() == "False"
