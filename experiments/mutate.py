"""Mutation testing of kitejax: plant one realistic one-line bug at a time, run the
tests that cover the mutated module, and count the bugs the tests miss.

    python experiments/mutate.py --package physics --n 30 --seed 0
    python experiments/mutate.py --package systems --list          # candidates only
    python experiments/mutate.py --package logs --rerun OUT/results.json

Each mutant is one small edit found with `ast`: `+` <-> `-`, `*` <-> `/`, a
comparison flipped, a constant changed (0 <-> 1, c -> -c, c -> 1/c), the two
arguments of `cross` / `arctan2` / `maximum`-like calls swapped, `minimum` <->
`maximum`, a term of a sum removed, a unary minus removed, a returned value's sign
flipped, `+=` <-> `-=`. Messages of `raise` and `warn`, docstrings, annotations,
array shapes and axes are left alone.

The mutants are sampled (seeded; the newest modules weigh more, see `WEIGHTS`),
applied one at a time to a scratch copy of the repository (the checked-in files are
never written), and the test files mapped to the mutated module (`TESTS`, or by
default the test files of the same subpackage that name one of the module's
top-level names) run with `-m 'not slow' -x` under a per-mutant timeout. A mutant is
*killed* when a test fails (or the package no longer imports), *survived* when every
test passes, *timeout* when the run exceeds `--timeout` (counted as killed, reported
apart), *skipped* when the module's tests take longer than `--timeout` even unmutated
(not counted). Mutants listed in `experiments/mutation_equivalent.toml` (file,
original and mutated code, why) are *equivalent*: they change no behaviour and are
not counted.

Writes `results.json` and `table.md` into the folder it prints,
`experiments/out/mutation/<package>-n<n>-seed<seed>/` by default.
`--rerun` re-runs only the survivors (and skipped mutants) of an earlier
`results.json` (killed mutants stay killed when tests are only added), which is how a
new test is checked against the mutants it was written for. See
`docs/development/mutation.md`.
"""

from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import fnmatch
import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("physics", "systems", "logs", "identify")
EQUIVALENT = ROOT / "experiments" / "mutation_equivalent.toml"

# Sampling weight of a module (default 1): the newest, least tested code weighs more.
WEIGHTS = {
    "physics/_tether.py": 4,
    "physics/_descent.py": 3,
    "physics/_payload.py": 2,
    "systems/_multibody.py": 4,
    "systems/_descent.py": 3,
    "logs/_channel_map.py": 4,
    "logs/_map_template.py": 2,
    "logs/_flightlog.py": 2,
    "identify/_fit.py": 3,
    "identify/_descent.py": 3,
    "identify/_equation_error.py": 3,
    "identify/_report.py": 0.5,  # text of the report
    # not sampled unless named with --module: their tests (tests/systems/test_canopy.py)
    # take about 9 minutes on a shared two-core machine, longer than --timeout
    "systems/_canopy.py": 0,
    "systems/_base.py": 0,
}
# Modules not mutated: re-exports only, or plotting/reporting text.
SKIP_MODULES = {"__init__.py"}

