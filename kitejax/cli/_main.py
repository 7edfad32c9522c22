"""The `kitejax` command line.

`kitejax stability|simulate|trim FILE` dispatch on the system file's `[system] kind`;
`kitejax fit LOG --system FILE --free NAMES...` runs an identification;
`kitejax montecarlo FILE --samples N --out DIR` and `kitejax sensitivity FILE --out DIR`
run the studies of a system file's `[montecarlo]` / `[sensitivity]` tables;
`kitejax params FILE` lists the names a fit can free, with units and meanings;
`kitejax report OUTDIR` writes a fit folder's HTML report; `kitejax --version` answers
without loading JAX. Each verb's `--help` ends with examples and its exit codes
(`EXAMPLES`, `EXIT_CODES`). The CLI always computes in float64.

Every verb that writes checks its `--out` folder before any work
(`kitejax.cli._outdir`), never replaces a file kitejax did not write there unless
`--force`, and writes atomically with the umask's permissions (`kitejax._atomic`).
Exit codes: 0 success, 1 a fit or simulation that did not converge or failed, 2 bad
input or any operating-system error (one line on stderr, no traceback), 3 a fit that
converged but whose model does not explain the data (`--allow-misfit`: 0), 130
interrupted by Ctrl-C (`kitejax.cli._interrupt`). Warnings are printed once each, as
one line `warning: <text>`.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import textwrap
import warnings

from .._stages import listen_to_jax, recording, stage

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


# Examples in each verb's --help (runnable from a clone: the files under data/).
EXAMPLES: dict[str, tuple[str, ...]] = {
    "stability": (
        "kitejax stability data/systems/planar_1964.toml",
        "kitejax stability data/systems/axisym_canopy_48kg.toml --json",
    ),
    "trim": (
        "kitejax trim data/systems/planar_1964_si.toml",
        "kitejax trim data/systems/canopy_payload.toml --json",
    ),
    "simulate": (
        "kitejax simulate data/systems/planar_1964_si.toml --out out/planar_1964",
        "kitejax simulate data/systems/wind_kite.toml --t1 5 --out out/wind_kite",
    ),
    "fit": (
        "kitejax fit data/virtual/descent_drop --system "
        "data/virtual/descent_drop/design.toml --out out/descent_fit --html",
        "kitejax fit data/virtual/planar_1964 --system "
        "data/virtual/planar_1964/system.toml --free dCN_dalpha I_a "
        "'omega.bias[0]' --out out/planar_fit",
        "kitejax fit data/flights/prometheus-2022/"
        "2022-06-24-serial-6583-flight-0003-TeleMega.csv --system "
        "data/systems/prometheus_descent.toml --map "
        "data/systems/telemega_prometheus.map.toml --out out/prometheus",
    ),
    "make-drop": (
        "kitejax make-drop data/systems/descent_drop.toml --out out/my_drop --seed 3 "
        "--sensors data/virtual/sources/descent_drop.toml",
    ),
    "predict": (
        "kitejax predict data/virtual/descent_drop --system "
        "data/virtual/descent_drop/design.toml --fit out/descent_fit/fit.json "
        "--out out/descent_predict",
    ),
    "map-template": (
        "kitejax map-template data/flights/prometheus-2022/"
        "2022-06-24-serial-6583-flight-0003-TeleMega.csv --out out/telemega.map.toml",
    ),
    "montecarlo": (
        "kitejax montecarlo data/systems/canopy_payload_mc.toml --samples 1000 "
        "--out out/mc",
    ),
    "sensitivity": (
        "kitejax sensitivity data/systems/canopy_payload_mc.toml --out out/sensitivity",
    ),
    "report": ("kitejax report out/descent_fit --html",),
    "design": (
        "kitejax design data/systems/canopy_payload.toml --free lambda_11 lambda_22 "
        "lambda_26 --sensors data/virtual/sources/canopy_drop_60s.toml --duration 60 "
        "--criterion d --out out/design_canopy",
    ),
}

# The exit codes every verb uses (docs/cli/exit-codes.md); 3 is the fit's alone.
EXIT_CODES: tuple[tuple[int, str], ...] = (
    (0, "success"),
    (1, "a fit that did not converge, a simulation that failed, or a design whose "
     "best schedule still leaves the flight envelope"),
    (2, "bad input, or an error reading or writing a file (one line on stderr)"),
    (3, "the fit converged but its model does not explain the data (a misfit); "
     "--allow-misfit turns it into 0"),
    (130, "interrupted (Ctrl-C)"),
)  # fmt: skip
_CODES_OF = {"fit": (0, 1, 2, 3, 130), "params": (0, 2, 130)}


def epilog(examples: tuple[str, ...], verb: str | None) -> str:
    """The end of a `--help`: the examples and the exit codes of the verb (of every
    verb for the program's own `--help`)."""
    every = tuple(c for c, _ in EXIT_CODES)
    codes = every if verb is None else _CODES_OF.get(verb, (0, 1, 2, 130))
    lines = ["examples:", *(f"  {e}" for e in examples), "", "exit codes:"]
    for c, text in EXIT_CODES:
        if c in codes:
            text = f"(fit) {text}" if verb is None and c == 3 else text
            lines += textwrap.wrap(
                text, 79, initial_indent=f"  {c:<4} ", subsequent_indent=" " * 7
            )
    return "\n".join(lines)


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


def _add_system_parsers(sub) -> None:
    """The verbs that take one system file: `stability`, `trim`, `simulate`."""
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


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kitejax",
        description="Simulate parachute systems and identify their aerodynamics "
        "and apparent masses from flight logs.",
        epilog=epilog(
            (
                "kitejax --version",
                "kitejax params data/systems/planar_1964.toml",
                "kitejax stability data/systems/planar_1964.toml",
                "kitejax fit --help",
            ),
            None,
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--version",
        action=_VersionAction,
        help="print the versions of kitejax, JAX and diffrax and exit",
    )
    sub = p.add_subparsers(dest="command", required=True)
    _add_system_parsers(sub)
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
        "--html",
        action="store_true",
        help="also write report.html: one self-contained page with the parameter "
        "table, convergence, identifiability, channel statistics and the figures",
    )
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
    from ._design import add_design_parser

    _add_force(add_design_parser(sub))
    _add_study_parsers(sub)

    # -- practice verbs and options (kitejax.cli._practice), compilation cache --
    from ._cache import add_cache_arguments
    from ._practice import register

    register(sub)
    _add_force(sub.choices["predict"])
    from ._params import add_params_parser

    add_params_parser(sub, epilog)
    _add_report_parser(sub)
    for name, sp in sub.choices.items():
        add_cache_arguments(sp)
        if name in EXAMPLES:
            sp.epilog = epilog(EXAMPLES[name], name)
            sp.formatter_class = argparse.RawDescriptionHelpFormatter
        _add_timing_arguments(sp, argparse.SUPPRESS)
    _add_timing_arguments(p, False)
    return p


