"""The `kitejax` command line.

`kitejax stability|simulate|trim FILE` dispatch on the system file's `[system] kind`;
`kitejax fit LOG --system FILE --free NAMES...` runs an identification;
`kitejax montecarlo FILE --samples N --out DIR` and `kitejax sensitivity FILE --out DIR`
run the studies of a system file's `[montecarlo]` / `[sensitivity]` tables. The CLI
always computes in float64.

Every verb that writes checks its `--out` folder before any work
(`kitejax.cli._outdir`), never replaces a file kitejax did not write there unless
`--force`, and writes atomically with the umask's permissions (`kitejax._atomic`).
Exit codes: 0 success, 1 a fit or simulation that did not converge or failed, 2 bad
input or any operating-system error (one line on stderr, no traceback), 130
interrupted by Ctrl-C (`kitejax.cli._interrupt`). Warnings are printed once each, as
one line `warning: <text>`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings

from .._stages import recording, stage

__all__ = ["main"]

# kind -> module providing the CLI commands `stability`, `simulate`, `trim`
# (functions `(system, doc, args) -> int`).
CLI_MODULES: dict[str, str] = {
    "planar-parachute-load": "kitejax.cli._planar",
    "canopy-payload": "kitejax.cli._canopy",
    # tethered multi-body kinds
    "wind-kite": "kitejax.cli._tethered",
    "canopy-riser-payload": "kitejax.cli._tethered",
    # point-mass descent under recovery phases
    "point-mass-descent": "kitejax.cli._descent",
    "ground-kite": "kitejax.cli._groundkite",  # -kite
}


def _system_command(command: str, args: argparse.Namespace) -> int:
    from .._toml import load_toml
    from ..config._system_file import load_system, system_kind

    with stage("loading files"):
        doc = load_toml(args.file)
        kind = system_kind(doc)
    with stage("import (kitejax)"):
        module = importlib.import_module(CLI_MODULES[kind])
    handler = getattr(module, command, None)
    if handler is None:
        print(
            f"kitejax {command}: not available for system kind {kind!r}", file=sys.stderr
        )
        return 2
    with stage("loading files"):
        system = load_system(doc)
    return int(handler(system, doc, args) or 0)


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kitejax",
        description="Simulate parachute systems and identify their aerodynamics "
        "and apparent masses from flight logs.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    st = sub.add_parser("stability", help="equilibrium, linearisation and modes")
    st.add_argument("file", help="system file (TOML)")
    st.add_argument("--json", action="store_true", help="print one JSON object")

    tr = sub.add_parser("trim", help="equilibrium (trim) state of a system")
    tr.add_argument("file", help="system file (TOML)")
    tr.add_argument("--json", action="store_true", help="print one JSON object")

    si = sub.add_parser("simulate", help="integrate the nonlinear equations")
    si.add_argument("file", help="system file (TOML)")
    si.add_argument("--out", default=None, help="output folder (default: ./out/<name>)")
    si.add_argument("--t1", type=float, default=None, help="end time (overrides file)")
    si.add_argument("--no-plot", action="store_true", help="skip the figure")
    _add_force(si)

    fi = sub.add_parser("fit", help="fit free parameters to a flight log")
    fi.add_argument(
        "log",
        nargs="+",
        help="flight log (CSV) or virtual drop test folder; several: a joint fit",
    )
    fi.add_argument("--system", required=True, help="system file (TOML)")
    fi.add_argument("--free", nargs="+", default=None, help="names of free parameters")
    fi.add_argument("--map", default=None, help="channel map (TOML) for the CSV")
    fi.add_argument("--out", default=None, help="output folder")
    _add_force(fi)
    fi.add_argument(
        "--t0",
        type=float,
        default=None,
        help="fit the record from this time (s; overrides [fit] t0): samples whose "
        "measured instant (time stamp minus the channel's latency) is at or after it",
    )
    fi.add_argument(
        "--t1",
        type=float,
        default=None,
        help="fit the record up to this time (s; overrides [fit] t1), likewise",
    )
    fi.add_argument(
        "--start",
        choices=("given", "equation-error"),
        default=None,
        help="start values: the system file's (default) or an equation-error "
        "estimate of the aerodynamic weights (needs an attitude channel)",
    )
    fi.add_argument(
        "--horizons",
        type=float,
        nargs="+",
        default=None,
        help="growing-horizon continuation: fit the record up to these times (s) "
        "first (unstable systems, poor starts)",
    )
    # the whole initial state free
    fi.add_argument(
        "--free-initial",
        action="store_true",
        help="also free the whole initial state (position, velocity, rates and the "
        "attitude as y0.attitude[0..2], a rotation from the start attitude)",
    )
    # preset ties from the command line (kitejax.fit ties=)
    fi.add_argument(
        "--ties",
        choices=("preset", "none"),
        default="preset",
        help="keep the system's preset ties (default; e.g. axisymmetric "
        "lambda_22 -> lambda_22, lambda_33) or drop them all",
    )
    fi.add_argument(
        "--untie",
        nargs="+",
        default=None,
        metavar="NAME",
        help="drop the preset tie of a driving name, or a tied name from its tie",
    )
    fi.add_argument(
        "--tie",
        action="append",
        default=None,
        metavar="DRIVER=TERMS",
        help="add or replace a tie, e.g. 'lambda_26=-lambda_35' (terms NAME, -NAME, "
        "COEF*NAME, comma-separated); repeatable",
    )
    fi.add_argument("--no-plot", action="store_true", help="skip the figures")
    fi.add_argument("--quiet", action="store_true", help="no progress display")
    fi.add_argument(
        "--allow-misfit",
        action="store_true",
        help="exit 0 (not 3) when the fit converged but the model does not explain "
        "a channel (the verdict is still printed and written to fit.json)",
    )
    # (lambda_--profile NAME... (profile-likelihood intervals)
    from ._fit import add_profile_arguments

    add_profile_arguments(fi)

    md = sub.add_parser("make-drop", help="virtual drop test: simulate and record a log")
    md.add_argument("system", help="system file (TOML) with its initial state")
    md.add_argument("--out", required=True, help="output folder")
    md.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    md.add_argument("--t1", type=float, default=None, help="end time (overrides file)")
    md.add_argument("--sensors", default=None, help="sensor configuration (TOML)")
    _add_force(md)
    _add_study_parsers(sub)

    # -- practice verbs and options (kitejax.cli._practice), compilation cache --
    from ._cache import add_cache_arguments
    from ._practice import register

    register(sub)
    _add_force(sub.choices["predict"])
    for sp in sub.choices.values():
        add_cache_arguments(sp)
        _add_timing_arguments(sp, argparse.SUPPRESS)
    _add_timing_arguments(p, False)
    return p


def _add_timing_arguments(p: argparse.ArgumentParser, default) -> None:
    """`--timings` and `--progress`, before or after the verb."""
    p.add_argument(
        "--timings",
        action="store_true",
        default=default,
        help="print where the time went at the end (also KITEJAX_TIMINGS=1)",
    )
    p.add_argument(
        "--progress",
        action="store_true",
        default=default,
        help="progress lines on stderr even when it is not a terminal",
    )


def _add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--force",
        action="store_true",
        help="replace files in the output folder that kitejax did not write",
    )


# --- Monte Carlo and sensitivity studies ---
def _add_study_parsers(sub) -> None:
    mc = sub.add_parser("montecarlo", help="Monte Carlo of a system file's [montecarlo]")
    mc.add_argument("file", help="system file with [montecarlo] (or a file naming one)")
    mc.add_argument("--samples", type=int, default=None, help="members (default: file)")
    mc.add_argument("--out", required=True, help="output folder")
    mc.add_argument("--seed", type=int, default=None, help="seed (default: file)")
    mc.add_argument("--chunk-size", type=int, default=None, help="members per call")
    mc.add_argument("--no-plot", action="store_true", help="skip the figures")
    mc.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_force(mc)
    se = sub.add_parser("sensitivity", help="local and Sobol sensitivities")
    se.add_argument("file", help="system file with [sensitivity] (or a file naming one)")
    se.add_argument("--out", required=True, help="output folder")
    se.add_argument("--samples", type=int, default=None, help="Sobol base samples")
    se.add_argument("--seed", type=int, default=None, help="seed (default: file)")
    se.add_argument("--no-plot", action="store_true", help="skip the figures")
    se.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_force(se)


STUDY_COMMANDS = {
    "montecarlo": "kitejax.cli._montecarlo:montecarlo_command",
    "sensitivity": "kitejax.cli._sensitivity:sensitivity_command",
}


def _out_folder(args: argparse.Namespace) -> str | None:
    """The output folder of a writing verb, as far as it is known before any work
    (`simulate` without `--out` writes to `out/<name>`, known once its file is read:
    guarded when written)."""
    command = args.command
    if command == "fit":
        from ._fit import _default_out

        return _default_out(args, args.log if isinstance(args.log, list) else [args.log])
    if command == "predict" and args.out is None:
        stem = os.path.splitext(os.path.basename(os.path.normpath(args.log)))[0]
        return os.path.join("out", f"predict_{stem}")
    return getattr(args, "out", None)


def _check_out(args: argparse.Namespace) -> None:
    from ._outdir import OUTPUTS, check_out

    if args.command not in OUTPUTS:
        return
    out = _out_folder(args)
    if out is not None:
        check_out(out, args.command, force=bool(getattr(args, "force", False)))


def _run(args: argparse.Namespace) -> int:
    from ._practice import dispatch

    _check_out(args)
    code = dispatch(args.command, args)
    if code is not None:
        return int(code)
    if args.command == "fit":
        from ._fit import fit_command

        return int(fit_command(args) or 0)
    if args.command == "make-drop":
        from ._virtual import make_drop_command

        return int(make_drop_command(args) or 0)
    if args.command in STUDY_COMMANDS:
        module, func = STUDY_COMMANDS[args.command].split(":")
        return int(getattr(importlib.import_module(module), func)(args) or 0)
    return _system_command(args.command, args)


def _os_error_line(e: OSError) -> str:
    """One line for an operating-system error: the path and the reason."""
    if e.strerror and e.filename:
        return f"{e.filename}: {e.strerror}" + (
            f" (-> {e.filename2})" if getattr(e, "filename2", None) else ""
        )
    return str(e) or type(e).__name__


@contextlib.contextmanager
def warnings_once():
    """Python warnings as one line `warning: <text>` on stderr (no source path),
    each distinct text once."""
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None):
        text = " ".join(str(message).split())
        if text in seen:
            return
        seen.add(text)
        print(f"warning: {text}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():  # the filters stay (library deprecations hidden)
        warnings.showwarning = show
        yield


def main(argv: list[str] | None = None) -> int:
    from ._interrupt import (
        EXIT_INTERRUPTED,
        Interrupted,
        hard_exit,
        interrupt_handling,
        interrupted_line,
    )

    with interrupt_handling(), recording(from_process_start=argv is None) as rec:
        try:
            code = _main(argv, rec)
        except KeyboardInterrupt as e:
            line = e.line if isinstance(e, Interrupted) else interrupted_line()
            if argv is None:  # the program itself: do not wait for in-flight device
                hard_exit(line)  # work (a dispatched solver step) at shutdown
            print(line, file=sys.stderr, flush=True)
            return EXIT_INTERRUPTED
    if argv is None and sys.getprofile() is None and sys.gettrace() is None:
        _quick_exit(code)  # the program itself, not profiled or traced: skip the
    return code  # interpreter's teardown of JAX (seconds on a busy machine)


def _quick_exit(code: int) -> None:
    """Flush stdout and stderr and end the process with `code` at once."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(int(code))


def _main(argv: list[str] | None, rec) -> int:
    with stage("import (JAX)"):
        import jax

    jax.config.update("jax_enable_x64", True)
    from .._atomic import guard_outputs

    args = _build_parser().parse_args(argv)
    rec.want_table = rec.want_table or bool(getattr(args, "timings", False))
    if getattr(args, "progress", False):
        rec.show_progress()
    from ._cache import configure_cache

    guard = (
        contextlib.nullcontext()
        if args.command == "map-template"  # a single file, its own --force
        else guard_outputs(force=bool(getattr(args, "force", False)))
    )
    with warnings_once(), guard:
        restore = None
        try:
            _, restore = configure_cache(args)
            return _run(args)
        except ValueError as e:  # ConfigError included
            print(f"kitejax: error: {' '.join(str(e).split())}", file=sys.stderr)
            return 2
        except OSError as e:
            print(f"kitejax: error: {_os_error_line(e)}", file=sys.stderr)
            return 2
        finally:
            if restore is not None:
                restore()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
