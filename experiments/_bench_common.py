"""Shared helpers of the ensemble benchmarks (`bench_*_ensemble.py`, `bench_scaling.py`,
`bench_gradients.py`): host devices, timing in wall and CPU time."""

import os
import sys
import time


def set_host_devices(n: int) -> None:
    """Ask XLA for `n` CPU devices (must run before `jax` is imported, as a user must
    do: `XLA_FLAGS=--xla_force_host_platform_device_count=N`)."""
    if "jax" in sys.modules:
        raise RuntimeError("set_host_devices must run before jax is imported")
    flag = f"--xla_force_host_platform_device_count={n}"
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


def timed(fn, repeats):
    """`(output, first call wall s, min wall s, min CPU s)` of `fn()` over later calls.

    CPU time (`time.process_time`, all threads of this process) is the fairer measure
    of single-threaded code on a machine shared with other jobs; wall time is the one
    that counts for runs sharded over several host devices (several threads).
    """
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return out, first, min(walls), min(cpus)


def timed_once(fn):
    """`(output, wall s, CPU s)` of one call of `fn()`."""
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0, time.process_time() - c0


def entry(wall, cpu, members, **more):
    """A result row: per-member wall and CPU microseconds plus `more`."""
    return dict(
        us_per_member=wall / members * 1e6, cpu_us_per_member=cpu / members * 1e6, **more
    )


def load_line() -> str:
    """The 1-minute load average and the core count, for the record."""
    try:
        la = os.getloadavg()[0]
    except OSError:
        return f"{os.cpu_count()} cores"
    return f"{os.cpu_count()} cores, load average {la:.1f} at the start"


DOCS_PAGE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs",
                         "benchmarks.md")  # fmt: skip


def machine_line() -> str:
    """The machine, the library versions and the load, for a benchmark table."""
    import platform
    from importlib import metadata

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "-"

    cpu = platform.processor() or platform.machine()
    libs = ", ".join(f"{n} {version(n)}" for n in ("kitejax", "jax", "diffrax"))
    return (f"{cpu}, {platform.system()}, Python {platform.python_version()}, {libs}; "
            f"{load_line()}")  # fmt: skip


def docs_block(name: str, table: str, command: str) -> str:
    """The text of benchmark `name`'s block on the benchmarks page: its table, the
    machine and versions, the date and the command that produced it."""
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return (f"<!-- bench: {name} -->\n{table.strip()}\n\n"
            f"Machine: {machine_line()}; measured {stamp}. Command: `{command}`.\n"
            f"<!-- /bench: {name} -->")  # fmt: skip


def write_docs(name: str, table: str, command: str, page: str = DOCS_PAGE) -> str:
    """Replace benchmark `name`'s block (between `<!-- bench: name -->` and
    `<!-- /bench: name -->`) on the benchmarks page by `docs_block(...)`, atomically;
    the rest of the page is kept. Raises `ValueError` if the page has no such block."""
    from kitejax import atomic_write_text

    with open(page, encoding="utf-8") as f:
        text = f.read()
    start, end = f"<!-- bench: {name} -->", f"<!-- /bench: {name} -->"
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{page}: no block {start} ... {end}")
    atomic_write_text(page, text[:i] + docs_block(name, table, command)
                      + text[j + len(end):])  # fmt: skip
    return page
