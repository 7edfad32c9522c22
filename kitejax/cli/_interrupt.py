"""Ctrl-C for the command line: one line and exit code 130, within a second or two.

Python raises `KeyboardInterrupt` only when the main thread next runs Python code;
while it waits on a compilation or a long compiled step (seconds to a minute) nothing
would happen. [`interrupt_handling`][] therefore also watches the signal from a
thread (through `signal.set_wakeup_fd`, written by the C-level handler at once): if
the main thread has not begun to handle it after `GRACE_S`, the watcher runs the
registered rescue actions (a fit's writes its best iterate so far), prints the
one line and ends the process with exit code 130. A second Ctrl-C ends it at once.

kitejax installs this handler also when it was started with SIGINT ignored (a
background job of a non-interactive shell), so `kill -INT` always stops it.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

__all__ = [
    "EXIT_INTERRUPTED",
    "Interrupted",
    "hard_exit",
    "interrupt_handling",
    "rescue",
]

EXIT_INTERRUPTED = 130
GRACE_S = 1.5  # the main thread's time to react before the watcher ends the process
UNWIND_S = 10.0  # its time to finish once it reacted (rescues, the line)


class Interrupted(KeyboardInterrupt):
    """A Ctrl-C with the line the command line prints for it."""

    def __init__(self, line: str):
        super().__init__(line)
        self.line = line


class _State:
    def __init__(self):
        self.count = 0
        self.handled = threading.Event()  # the main thread began handling it
        self.lock = threading.Lock()
        self.rescues: list[Callable[[], str | None]] = []
        self.done = False
        self.exiting = threading.Event()  # the watcher ends the process


_STATE: list[_State] = []


def _finish_line(notes: list[str]) -> str:
    tail = "; ".join(n for n in notes if n)
    return "kitejax: interrupted (Ctrl-C)" + (f"; {tail}" if tail else "")


def run_rescues() -> list[str]:
    """Run the registered rescue actions once (main thread or watcher, whichever
    comes first); their notes (e.g. "best iterate so far in out/best-iterate.json")."""
    if not _STATE:
        return []
    st = _STATE[-1]
    with st.lock:
        if st.done:
            return []
        st.done = True
        notes = []
        for fn in st.rescues:
            try:
                note = fn()
            except Exception as e:  # a rescue must not hide the interrupt
                note = f"could not keep the best iterate ({e})"
            if note:
                notes.append(note)
        return notes


@contextlib.contextmanager
def rescue(fn: Callable[[], str | None]):
    """Register `fn` (returning a note or None) to run on Ctrl-C while active."""
    if not _STATE:
        yield
        return
    st = _STATE[-1]
    st.rescues.append(fn)
    try:
        yield
    finally:
        st.rescues.remove(fn)


def interrupted_line() -> str:
    """The line for a Ctrl-C handled by the main thread (runs the rescues)."""
    if _STATE and _STATE[-1].exiting.is_set():  # the watcher prints and ends it
        time.sleep(UNWIND_S)
    return _finish_line(run_rescues())


def hard_exit(line: str) -> None:
    """Print `line` on stderr and end the process at once with exit code 130 (no
    interpreter shutdown, which would wait for device work in flight)."""
    with contextlib.suppress(Exception):
        sys.stdout.flush()
    with contextlib.suppress(Exception):
        sys.stderr.write(line + "\n")
        sys.stderr.flush()
    os._exit(EXIT_INTERRUPTED)


def _watch(st: _State, rfd: int, stop: threading.Event) -> None:
    """The watcher thread: on SIGINT, give the main thread `GRACE_S` to react."""
    while not stop.is_set():
        try:
            data = os.read(rfd, 64)
        except OSError:
            return
        if stop.is_set() or not data:
            return
        if signal.SIGINT not in data:
            continue
        deadline = time.monotonic() + GRACE_S
        while time.monotonic() < deadline and not stop.is_set():
            if st.handled.wait(0.05):
                break
        if stop.is_set():
            return
        if st.handled.is_set():  # the main thread handles it: let it finish
            if stop.wait(UNWIND_S):
                return
            hard_exit(_finish_line(["stopped (the command did not end in time)"]))
        # the main thread is inside compiled code (a compilation, a solver step)
        st.exiting.set()
        hard_exit(_finish_line(run_rescues()))


def _on_sigint(signum, frame) -> None:
    st = _STATE[-1]
    st.count += 1
    st.handled.set()
    if st.count > 1:
        hard_exit(_finish_line(["stopped at once (second Ctrl-C)"]))
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupt_handling():
    """Install the Ctrl-C handling of the command line (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    st = _State()
    _STATE.append(st)
    rfd, wfd = os.pipe()
    os.set_blocking(wfd, False)
    stop = threading.Event()
    old_handler = signal.signal(signal.SIGINT, _on_sigint)
    old_fd = signal.set_wakeup_fd(wfd, warn_on_full_buffer=False)
    watcher = threading.Thread(
        target=_watch, args=(st, rfd, stop), name="kitejax-ctrl-c", daemon=True
    )
    watcher.start()
    try:
        yield st
    finally:
        st.handled.set()
        stop.set()
        signal.set_wakeup_fd(old_fd)
        signal.signal(
            signal.SIGINT, old_handler if old_handler is not None else signal.SIG_DFL
        )
        with contextlib.suppress(OSError):
            os.write(wfd, b"\0")  # wake the watcher
        watcher.join(1.0)
        for fd in (rfd, wfd):
            with contextlib.suppress(OSError):
                os.close(fd)
        _STATE.pop()