# Test files run for a module, beyond (or instead of) the automatic choice. Paths
# relative to the repository root; `tests/<pkg>/test_mutants_*.py` files that name
# the module are always added.
TESTS: dict[str, list[str]] = {
    "physics/_tether.py": [
        "tests/physics/test_tether.py",
        "tests/physics/test_logged_reel.py",
    ],
    "physics/_descent.py": ["tests/physics/test_descent_physics.py"],
    "physics/_payload.py": ["tests/physics/test_bodies.py"],
    "systems/_multibody.py": [
        "tests/systems/test_multibody.py",
        "tests/systems/test_groundkite.py",
    ],
    "systems/_descent.py": ["tests/systems/test_descent_system.py"],
    "logs/_channel_map.py": [
        "tests/logs/test_channel_map.py",
        "tests/logs/test_altimeter_map.py",
        "tests/logs/test_flightlog.py",
    ],
    "logs/_map_template.py": ["tests/logs/test_map_template.py"],
    "logs/_flightlog.py": [
        "tests/logs/test_flightlog.py",
        "tests/logs/test_channel_map.py",
    ],
    "logs/_log_presets.py": ["tests/logs/test_log_presets.py"],
    "identify/_equation_error.py": ["tests/identify/test_equation_error.py"],
    "identify/_descent.py": ["tests/identify/test_descent_fit.py"],
    "identify/_fit.py": [
        "tests/identify/test_identify.py",
        "tests/identify/test_ties.py",
    ],
    "identify/_parameters.py": [
        "tests/identify/test_ties.py",
        "tests/identify/test_measurement.py",
        "tests/identify/test_identify.py",
    ],
    "identify/_records.py": [
        "tests/identify/test_coloured_noise.py",
        "tests/identify/test_identify.py",
    ],
    "identify/_report.py": ["tests/identify/test_report_cli.py"],
    "identify/_problem.py": [
        "tests/identify/test_problem_start_state.py",
        "tests/identify/test_identify.py",
    ],
    "identify/_virtual.py": ["tests/identify/test_virtual.py"],
    "identify/_measurement.py": ["tests/identify/test_measurement.py"],
    "systems/_base.py": ["tests/systems/test_canopy.py"],
    "systems/_canopy.py": ["tests/systems/test_canopy.py"],
    "systems/_planar.py": ["tests/systems/test_planar_model.py"],
    "systems/_planar_stability.py": ["tests/systems/test_planar_stability.py"],
    "physics/_aero.py": ["tests/physics/test_aero.py"],
    "physics/_vec.py": ["tests/physics/test_vec.py", "tests/physics/test_aero.py"],
    "physics/_bodies.py": ["tests/physics/test_bodies.py"],
    "physics/_geometry.py": [
        "tests/physics/test_geometry.py",
        "tests/physics/test_bodies.py",
    ],
}

BINOP_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult}
CMP_SWAP = {
    ast.Lt: ast.Gt,
    ast.Gt: ast.Lt,
    ast.LtE: ast.GtE,
    ast.GtE: ast.LtE,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
}
AUG_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult}
SWAP_ARGS = {"cross", "arctan2", "atan2", "subtract", "divide", "power"}
MINMAX = {"maximum": "minimum", "minimum": "maximum", "max": "min", "min": "max"}
# Calls whose constant arguments are shapes, axes, counts or formatting.
SHAPE_CALLS = {
    "zeros",
    "ones",
    "eye",
    "empty",
    "full",
    "reshape",
    "range",
    "arange",
    "linspace",
    "zeros_like",
    "ones_like",
    "full_like",
    "round",
    "format",
    "ljust",
    "rjust",
    "split",
    "partition",
    "rsplit",
    "repeat",
    "tile",
    "broadcast_to",
    "take",
    "expand_dims",
    "at",
    "set",
    "get",
    "pop",
    "setdefault",
    "isinstance",
    "len",
    "enumerate",
    "print",
    "warn",
    "_warn",
    "note",
    "field",
    "static_field",
    "index",
    "ndim",
    "squeeze",
    "flatten",
    "ravel",
    "swapaxes",
    "moveaxis",
    "transpose",
    "diagonal",
    "roll",
}
SHAPE_KEYWORDS = {
    "axis",
    "axes",
    "ndim",
    "dtype",
    "stacklevel",
    "maxsplit",
    "decimals",
    "ord",
    "k",
    "n_max",
    "indent",
    "width",
    "precision",
    "max_steps",
}


@dataclasses.dataclass
class Mutant:
    module: str  # "physics/_tether.py"
    line: int
    kind: str
    original: str  # ast.unparse of the replaced node
    mutated: str
    start: tuple[int, int]  # (line, col) of the replaced span, 1-based lines
    end: tuple[int, int]

    @property
    def key(self) -> str:
        return f"{self.module}:{self.start[0]}:{self.start[1]}|{self.kind}|{self.mutated}"

    def describe(self, width: int = 70) -> str:
        def short(s):
            return s if len(s) <= width else s[: width - 3] + "..."

        return f"{short(self.original)}  ->  {short(self.mutated)}"


