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

    p2, lp = system.bodies[1].prefix, system.links[0].prefix
    fig = plt.figure(figsize=(11, 7))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    for key, label in (("position_ned", "main koush"), (p2 + "position_ned", p2[:-1])):
        p = np.asarray(out[key])[ok]
        ax.plot(p[:, 1], p[:, 0], -p[:, 2], label=label)
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_zlabel("height (m)")
    ax.legend()
    ax = fig.add_subplot(2, 2, 2)
    ax.plot(t, np.asarray(out[lp + "tension_a"])[ok], label="at the main koush")
    ax.plot(
        t, np.asarray(out[lp + "tension_b"])[ok], "--", label=f"at the {p2[:-1]} koush"
    )
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tension (N)")
    ax.legend()
    for i, (key, title) in enumerate(
        (("seed_angles", "main"), (p2 + "seed_angles", p2[:-1]))
    ):
        ax = fig.add_subplot(2, 2, 3 + i)
        a = np.degrees(np.asarray(out[key])[ok])
        for j, n in enumerate(("theta", "gamma", "phi")):
            ax.plot(t, a[:, j], label=n)
        ax.set_title(f"{title}: seed angles")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("deg")
        ax.legend()
    fig.suptitle(name)
    fig.tight_layout()
    atomic_savefig(fig, path)
    plt.close(fig)


simulate = simulate_command
