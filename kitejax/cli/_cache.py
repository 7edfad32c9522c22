"""JAX's persistent compilation cache for the command line.

Compiling the simulation, its Jacobian and the solver step is most of a short fit's wall
time; with the cache a second `kitejax fit` of the same problem (same shapes, same
system class, same JAX version) loads the compiled executables from disk instead.

Location, first found: `--cache-dir DIR`; the environment variable `KITEJAX_CACHE_DIR`;
`$XDG_CACHE_HOME/kitejax/jax`; `~/.cache/kitejax/jax`. `--no-cache` turns it off.
Every computation is stored (`MIN_COMPILE_TIME_S = 0`): a command compiles dozens of
small programs (array constructors, the outputs along a trajectory, small reductions),
and reading one back takes milliseconds where compiling it takes tens of milliseconds,
more on a busy machine; the entries are small.

JAX does not store computations that call back into Python, and equinox's runtime
checks (`eqx.error_if`, inside diffrax, optimistix and lineax) are such callbacks by
default. With the cache on, the CLI therefore sets equinox's documented error mode
`EQX_ON_ERROR=nan` (a failed check returns NaN instead of raising) unless the
environment sets `EQX_ON_ERROR` itself: the simulation then reports the failure in
its `success` flag and the fit as a non-finite cost (status "diverged"), as for any
other numerical failure.
"""

from __future__ import annotations

import argparse
import os

__all__ = ["MIN_COMPILE_TIME_S", "add_cache_arguments", "cache_dir", "configure_cache"]

ENV_VAR = "KITEJAX_CACHE_DIR"
MIN_COMPILE_TIME_S = 0.0


def cache_dir(explicit: str | None = None) -> str:
    """The cache folder: `explicit`, else `$KITEJAX_CACHE_DIR`, else
    `$XDG_CACHE_HOME/kitejax/jax`, else `~/.cache/kitejax/jax`."""
    if explicit:
        return os.path.abspath(os.path.expanduser(explicit))
    env = os.environ.get(ENV_VAR)
    if env:
        return os.path.abspath(os.path.expanduser(env))
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(
        os.path.expanduser("~"), ".cache"
    )
    return os.path.join(xdg, "kitejax", "jax")


def add_cache_arguments(p: argparse.ArgumentParser) -> None:
    """Add `--no-cache` and `--cache-dir` to a (sub)parser."""
    g = p.add_argument_group("compilation cache")
    g.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use JAX's persistent compilation cache",
    )
    g.add_argument(
        "--cache-dir",
        default=None,
        help=f"compilation cache folder (default: ${ENV_VAR}, else "
        "$XDG_CACHE_HOME/kitejax/jax or ~/.cache/kitejax/jax)",
    )


def configure_cache(args: argparse.Namespace):
    """Switch JAX's persistent compilation cache on (before anything is compiled).

    **Returns:** `(folder or None when --no-cache, restore)`: calling `restore()` puts
    the JAX settings and equinox's error mode back as they were (the CLI does so when
    a command returns, so that an in-process caller such as a test keeps its own
    settings for what it traces afterwards).
    """
    import jax

    before = {
        k: getattr(jax.config, k)
        for k in (
            "jax_compilation_cache_dir",
            "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes",
        )
    }

    def restore_jax():
        for k, v in before.items():
            jax.config.update(k, v)

    if getattr(args, "no_cache", False):
        jax.config.update("jax_compilation_cache_dir", None)
        return None, restore_jax
    path = cache_dir(getattr(args, "cache_dir", None))
    os.makedirs(path, exist_ok=True)
    restore_errors = _errors_as_nan()
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    def restore():
        restore_jax()
        restore_errors()

    return path, restore


def _errors_as_nan():
    """equinox's runtime checks as NaN, not host callbacks (cacheable), unless the
    environment chose an `EQX_ON_ERROR` mode. Returns a function undoing it."""
    if "EQX_ON_ERROR" in os.environ:
        return lambda: None
    os.environ["EQX_ON_ERROR"] = "nan"
    try:  # equinox reads the variable at import; the CLI imports it first
        import equinox._errors as errors
    except ImportError:  # pragma: no cover - other equinox layout
        errors = None
    old = getattr(errors, "EQX_ON_ERROR", None)
    if old == "raise":
        errors.EQX_ON_ERROR = "nan"

    def restore():
        os.environ.pop("EQX_ON_ERROR", None)
        if old is not None:
            errors.EQX_ON_ERROR = old

    return restore