class _VersionAction(argparse.Action):
    """`kitejax --version`: the installed versions, read from the package metadata
    (nothing numerical is imported)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kwargs):
        super().__init__(
            option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs
        )

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def version_text() -> str:
    """`kitejax X.Y.Z` and, on a second line, the versions of JAX and diffrax."""
    from importlib import metadata

    from .._version import __version__

    def installed(name: str, fallback: str = "not installed") -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return fallback

    deps = ", ".join(f"{n} {installed(n)}" for n in ("jax", "jaxlib", "diffrax"))
    return f"kitejax {installed('kitejax', __version__)}\n{deps}"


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


def _add_report_parser(sub) -> None:
    rp = sub.add_parser(
        "report",
        help="write the HTML report of an existing fit folder",
        description="Build report.html from what `kitejax fit` wrote into its output\n"
        "folder (fit.json, recovery.json, validation*.json, descent.json, the PNGs).",
    )
    rp.add_argument("out", metavar="OUTDIR", help="the fit's output folder")
    rp.add_argument(
        "--html",
        action="store_true",
        help="write report.html (the one format; the default)",
    )
    _add_force(rp)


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
    if command == "design" and args.out is None:
        from ._design import _default_out as design_out

        return design_out(args)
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
    if args.command == "design":
        from ._design import design_command

        return int(design_command(args) or 0)
    if args.command == "report":
        from ._fit import report_command

        return int(report_command(args) or 0)
    if args.command == "params":
        from ._params import params_command

        return int(params_command(args) or 0)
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

    with (
        interrupt_handling(),
        recording(from_process_start=argv is None, listen=False) as rec,
    ):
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
    args = _build_parser().parse_args(argv)  # `--version` answers here, without JAX
    args.command_line = ["kitejax", *(sys.argv[1:] if argv is None else argv)]
    rec.want_table = rec.want_table or bool(getattr(args, "timings", False))
    if getattr(args, "progress", False):
        rec.show_progress()
    with stage("import (JAX)"):
        import jax

        listen_to_jax()
    jax.config.update("jax_enable_x64", True)
    from .._atomic import guard_outputs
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
