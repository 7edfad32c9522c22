"""A controlled ram-air canopy with a 100 kg payload (data/systems/canopy_payload.toml).

Three runs of the 6-DOF canopy-payload system:

1. release with a swing (15 deg in the glide plane, 8 deg lateral) in still air: the
   pendulum and glide oscillations decay towards the trim glide;
2. the file's control schedule (brakes 0.3 from 20 to 35 s, a left turn from deltaDelta
   = 0.06 from 50 to 80 s) in the file's wind profile, down to the ground;
3. the same descent without controls: a straight glide drifting with the wind.

Prints the trim and the mode table, and writes figures (3-D trajectory, ground track,
time histories) and the mode table to the output folder it prints.

    .venv/bin/python experiments/canopy_descent.py [--out DIR]
"""

import argparse
import math
import os

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
FILE = os.path.join(HERE, "..", "data", "systems", "canopy_payload.toml")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join(HERE, "out", "canopy_descent"))
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)

    system = kj.load_system(FILE)
    still = eqx.tree_at(lambda s: s.wind, system, kj.NoWind())

    # --- trim and modes (still air) ---
    guess = kj.canopy_initial_state((0.0, 0.0, -1000.0), seed_angles=(0.0, 0.0, 0.0),
                                    v_body=(4.5, 10.0, 0.0))  # fmt: skip
    eq = kj.trim(still, guess)
    assert bool(eq.success), eq.residual_norm
    o = still.outputs(0.0, eq.y, None)
    vn = np.asarray(o["velocity_ned"])
    glide = math.hypot(vn[0], vn[1]) / vn[2]
    lines = [
        f"trim at 1000 m (ISA, still air): airspeed {float(o['airspeed']):.3f} m/s, "
        f"sink {vn[2]:.3f} m/s, glide ratio {glide:.3f}, alpha1 "
        f"{math.degrees(float(o['alpha1'])):.2f} deg, swing theta "
        f"{math.degrees(float(o['seed_angles'][0])):.3f} deg",
    ]
    lin = kj.linearise_system(still, eq.y)
    ms = kj.modes(lin)
    lines.append(kj.mode_table(ms))
    # Steady left turn at deltaDelta = 0.06.
    turn = kj.ConstantControl(0.0, 0.06)
    eq_t = kj.trim(still, eq.y, controls=turn)
    ot = still.outputs(0.0, eq_t.y, turn)
    rate = float(np.asarray(ot["omega_body"]) @ np.asarray(
        kj.quat_to_dcm(ot["quat"]).T @ jnp.array([0.0, 0.0, 1.0])))  # fmt: skip
    v_hor = float(np.hypot(*np.asarray(ot["velocity_ned"])[:2]))
    lines.append(
        f"steady turn at deltaDelta = 0.06: turn rate {math.degrees(rate):.2f} deg/s, "
        f"radius {v_hor / abs(rate):.0f} m, "
        f"lateral swing gamma {math.degrees(float(ot['seed_angles'][1])):.2f} deg, "
        f"sink {float(ot['velocity_ned'][2]):.3f} m/s (trim found: {bool(eq_t.success)})"
    )  # fmt: skip
    table = "\n".join(lines)
    print(table)
    kj.atomic_write_text(os.path.join(args.out, "trim_modes.txt"), table + "\n")

    # --- 1: release with a swing, still air ---
    R = kj.quat_to_dcm(eq.y[3:7])
    v_air_ned = R @ eq.y[7:10]
    y_swing = kj.canopy_initial_state(
        (0.0, 0.0, -1000.0), seed_angles=(math.radians(15), math.radians(8), 0.0),
        velocity_ned=v_air_ned,
    )  # fmt: skip
    ts1 = jnp.linspace(0.0, 60.0, 1201)
    tr1 = kj.simulate(still, y_swing, 0.0, 60.0, ts=ts1)
    assert bool(tr1.success)
    out1 = tr1.outputs(still)

    # --- 2 and 3: controlled descent and uncontrolled drift, in the file's wind ---
    ctrl = kj.ControlSchedule(
        [0.0, 20.0, 21.0, 35.0, 36.0, 50.0, 51.0, 80.0, 81.0, 400.0],
        [0.0, 0.0, 0.3, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.06, 0.06, 0.0, 0.0],
    )
    W = np.asarray(system.wind.velocity(1000.0))
    y0 = kj.canopy_initial_state((0.0, 0.0, -1000.0), seed_angles=(0.0, 0.0, 0.0),
                                 velocity_ned=np.asarray(v_air_ned) + W)  # fmt: skip
    ts = jnp.linspace(0.0, 400.0, 4001)
    tr2 = kj.simulate(system, y0, 0.0, 400.0, ts=ts, controls=ctrl)
    tr3 = kj.simulate(system, y0, 0.0, 400.0, ts=ts)
    tr4 = kj.simulate(still, y0.at[7:10].set(eq.y[7:10]), 0.0, 400.0, ts=ts)
    for name, tr in (("controlled", tr2), ("drift", tr3), ("still", tr4)):
        assert bool(tr.success) and bool(tr.impacted), name
    out2, out3, out4 = tr2.outputs(system, ctrl), tr3.outputs(system), tr4.outputs(still)
    ok2, ok3, ok4 = (np.asarray(t.valid) for t in (tr2, tr3, tr4))
    summary = [
        f"controlled descent: ground at t = {float(tr2.t_end):.1f} s, landing point "
        f"N {float(tr2.y_end[0]):.0f} m, E {float(tr2.y_end[1]):.0f} m",
        f"uncontrolled (wind): ground at t = {float(tr3.t_end):.1f} s, landing point "
        f"N {float(tr3.y_end[0]):.0f} m, E {float(tr3.y_end[1]):.0f} m",
        f"uncontrolled (still air): ground at t = {float(tr4.t_end):.1f} s, landing "
        f"point N {float(tr4.y_end[0]):.0f} m, E {float(tr4.y_end[1]):.0f} m",
    ]
    print("\n".join(summary))
    kj.atomic_write_text(
        os.path.join(args.out, "descents.txt"), "\n".join(summary) + "\n"
    )

    # --- figures ---
    t1 = np.asarray(ts1)
    sa1 = np.degrees(np.asarray(out1["seed_angles"]))
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    ax[0, 0].plot(t1, sa1[:, 0], label="theta (swing in glide plane)")
    ax[0, 0].plot(t1, sa1[:, 1], label="gamma (lateral swing)")
    ax[0, 0].set(xlabel="t (s)", ylabel="deg", title="release with a swing (still air)")
    ax[0, 0].legend()
    ax[0, 1].plot(t1, np.asarray(out1["airspeed"]), label="airspeed")
    ax[0, 1].plot(t1, np.asarray(out1["velocity_ned"])[:, 2], label="sink rate")
    ax[0, 1].set(xlabel="t (s)", ylabel="m/s", title="glide oscillation")
    ax[0, 1].legend()
    ax[1, 0].plot(t1, np.degrees(np.asarray(out1["alpha1"])), label="alpha1")
    ax[1, 0].plot(t1, np.degrees(np.asarray(out1["sideslip"])), label="sideslip")
    ax[1, 0].set(xlabel="t (s)", ylabel="deg")
    ax[1, 0].legend()
    ax[1, 1].plot(t1, np.asarray(out1["load_factor"]))
    ax[1, 1].set(xlabel="t (s)", ylabel="load factor (g)")
    fig.tight_layout()
    kj.atomic_savefig(fig, os.path.join(args.out, "release_swing.png"), dpi=100)
    plt.close(fig)

    fig = plt.figure(figsize=(13, 6))
    a3 = fig.add_subplot(1, 2, 1, projection="3d")
    for out, ok, lab in ((out2, ok2, "controlled, wind"), (out3, ok3, "no control, wind"),
                         (out4, ok4, "no control, still air")):  # fmt: skip
        pos = np.asarray(out["position_ned"])[ok]
        a3.plot(pos[:, 1], pos[:, 0], -pos[:, 2], label=lab)
    a3.set(xlabel="east (m)", ylabel="north (m)", zlabel="altitude (m)",
           title="3-D trajectories")  # fmt: skip
    a3.legend()
    a2 = fig.add_subplot(1, 2, 2)
    for out, ok, lab in ((out2, ok2, "controlled, wind"), (out3, ok3, "no control, wind"),
                         (out4, ok4, "no control, still air")):  # fmt: skip
        pos = np.asarray(out["position_ned"])[ok]
        a2.plot(pos[:, 1], pos[:, 0], label=lab)
        a2.plot(pos[-1, 1], pos[-1, 0], "x")
    t2 = np.asarray(tr2.ts)[ok2]
    pos2 = np.asarray(out2["position_ned"])[ok2]
    for tm in (20.0, 35.0, 50.0, 80.0):
        k = int(np.argmin(np.abs(t2 - tm)))
        a2.annotate(f"{tm:.0f} s", (pos2[k, 1], pos2[k, 0]))
    a2.set(xlabel="east (m)", ylabel="north (m)", title="ground tracks (x: landing)")
    a2.axis("equal")
    a2.legend()
    fig.tight_layout()
    kj.atomic_savefig(fig, os.path.join(args.out, "trajectory_3d_ground_track.png"),
                      dpi=100)  # fmt: skip
    plt.close(fig)

    fig, ax = plt.subplots(3, 2, figsize=(12, 10), sharex=True)
    sa2 = np.degrees(np.asarray(out2["seed_angles"])[ok2])
    ax[0, 0].plot(t2, np.asarray(out2["delta"])[ok2], label="delta (brakes)")
    ax[0, 0].plot(t2, np.asarray(out2["delta_delta"])[ok2], label="deltaDelta (turn)")
    ax[0, 0].set(ylabel="control")
    ax[0, 0].legend()
    ax[0, 1].plot(t2, -np.asarray(out2["position_ned"])[ok2, 2])
    ax[0, 1].set(ylabel="altitude (m)")
    ax[1, 0].plot(t2, sa2[:, 0], label="theta")
    ax[1, 0].plot(t2, sa2[:, 1], label="gamma")
    ax[1, 0].set(ylabel="swing (deg)")
    ax[1, 0].legend()
    ax[1, 1].plot(t2, np.unwrap(np.radians(sa2[:, 2])) * 180 / np.pi)
    ax[1, 1].set(ylabel="heading phi (deg)")
    ax[2, 0].plot(t2, np.asarray(out2["airspeed"])[ok2], label="airspeed")
    ax[2, 0].plot(t2, np.asarray(out2["velocity_ned"])[ok2, 2], label="sink rate")
    ax[2, 0].set(xlabel="t (s)", ylabel="m/s")
    ax[2, 0].legend()
    wn = np.asarray(out2["wind_ned"])[ok2]
    ax[2, 1].plot(t2, np.hypot(wn[:, 0], wn[:, 1]), label="wind speed at the canopy")
    ax[2, 1].plot(t2, np.asarray(out2["load_factor"])[ok2], label="load factor (g)")
    ax[2, 1].set(xlabel="t (s)")
    ax[2, 1].legend()
    fig.suptitle("controlled descent in wind: time histories")
    fig.tight_layout()
    kj.atomic_savefig(fig, os.path.join(args.out, "controlled_time_histories.png"),
                      dpi=100)  # fmt: skip
    plt.close(fig)
    print(f"wrote {os.path.abspath(args.out)}")


if __name__ == "__main__":
    main()
