"""Cost of the lumped-mass thread per simulated second against N and EA for an explicit
(Tsit5), an implicit (Kvaerno5) and an IMEX (KenCarp4, thread tensions implicit)
solver, with the error of each against a tight reference; the real-time factor of the
wind-kite system of the paper with a 10-segment thread; wind-kite ensembles of 64-1000
members: vmapped IMEX KenCarp4 and lock-step DP5 (baselines) against the lock-step
batched W-method (`simulate_ensemble(method="lockstep_w")`), with the error of a few
members against single Tsit5 runs at rtol 1e-10.

Scaling case: a 5 kg body (plain drag) hanging on a 20 m thread 37 deg off the
vertical below an anchor 100 m up, in a 6 m/s wind, c_d = 0.01 sqrt(EA) N s, 1 s
simulated, rtol = atol = 1e-6. Reference: Tsit5 at rtol = atol = 1e-10. The implicit
and IMEX solvers use kitejax's stage solver `kj.DenseChord` (one dense LU per step;
diffrax's default `VeryChord` rejected most steps of these cases). Timings are of the
second call; wall and CPU (`time.process_time`) time; compile time separately.

    PYTHONPATH=. python experiments/bench_tether_scaling.py [--quick] [--members M]
        [--ensemble-methods lockstep] [--ensemble-rtols 1e-5 1e-6]

Writes table_*.md, results_*.json and scaling.png under
experiments/out/bench_tether_scaling/.
"""

import argparse
import json
import os
import pathlib
import time

import diffrax
import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "out" / "bench_tether_scaling"
ROOT = pathlib.Path(__file__).resolve().parents[1]


def solvers():
    chord = diffrax.with_stepsize_controller_tols(kj.DenseChord)()
    return {
        "explicit Tsit5": diffrax.Tsit5(),
        "implicit Kvaerno5": diffrax.Kvaerno5(root_finder=chord),
        "IMEX KenCarp4": kj.imex_solver(4),
        "W-method RosenbrockW": kj.RosenbrockW(),
    }


