"""Time to first result: the wall and CPU time of whole `kitejax` commands, each in a
fresh Python process, against the bare start-up of Python, JAX's first operation and
matplotlib's import, measured in the same run.

Each command runs first with an empty compilation cache (a temporary folder: "cold"),
then `--repeats` times with that cache filled ("warm"; the minimum is kept). The ratio
to the baseline is the figure to compare between machines and loads. Every command
runs with `KITEJAX_TIMINGS=1`, and the breakdown of its last warm run (where the time
went: import, loading, tracing, compiling, numerical work, figures, writing) is
printed below the table; a kitejax without timings gives no breakdown.

    PYTHONPATH=. python experiments/bench_startup.py [--repeats N] [--only NAME...]
        [--skip-cold] [--write-docs]
"""

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_common import load_line, write_docs  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASELINE_CODE = (
    "import jax, jax.numpy as jnp; jnp.ones(3).block_until_ready(); "
    "import matplotlib.pyplot"
)
README_FIT_FREE = [
    "C_x[const]", "C_y[const]", "m_z[const]", "lambda_11", "lambda_26",
    "gyro.bias[0]", "gyro.bias[1]", "gyro.bias[2]",
    "accel.bias[0]", "accel.bias[1]", "accel.bias[2]",
]  # fmt: skip
# name -> (label, kitejax arguments; "{out}" is a fresh output folder)
COMMANDS = {
    "planar_1964": ("`kitejax simulate data/systems/planar_1964.toml`",
                ["simulate", "data/systems/planar_1964.toml", "--out", "{out}"]),
    "stability": ("`kitejax stability data/systems/canopy_payload.toml`",
                  ["stability", "data/systems/canopy_payload.toml"]),
    "wind_kite": ("`kitejax simulate data/systems/wind_kite.toml` (60 s)",
                  ["simulate", "data/systems/wind_kite.toml", "--out", "{out}"]),
    "fit": ("README main fit (11 unknowns)",
            ["fit", "data/virtual/canopy_drop_60s", "--system",
             "data/virtual/canopy_drop_60s/design.toml", "--free", *README_FIT_FREE,
             "--out", "{out}", "--quiet"]),
}  # fmt: skip
TARGETS = {"planar_1964": (1.5, None), "stability": (2.0, None),
           "wind_kite": (2.5, None), "fit": (4.0, 12.0)}  # fmt: skip


