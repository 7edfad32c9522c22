"""Benchmark: the planar 1964-report ensemble (10,000 members) against compiled scalar
code.

The system of `data/systems/planar_1964.toml` in SI (the report's scales r = 0.762 m,
rho = 1.2256 kg/m^3, g = 9.8054 m/s^2), members with C_T and dCN_dalpha spread 5 %
(normal, seeded) and release angles alpha uniform in [-30, 30] deg, 10 s, rtol 1e-6,
atol 1e-8, 201 saved points. Timed in one process (second call; compile separately):

- kitejax `simulate_ensemble` with its default method (`"auto"`) and
  `method="lockstep"` (sharded over all host devices),
  the same with `shard=False` (one device), `method="vmap"` (vmapped diffrax), and a
  loop of single jitted `kj.simulate` calls (a subset, scaled);
- BASELINE numba: a compiled scalar Dormand-Prince 5(4) looping over every member, the
  same algorithm as the lock-step solver (dense output at the save times, the same
  error norm and controller), right-hand side with per-member constants precomputed;
- BASELINE scipy: `solve_ivp(method="RK45")` looping over a subset of members with a
  NumPy/`math` right-hand side (scaled to the whole ensemble: say so when quoting it).

Accuracy: each method's saved states against a tight reference (scipy DOP853,
rtol 1e-12, atol 1e-14) on a subset of members, as the max over members and times of
`|y - y_ref| / (atol + rtol |y_ref|)` with the benchmark's rtol/atol (1 = one
tolerance unit) and as the max absolute error of theta (rad).

The host devices: the script sets `XLA_FLAGS=--xla_force_host_platform_device_count`
to `--devices` (default: the number of cores) before importing jax, as a user must.

    python experiments/bench_planar_ensemble.py [--members 10000] [--devices 2]
"""

import argparse
import json
import os
import sys
import time

from _bench_common import entry, load_line, set_host_devices, timed, timed_once

_p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
_p.add_argument("--members", type=int, default=10_000)
_p.add_argument("--devices", type=int, default=os.cpu_count() or 1)
_p.add_argument("--scipy-members", type=int, default=200)
_p.add_argument("--loop-members", type=int, default=200)
_p.add_argument("--ref-members", type=int, default=50)
_p.add_argument("--repeats", type=int, default=5)
_p.add_argument("--skip-vmap", action="store_true")
_p.add_argument("--write-docs", action="store_true", help="replace its benchmarks block")
ARGS = _p.parse_args()
set_host_devices(ARGS.devices)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _planar_baselines import (  # noqa: E402
    ATOL,
    HERE,
    N_SAVE,
    RTOL,
    T1,
    accuracy,
    build,
    make_numba_solver,
    member_constants,
    scipy_solve,
)

import kitejax as kj  # noqa: E402

OUT = os.path.join(HERE, "out", "bench_planar_ensemble")


def main():
    B = ARGS.members
    base, sysb, vals, y0s = build(B)
    ts = np.linspace(0.0, T1, N_SAVE)
    P = member_constants(base, vals)
    n_ref = min(ARGS.ref_members, B)
    ref_idx = np.linspace(0, B - 1, n_ref).astype(int)
    t0r = time.perf_counter()
    ref = scipy_solve(P[ref_idx], y0s[ref_idx], ts, "DOP853", 1e-12, 1e-14)
    print(f"reference: scipy DOP853 rtol 1e-12 on {n_ref} members "
          f"({time.perf_counter() - t0r:.1f} s)")  # fmt: skip
    res = {"members": B, "devices": len(jax.devices()), "machine": load_line()}
    kw = dict(ts=jnp.asarray(ts), rtol=RTOL, atol=ATOL)
    y0j = jnp.asarray(y0s)

    def kitejax_case(name, **opts):
        out, first, t, cpu = timed(
            lambda: kj.simulate_ensemble(sysb, y0j, 0.0, T1, **kw, **opts), ARGS.repeats
        )
        assert bool(np.all(np.asarray(out.success))), name
        acc = accuracy(np.asarray(out.ys)[ref_idx], ref)
        steps = float(np.mean(np.asarray(out.num_steps)))
        res[name] = entry(t, cpu, B, first_call_s=first, compile_s=first - t,
                          err_tol_units=acc[0], err_theta_rad=acc[1],
                          mean_steps=steps)  # fmt: skip

    kitejax_case("kitejax_default", shard=True)  # method="auto"
    kitejax_case("kitejax_lockstep_sharded", method="lockstep")
    kitejax_case("kitejax_lockstep_one_device", method="lockstep", shard=False)
    if not ARGS.skip_vmap:
        kitejax_case("kitejax_vmap_diffrax", method="vmap")

    # Loop of single jitted simulate calls (Tsit5, diffrax; one member per call).
    n_loop = min(ARGS.loop_members, B)
    members = [jax.tree_util.tree_map(lambda x, i=i: x[i], sysb) for i in range(n_loop)]
    single = jax.jit(lambda s, y: kj.simulate(s, y, 0.0, T1, **kw).ys)
    _, _, t, cpu = timed(
        lambda: [single(m, y0j[i]) for i, m in enumerate(members)], ARGS.repeats
    )
    res["kitejax_loop_of_single_jitted_simulate"] = entry(
        t, cpu, n_loop, members_timed=n_loop
    )

    # BASELINE: numba DP5 over all members.
    solve_all = make_numba_solver()
    YS = np.empty((B, N_SAVE, 4))
    steps = np.empty(B, np.int64)
    t0 = time.perf_counter()
    solve_all(P[:2], y0s[:2], ts, T1, RTOL, ATOL, YS[:2], steps[:2])
    t_compile = time.perf_counter() - t0
    _, _, t, cpu = timed(
        lambda: solve_all(P, y0s, ts, T1, RTOL, ATOL, YS, steps), ARGS.repeats
    )
    acc = accuracy(YS[ref_idx], ref)
    res["BASELINE_numba_dp5_loop"] = entry(
        t, cpu, B, compile_s=t_compile, err_tol_units=acc[0], err_theta_rad=acc[1],
        mean_steps=float(steps.mean()))  # fmt: skip

    # BASELINE: scipy RK45 over a subset (scaled per member), timed once.
    n_sc = min(ARGS.scipy_members, B)
    ys_sc, t_sc, c_sc = timed_once(
        lambda: scipy_solve(P[:n_sc], y0s[:n_sc], ts, "RK45", RTOL, ATOL)
    )
    sub = [i for i, j in enumerate(ref_idx) if j < n_sc]
    acc = accuracy(ys_sc[ref_idx[sub]], ref[sub]) if sub else (float("nan"),) * 2
    res["BASELINE_scipy_rk45_loop"] = entry(
        t_sc, c_sc, n_sc, members_timed=n_sc, err_tol_units=acc[0],
        err_theta_rad=acc[1])  # fmt: skip

    report(res)


