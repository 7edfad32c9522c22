"""`kitejax stability|trim|simulate FILE` for system files of kind `canopy-payload`."""

from __future__ import annotations

import json
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._atomic import atomic_savefig, atomic_write_text
from .._stages import stage
from ..analysis._linearise import linearise, mode_table, modes
from ..analysis._linearise import trim as _trim
from ..config._canopy_io import load_case
from ..physics._wind import NoWind
from ._case import columns, run_case, write_csv

__all__ = ["simulate", "simulate_command", "stability", "trim", "trim_command"]


def _trim_summary(system, y, controls) -> dict:
    out = system.outputs(0.0, y, controls)
    vn = np.asarray(out["velocity_ned"])
    w = np.asarray(out["wind_ned"])
    va = vn - w
    horiz = float(np.hypot(va[0], va[1]))
    sink = float(va[2])
    return {
        "altitude_m": float(out["altitude"]),
        "airspeed_m_s": float(out["airspeed"]),
        "sink_rate_m_s": sink,
        "horizontal_airspeed_m_s": horiz,
        "glide_ratio": horiz / sink if sink > 0 else math.inf,
        "alpha1_deg": math.degrees(float(out["alpha1"])),
        "sideslip_deg": math.degrees(float(out["sideslip"])),
        "seed_angles_deg": np.degrees(np.asarray(out["seed_angles"])).tolist(),
        "euler321_deg": np.degrees(np.asarray(out["euler321"])).tolist(),
        "v_body_m_s": np.asarray(out["v_body"]).tolist(),
        "omega_body_rad_s": np.asarray(out["omega_body"]).tolist(),
        "turn_rate_deg_s": math.degrees(
            float(np.asarray(out["omega_body"]) @ np.asarray(_down_in_body(system, y)))
        ),
    }


def _down_in_body(system, y):
    from ..physics._frames import quat_to_dcm

    q = y[3:7] / jnp.linalg.norm(y[3:7])
    return quat_to_dcm(q).T @ jnp.array([0.0, 0.0, 1.0])


def _still_air(system):
    # Trim and modes are computed relative to still air: in uniform wind the motion
    # relative to the air is the same (Galilean invariance, tested), and a wind
    # gradient would make the "steady" state drift. The [wind] table is used by
    # `simulate` only.
    return eqx.tree_at(lambda s: s.wind, system, NoWind())


def _do_trim(system, doc):
    case = load_case(doc)
    with stage("trimming"):
        eq = _trim(system, case.trim_guess, controls=case.trim_controls)
        ok = bool(eq.success)
    if not ok:
        raise ValueError(
            f"{doc.path}: no trim found from the [trim] guess (residual norm "
            f"{float(eq.residual_norm):.3g}); give a better guess in [trim]"
        )
    return case, eq


def trim_command(system, doc, args) -> int:
    """Print the trim (steady glide or descent, still air) of the file's system."""
    system = _still_air(system)
    case, eq = _do_trim(system, doc)
    summary = _trim_summary(system, eq.y, case.trim_controls)
    summary["state"] = dict(
        zip(system.state_names(), np.asarray(eq.y).tolist(), strict=True)
    )
    summary["residual_norm"] = float(eq.residual_norm)
    if getattr(args, "json", False):
        print(json.dumps({"system": case.name, "trim": summary}, indent=2))
        return 0
    print(f"trim of {case.name} (delta = {float(case.trim_controls.delta):g}, "
          f"delta_delta = {float(case.trim_controls.delta_delta):g})")  # fmt: skip
    for k, v in summary.items():
        if k == "state":
            continue
        print(f"  {k:26s} {v}")
    print("  state:")
    for k, v in summary["state"].items():
        print(f"    {k:12s} {v: .9g}")
    return 0


def stability(system, doc, args) -> int:
    """Trim, linearise and print the modes of the file's system (still air)."""
    system = _still_air(system)
    case, eq = _do_trim(system, doc)
    with stage("linearising"):
        lin = linearise(system, eq.y, controls=case.trim_controls)
        ms = modes(lin)
        summary = _trim_summary(system, eq.y, case.trim_controls)
    if getattr(args, "json", False):
        out = {
            "system": case.name,
            "trim": summary,
            "reduced_state": list(lin.names),
            "modes": [
                {
                    "eigenvalue": [m.eigenvalue.real, m.eigenvalue.imag],
                    "natural_frequency": m.natural_frequency,
                    "damping_ratio": None if math.isnan(m.damping_ratio)
                    else m.damping_ratio,
                    "period": None if math.isinf(m.period) else m.period,
                    "time_to_half": None if math.isinf(m.time_to_half)
                    else m.time_to_half,
                    "time_to_double": None if math.isinf(m.time_to_double)
                    else m.time_to_double,
                    "dominant": list(m.dominant),
                }
                for m in ms
            ],
            "stable": all(m.eigenvalue.real < 1e-9 for m in ms),
        }  # fmt: skip
        print(json.dumps(out, indent=2))
        return 0
    print(f"stability of {case.name}: trim at {summary['altitude_m']:.0f} m, airspeed "
          f"{summary['airspeed_m_s']:.3f} m/s, sink {summary['sink_rate_m_s']:.3f} m/s, "
          f"glide ratio {summary['glide_ratio']:.3f}, alpha1 "
          f"{summary['alpha1_deg']:.2f} deg")  # fmt: skip
    print(mode_table(ms))
    unstable = [m for m in ms if m.eigenvalue.real > 1e-9]
    print("all modes stable" if not unstable else f"{len(unstable)} unstable mode(s)")
    return 0


