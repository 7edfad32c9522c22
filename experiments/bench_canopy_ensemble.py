"""Benchmark: an ensemble of the 6-DOF canopy with payload (1,000 members, 60 s).

`data/systems/canopy_payload.toml` (ram-air canopy, 100 kg payload, ISA, wind
profile), members with five parameters (lambda_11, lambda_26, C_x[const], C_y[a1],
mass) spread uniformly +-10 % and random swing angles (theta up to 15 deg), the file's
brake/turn schedule (linear ramps), 60 s from 1000 m, rtol 1e-6, atol 1e-8, 121 saved
points. Timed in one process (later calls; compile reported separately):

- kitejax `simulate_ensemble(method="lockstep")` sharded over the host devices, the
  same on one device, and `method="vmap"` (vmapped diffrax Tsit5);
- a loop of single jitted `kj.simulate` calls (diffrax Tsit5; a subset, scaled);
- BASELINE scipy: `solve_ivp(method="RK45")` looping over a few members (scaled). There
  is no NumPy port of the 6-DOF model, so scipy calls the kitejax right-hand side
  compiled ahead of time (`jax.jit(...).lower(...).compile()`): its per-call dispatch is
  part of the cost, as it would be for a scipy user of kitejax.

Accuracy: against diffrax Dopri8 at rtol 1e-12 on a few members, as the max position
error (m) over the saved points.

    python experiments/bench_canopy_ensemble.py [--members 1000] [--devices 2] \
        [--write-docs]

With `--write-docs` the table also replaces this benchmark's block of
`docs/benchmarks.md`.
"""

import argparse
import json
import os

from _bench_common import entry, load_line, set_host_devices, timed, timed_once

_p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
_p.add_argument("--members", type=int, default=1000)
_p.add_argument("--write-docs", action="store_true",
                help="write the table into docs/benchmarks.md")  # fmt: skip
_p.add_argument("--devices", type=int, default=os.cpu_count() or 1)
_p.add_argument("--loop-members", type=int, default=20)
_p.add_argument("--scipy-members", type=int, default=2)
_p.add_argument("--ref-members", type=int, default=4)
_p.add_argument("--repeats", type=int, default=2)
_p.add_argument("--skip-vmap", action="store_true")
ARGS = _p.parse_args()
set_host_devices(ARGS.devices)

import diffrax  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "canopy_payload.toml")
OUT = os.path.join(HERE, "out", "bench_canopy_ensemble")
T1, N_SAVE, RTOL, ATOL = 60.0, 121, 1e-6, 1e-8
NAMES = ["lambda_11", "lambda_26", "C_x[const]", "C_y[a1]", "mass"]
CTRL = kj.ControlSchedule(
    [0.0, 20.0, 21.0, 35.0, 36.0, 50.0, 51.0, 60.0],
    [0.0, 0.0, 0.3, 0.3, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.06, 0.06],
)


def build(members, seed=0):
    system = kj.load_system(FILE)
    rng = np.random.default_rng(seed)
    p0 = np.asarray(system.get_parameters(NAMES))
    vals = p0 * rng.uniform(0.9, 1.1, (members, len(NAMES)))
    sysb = kj.batch_parameters(system, NAMES, vals)
    theta = rng.uniform(0.0, np.deg2rad(15.0), members)
    y0s = np.stack(
        [
            np.asarray(
                kj.canopy_initial_state(
                    (0.0, 0.0, -1000.0),
                    seed_angles=(th, 0.0, 0.0),
                    velocity_ned=(-1.4, 17.9, 4.5),
                )
            )
            for th in theta
        ]
    )
    return sysb, y0s


def scipy_loop(members, y0s, ts):
    from scipy.integrate import solve_ivp

    out = []
    for s, y0 in zip(members, y0s, strict=True):
        f = (
            jax.jit(lambda t, y, s=s: s.vector_field(t, y, CTRL))
            .lower(0.0, jnp.asarray(y0))
            .compile()
        )
        sol = solve_ivp(
            lambda t, y, f=f: np.asarray(f(t, y)),
            (0.0, T1),
            y0,
            method="RK45",
            t_eval=ts,
            rtol=RTOL,
            atol=ATOL,
        )
        assert sol.success, sol.message
        out.append(sol.y.T)
    return np.asarray(out)


