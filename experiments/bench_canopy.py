"""Benchmark of the 6-DOF canopy-payload system (data/systems/canopy_payload.toml).

Measures, in one process: the cost of one right-hand-side evaluation (jitted), the
compile time of the first 60 s simulation and the cost of later ones, the gradient of
a 60 s trajectory loss, and the throughput of a vmapped ensemble against a loop of
single simulations (same process, same tolerances). Times are the median of repeats
after a warm-up call (compile reported separately).

    .venv/bin/python experiments/bench_canopy.py [--members 32] [--out DIR] [--write-docs]

With `--write-docs` the table also replaces this benchmark's block of
`docs/benchmarks.md`.
"""

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "canopy_payload.toml")


def _time(fn, *args, repeats=5):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--members", type=int, default=32)
    p.add_argument("--out", default=os.path.join(HERE, "out", "bench_canopy"))
    p.add_argument("--write-docs", action="store_true",
                   help="write the table into docs/benchmarks.md")  # fmt: skip
    args = p.parse_args()
    system = kj.load_system(FILE)
    y0 = kj.canopy_initial_state((0.0, 0.0, -1000.0), seed_angles=(0.25, 0.1, 0.0),
                                 v_body=(4.5, 10.0, 0.0))  # fmt: skip
    ctrl = kj.ControlSchedule([0.0, 20.0, 21.0, 60.0], [0.0, 0.0, 0.2, 0.2],
                              [0.0, 0.0, 0.03, 0.03])  # fmt: skip
    ts = jnp.linspace(0.0, 60.0, 601)

    rhs = eqx.filter_jit(lambda s, y: s.vector_field(0.0, y, ctrl))
    rhs(system, y0).block_until_ready()
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        out = rhs(system, y0)
    out.block_until_ready()
    t_rhs_call = (time.perf_counter() - t0) / n

    # RHS cost inside a compiled loop (no Python dispatch): 10000 evaluations in a scan.
    def many(s, y):
        def body(c, _):
            return c + 1e-12 * s.vector_field(0.0, c, ctrl), None

        return jax.lax.scan(body, y, None, length=10000)[0]

    many_j = eqx.filter_jit(many)
    _, t_many = _time(many_j, system, y0, repeats=3)
    t_rhs = t_many / 10000

    @eqx.filter_jit
    def sim(s, y):
        return kj.simulate(s, y, 0.0, 60.0, ts=ts, controls=ctrl)

    t_first, t_sim = _time(sim, system, y0)
    steps = int(sim(system, y0).num_steps)

    names = ["lambda_11", "lambda_26", "C_x[const]", "C_y[a1]", "mass"]
    p0 = system.get_parameters(names)

    @eqx.filter_jit
    def loss_grad(pv):
        def loss(pv):
            tr = kj.simulate(system.with_parameters(names, pv), y0, 0.0, 60.0, ts=ts,
                             controls=ctrl)  # fmt: skip
            return jnp.sum(tr.ys[:, :3] ** 2) * 1e-6

        return jax.value_and_grad(loss)(pv)

    t_grad_first, t_grad = _time(loss_grad, p0, repeats=3)

    B = args.members
    rng = np.random.default_rng(0)
    vals = np.asarray(p0)[None, :] * rng.uniform(0.9, 1.1, (B, len(names)))
    sysb = kj.batch_parameters(system, names, vals)
    ens = eqx.filter_jit(
        lambda sb: kj.simulate_ensemble(
            sb, y0, 0.0, 60.0, ts=ts, controls=ctrl, method="vmap"
        )
    )
    t_ens_first, t_ens = _time(ens, sysb, repeats=3)
    assert bool(np.all(np.asarray(ens(sysb).success)))
    members = [system.with_parameters(names, jnp.asarray(v)) for v in vals]

    def loop():
        return [sim(m, y0).ys for m in members]

    t0 = time.perf_counter()
    jax.block_until_ready(loop())
    t_loop = time.perf_counter() - t0
    chunked = eqx.filter_jit(
        lambda sb: kj.simulate_ensemble(
            sb, y0, 0.0, 60.0, ts=ts, controls=ctrl, chunk_size=8, method="vmap"
        )  # fmt: skip
    )
    _, t_chunk = _time(chunked, sysb, repeats=3)
    res = {
        "device": str(jax.devices()[0]),
        "rhs_eval_in_compiled_loop_us": t_rhs * 1e6,
        "rhs_eval_python_call_us": t_rhs_call * 1e6,
        "sim_60s_first_call_incl_compile_s": t_first,
        "sim_60s_s": t_sim,
        "sim_60s_steps": steps,
        "grad_60s_first_call_incl_compile_s": t_grad_first,
        "grad_60s_s": t_grad,
        "ensemble_members": B,
        "ensemble_vmap_s": t_ens,
        "ensemble_vmap_first_call_incl_compile_s": t_ens_first,
        "ensemble_chunked8_s": t_chunk,
        "loop_of_single_sims_s": t_loop,
        "vmap_speedup_vs_loop": t_loop / t_ens,
        "members_per_s_vmap": B / t_ens,
        "members_per_s_loop": B / t_loop,
    }
    for k, v in res.items():
        print(f"{k:42s} {v:.4g}" if isinstance(v, float) else f"{k:42s} {v}")
    os.makedirs(args.out, exist_ok=True)
    kj.atomic_write_text(os.path.join(args.out, "bench.json"), json.dumps(res, indent=2))
    table = markdown_table(res)
    kj.atomic_write_text(os.path.join(args.out, "table.md"), table + "\n")
    print(f"wrote {os.path.abspath(args.out)}")
    if args.write_docs:
        from _bench_common import write_docs

        command = f"python experiments/bench_canopy.py --members {B}"
        print(write_docs("bench_canopy", table, command))


def markdown_table(r: dict) -> str:
    """The benchmark's result as the markdown table of the benchmarks page."""
    B = r["ensemble_members"]
    rows = [
        ("one right-hand-side evaluation (inside a compiled loop)",
         f"{r['rhs_eval_in_compiled_loop_us']:.2g} us"),
        ("one right-hand-side evaluation (jitted Python call, dispatch-bound)",
         f"{r['rhs_eval_python_call_us']:.3g} us"),
        ("60 s simulation, first call incl. compile",
         f"{r['sim_60s_first_call_incl_compile_s']:.3g} s"),
        ("60 s simulation, later calls",
         f"{r['sim_60s_s']:.3g} s ({r['sim_60s_steps']} steps)"),
        ("gradient of a 60 s trajectory loss (reverse mode), first call / later",
         f"{r['grad_60s_first_call_incl_compile_s']:.3g} s / {r['grad_60s_s']:.3g} s"),
        (f"ensemble of {B} members (vmap), first call incl. compile / later",
         f"{r['ensemble_vmap_first_call_incl_compile_s']:.3g} s / "
         f"{r['ensemble_vmap_s']:.3g} s"),
        ("same, chunked `lax.map` of 8-member vmaps",
         f"{r['ensemble_chunked8_s']:.3g} s"),
        (f"loop of {B} single (compiled) simulations",
         f"{r['loop_of_single_sims_s']:.3g} s"),
        ("vmap speed-up over the loop (same process)",
         f"{r['vmap_speedup_vs_loop']:.2g}x ({r['members_per_s_vmap']:.3g} vs "
         f"{r['members_per_s_loop']:.3g} members/s)"),
    ]  # fmt: skip
    return "\n".join(["| quantity | value |", "|---|---|"]
                     + [f"| {a} | {b} |" for a, b in rows])  # fmt: skip


if __name__ == "__main__":
    main()
