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
