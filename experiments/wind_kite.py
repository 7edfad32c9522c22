"""The wind-kite system of the paper (data/systems/wind_kite.toml) in its power-law wind
profile with the bundled manoeuvres (a delta step 20-30 s, a deltaDelta turn 40-55 s),
with the three tether models side by side: the weightless rigid link (seed eq 4), the
weightless elastic link and the 10-segment lumped-mass thread (seed eq 6).

Figures: 3-D trajectories, tether shapes at several times (thread), tensions at both
koushes, seed angles of both parachutes. Writes experiments/out/wind_kite/.

    PYTHONPATH=. python experiments/wind_kite.py
"""

import json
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
OUT = ROOT / "experiments" / "out" / "wind_kite"


def run(model, t1=60.0, n=601):
    text = (ROOT / "data/systems/wind_kite.toml").read_text()
    path = OUT / f"wind_kite_{model}.toml"
    path.write_text(text.replace('model = "rigid"', f'model = "{model}"', 1))
    case = kj.load_tethered_case(path)
    ts = jnp.linspace(0.0, t1, n)
    t = time.perf_counter()
    sol = kj.simulate(case.system, case.y0, 0.0, t1, ts=ts, controls=case.controls,
                      rtol=1e-7, atol=1e-8, max_steps=400_000)  # fmt: skip
    sol.ys.block_until_ready()
    wall = time.perf_counter() - t
    out = {k: np.asarray(v) for k, v in sol.outputs(case.system, case.controls).items()}
    return np.asarray(ts), out, dict(success=bool(sol.success), steps=int(sol.num_steps),
                                     wall_s_incl_compile=wall)  # fmt: skip


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    runs = {m: run(m) for m in ("rigid", "elastic", "thread")}
    summary = {m: r[2] for m, r in runs.items()}
    for _, out, info in runs.values():
        info["max_tension_N"] = float(out["tether.tension_a"].max())
        info["min_tension_N"] = float(out["tether.tension_a"].min())
        if "tether.slack" in out:
            info["negative_tension_samples"] = int(out["tether.slack"].sum())
        info["final_main_position_ned"] = out["position_ned"][-1].tolist()
    (OUT / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    fig = plt.figure(figsize=(12, 9))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    for m, (_, out, _) in runs.items():
        p, b = out["position_ned"], out["bp.position_ned"]
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], label=f"main ({m})")
        ax.plot(b[:, 1], b[:, 0], -b[:, 2], "--", label=f"brake ({m})")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_zlabel("height (m)")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 2, 2)
    ts, out, _ = runs["thread"]
    for k in range(0, len(ts), 100):
        X = out["tether.nodes_ned"][k]
        base = out["position_ned"][k]
        ax.plot(
            X[:, 1] - base[1],
            -(X[:, 2] - base[2]),
            "o-",
            ms=3,
            label=f"t = {ts[k]:.0f} s",
        )
    ax.set_xlabel("East relative to the main koush (m)")
    ax.set_ylabel("height relative to the main koush (m)")
    ax.set_title("thread shapes (nodes)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 2, 3)
    for m, (ts, out, _) in runs.items():
        ax.plot(ts, out["tether.tension_a"], label=f"{m}: at the main koush")
        ax.plot(ts, out["tether.tension_b"], "--", label=f"{m}: at the brake koush")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tension (N)")
    ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
    ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 2, 4)
    for m, (ts, out, _) in runs.items():
        a = np.degrees(out["seed_angles"])
        ab = np.degrees(out["bp.seed_angles"])
        ax.plot(ts, a[:, 0], label=f"main theta ({m})")
        ax.plot(ts, a[:, 2], label=f"main phi ({m})")
        ax.plot(ts, ab[:, 0], ":", label=f"brake theta ({m})")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("deg")
    ax.legend(fontsize=6, ncol=2)
    fig.suptitle("wind kite: delta step 20-30 s, deltaDelta turn 40-55 s")
    fig.tight_layout()
    fig.savefig(OUT / "wind_kite.png", dpi=110)
    plt.close(fig)
    print(json.dumps(summary, indent=2))
    print(OUT)


if __name__ == "__main__":
    main()