# ----------------------------------------------------------------- generation
def _call_name(node: ast.Call) -> str:
    f = node.func
    return f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")


def _is_docstring(node, parents) -> bool:
    p = parents.get(node)
    return (
        isinstance(p, ast.Expr)
        and isinstance(node, ast.Constant)
        and isinstance(node.value, str)
    )


class _Finder(ast.NodeVisitor):
    """Collects (node, kind, replacement node) triples, skipping the parts of the code
    that carry no behaviour worth testing (messages, annotations, shapes)."""

    def __init__(self):
        self.found: list[tuple[ast.AST, str, ast.AST]] = []

    # subtrees left alone
    def visit_Raise(self, node):
        return

    def visit_Assert(self, node):
        return

    def visit_JoinedStr(self, node):
        return

    def visit_AnnAssign(self, node):
        if node.value is not None:
            self.visit(node.value)

    def visit_arg(self, node):
        return

    def visit_Subscript(self, node):
        self.visit(node.value)  # the index is layout, not physics

    def visit_FunctionDef(self, node):
        if "plot" in node.name or "figure" in node.name:
            return  # drawing code: a colour or a font size is not what is measured
        for stmt in node.body:
            self.visit(stmt)
        for d in node.args.defaults + [d for d in node.args.kw_defaults if d]:
            self.visit(d)

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_ClassDef(self, node):
        for stmt in node.body:
            self.visit(stmt)

    def visit_Call(self, node):
        name = _call_name(node)
        if name in {"warn", "_warn", "print", "note", "ValueError", "TypeError"}:
            return
        if name in SHAPE_CALLS:
            self.visit(node.func)
            return
        if name in SWAP_ARGS and len(node.args) == 2 and not node.keywords:
            new = copy.deepcopy(node)
            new.args = [new.args[1], new.args[0]]
            self.found.append((node, "swap-args", new))
        if name in MINMAX and isinstance(node.func, ast.Attribute):
            new = copy.deepcopy(node)
            new.func.attr = MINMAX[name]
            self.found.append((node, "min-max", new))
        self.visit(node.func)
        for a in node.args:
            self.visit(a)
        for kw in node.keywords:
            if kw.arg not in SHAPE_KEYWORDS:
                self.visit(kw.value)

    def visit_BinOp(self, node):
        op = type(node.op)
        if _is_str(node) or _is_seq(node.left) or _is_seq(node.right):  # names, lists
            self.generic_visit(node)
            return
        if op in BINOP_SWAP:
            new = copy.deepcopy(node)
            new.op = BINOP_SWAP[op]()
            self.found.append((node, "operator", new))
        if op in (ast.Add, ast.Sub):
            self.found.append((node, "drop-term", copy.deepcopy(node.left)))
        self.generic_visit(node)

    def visit_AugAssign(self, node):
        op = type(node.op)
        if op in AUG_SWAP and not (_is_seq(node.value) or _is_str(node.value)):
            new = copy.deepcopy(node)
            new.op = AUG_SWAP[op]()
            self.found.append((node, "augassign", new))
        self.visit(node.value)

    def visit_UnaryOp(self, node):
        if isinstance(node.op, ast.USub):
            if isinstance(node.operand, ast.Constant):
                return  # -1.0 is a constant: the Constant rule changes it
            self.found.append((node, "drop-minus", copy.deepcopy(node.operand)))
        elif isinstance(node.op, ast.Not):
            self.found.append((node, "drop-not", copy.deepcopy(node.operand)))
        self.generic_visit(node)

    def visit_Compare(self, node):
        if len(node.ops) == 1 and type(node.ops[0]) in CMP_SWAP:
            new = copy.deepcopy(node)
            new.ops = [CMP_SWAP[type(node.ops[0])]()]
            self.found.append((node, "compare", new))
        self.generic_visit(node)

    def visit_BoolOp(self, node):
        new = copy.deepcopy(node)
        new.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        self.found.append((node, "and-or", new))
        self.generic_visit(node)

    def visit_Return(self, node):
        v = node.value
        numeric_call = (
            isinstance(v, ast.Call)
            and isinstance(v.func, ast.Attribute)
            and getattr(v.func.value, "id", "") in ("jnp", "np", "math")
        )
        if numeric_call and _call_name(v) in ("zeros", "zeros_like", "empty"):
            numeric_call = False  # -0 is 0
        if isinstance(v, ast.BinOp) or numeric_call:
            new = ast.Return(value=ast.UnaryOp(op=ast.USub(), operand=copy.deepcopy(v)))
            self.found.append((node, "negate-return", new))
        if v is not None:
            self.visit(v)

    def visit_Constant(self, node):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return
        for new_value in _constant_mutations(v):
            self.found.append((node, "constant", ast.Constant(new_value)))