def case(N, EA, L=20.0):
    body = kj.Body(
        kj.MassProperties(5.0, [0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0, 0, 0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero.plain_drag(0.2, 1.0),
    )
    th = kj.LumpedThread(L, EA, 0.01, 0.003, 1.1, 0.01, 0.01 * np.sqrt(EA), n_segments=N)
    link = kj.Link(th, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))
    system = kj.TetheredBodies([body], [link], wind=kj.ConstantWind(6.0, 180.0))
    b = kj.canopy_initial_state([0.6 * L, 0.0, -100.0 + 0.8 * L], seed_angles=[0, 0, 0])
    return system, system.assemble_state([b])


def timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    jax.block_until_ready(out)
    return out, time.perf_counter() - t, time.process_time() - c


def run_one(system, y0, solver, t1, rtol, ts, controls=None, max_steps=400_000):
    kw = dict(
        ts=ts, solver=solver, rtol=rtol, atol=rtol, max_steps=max_steps, controls=controls
    )

    def go():
        return kj.simulate(system, y0, 0.0, t1, **kw)

    _, first, _ = timed(go)
    sol, wall, cpu = timed(go)
    return sol, dict(
        wall=wall,
        cpu=cpu,
        compile=first - wall,
        steps=int(sol.num_steps),
        ok=bool(sol.success),
    )


def errors(system, sol, ref, controls=None):
    pos = float(jnp.max(jnp.abs(sol.ys[:, :3] - ref.ys[:, :3])))
    T = sol.outputs(system, controls)["tether.tension_a"][1:]
    Tr = ref.outputs(system, controls)["tether.tension_a"][1:]
    return pos, float(jnp.max(jnp.abs(T - Tr)) / jnp.mean(jnp.abs(Tr)))


def scaling(Ns, EAs, t1, skip):
    rows = []
    ts = jnp.linspace(0.0, t1, 11)
    for N in Ns:
        for EA in EAs:
            system, y0 = case(N, EA)
            ref, _ = run_one(
                system, y0, diffrax.Tsit5(), t1, 1e-10, ts, max_steps=2_000_000
            )
            for name, solver in solvers().items():
                if (name, N, EA) in skip or (name, N) in skip:
                    continue
                sol, r = run_one(system, y0, solver, t1, 1e-6, ts)
                r["pos_err"], r["tension_err"] = errors(system, sol, ref)
                r.update(N=N, EA=EA, solver=name)
                rows.append(r)
                print(
                    f"N {N:3d} EA {EA:.0e} {name:18s} wall/s {r['wall'] / t1:.4f} "
                    f"cpu/s {r['cpu'] / t1:.4f} steps {r['steps']} ok {r['ok']} "
                    f"pos err {r['pos_err']:.1e} m tension err {r['tension_err']:.1e} "
                    f"compile {r['compile']:.1f} s",
                    flush=True,
                )
    return rows


def _kite_case():
    """The wind kite of `data/systems/wind_kite.toml` with the 10-segment thread."""
    src = ROOT / "data/systems/wind_kite.toml"
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "wind_kite_thread.toml"
    path.write_text(src.read_text().replace('model = "rigid"', 'model = "thread"', 1))
    return kj.load_tethered_case(path)


def wind_kite(t1, rtols):
    case_ = _kite_case()
    S, y0, c = case_.system, case_.y0, case_.controls
    ts = jnp.linspace(0.0, t1, 21)
    ref, _ = run_one(S, y0, diffrax.Tsit5(), t1, 1e-10, ts, c, max_steps=2_000_000)
    rows = []
    for name, solver in (
        ("explicit Tsit5", diffrax.Tsit5()),
        ("IMEX KenCarp4", kj.imex_solver(4)),
        ("W-method RosenbrockW", kj.RosenbrockW()),
    ):
        for rtol in rtols:
            sol, r = run_one(S, y0, solver, t1, rtol, ts, c)
            r["pos_err"], r["tension_err"] = errors(S, sol, ref, c)
            r.update(
                solver=name, rtol=rtol, rtf_wall=t1 / r["wall"], rtf_cpu=t1 / r["cpu"]
            )
            rows.append(r)
            print(
                f"wind-kite {name:15s} rtol {rtol:.0e}: {r['rtf_wall']:.1f}x real time "
                f"wall ({r['rtf_cpu']:.1f}x cpu), {r['steps']} steps, pos err "
                f"{r['pos_err']:.1e} m, tension err {r['tension_err']:.1e}",
                flush=True,
            )
    return case_, rows


ENSEMBLE_METHODS = (
    # baselines
    ("vmap, IMEX KenCarp4", dict(solver=kj.imex_solver(4))),
    ("vmap, W-method RosenbrockW", dict(solver=kj.RosenbrockW())),
    ("lockstep DP5 (explicit)", dict(method="lockstep")),
    # the lock-step batched W-method
    ("lockstep W ROS34PW2", dict(method="lockstep_w")),
)
N_CHECK = 3  # members checked against a tight single-trajectory reference


def _kite_batch(case_, members):
    """`members` wind kites with EA and the wind speed spread +-20 % (seeded)."""
    S = case_.system
    rng = np.random.default_rng(0)
    base = np.array([float(S.links[0].tether.EA), 5.0])
    values = base * rng.uniform(0.8, 1.2, (members, 2))
    names = ["tether.EA", "wind.speed_ref"]
    if "wind.speed_ref" not in S.parameter_refs():
        names[1] = [n for n in S.parameter_refs() if n.startswith("wind.")][0]
    return kj.batch_parameters(S, names, values)


def _references(case_, sysb, t1, ts):
    """Tsit5 at rtol = atol = 1e-10 for the first N_CHECK members: (positions of
    both bodies, tether tension at the main canopy) at `ts`."""
    refs = []
    for b in range(N_CHECK):
        s = jax.tree_util.tree_map(lambda x, b=b: x[b], sysb)
        ref = kj.simulate(s, case_.y0, 0.0, t1, ts=ts, controls=case_.controls,
                          rtol=1e-10, atol=1e-10, max_steps=2_000_000)  # fmt: skip
        refs.append(_observed(s, ref, case_.controls))
    return refs


def _observed(system, tr, controls):
    pos = jnp.concatenate([tr.ys[:, :3], tr.ys[:, 13:16]], axis=1)
    return pos, tr.outputs(system, controls)["tether.tension_a"]


def _member_errors(case_, sysb, tr, refs):
    """Largest body position error (m) and tension error (relative to the mean
    tension) over the checked members."""
    pos_err, ten_err = 0.0, 0.0
    for b, (pos_r, ten_r) in enumerate(refs):
        s = jax.tree_util.tree_map(lambda x, b=b: x[b], sysb)
        one = jax.tree_util.tree_map(lambda x, b=b: x[b], tr)
        pos, ten = _observed(s, one, case_.controls)
        pos_err = max(pos_err, float(jnp.max(jnp.abs(pos - pos_r))))
        rel = jnp.max(jnp.abs(ten[1:] - ten_r[1:])) / jnp.mean(jnp.abs(ten_r))
        ten_err = max(ten_err, float(rel))
    return pos_err, ten_err


def ensemble(case_, members, t1, rtol, only=(), refs=None):
    """`members` wind kites with EA and the wind speed spread +-20 %, 1 s."""
    c = case_.controls
    sysb = _kite_batch(case_, members)
    y0s = jnp.broadcast_to(case_.y0, (members, case_.y0.shape[0]))
    ts = jnp.linspace(0.0, t1, 11)
    refs = _references(case_, sysb, t1, ts) if refs is None else refs
    rows = []
    for name, kw in ENSEMBLE_METHODS:
        if only and not any(o in name for o in only):
            continue

        def go(kw=kw):
            return kj.simulate_ensemble(
                sysb,
                y0s,
                0.0,
                t1,
                ts=ts,
                controls=c,
                rtol=rtol,
                atol=rtol,
                max_steps=200_000,
                **kw,
            )

        _, first, _ = timed(go)
        tr, wall, cpu = timed(go)
        agg_w, agg_c = members * t1 / wall, members * t1 / cpu
        ok = int(np.sum(np.asarray(tr.success)))
        pos_err, ten_err = _member_errors(case_, sysb, tr, refs)
        rows.append(
            dict(
                method=name,
                members=members,
                t1=t1,
                rtol=rtol,
                wall=wall,
                cpu=cpu,
                compile=first - wall,
                agg_wall=agg_w,
                agg_cpu=agg_c,
                us_member=1e6 * cpu / members,
                steps_mean=float(np.mean(np.asarray(tr.num_steps))),
                steps_max=int(np.max(np.asarray(tr.num_steps))),
                ok=ok,
                pos_err=pos_err,
                tension_err=ten_err,
            )
        )
        print(
            f"ensemble {members} x {t1} s, rtol {rtol:.0e}, {name}: {agg_w:.0f}x real "
            f"time aggregate wall ({agg_c:.0f}x cpu, {1e6 * cpu / members:.0f} us cpu "
            f"per member), steps mean {rows[-1]['steps_mean']:.0f} max "
            f"{rows[-1]['steps_max']}, {ok} succeeded, pos err {pos_err:.1e} m, "
            f"tension err {ten_err:.1e}, compile {first - wall:.0f} s",
            flush=True,
        )
    return rows, refs


def figure(rows, EAs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, len(EAs), figsize=(4.2 * len(EAs), 3.8), sharey=True)
    for ax, EA in zip(np.atleast_1d(axes), EAs, strict=True):
        for name, mk in zip(solvers(), "osD^", strict=True):
            pts = [
                (r["N"], r["cpu"]) for r in rows if r["EA"] == EA and r["solver"] == name
            ]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.loglog(x, y, mk + "-", label=name)
        Ns = sorted({r["N"] for r in rows})
        ax.set_xticks(Ns)
        ax.set_xticklabels([str(n) for n in Ns])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.axhline(1.0, color="k", lw=0.6, ls=":")
        ax.axhline(1e-3, color="r", lw=0.6, ls="--")
        ax.set_title(f"EA = {EA:.0e} N")
        ax.set_xlabel("segments N")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel("CPU s per simulated s")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.suptitle(
        "lumped thread, rtol 1e-6 (dotted: real time; dashed: 1000x)", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(OUT / "scaling.png", dpi=110)


def table(scal, kite, ens):
    lines = [
        f"Measured {time.strftime('%Y-%m-%d %H:%M')} UTC, load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores",
        "",
        "| N | EA (N) | solver | wall s / sim s | CPU s / sim s | steps (1 s) | "
        "body pos err (m) | tension err (rel) | compile s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in scal:
        lines.append(
            f"| {r['N']} | {r['EA']:.0e} | {r['solver']} | {r['wall']:.4f} | "
            f"{r['cpu']:.4f} | {r['steps']}{'' if r['ok'] else ' (failed)'} | "
            f"{r['pos_err']:.1e} | {r['tension_err']:.1e} | {r['compile']:.0f} |"
        )
    lines += [
        "",
        "| wind kite, 10-segment thread | rtol | x real time wall (CPU) | steps | "
        "pos err (m) | tension err (rel) |",
        "|---|---|---|---|---|---|",
    ]
    for r in kite:
        lines.append(
            f"| {r['solver']} | {r['rtol']:.0e} | {r['rtf_wall']:.1f} "
            f"({r['rtf_cpu']:.1f}) | {r['steps']} | {r['pos_err']:.1e} | "
            f"{r['tension_err']:.1e} |"
        )
    lines += [
        "",
        "| ensemble | members x s | rtol | aggregate x real time wall (CPU) | "
        "CPU us per member | steps mean / max | ok | pos err (m) | tension err (rel) "
        "| compile s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in ens:
        lines.append(
            f"| {r['method']} | {r['members']} x {r['t1']} | {r['rtol']:.0e} | "
            f"{r['agg_wall']:.0f} ({r['agg_cpu']:.0f}) | {r['us_member']:.0f} | "
            f"{r['steps_mean']:.0f} / {r['steps_max']} | {r['ok']} | "
            f"{r['pos_err']:.1e} | {r['tension_err']:.1e} | {r['compile']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--members", type=int, nargs="*", default=[1000])
    p.add_argument(
        "--ensemble-methods", nargs="*", default=(),
        help="substrings of the ensemble methods to run (default: all)",
    )  # fmt: skip
    p.add_argument("--kite-rtols", type=float, nargs="*", default=[1e-6, 1e-5])
    p.add_argument("--ensemble-rtols", type=float, nargs="*", default=[1e-6])
    p.add_argument("--kite-t1", type=float, default=20.0)
    p.add_argument("--ensemble-t1", type=float, default=1.0)
    p.add_argument("--Ns", type=int, nargs="*", help="segment counts (default: all)")
    p.add_argument(
        "--merge",
        action="store_true",
        help="only redraw scaling.png from every results_scaling*.json written so far",
    )
    p.add_argument("--skip-scaling", action="store_true")
    p.add_argument(
        "--write-docs",
        action="store_true",
        help="write the tables into docs/benchmarks.md",
    )
    p.add_argument("--skip-kite", action="store_true", help="and the ensemble")
    p.add_argument(
        "--skip-single", action="store_true",
        help="skip the single wind-kite runs (the ensembles only)",
    )  # fmt: skip
    args = p.parse_args()
    if args.merge:
        rows = {}
        for f in sorted(OUT.glob("results_scaling*.json")):
            for r in json.loads(f.read_text())["scaling"]:
                rows[(r["N"], r["EA"], r["solver"])] = r
        figure(sorted(rows.values(), key=lambda r: r["N"]), (2e4, 2e5, 2e6))
        print(OUT / "scaling.png")
        return
    Ns = (2, 10, 20) if args.quick else (2, 5, 10, 20, 50)
    Ns = tuple(args.Ns) if args.Ns else Ns
    EAs = (2e4, 2e5, 2e6)
    # Kvaerno5 (implicit in every state: the dense Jacobian of the whole system) only
    # where it finishes in reasonable time.
    skip = {("implicit Kvaerno5", 50), ("implicit Kvaerno5", 20)}
    OUT.mkdir(parents=True, exist_ok=True)
    scal = [] if args.skip_scaling else scaling(Ns, EAs, 1.0, skip)
    if scal:
        figure(scal, EAs)
    kite, ens = [], []
    if args.skip_single:
        case_ = _kite_case()
    elif not args.skip_kite:
        case_, kite = wind_kite(args.kite_t1, tuple(args.kite_rtols))
    if not args.skip_kite:
        refs = {}
        for m in args.members:
            for rtol in args.ensemble_rtols:
                rows, refs[m] = ensemble(
                    case_,
                    m,
                    args.ensemble_t1,
                    rtol,
                    tuple(args.ensemble_methods),
                    refs.get(m),
                )
                ens += rows  # fmt: skip
    text = table(scal, kite, ens)
    if args.write_docs:
        import sys

        from _bench_common import write_docs

        command = " ".join(["python experiments/bench_tether_scaling.py", *sys.argv[1:]])
        print(write_docs("bench_tether_scaling", text.split("\n", 2)[2], command))
    stem = "kite" if args.skip_scaling else ("scaling" if args.skip_kite else "all")
    if args.skip_single:
        stem = "ensemble_M" + "-".join(map(str, args.members))
    stem += "_N" + "-".join(map(str, Ns)) if args.Ns else ""
    (OUT / f"table_{stem}.md").write_text(text)
    (OUT / f"results_{stem}.json").write_text(
        json.dumps(dict(scaling=scal, kite=kite, ensemble=ens))
    )
    print(text)
    print(OUT)


if __name__ == "__main__":
    main()
