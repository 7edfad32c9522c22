"""256 wind kites in one `simulate_ensemble` call: the wind-kite paper's system of
data/systems/wind_kite.toml with the weightless elastic link, 16 tether stiffnesses EA
(2e4 .. 2e6 N, log-spaced) x 16 reference wind speeds (1 .. 10 m/s at 10 m, power law),
each released at the bundled straight-glide trim (attitudes and ground velocity of the
trim in the 5 m/s wind, the link stretched by the trim tension, T0 / EA): a member in
another wind meets a horizontal gust of (U - 5) x 1.9 m/s at release (-7.6 .. +9.5
m/s at 1000 m), then flies 20 s with a brake step (delta 0.3 from 4 to 10 s) and a
turn (deltaDelta 0.06 from 12 s). (With `--carry-trim` every member starts at the
trim carried into its own wind instead: the wind is then nearly a Galilean shift and
the 256 tension histories agree to 0.5 N.)

Figures: peak and mean tension at the main koush over (EA, wind), tension histories of a
few members, ground tracks. Timing: wall and CPU time of the batched call (second
call, compile reported separately) against a loop of single simulations (a sample of
members, extrapolated to 256). Writes experiments/out/wind_kite_ensemble/.

    PYTHONPATH=. python experiments/wind_kite_ensemble.py [--members-per-side 16]
"""

import argparse
import json
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "out" / "wind_kite_ensemble"
T1 = 20.0
CONTROLS = kj.ControlSchedule(
    [0.0, 4.0, 4.5, 10.0, 10.5, 12.0, 13.0, 20.0],
    [0.0, 0.0, 0.3, 0.3, 0.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.06, 0.06],
)
NAMES = ["tether.EA", "wind.speed_ref"]
KW = dict(controls=CONTROLS, rtol=1e-7, atol=1e-8, max_steps=100_000)


def _case():
    text = (ROOT / "data/systems/wind_kite.toml").read_text()
    path = OUT / "wind_kite_elastic.toml"
    path.write_text(text.replace('model = "rigid"', 'model = "elastic"', 1))
    return kj.load_tethered_case(path)


def _starts(case, batched, EA, carry_trim):
    """Per-member start: `case.y0` (or, with `carry_trim`, its trim carried into each
    member's wind), the elastic link pre-stretched by the trim tension (both bodies'
    koushes at the body origins)."""
    y0 = case.y0
    rigid = kj.load_tethered_case(ROOT / "data/systems/wind_kite.toml")
    T0 = rigid.system.outputs(0.0, rigid.y0, None)["tether.tension_a"]  # trim, 97.7 N
    d = y0[13:16] - y0[:3]
    stretch = (T0 / jnp.asarray(EA))[:, None] * d[None, :]  # (members, 3)

    def one(system, dx):
        y = y0.at[13:16].add(dx)
        for k in range(2):
            o = 13 * k
            h = -y[o + 2]
            dW = system.wind.velocity(h) - case.system.wind.velocity(h)
            dW = dW if carry_trim else jnp.zeros_like(dW)
            R = kj.quat_to_dcm(y[o + 3 : o + 7])
            y = y.at[o + 7 : o + 10].add(R.T @ dW)
        return y

    return jax.vmap(one)(batched, stretch)


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    jax.block_until_ready(out.ys)
    return out, time.perf_counter() - w, time.process_time() - c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--members-per-side", type=int, default=16)
    ap.add_argument("--loop-sample", type=int, default=4)
    ap.add_argument("--carry-trim", action="store_true")
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    case = _case()
    n = args.members_per_side
    EA = np.geomspace(2e4, 2e6, n)
    U = np.linspace(1.0, 10.0, n)
    grid = np.array([[a, u] for a in EA for u in U])
    ts = jnp.linspace(0.0, T1, 201)
    batched = kj.batch_parameters(case.system, NAMES, jnp.asarray(grid))
    y0s = _starts(case, batched, grid[:, 0], args.carry_trim)

    def ens():
        return kj.simulate_ensemble(batched, y0s, 0.0, T1, ts=ts, **KW)

    _, wall_first, cpu_first = _timed(ens)
    sol, wall, cpu = _timed(ens)
    ok = np.asarray(sol.success)

    def one(k):
        system = case.system.with_parameters(NAMES, jnp.asarray(grid[k]))
        return kj.simulate(system, y0s[k], 0.0, T1, ts=ts, **KW)

    _timed(lambda: one(0))  # compile
    sample = np.linspace(0, len(grid) - 1, args.loop_sample).astype(int)
    loop = [_timed(lambda k=k: one(k)) for k in sample]
    err = max(
        float(jnp.max(jnp.abs(r[0].ys - sol.ys[k])))
        for r, k in zip(loop, sample, strict=True)
    )
    loop_wall = float(np.mean([r[1] for r in loop])) * len(grid)
    loop_cpu = float(np.mean([r[2] for r in loop])) * len(grid)

    outs = jax.vmap(lambda s, tr: tr.outputs(s, CONTROLS))(batched, sol)
    T = np.asarray(outs["tether.tension_a"])  # (members, times)
    pos = np.asarray(outs["position_ned"])
    summary = dict(
        members=len(grid), all_success=bool(ok.all()), failed=int((~ok).sum()),
        t1_s=T1, n_save=len(ts), steps_max=int(np.max(sol.num_steps)),
        steps_median=float(np.median(sol.num_steps)),
        batched_first_call_wall_s=wall_first, batched_first_call_cpu_s=cpu_first,
        batched_wall_s=wall, batched_cpu_s=cpu,
        loop_estimate_wall_s=loop_wall, loop_estimate_cpu_s=loop_cpu,
        loop_sample=[int(k) for k in sample], max_abs_diff_batch_vs_loop=err,
        min_tension_N=float(T.min()), max_tension_N=float(T.max()),
        load_average=os.getloadavg(), cpu_count=os.cpu_count(),
    )  # fmt: skip
    (OUT / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _figure(EA, U, ts, T, pos, n)
    print(json.dumps(summary, indent=2))
    print(OUT)


def _figure(EA, U, ts, T, pos, n):
    fig, axs = plt.subplots(2, 2, figsize=(12, 9))
    panels = ((axs[0, 0], T.max(axis=1), "peak tension at the main koush (N)"),
              (axs[0, 1], T.mean(axis=1), "mean tension (N)"))  # fmt: skip
    for ax, data, title in panels:
        im = ax.pcolormesh(U, EA, data.reshape(n, n), shading="nearest")
        ax.set_yscale("log")
        ax.set_xlabel("reference wind speed at 10 m (m/s)")
        ax.set_ylabel("tether EA (N)")
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
    ax = axs[1, 0]
    for i in (0, n - 1):
        for j in (0, n // 2, n - 1):
            k = i * n + j
            ax.plot(ts, T[k], label=f"EA {EA[i]:.0e} N, U {U[j]:.1f} m/s", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tension at the main koush (N)")
    ax.set_title("release gust, brake 4-10 s, turn from 12 s")
    ax.legend(fontsize=7)
    ax = axs[1, 1]
    for j in range(0, n, max(1, n // 6)):
        k = (n // 2) * n + j
        ax.plot(pos[k, :, 1], pos[k, :, 0], label=f"U {U[j]:.1f} m/s")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_title(f"ground tracks (EA {EA[n // 2]:.0e} N)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)
    fig.suptitle(f"{n * n} wind kites (elastic link) in one simulate_ensemble call")
    fig.tight_layout()
    fig.savefig(OUT / "wind_kite_ensemble.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