_CSV_KEYS = ("position_ned", "altitude", "velocity_ned", "euler321", "seed_angles",
             "v_body", "omega_body", "alpha1", "sideslip", "airspeed",
             "dynamic_pressure", "load_factor", "delta", "delta_delta")  # fmt: skip


def simulate_command(system, doc, args) -> int:
    """Simulate the file's `[initial]` state with its `[controls]`; write a CSV of
    outputs, a JSON summary and (unless --no-plot) a figure."""
    case = load_case(doc)
    tr, out, ok, out_dir, files = run_case(system, case, doc, args)
    cols, data = columns(out, _CSV_KEYS, ok)
    write_csv(files[0], np.asarray(tr.ts)[ok], cols, data)
    pos = np.asarray(out["position_ned"])[ok]
    summary = {
        "system": case.name,
        "t_end_s": float(tr.t_end),
        "impacted": bool(tr.impacted),
        "num_steps": int(tr.num_steps),
        "final_position_ned_m": np.asarray(tr.y_end[:3]).tolist(),
        "drift_m": float(np.hypot(pos[-1, 0] - pos[0, 0], pos[-1, 1] - pos[0, 1])),
        "max_load_factor": float(np.max(np.asarray(out["load_factor"])[ok])),
        "max_swing_deg": float(np.degrees(np.max(np.abs(
            np.asarray(out["seed_angles"])[ok, :2])))),
    }  # fmt: skip
    with stage("writing"):
        atomic_write_text(files[1], json.dumps(summary, indent=2) + "\n")
    if not getattr(args, "no_plot", False):
        with stage("figures"):
            _plot(files[2], np.asarray(tr.ts)[ok], out, ok, case.name)
    impact = " (ground impact)" if summary["impacted"] else ""
    print(f"simulated {case.name} to t = {summary['t_end_s']:.2f} s{impact}; "
          f"wrote {out_dir}")  # fmt: skip
    return 0


def _plot(path, t, out, ok, name):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _figure(t, out, ok, name)
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def _figure(t, out, ok, name):
    """Ground track, altitude, swing angles, speeds and the controls of one
    simulated canopy flight."""
    import matplotlib.pyplot as plt

    from .._figures import TIME_LABEL, controls_panel

    pos = np.asarray(out["position_ned"])[ok]
    fig = plt.figure(figsize=(11, 10))
    gs = fig.add_gridspec(3, 2, height_ratios=(1.0, 1.0, 0.6))
    ax = fig.add_subplot(gs[0, 0])
    ax.plot(pos[:, 1], pos[:, 0])
    ax.plot(pos[:1, 1], pos[:1, 0], "k^", label="start")
    ax.set(xlabel="east (m)", ylabel="north (m)", title="ground track")
    ax.axis("equal")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(gs[0, 1])
    ax.plot(t, np.asarray(out["altitude"])[ok])
    ax.set(xlabel=TIME_LABEL, ylabel="altitude h (m)", title="altitude")
    ax = fig.add_subplot(gs[1, 0])
    sa = np.degrees(np.asarray(out["seed_angles"])[ok])
    ax.plot(t, sa[:, 0], label="theta: swing in the glide plane")
    ax.plot(t, sa[:, 1], label="gamma: lateral swing")
    ax.set(xlabel=TIME_LABEL, ylabel="swing angle (deg)", title="swing angles")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(gs[1, 1])
    ax.plot(t, np.asarray(out["airspeed"])[ok], label="airspeed")
    ax.plot(t, np.asarray(out["velocity_ned"])[ok, 2], label="sink rate (v_D)")
    ax.set(xlabel=TIME_LABEL, ylabel="speed (m/s)", title="speeds")
    ax.legend(fontsize=8)
    controls_panel(fig.add_subplot(gs[2, :]), t, np.asarray(out["delta"])[ok],
                   np.asarray(out["delta_delta"])[ok])  # fmt: skip
    fig.suptitle(f"{name}: simulated flight")
    fig.tight_layout()
    return fig


# The CLI dispatcher looks the handlers up by command name.
simulate = simulate_command
trim = trim_command