def run_once(argv, env):
    """`(wall s, CPU s of the child, returncode, stderr)` of one fresh process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, p.returncode, p.stderr


def breakdown(stderr: str) -> str:
    """The `--timings` table printed at the end of stderr ("" when there is none)."""
    i = stderr.rfind("timings (")
    return stderr[i:].strip() if i >= 0 else ""


def command_env(cache: str) -> dict:
    env = dict(os.environ)
    env["KITEJAX_CACHE_DIR"] = cache
    env["KITEJAX_TIMINGS"] = "1"
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("EQX_ON_ERROR", None)
    return env


def measure_baseline(repeats):
    runs = [run_once([sys.executable, "-c", BASELINE_CODE], dict(os.environ))
            for _ in range(max(repeats, 1))]  # fmt: skip
    for r in runs:
        if r[2] != 0:
            raise SystemExit(f"baseline failed: {r[3].strip()[-400:]}")
    return min(r[0] for r in runs), min(r[1] for r in runs)


def measure_command(name, repeats, cold, tmp):
    """Cold (empty cache) then warm runs of one command in fresh processes."""
    label, args = COMMANDS[name]
    cache = os.path.join(tmp, f"cache_{name}")
    out = os.path.join(tmp, f"out_{name}")
    argv = [sys.executable, "-m", "kitejax.cli"]
    argv += [a.replace("{out}", out) for a in args] + ["--force"] * ("{out}" in args)
    env = command_env(cache)
    result = {"label": label}
    if cold:
        shutil.rmtree(cache, ignore_errors=True)
        wall, cpu, rc, err = run_once(argv, env)
        result.update(cold=(wall, cpu), cold_rc=rc, cold_timings=breakdown(err))
    else:  # fill the cache once, unmeasured
        run_once(argv, env)
    warm = [run_once(argv, env) for _ in range(max(repeats, 1))]
    best = min(warm, key=lambda r: r[0])
    result.update(warm=(best[0], min(r[1] for r in warm)), warm_rc=best[2],
                  warm_timings=breakdown(best[3]),
                  stderr_tail=best[3][-600:])  # fmt: skip
    return result


def table(baseline, results) -> str:
    bw, bc = baseline
    rows = [
        "| command | warm wall s (cpu s) | x baseline warm | cold wall s (cpu s) "
        "| x baseline cold | target warm (cold) | exit |",
        "|---|---|---|---|---|---|---|",
        f'| BASELINE `python -c "{BASELINE_CODE}"` | {bw:.1f} ({bc:.1f}) | 1.0 | - '
        "| - | - | 0 |",
    ]
    for name, r in results.items():
        ww, wc = r["warm"]
        cold = r.get("cold")
        cold_s = f"{cold[0]:.1f} ({cold[1]:.1f})" if cold else "-"
        cold_x = f"{cold[0] / bw:.1f}" if cold else "-"
        tw, tc = TARGETS[name]
        target = f"<= {tw}" + (f" (<= {tc})" if tc else "")
        rc = str(r["warm_rc"]) + (f"/{r['cold_rc']}" if cold else "")
        rows.append(f"| {r['label']} | {ww:.1f} ({wc:.1f}) | {ww / bw:.1f} | {cold_s} "
                    f"| {cold_x} | {target} | {rc} |")  # fmt: skip
    return "\n".join(rows)


def details(results) -> str:
    parts = []
    for r in results.values():
        for key, what in (("warm_timings", "warm"), ("cold_timings", "cold")):
            text = r.get(key)
            if text:
                parts.append(f"{r['label']}, {what}:\n\n```text\n{text}\n```")
    return "\n\n".join(parts)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=1, help="warm runs (minimum kept)")
    p.add_argument("--only", nargs="+", choices=sorted(COMMANDS), default=None)
    p.add_argument("--skip-cold", action="store_true", help="warm runs only")
    p.add_argument("--write-docs", action="store_true")
    a = p.parse_args()
    names = a.only or list(COMMANDS)
    load0 = load_line()
    baseline = measure_baseline(max(a.repeats, 3))
    print(f"baseline: {baseline[0]:.1f} s wall, {baseline[1]:.1f} s CPU ({load0})",
          file=sys.stderr, flush=True)  # fmt: skip
    results = {}
    with tempfile.TemporaryDirectory(prefix="kitejax_bench_startup_") as tmp:
        for name in names:
            results[name] = measure_command(name, a.repeats, not a.skip_cold, tmp)
            r = results[name]
            print(f"{name}: warm {r['warm'][0]:.1f} s (cpu {r['warm'][1]:.1f})"
                  + (f", cold {r['cold'][0]:.1f} s (cpu {r['cold'][1]:.1f})"
                     if "cold" in r else "")
                  + f", load {os.getloadavg()[0]:.1f}",
                  file=sys.stderr, flush=True)  # fmt: skip
            if r["warm_rc"] not in (0, 3):
                print(r["stderr_tail"], file=sys.stderr)
    la = os.getloadavg()[0]
    text = table(baseline, results)
    info = f"{load0}; load average {la:.1f} at the end"
    print(text)
    print(f"\n({info})\n")
    print(details(results))
    if a.write_docs:
        more = details(results)
        cmd = "python experiments/bench_startup.py " + " ".join(sys.argv[1:])
        write_docs("bench_startup", text + "\n\n" + more, cmd.strip())


if __name__ == "__main__":
    main()