def _is_seq(node) -> bool:
    return isinstance(node, (ast.Tuple, ast.List, ast.ListComp, ast.Dict, ast.Set))


def _is_str(node) -> bool:
    """Whether a `+` joins strings (one side a string literal, f-string or a `+` of
    them)."""
    if isinstance(node, ast.JoinedStr):
        return True
    if isinstance(node, ast.Constant):
        return isinstance(node.value, str)
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        return _is_str(node.left) or _is_str(node.right)
    return False


def _constant_mutations(v):
    if v == 0:
        return [type(v)(1)]
    if v == 1:
        return [type(v)(0), -v]
    out = [-v]
    if isinstance(v, float):
        out.append(1.0 / v)
    else:
        out.append(v + 1)
    return out


def find_mutants(module: str, source: str) -> list[Mutant]:
    tree = ast.parse(source)
    finder = _Finder()
    finder.visit(tree)
    mutants = []
    seen = set()
    for node, kind, new in finder.found:
        original = ast.unparse(node)
        mutated = ast.unparse(new)
        if original == mutated:
            continue
        if isinstance(node, ast.stmt) and node.end_lineno != node.lineno:
            continue  # a statement over several lines: the edit is not one line
        start = (node.lineno, node.col_offset)
        end = (node.end_lineno, node.end_col_offset)
        if (start, end, mutated) in seen:
            continue
        seen.add((start, end, mutated))
        mutants.append(Mutant(module, node.lineno, kind, original, mutated, start, end))
    return mutants


def apply(source: str, m: Mutant) -> str:
    """The source with the span of `m` replaced by its mutated code (in parentheses
    where it is an expression, so precedence and line breaks cannot change it)."""
    lines = source.splitlines(keepends=True)
    offsets = [0]
    for ln in lines:
        offsets.append(offsets[-1] + len(ln.encode()))
    data = source.encode()
    a = offsets[m.start[0] - 1] + m.start[1]
    b = offsets[m.end[0] - 1] + m.end[1]
    statement = m.kind in ("augassign", "negate-return")
    text = m.mutated if statement else f"({m.mutated})"
    new = (data[:a] + text.encode() + data[b:]).decode()
    ast.parse(new)  # a mutant must still compile
    return new


# ---------------------------------------------------------------- test choice
def _top_level_names(source: str) -> set[str]:
    names = set()
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith(
            "_"
        ):
            names.add(node.name)
    return names


