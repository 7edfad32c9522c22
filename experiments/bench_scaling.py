"""Scaling: cost of the planar 1964-report ensemble against the batch size (1 to 100,000).

The members of `experiments/bench_planar_ensemble.py` (C_T and dCN_dalpha spread 5 %,
random release angles, 10 s, rtol 1e-6, atol 1e-8, 201 saved points). For each batch
size, the wall and CPU time per member (later calls) of:

- kitejax `simulate_ensemble(method="lockstep")` over all host devices (default
  chunks of <= 1000 members per device), and on one device;
- kitejax `simulate_ensemble(method="vmap")` (vmapped diffrax Tsit5; up to 10,000);
- BASELINE: the numba DP5 loop of `_planar_baselines.py`.

Writes `scaling.json`, `scaling.csv` and `scaling.png` (log-log per-member wall time).

    python experiments/bench_scaling.py [--max-members 100000] [--devices 2]
        [--write-docs]

With `--write-docs` the table also replaces this benchmark's block of
`docs/benchmarks.md`.
"""

import argparse
import json
import os

from _bench_common import entry, load_line, set_host_devices, timed

_p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
_p.add_argument("--max-members", type=int, default=100_000)
_p.add_argument("--vmap-max", type=int, default=10_000)
_p.add_argument("--devices", type=int, default=os.cpu_count() or 1)
_p.add_argument("--repeats", type=int, default=3)
_p.add_argument("--write-docs", action="store_true",
                help="write the table into docs/benchmarks.md")  # fmt: skip
ARGS = _p.parse_args()
set_host_devices(ARGS.devices)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from _planar_baselines import (  # noqa: E402
    ATOL,
    HERE,
    N_SAVE,
    RTOL,
    T1,
    build,
    make_numba_solver,
    member_constants,
)

import kitejax as kj  # noqa: E402

OUT = os.path.join(HERE, "out", "bench_scaling")


def main():
    sizes = [b for b in (1, 10, 100, 1000, 10_000, 100_000) if b <= ARGS.max_members]
    base, sysb_all, vals_all, y0_all = build(max(sizes))
    ts = np.linspace(0.0, T1, N_SAVE)
    kw = dict(ts=jnp.asarray(ts), rtol=RTOL, atol=ATOL)
    solve_all = make_numba_solver()
    P_all = member_constants(base, vals_all)
    solve_all(P_all[:1], y0_all[:1], ts, T1, RTOL, ATOL, np.empty((1, N_SAVE, 4)),
              np.empty(1, np.int64))  # fmt: skip
    rows = []
    for B in sizes:
        sysb = jax.tree_util.tree_map(lambda x, B=B: x[:B], sysb_all)
        y0 = jnp.asarray(y0_all[:B])
        reps = ARGS.repeats if B <= 10_000 else 1
        row = {"members": B}
        cases = {"lockstep_all_devices": dict(method="lockstep"),
                 "lockstep_one_device": dict(method="lockstep", shard=False)}  # fmt: skip
        if B <= ARGS.vmap_max:
            cases["vmap_diffrax"] = dict(method="vmap")
        for name, opts in cases.items():
            _, first, t, cpu = timed(
                lambda sysb=sysb, y0=y0, opts=opts: (
                    kj.simulate_ensemble(sysb, y0, 0.0, T1, **kw, **opts).ys
                ),
                reps,
            )
            row[name] = entry(t, cpu, B, compile_s=first - t)
        P, Y0 = P_all[:B], y0_all[:B]
        YS, st = np.empty((B, N_SAVE, 4)), np.empty(B, np.int64)
        _, _, t, cpu = timed(lambda P=P, Y0=Y0, YS=YS, st=st: solve_all(
            P, Y0, ts, T1, RTOL, ATOL, YS, st), reps)  # fmt: skip
        row["BASELINE_numba_dp5_loop"] = entry(t, cpu, B)
        rows.append(row)
        print(" | ".join([f"{B:>7d}"] + [
            f"{k} {v['us_per_member']:.1f} us ({v['cpu_us_per_member']:.1f} cpu)"
            for k, v in row.items() if isinstance(v, dict)]), flush=True)  # fmt: skip
    save(rows)


def save(rows):
    os.makedirs(OUT, exist_ok=True)
    names = [k for k in rows[0] if k != "members"]
    meta = {"machine": load_line(), "devices": len(jax.devices())}
    kj.atomic_write_text(
        os.path.join(OUT, "scaling.json"), json.dumps({**meta, "rows": rows}, indent=2)
    )
    header = "members," + ",".join(f"{n}_wall_us,{n}_cpu_us" for n in names)
    lines = [header]
    for r in rows:
        cells = []
        for n in names:
            v = r.get(n)
            cells += (
                [f"{v['us_per_member']:.3f}", f"{v['cpu_us_per_member']:.3f}"]
                if v
                else ["", ""]
            )
        lines.append(f"{r['members']}," + ",".join(cells))
    kj.atomic_write_text(os.path.join(OUT, "scaling.csv"), "\n".join(lines) + "\n")
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    for n in names:
        pts = [(r["members"], r[n]) for r in rows if n in r]
        b = [p[0] for p in pts]
        ax[0].loglog(b, [p[1]["us_per_member"] for p in pts], "o-", label=n)
        ax[1].loglog(b, [p[1]["us_per_member"] * p[0] * 1e-6 for p in pts], "o-",
                     label=n)  # fmt: skip
    ax[0].set_ylabel("wall time per member (us)")
    ax[1].set_ylabel("wall time of the whole batch (s)")
    for a in ax:
        a.set_xlabel("members in the batch")
        a.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=8)
    fig.suptitle(f"planar 1964-report ensemble, 10 s, rtol {RTOL}; {meta['machine']}, "
                 f"{meta['devices']} host devices", fontsize=9)  # fmt: skip
    fig.tight_layout()
    kj.atomic_savefig(fig, os.path.join(OUT, "scaling.png"), dpi=120)
    table = markdown_table(rows, names)
    kj.atomic_write_text(os.path.join(OUT, "table.md"), table + "\n")
    print(f"wrote {os.path.abspath(OUT)}")
    if ARGS.write_docs:
        from _bench_common import write_docs

        command = (f"python experiments/bench_scaling.py --max-members {ARGS.max_members}"
                   f" --devices {ARGS.devices}")  # fmt: skip
        print(write_docs("bench_scaling", table, command))


_HEADS = {"lockstep_all_devices": "lock-step, all devices",
          "lockstep_one_device": "lock-step, 1 device", "vmap_diffrax": "vmap diffrax",
          "BASELINE_numba_dp5_loop": "numba loop (BASELINE)"}  # fmt: skip


def markdown_table(rows: list, names: list) -> str:
    """Per-member wall (CPU) microseconds by batch size, one column per method."""
    out = ["| members | " + " | ".join(_HEADS.get(n, n) for n in names) + " |",
           "|---" * (len(names) + 1) + "|"]  # fmt: skip
    for r in rows:
        cells = [f"{r[n]['us_per_member']:.0f} ({r[n]['cpu_us_per_member']:.0f})"
                 if n in r else "-" for n in names]  # fmt: skip
        out.append(f"| {r['members']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":
    main()
