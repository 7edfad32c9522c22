"""The stage recorder behind `kitejax --timings` and the progress lines."""

import io
import re
import time

import jax
import jax.numpy as jnp
import pytest

from kitejax import _stages
from kitejax._stages import Recorder, recording, stage


def _rows(rec):
    return dict(rec.table())


def test_nested_stages_are_charged_to_the_innermost_and_add_up():
    t0 = time.perf_counter()
    with recording(timings=False) as rec:
        with stage("outer"):
            time.sleep(0.10)
            with stage("inner"):
                time.sleep(0.20)
            time.sleep(0.10)
        time.sleep(0.05)  # no stage: "other"
        rows = _rows(rec)
    wall = time.perf_counter() - t0
    assert rows["outer"] == pytest.approx(0.20, abs=0.05)
    assert rows["inner"] == pytest.approx(0.20, abs=0.05)
    assert rows["other"] >= 0.04
    parts = sum(v for k, v in rows.items() if k != "total")
    assert parts == pytest.approx(rows["total"], rel=1e-9)
    assert rows["total"] == pytest.approx(wall, rel=0.05)


def test_jax_compilation_is_a_row_of_its_own_not_the_stage_s():
    scale = float(time.time() % 1.0) + 2.0  # a program no other test has compiled

    def f(x):
        for _ in range(30):
            x = jnp.sin(x) * scale + jnp.cos(x)
        return x

    with recording(timings=False) as rec:
        t0 = time.perf_counter()
        with stage("first call"):
            jax.block_until_ready(jax.jit(f)(jnp.ones(4)))
        spent = time.perf_counter() - t0
        rows = _rows(rec)
    jax_rows = {k: v for k, v in rows.items() if "(JAX)" in k or "(XLA)" in k}
    tracing = [k for k in jax_rows if k.startswith("tracing")]
    compiling = [k for k in jax_rows if k.startswith("compiling")]
    assert tracing and compiling, rows
    assert "1 programs" in tracing[0] or "programs" in tracing[0]
    assert sum(jax_rows.values()) > 0
    # the stage keeps only what JAX did not report: together they are its wall time
    assert rows["first call"] + sum(jax_rows.values()) == pytest.approx(spent, abs=0.05)
    assert rows["first call"] < spent


def test_the_table_names_the_stages_and_prints_at_the_end(capsys):
    with recording(timings=True):
        with stage("loading files"):
            time.sleep(0.01)
    err = capsys.readouterr().err
    assert err.startswith("timings (wall s; CPU ")
    for name in ("loading files", "other", "total", "import (JAX)"):
        assert name in err


def test_a_long_stage_says_so_when_asked(capsys):
    with recording(timings=False, progress=True):
        with stage("compiling the test program"):
            time.sleep(2.8)
    err = capsys.readouterr().err
    assert re.search(r"^compiling the test program \([23] s\) \.\.\.$", err, re.M), err


def test_no_progress_lines_unless_asked_or_a_terminal(capsys):
    with recording(timings=False, progress=False):
        with stage("quiet stage"):
            time.sleep(2.4)
    assert "quiet stage" not in capsys.readouterr().err


def test_progress_line_on_a_terminal_is_rewritten_in_place():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    out = Tty()
    rec = Recorder(progress=True, stream=out)
    rec.enter("long stage")
    rec.stack[-1][2] -= 5.0  # started five seconds ago
    rec._last_line -= 5.0
    rec.start_progress()
    time.sleep(0.6)
    rec.exit()
    rec.stop_progress()
    text = out.getvalue()
    assert "\r\x1b[Klong stage (5 s) ..." in text
    assert text.endswith("\r\x1b[K")  # cleared when the stage ended


def test_stage_outside_a_recording_does_nothing():
    assert _stages._active is None
    with stage("nothing records this"):
        pass
    assert _stages._active is None


@pytest.mark.parametrize(
    "value, expected", [("1", True), ("yes", True), ("0", False), ("", False)]
)
def test_timings_from_the_environment(monkeypatch, value, expected):
    monkeypatch.setenv("KITEJAX_TIMINGS", value)
    assert _stages.timings_from_env() is expected


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_study_progress_bar_is_labelled_by_the_stage_and_moves_line_by_line():
    """A study's bar says which stage it belongs to (not "monte carlo" during a
    tornado); written to a file or a pipe, each chunk is a line of its own, while a
    terminal gets one line redrawn in place."""
    from kitejax.analysis._montecarlo import _Progress

    log = io.StringIO()
    with recording(timings=False), stage("tornado"):
        bar = _Progress(4, True, stream=log)
        for done in (2, 4):
            bar.update(done, 0)
    lines = log.getvalue().splitlines()
    assert [ln.split(" [")[0] for ln in lines] == ["tornado", "tornado"]
    assert "2/4 members" in lines[0] and "4/4 members" in lines[1]
    assert "\r" not in log.getvalue()

    tty = _Tty()
    bar = _Progress(4, True, stream=tty)  # outside any stage
    bar.update(2, 1)
    bar.update(4, 1)
    text = tty.getvalue()
    assert text.startswith("\rmonte carlo [") and text.count("\r") == 2
    assert text.endswith("\n") and text.count("\n") == 1