def main():
    B = ARGS.members
    sysb, y0s = build(B)
    ts = np.linspace(0.0, T1, N_SAVE)
    tsj, y0j = jnp.asarray(ts), jnp.asarray(y0s)
    member = [jax.tree_util.tree_map(lambda x, i=i: x[i], sysb) for i in range(B)]
    n_ref = min(ARGS.ref_members, B)
    ref_idx = np.linspace(0, B - 1, n_ref).astype(int)
    ref_sim = jax.jit(
        lambda s, y: (
            kj.simulate(
                s,
                y,
                0.0,
                T1,
                ts=tsj,
                controls=CTRL,
                rtol=1e-12,
                atol=1e-12,
                solver=diffrax.Dopri8(),
            ).ys
        )  # fmt: skip
    )
    ref = np.asarray([ref_sim(member[i], y0j[i]) for i in ref_idx])
    res = {"members": B, "devices": len(jax.devices()), "machine": load_line()}

    def pos_err(ys):
        return float(np.abs(np.asarray(ys)[..., :3] - ref[..., :3]).max())

    def case(name, **opts):
        out, first, t, cpu = timed(
            lambda: kj.simulate_ensemble(sysb, y0j, 0.0, T1, ts=tsj, controls=CTRL,
                                         rtol=RTOL, atol=ATOL, **opts),
            ARGS.repeats,
        )  # fmt: skip
        assert bool(np.all(np.asarray(out.success))), name
        res[name] = entry(t, cpu, B, compile_s=first - t, first_call_s=first,
                          err_pos_m=pos_err(np.asarray(out.ys)[ref_idx]),
                          mean_steps=float(np.mean(out.num_steps)))  # fmt: skip

    case("kitejax_lockstep_sharded", method="lockstep")
    case("kitejax_lockstep_one_device", method="lockstep", shard=False)
    if not ARGS.skip_vmap:
        case("kitejax_vmap_diffrax", method="vmap")

    n_loop = min(ARGS.loop_members, B)
    single = jax.jit(
        lambda s, y: (
            kj.simulate(s, y, 0.0, T1, ts=tsj, controls=CTRL, rtol=RTOL, atol=ATOL).ys
        )  # fmt: skip
    )
    _, first, t, cpu = timed(
        lambda: [single(member[i], y0j[i]) for i in range(n_loop)], ARGS.repeats
    )
    res["kitejax_loop_of_single_jitted_simulate"] = entry(
        t, cpu, n_loop, members_timed=n_loop, compile_s=first - t
    )

    n_sc = min(ARGS.scipy_members, B)
    ys_sc, t_sc, c_sc = timed_once(lambda: scipy_loop(member[:n_sc], y0s[:n_sc], ts))
    res["BASELINE_scipy_rk45_loop"] = entry(t_sc, c_sc, n_sc, members_timed=n_sc)
    report(res)


def report(res):
    sc = res["BASELINE_scipy_rk45_loop"]
    loop = res["kitejax_loop_of_single_jitted_simulate"]
    print(f"\n{res['members']} members, 60 s, {res['devices']} host device(s), "
          f"{res['machine']}; per-member times of later calls")  # fmt: skip
    print(f"{'method':40s} {'wall us':>10s} {'cpu us':>10s} {'scipy/x':>8s} "
          f"{'loop/x':>7s} {'err pos m':>10s} {'steps':>6s} {'compile':>8s}")  # fmt: skip
    for name, r in res.items():
        if not isinstance(r, dict):
            continue
        r["speedup_over_scipy_wall"] = sc["us_per_member"] / r["us_per_member"]
        r["speedup_over_single_loop_wall"] = loop["us_per_member"] / r["us_per_member"]
        print(f"{name:40s} {r['us_per_member']:10.0f} {r['cpu_us_per_member']:10.0f} "
              f"{r['speedup_over_scipy_wall']:8.1f} "
              f"{r['speedup_over_single_loop_wall']:7.1f} "
              f"{r.get('err_pos_m', np.nan):10.2g} {r.get('mean_steps', np.nan):6.0f} "
              f"{r.get('compile_s', np.nan):8.1f}")  # fmt: skip
    print("(scipy and the loop of single calls: subsets of members, scaled per member; "
          "err pos m: max position error against Dopri8 rtol 1e-12)")  # fmt: skip
    os.makedirs(OUT, exist_ok=True)
    kj.atomic_write_text(os.path.join(OUT, "bench.json"), json.dumps(res, indent=2))
    table = markdown_table(res)
    kj.atomic_write_text(os.path.join(OUT, "table.md"), table + "\n")
    print(f"wrote {os.path.abspath(OUT)}")
    if ARGS.write_docs:
        from _bench_common import write_docs

        command = ("python experiments/bench_canopy_ensemble.py "
                   f"--members {res['members']} --devices {res['devices']}")  # fmt: skip
        print(write_docs("bench_canopy_ensemble", table, command))


_LABELS = {
    "kitejax_lockstep_sharded": '`method="lockstep"`, {devices} devices',
    "kitejax_lockstep_one_device": '`method="lockstep"`, `shard=False`',
    "kitejax_vmap_diffrax": '`method="vmap"` (diffrax Tsit5)',
    "kitejax_loop_of_single_jitted_simulate": "loop of single jitted `kj.simulate`",
    "BASELINE_scipy_rk45_loop": "BASELINE scipy RK45 loop",
}


def markdown_table(res: dict) -> str:
    """The per-method rows (after `report` added the speed-ups) as a markdown table."""
    head = (
        "| method | ms/member wall (cpu) | x faster than scipy | x faster than a loop "
        "of single jitted calls | max position error | compile |\n"
        "|---|---|---|---|---|---|"
    )
    rows = [head]
    for name, label in _LABELS.items():
        r = res.get(name)
        if r is None:
            continue
        err = r.get("err_pos_m")
        comp = r.get("compile_s")
        wall, cpu = r["us_per_member"] / 1e3, r["cpu_us_per_member"] / 1e3
        rows.append(
            f"| {label.format(devices=res['devices'])} | {wall:.2g} ({cpu:.2g}) | "
            f"{r['speedup_over_scipy_wall']:.3g} | "
            f"{r['speedup_over_single_loop_wall']:.2g} | "
            f"{'-' if err is None else f'{err * 1e3:.2g} mm'} | "
            f"{'-' if comp is None else f'{comp:.0f} s'} |"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    main()