def report(res):
    base = {k: res[f"BASELINE_{k}"] for k in ("numba_dp5_loop", "scipy_rk45_loop")}
    print(
        f"\n{res['members']} members, {res['devices']} host device(s), "
        f"{res['machine']}; per-member times of later calls (min of repeats)"
    )
    print(f"{'method':40s} {'wall us':>8s} {'cpu us':>8s} {'x numba':>8s} "
          f"{'cpu x nb':>8s} {'scipy/x':>8s} {'err(tol)':>9s} {'err th':>8s} "
          f"{'steps':>6s} {'compile':>8s}")  # fmt: skip
    for name, r in res.items():
        if not isinstance(r, dict):
            continue
        nb, sc = base["numba_dp5_loop"], base["scipy_rk45_loop"]
        r["ratio_to_numba_wall"] = r["us_per_member"] / nb["us_per_member"]
        r["ratio_to_numba_cpu"] = r["cpu_us_per_member"] / nb["cpu_us_per_member"]
        r["speedup_over_scipy_wall"] = sc["us_per_member"] / r["us_per_member"]
        print(f"{name:40s} {r['us_per_member']:8.1f} {r['cpu_us_per_member']:8.1f} "
              f"{r['ratio_to_numba_wall']:8.2f} {r['ratio_to_numba_cpu']:8.2f} "
              f"{r['speedup_over_scipy_wall']:8.0f} "
              f"{r.get('err_tol_units', np.nan):9.2g} "
              f"{r.get('err_theta_rad', np.nan):8.2g} "
              f"{r.get('mean_steps', np.nan):6.0f} "
              f"{r.get('compile_s', np.nan):8.2f}")  # fmt: skip
    print(
        "(x numba, scipy/x: wall-time ratios; cpu x nb: CPU-time ratio. scipy and "
        "the loop of single calls: a subset of members timed, scaled per member. "
        "err(tol): max |y - y_ref| / (atol + rtol |y_ref|) against DOP853 rtol "
        "1e-12; err th: max |theta error| in rad)"
    )
    os.makedirs(OUT, exist_ok=True)
    kj.atomic_write_text(os.path.join(OUT, "bench.json"), json.dumps(res, indent=2))
    print(f"wrote {os.path.abspath(OUT)}")
    if ARGS.write_docs:
        from _bench_common import write_docs

        cmd = "python experiments/bench_planar_ensemble.py " + " ".join(
            a for a in sys.argv[1:] if a != "--write-docs"
        )
        print(f"wrote {write_docs('bench_planar_ensemble', docs_table(res), cmd)}")


DOCS_ROWS = {
    "kitejax_default": 'default (`method="auto"`: lock-step here), 2 devices',
    "kitejax_lockstep_sharded": '`method="lockstep"`, 2 devices',
    "kitejax_lockstep_one_device": '`method="lockstep"`, `shard=False`',
    "kitejax_vmap_diffrax": '`method="vmap"` (diffrax Tsit5)',
    "kitejax_loop_of_single_jitted_simulate": "loop of single jitted `kj.simulate`",
    "BASELINE_numba_dp5_loop": "BASELINE numba DP5 loop",
    "BASELINE_scipy_rk45_loop": "BASELINE scipy RK45 loop",
}


def docs_table(res) -> str:
    """The benchmarks page's table of `res` (after `report`)."""
    lines = [
        f"{res['members']} members, {res['devices']} host device(s).",
        "",
        "| method | us/member wall (cpu) | x numba wall (cpu) | x faster than scipy "
        "| error (tol units) | steps |",
        "|---|---|---|---|---|---|",
    ]
    for key, label in DOCS_ROWS.items():
        r = res.get(key)
        if r is None:
            continue
        err = r.get("err_tol_units")
        steps = r.get("mean_steps")
        lines.append(
            f"| {label} | {r['us_per_member']:.1f} ({r['cpu_us_per_member']:.1f}) "
            f"| {r['ratio_to_numba_wall']:.2f} ({r['ratio_to_numba_cpu']:.2f}) "
            f"| {r['speedup_over_scipy_wall']:.0f} "
            f"| {'-' if err is None else f'{err:.2g}'} "
            f"| {'-' if steps is None else f'{steps:.0f}'} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