def tests_for(
    module: str, source: str, exclude: list[str] = (), root: pathlib.Path = ROOT
) -> list[str]:
    """The test files of `module` in the tree `root` (the scratch copy when running)."""
    pkg = module.split("/")[0]
    names = _top_level_names(source)
    folder = root / "tests" / pkg
    auto, mutants_tests = [], []
    for f in sorted(folder.glob("test_*.py")):
        text = f.read_text()
        hit = any(n in text for n in names) or module.split("/")[1][:-3] in text
        rel = str(f.relative_to(root))
        if f.name.startswith("test_mutants_"):
            if hit:
                mutants_tests.append(rel)
        elif hit:
            auto.append(rel)
    chosen = TESTS.get(module, auto)
    # the focused mutation tests first: with -x they kill fastest
    tests = mutants_tests + [t for t in chosen if t not in mutants_tests]
    return [t for t in tests if not any(fnmatch.fnmatch(t, g) for g in exclude)]


# --------------------------------------------------------------------- running
@dataclasses.dataclass
class Result:
    key: str
    module: str
    line: int
    kind: str
    mutation: str
    status: str  # killed | survived | timeout | equivalent | error
    seconds: float
    detail: str = ""
    original: str = ""  # the full code, as `mutation_equivalent.toml` wants it
    mutated: str = ""


def load_equivalent(path: pathlib.Path = EQUIVALENT) -> dict[tuple[str, str, str], str]:
    if not path.exists():
        return {}
    data = tomllib.loads(path.read_text())
    out = {}
    for i, e in enumerate(data.get("mutant", [])):
        for field in ("file", "original", "mutated", "why"):
            if not str(e.get(field, "")).strip():
                raise ValueError(f"{path}: mutant #{i + 1} has no {field!r}")
        out[(e["file"], e["original"], e["mutated"])] = e["why"]
    return out


def make_scratch() -> pathlib.Path:
    """A copy of the repository (package, tests, data, experiments) in a temporary
    folder, with `../shared` linked so the tests that read the real logs still find
    them."""
    base = pathlib.Path(tempfile.mkdtemp(prefix="kitejax-mutate-"))
    tree = base / "repo"
    tree.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "out", ".pytest_cache")
    for name in ("kitejax", "tests", "data", "experiments", "docs"):
        if (ROOT / name).exists():
            shutil.copytree(ROOT / name, tree / name, ignore=ignore)
    for path in ROOT.iterdir():  # README.md, pyproject.toml, ...
        if path.is_file():
            shutil.copy(path, tree / path.name)
    shared = ROOT.parent / "shared"
    if shared.exists():
        (base / "shared").symlink_to(shared.resolve())
    return tree


def run_tests(tree: pathlib.Path, tests: list[str], timeout: float, cache: str):
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(tree),
        PYTHONDONTWRITEBYTECODE="1",
        JAX_COMPILATION_CACHE_DIR=cache,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="-1",
    )
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-x",
        "-p",
        "no:cacheprovider",
        "-m",
        "not slow",
        "--no-header",
        *tests,
    ]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd,
        cwd=tree,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return "timeout", time.monotonic() - t0, ""
    dt = time.monotonic() - t0
    if proc.returncode == 0:
        return "survived", dt, ""
    if proc.returncode == 5:
        return "error", dt, "no tests collected"
    if proc.returncode == 4:  # pytest usage error: a test file is missing, ...
        return "error", dt, out.strip().splitlines()[-1][:200] if out.strip() else ""
    failed = [ln for ln in out.splitlines() if ln.startswith(("FAILED", "ERROR"))]
    return "killed", dt, (failed[0] if failed else out.strip().splitlines()[-1])[:200]


