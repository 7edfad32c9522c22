"""`kitejax simulate` for the tethered kinds (`wind-kite`, `canopy-riser-payload`).

Writes `trajectory.csv` (positions, seed angles of both bodies, tensions at both
tether ends), `summary.json` (including the time the rigid link's tension was
negative and its slack impulse, never hidden) and `trajectory.png`.
"""

from __future__ import annotations

import json

import numpy as np

from .._atomic import atomic_savefig, atomic_write_text
from .._stages import stage
from ..config._tethered_io import load_case
from ._case import columns, run_case, write_csv

__all__ = ["simulate"]


def _columns(system, out, ok):
    p2 = system.bodies[1].prefix
    lp = system.links[0].prefix
    keys = ["position_ned", "seed_angles", "alpha1", f"{p2}position_ned",
            f"{p2}seed_angles", f"{p2}alpha1", f"{lp}tension_a", f"{lp}tension_b",
            "delta", "delta_delta"]  # fmt: skip
    return columns(out, keys, ok)


def simulate_command(system, doc, args) -> int:
    """Simulate the file's `[initial]` state with its `[controls]`."""
    case = load_case(doc)
    tr, out, ok, out_dir, files = run_case(system, case, doc, args)
    t = np.asarray(tr.ts)[ok]
    cols, data = _columns(system, out, ok)
    write_csv(files[0], t, cols, data)
    lp = system.links[0].prefix
    Ta = np.asarray(out[lp + "tension_a"])[ok]
    summary = {
        "system": case.name, "kind": case.kind, "t_end_s": float(tr.t_end),
        "impacted": bool(tr.impacted), "num_steps": int(tr.num_steps),
        "tether_model": type(system.links[0].tether).__name__,
        "max_tension_N": float(Ta.max()), "min_tension_N": float(Ta.min()),
    }  # fmt: skip
    if lp + "slack" in out:
        slack = np.asarray(out[lp + "slack"])[ok]
        summary["negative_tension_samples"] = int(slack.sum())
        summary["slack_impulse_Ns"] = float(np.asarray(out[lp + "slack_impulse"])[ok][-1])
    with stage("writing"):
        atomic_write_text(files[1], json.dumps(summary, indent=2) + "\n")
    if not getattr(args, "no_plot", False):
        with stage("figures"):
            _plot(files[2], t, out, ok, system, case.name)
    note = ""
    if summary.get("negative_tension_samples"):
        note = (f"; WARNING: the rigid link's tension was negative at "
                f"{summary['negative_tension_samples']} saved times")  # fmt: skip
    print(
        f"simulated {case.name} to t = {summary['t_end_s']:.2f} s; wrote {out_dir}{note}"
    )
    return 0


def _plot(path, t, out, ok, system, name):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _figure(t, out, ok, system, name)
    atomic_savefig(fig, path)
    plt.close(fig)


_SEED_NAMES = ("theta: swing", "gamma: lateral swing", "phi: heading")


def _figure(t, out, ok, system, name):
    """Path in 3-D, tether tensions, seed angles of both bodies and the controls of
    one simulated tethered flight."""
    import matplotlib.pyplot as plt

    from .._figures import TIME_LABEL, body_name, controls_panel, widen_3d

    p2, lp = system.bodies[1].prefix, system.links[0].prefix
    b1, b2 = body_name(""), body_name(p2)
    fig = plt.figure(figsize=(11, 10))
    gs = fig.add_gridspec(3, 2, height_ratios=(1.0, 1.0, 0.6))
    ax = fig.add_subplot(gs[0, 0], projection="3d")
    for key, label in (("position_ned", b1), (p2 + "position_ned", b2)):
        p = np.asarray(out[key])[ok]
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], label=f"{label}: koush path")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("altitude h (m)")
    ax.legend(fontsize=8)
    widen_3d(ax)
    ax = fig.add_subplot(gs[0, 1])
    ax.plot(t, np.asarray(out[lp + "tension_a"])[ok], label=f"at the {b1}")
    ax.plot(t, np.asarray(out[lp + "tension_b"])[ok], "--", label=f"at the {b2}")
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel("tether tension (N)")
    ax.set_title("tether tension at both ends", fontsize=9)
    ax.legend(fontsize=8)
    for i, (key, title) in enumerate((("seed_angles", b1), (p2 + "seed_angles", b2))):
        ax = fig.add_subplot(gs[1, i])
        a = np.degrees(np.asarray(out[key])[ok])
        for j, n in enumerate(_SEED_NAMES):
            ax.plot(t, a[:, j], label=n)
        ax.set_title(f"{title}: attitude angles", fontsize=9)
        ax.set_xlabel(TIME_LABEL)
        ax.set_ylabel("angle (deg)")
        ax.legend(fontsize=8)
    controls_panel(fig.add_subplot(gs[2, :]), t, np.asarray(out["delta"])[ok],
                   np.asarray(out["delta_delta"])[ok])  # fmt: skip
    fig.suptitle(f"{name}: simulated flight")
    fig.tight_layout()
    return fig


simulate = simulate_command
