"""Where a command's time goes: a small stage recorder, and progress lines.

The command line runs inside `recording(...)`; its stages are marked with
`with stage("simulating"):`. Each stage's row is its own wall time (a stage inside
another is charged to the inner one), less the time JAX spent during it tracing
Python functions to programs, lowering them to XLA and compiling them (or loading
them from the persistent compilation cache): those are rows of their own, taken from
JAX's monitoring events. What no stage covers is the row "other". With `timings=True`
the recorder prints a table at the end whose rows add up to the command's wall time
(from the start of the process when the command is the program).

While a stage runs for more than 2 s, a progress line on stderr says which and for how
long ("simulating (12 s) ..."), updated every few seconds: only when stderr is a
terminal or `progress=True`.

This module imports nothing heavy at import time; JAX is imported only to listen to
its events once a recording starts.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time

__all__ = ["Recorder", "recording", "said", "stage", "timings_from_env"]

ENV_VAR = "KITEJAX_TIMINGS"
SILENT_S = 2.0  # a stage running this long without a line gets a progress line
EVERY_S = 3.0  # at most one progress update this often
# JAX monitoring event -> row
JAX_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "tracing (JAX)",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lowering to XLA (JAX)",
    "/jax/core/compile/backend_compile_duration": "compiling or cache load (XLA)",
}
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"

_active: Recorder | None = None
_listening = False
_lock = threading.Lock()


def timings_from_env() -> bool:
    """Whether `KITEJAX_TIMINGS` asks for the timings table (1, true, yes, on)."""
    return os.environ.get(ENV_VAR, "").strip().lower() in ("1", "true", "yes", "on")


def process_age_s() -> float | None:
    """Seconds since this process started (Linux `/proc`), else None."""
    try:
        with open("/proc/self/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open("/proc/uptime", encoding="ascii") as f:
            uptime = float(f.read().split()[0])
        return max(uptime - int(fields[19]) / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class Recorder:
    """Stage times of one command (wall seconds, exclusive of inner stages and of the
    JAX compilation events that happened inside them)."""

    def __init__(self, progress: bool = False, stream=None, before_s: float = 0.0):
        self.stream = stream if stream is not None else sys.stderr
        self.progress = progress
        self.t0 = time.perf_counter()
        self.c0 = time.process_time()
        self.before_s = before_s  # process start-up before the recording began
        self.rows: dict[str, float] = {}
        self.jax_rows: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.cache_hits = 0
        self.stack: list[list] = []  # [name, resumed at, started at]
        self._deduct: dict[str, float] = {}
        self._last_line = 0.0
        self._shown = False
        self._stop = threading.Event()
        self._thread = None
        self.want_table = False

    # -- stages --
    def enter(self, name: str) -> None:
        now = time.perf_counter()
        with _lock:
            if self.stack:
                self._charge(self.stack[-1], now)
            self.stack.append([name, now, now])
            self._last_line = now

    def exit(self) -> None:
        now = time.perf_counter()
        with _lock:
            top = self.stack.pop()
            self._charge(top, now)
            if self.stack:
                self.stack[-1][1] = now
            self._last_line = now
            self._clear_line()

    def _charge(self, entry, now) -> None:
        name = entry[0]
        self.rows[name] = self.rows.get(name, 0.0) + (now - entry[1])
        entry[1] = now

    def jax_event(self, event: str, seconds: float) -> None:
        row = JAX_EVENTS.get(event)
        if row is None:
            return
        with _lock:
            self.jax_rows[row] = self.jax_rows.get(row, 0.0) + seconds
            self.counts[row] = self.counts.get(row, 0) + 1
            where = self.stack[-1][0] if self.stack else None
            self._deduct[where] = self._deduct.get(where, 0.0) + seconds

    # -- the table --
    def table(self) -> list[tuple[str, float]]:
        """`[(row, wall s)]`: start-up, the stages, the JAX rows and "other"; the rows
        add up to the total wall time (the last row, "total")."""
        now = time.perf_counter()
        with _lock:
            for entry in self.stack:  # still open (an error): charge them so far
                self._charge(entry, now)
            rows = (
                [("start-up (Python, imports)", self.before_s)] if self.before_s else []
            )
            for name, wall in self.rows.items():
                rows.append((name, max(wall - self._deduct.get(name, 0.0), 0.0)))
            for name, wall in self.jax_rows.items():
                label = f"{name}, {self.counts[name]} programs"
                if name.startswith("compiling") and self.cache_hits:
                    label += f", {self.cache_hits} from the cache"
                rows.append((label, wall))
        total = self.before_s + (now - self.t0)
        other = total - sum(w for _, w in rows)
        rows.append(("other", max(other, 0.0)))
        rows.append(("total", total))
        return rows

    def format_table(self) -> str:
        rows = self.table()
        total = rows[-1][1]
        cpu = time.process_time() - self.c0
        width = max(len(name) for name, _ in rows)
        lines = [f"timings (wall s; CPU {cpu:.2f} s since the command began):"]
        for name, wall in rows:
            share = 100.0 * wall / total if total > 0 else 0.0
            lines.append(f"  {name:<{width}}  {wall:8.2f}  {share:5.1f} %")
        return "\n".join(lines)

    # -- progress lines --
    def show_progress(self) -> None:
        """Switch progress lines on (from now)."""
        self.progress = True
        self.start_progress()

    def start_progress(self) -> None:
        if not self.progress or self._thread is not None:
            return
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def stop_progress(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        with _lock:
            self._clear_line()

    def _watch(self) -> None:
        while not self._stop.wait(0.25):
            now = time.perf_counter()
            with _lock:
                if not self.stack or now - self._last_line < SILENT_S:
                    continue
                if self._shown and now - self._last_line < EVERY_S:
                    continue
                name, _, started = self.stack[-1]
                self._write_line(f"{name} ({now - started:.0f} s) ...")
                self._last_line = now

    def _tty(self) -> bool:
        try:
            return bool(self.stream.isatty())
        except (AttributeError, ValueError):
            return False

    def _write_line(self, text: str) -> None:
        try:
            if self._tty():
                self.stream.write("\r\x1b[K" + text)
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):
            return
        self._shown = True

    def _clear_line(self) -> None:
        if self._shown and self._tty():
            try:
                self.stream.write("\r\x1b[K")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self._shown = False


@contextlib.contextmanager
def stage(name: str):
    """Mark a stage of the running command (does nothing outside `recording`)."""
    rec = _active
    if rec is None:
        yield
        return
    rec.enter(name)
    try:
        yield
    finally:
        rec.exit()


def current_stage() -> str | None:
    """The innermost running stage's name (None outside `recording` or any stage)."""
    rec = _active
    if rec is None:
        return None
    with _lock:
        return rec.stack[-1][0] if rec.stack else None