def check_import(tree: pathlib.Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    where = subprocess.run(
        [sys.executable, "-c", "import kitejax; print(kitejax.__file__)"],
        env=env,
        cwd=tree,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    if not where.startswith(str(tree)):
        raise SystemExit(f"the scratch copy is not the package imported: {where}")


def sample(mutants: list[Mutant], n: int, seed: int, named=False) -> list[Mutant]:
    """`n` mutants: a module drawn by weight, then a mutant of it at random (modules
    named on the command line weigh at least 1)."""
    rng = random.Random(seed)
    by_module: dict[str, list[Mutant]] = {}
    for m in mutants:
        by_module.setdefault(m.module, []).append(m)
    for ms in by_module.values():
        rng.shuffle(ms)
    chosen = []
    while len(chosen) < n and any(by_module.values()):
        modules = sorted(k for k, v in by_module.items() if v)
        weights = [max(WEIGHTS.get(k, 1), 1 if named else 0) for k in modules]
        if not any(weights):
            break
        k = rng.choices(modules, weights)[0]
        chosen.append(by_module[k].pop())
    return sorted(chosen, key=lambda m: (m.module, m.line))


def all_mutants(package: str) -> dict[str, tuple[str, list[Mutant]]]:
    out = {}
    for path in sorted((ROOT / "kitejax" / package).glob("*.py")):
        if path.name in SKIP_MODULES:
            continue
        module = f"{package}/{path.name}"
        source = path.read_text()
        out[module] = (source, find_mutants(module, source))
    return out


def table(results: list[Result], package: str) -> str:
    count = {
        s: sum(r.status == s for r in results)
        for s in ("killed", "survived", "timeout", "equivalent", "error", "skipped")
    }
    counted = count["killed"] + count["survived"] + count["timeout"]
    rate = 100.0 * count["survived"] / counted if counted else 0.0
    lines = [
        "| package | mutants | killed | survived | timeouts | equivalent | errors "
        "| skipped | survival |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {package} | {len(results)} | {count['killed']} | {count['survived']} | "
        f"{count['timeout']} | {count['equivalent']} | {count['error']} | "
        f"{count['skipped']} | {rate:.0f} % |",
        "",
        "Survival: survived / (killed + survived + timeouts); equivalent mutants, "
        "errors (no test ran) and skipped mutants (their module's tests alone take "
        "longer than --timeout) are not counted.",
        "",
        "| module | line | kind | mutation | status | s |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        mut = r.mutation.replace("|", "\\|")
        lines.append(
            f"| {r.module} | {r.line} | {r.kind} | `{mut}` | {r.status} "
            f"| {r.seconds:.0f} |"
        )
    return "\n".join(lines) + "\n"


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--package", required=True, choices=PACKAGES)
    p.add_argument("--n", type=int, default=30, help="mutants to sample (default 30)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=240.0, help="seconds per mutant")
    p.add_argument("--module", action="append", help="only this module (e.g. _tether.py)")
    p.add_argument(
        "--line",
        type=int,
        action="append",
        help="only mutants on this line (with --module)",
    )
    p.add_argument(
        "--kind", action="append", help="only mutants of this kind (swap-args, ...)"
    )
    p.add_argument("--out", type=pathlib.Path, help="output folder")
    p.add_argument("--rerun", type=pathlib.Path, help="results.json: rerun its survivors")
    p.add_argument(
        "--exclude-tests",
        action="append",
        metavar="GLOB",
        help="leave out test files matching GLOB (e.g. 'tests/*/test_mutants_*': "
        "what the other tests alone catch)",
    )
    p.add_argument(
        "--rerun-status",
        default="survived,skipped",
        help="with --rerun: the statuses run again (default survived,skipped)",
    )
    p.add_argument("--list", action="store_true", help="list the sample, run nothing")
    p.add_argument(
        "--no-baseline",
        action="store_true",
        help="skip the check that the unmutated tests pass",
    )
    return p.parse_args(argv)


def _rerun_key(x) -> tuple:
    """What identifies a mutant across runs on the same source: module, line, kind
    and the printed mutation."""
    if isinstance(x, dict):
        return (x["module"], x["line"], x["kind"], x["mutation"])
    return (x.module, x.line, x.kind, x.describe())


def main(argv=None) -> int:
    args = _parse(argv)
    modules = all_mutants(args.package)
    if args.module:
        keep = {f"{args.package}/{m}" for m in args.module}
        modules = {k: v for k, v in modules.items() if k in keep}
    candidates = [m for _, ms in modules.values() for m in ms]
    if args.line:
        candidates = [m for m in candidates if m.line in args.line]
    if args.kind:
        candidates = [m for m in candidates if m.kind in args.kind]
    chosen = sample(candidates, args.n, args.seed, named=bool(args.module))
    equivalent = load_equivalent()
    exclude = args.exclude_tests or []
    rerun_status = set(args.rerun_status.split(","))
    previous = {}
    if args.rerun:
        previous = {_rerun_key(r): r for r in json.loads(args.rerun.read_text())}
        chosen = list(
            {
                _rerun_key(m): m
                for m in reversed(candidates)
                if _rerun_key(m) in previous
            }.values()
        )
        chosen.sort(key=lambda m: (m.module, m.line))
    out = args.out or ROOT / "experiments" / "out" / "mutation" / (
        f"{args.package}-n{args.n}-seed{args.seed}" + ("-rerun" if args.rerun else "")
    )
    print(
        f"{len(candidates)} candidate mutants in kitejax/{args.package}; "
        f"{len(chosen)} chosen",
        flush=True,
    )
    if args.list:
        for module, (source, _) in modules.items():
            print(f"  tests of {module}: {' '.join(tests_for(module, source, exclude))}")
        for m in chosen:
            print(f"  {m.module}:{m.line} [{m.kind}] {m.describe()}")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    tree = make_scratch()
    cache = str(ROOT / "experiments" / "out" / "mutation" / "jax-cache")
    results: list[Result] = []
    try:
        check_import(tree)
        baseline_done: set[str] = set()
        too_slow: set[str] = set()
        for i, m in enumerate(chosen):
            source = modules[m.module][0]
            tests = tests_for(m.module, source, exclude, tree)
            eq = equivalent.get((m.module, m.original, m.mutated))
            prev = previous.get(_rerun_key(m))
            if eq is not None:
                res = Result(
                    m.key,
                    m.module,
                    m.line,
                    m.kind,
                    m.describe(),
                    "equivalent",
                    0.0,
                    eq,
                    m.original,
                    m.mutated,
                )
            elif prev is not None and prev["status"] not in rerun_status:
                res = Result(
                    **{**prev, "key": m.key, "original": m.original, "mutated": m.mutated}
                )
            else:
                if not args.no_baseline and m.module not in baseline_done:
                    status, dt, detail = run_tests(tree, tests, args.timeout, cache)
                    baseline_done.add(m.module)
                    print(
                        f"baseline {m.module}: {status} in {dt:.0f} s {detail}",
                        flush=True,
                    )
                    if status == "timeout":
                        too_slow.add(m.module)
                    elif status != "survived":
                        raise SystemExit(f"the unmutated tests of {m.module} do not pass")
                if m.module in too_slow:
                    res = Result(
                        m.key,
                        m.module,
                        m.line,
                        m.kind,
                        m.describe(),
                        "skipped",
                        0.0,
                        f"its tests take longer than --timeout {args.timeout:g} s "
                        "unmutated",
                        m.original,
                        m.mutated,
                    )
                    results.append(res)
                    print(f"[{i + 1}/{len(chosen)}] skipped (tests too slow) {m.module}")
                    continue
                target = tree / "kitejax" / m.module
                target.write_text(apply(source, m))
                try:
                    status, dt, detail = run_tests(tree, tests, args.timeout, cache)
                finally:
                    target.write_text(source)
                res = Result(
                    m.key,
                    m.module,
                    m.line,
                    m.kind,
                    m.describe(),
                    status,
                    dt,
                    detail,
                    m.original,
                    m.mutated,
                )
            results.append(res)
            print(
                f"[{i + 1}/{len(chosen)}] {res.status:10s} {res.seconds:5.0f} s  "
                f"{m.module}:{m.line} [{m.kind}] {m.describe()}",
                flush=True,
            )
            (out / "results.json").write_text(
                json.dumps([dataclasses.asdict(r) for r in results], indent=1)
            )
            (out / "table.md").write_text(table(results, args.package))
    finally:
        shutil.rmtree(tree.parent, ignore_errors=True)
    print(table(results, args.package).split("\n\n")[0])
    print(f"results in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
