"""Cost of the lumped-mass thread per simulated second against N and EA, explicit
(Tsit5, Dopri5 with PID step control) against implicit (Kvaerno5), and the real-time
factor of the wind-kite system of the paper with a 10-segment thread.

Case: a 5 kg body on a 20 m thread from a ground anchor, swinging in a 6 m/s wind
(drag on the thread and the body), 2 s simulated, rtol = atol = 1e-6. Wall times are of
the second call (compilation reported separately). Prints a table and writes it to
experiments/out/bench_tether/table.md (with `--write-docs`, also into its block of
docs/benchmarks.md).

    PYTHONPATH=. python experiments/bench_tether.py [--quick] [--write-docs]
"""

import argparse
import pathlib
import sys
import time

import diffrax
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "out" / "bench_tether"


def case(N, EA):
    body = kj.Body(
        kj.MassProperties(5.0, [0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0, 0, 0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero.plain_drag(0.2, 1.0),
    )
    th = kj.LumpedThread(
        20.0, EA, 0.01, 0.003, 1.1, 0.01, 0.01 * np.sqrt(EA), n_segments=N
    )
    link = kj.Link(th, kj.GroundPoint([0, 0, 0.0]), kj.BodyPoint(0))
    system = kj.TetheredBodies([body], [link], wind=kj.ConstantWind(6.0, 180.0))
    b = kj.canopy_initial_state([10.0, 0.0, -17.3], seed_angles=[0, 0, 0])
    return system, system.assemble_state([b])


def timed(system, y0, solver, t1):
    ts = jnp.linspace(0.0, t1, 5)
    kw = dict(ts=ts, solver=solver, rtol=1e-6, atol=1e-6, max_steps=400_000)
    t = time.perf_counter()
    sol = kj.simulate(system, y0, 0.0, t1, **kw)
    sol.ys.block_until_ready()
    first = time.perf_counter() - t
    t = time.perf_counter()
    sol = kj.simulate(system, y0, 0.0, t1, **kw)
    sol.ys.block_until_ready()
    second = time.perf_counter() - t
    return second / t1, first - second, int(sol.num_steps), bool(sol.success)


def wind_kite_rtf(t1=20.0):
    src = pathlib.Path(__file__).resolve().parents[1] / "data/systems/wind_kite.toml"
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "wind_kite_thread.toml"
    path.write_text(src.read_text().replace('model = "rigid"', 'model = "thread"', 1))
    case_ = kj.load_tethered_case(path)
    out = {}
    for name, solver in (("Tsit5", diffrax.Tsit5()),):
        kw = dict(ts=jnp.linspace(0, t1, 5), controls=case_.controls, solver=solver,
                  rtol=1e-6, atol=1e-6, max_steps=400_000)  # fmt: skip
        kj.simulate(case_.system, case_.y0, 0.0, t1, **kw).ys.block_until_ready()
        t = time.perf_counter()
        sol = kj.simulate(case_.system, case_.y0, 0.0, t1, **kw)
        sol.ys.block_until_ready()
        out[name] = (
            t1 / (time.perf_counter() - t),
            int(sol.num_steps),
            bool(sol.success),
        )
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument(
        "--implicit-max-n",
        type=int,
        default=50,
        help="skip Kvaerno5 above this N (it is slow here)",
    )
    p.add_argument(
        "--write-docs",
        action="store_true",
        help="write the table into docs/benchmarks.md",
    )
    args = p.parse_args()
    Ns = (2, 10, 50) if args.quick else (2, 5, 10, 20, 50)
    if args.quick:  # the stiff corner first
        Ns = (50, 10, 2)
    EAs = (1e6, 1e4) if args.quick else (1e4, 1e6)
    solvers = {"Tsit5": diffrax.Tsit5(), "Dopri5": diffrax.Dopri5(),
               "Kvaerno5": diffrax.Kvaerno5()}  # fmt: skip
    rows = ["| N | EA (N) | solver | wall s per simulated s | steps (2 s) | compile s |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    t1 = 2.0
    for EA in EAs:
        for N in Ns:
            system, y0 = case(N, EA)
            for name, solver in solvers.items():
                if name == "Dopri5" and N not in (10,):
                    continue
                if name == "Kvaerno5" and N > args.implicit_max_n:
                    continue
                cost, comp, steps, ok = timed(system, y0, solver, t1)
                flag = "" if ok else " (failed)"
                row = (f"| {N} | {EA:.0e} | {name} | {cost:.3g} | {steps}{flag} | "
                       f"{comp:.1f} |")  # fmt: skip
                rows.append(row)
                print(row, flush=True)
    rtf = wind_kite_rtf()  # Tsit5 only: Kvaerno5 took far longer (see the table)
    rows.append("")
    for name, (r, steps, ok) in rtf.items():
        line = (f"wind-kite, 10-segment thread, {name}: real-time factor {r:.2f} "
                f"({steps} steps in 20 s, success {ok})")  # fmt: skip
        rows.append(line)
        print(line)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "table.md").write_text("\n".join(rows) + "\n")
    print(OUT)
    if args.write_docs:
        from _bench_common import write_docs

        command = " ".join(["python experiments/bench_tether.py", *sys.argv[1:]])
        print(write_docs("bench_tether", "\n".join(rows), command))


if __name__ == "__main__":
    main()