def said() -> None:
    """Tell the recorder that the command printed a progress message of its own
    (clears a progress line and restarts the 2 s silence count)."""
    rec = _active
    if rec is not None:
        with _lock:
            rec._clear_line()
            rec._last_line = time.perf_counter()


def _on_jax_duration(event: str, duration: float, **kwargs) -> None:
    rec = _active
    if rec is not None:
        rec.jax_event(event, duration)


def _on_jax_event(event: str, **kwargs) -> None:
    rec = _active
    if rec is not None and event == CACHE_HIT_EVENT:
        rec.cache_hits += 1


def listen_to_jax() -> None:
    """Count JAX's tracing, lowering and compilation events in the running recording
    (imports JAX)."""
    global _listening
    if _listening:
        return
    from jax import monitoring

    monitoring.register_event_duration_secs_listener(_on_jax_duration)
    monitoring.register_event_listener(_on_jax_event)
    _listening = True


@contextlib.contextmanager
def recording(
    timings: bool | None = None,
    progress: bool = False,
    from_process_start: bool = False,
    listen: bool = True,
):
    """Record the stages of what runs inside; print the timings table to stderr at
    the end when `timings` (default: `KITEJAX_TIMINGS`), and progress lines while a
    stage runs long when `progress` or stderr is a terminal. `from_process_start`:
    count the process's start-up before this call as a row (for the command line as
    the program).

    Yields the `Recorder`; setting its `want_table` or calling `show_progress()` inside
    decides later (after the command line is parsed). `listen=False` leaves JAX
    unimported until `listen_to_jax()` is called (the command line's `--version` must
    not load JAX).
    """
    global _active
    before = (process_age_s() or 0.0) if from_process_start else 0.0
    rec = Recorder(progress=progress or _is_tty(sys.stderr), before_s=before)
    rec.want_table = timings_from_env() if timings is None else bool(timings)
    previous, _active = _active, rec
    rec.start_progress()
    try:
        if listen:
            with stage("import (JAX)"):
                listen_to_jax()
        yield rec
    finally:
        rec.stop_progress()
        _active = previous
        if rec.want_table:
            print(rec.format_table(), file=sys.stderr, flush=True)


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
