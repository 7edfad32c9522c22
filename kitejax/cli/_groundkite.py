"""`kitejax simulate` for the `ground-kite` kind.

Writes `trajectory.csv` (the bridle point's position and velocity, the kite's seed
angles and flow angle, airspeed, the tether tension at the winch and at the kite, the
unstretched length and reel-out speed, the controls), `summary.json` and
`trajectory.png` (path, tether shapes, tensions, controls).
"""

from __future__ import annotations

import json

import numpy as np

from .._atomic import atomic_savefig, atomic_write_text
from .._stages import stage
from ..config._groundkite_io import load_case
from ._case import columns, run_case, write_csv

__all__ = ["simulate"]

_KEYS = ("position_ned", "velocity_ned", "seed_angles", "alpha1", "airspeed",
         "tether_force", "tether_force_b", "tether.length", "reel_speed", "delta",
         "delta_delta")  # fmt: skip


def simulate(system, doc, args) -> int:
    """Simulate the file's `[initial]` state with its `[controls]` and `[reel]`."""
    case = load_case(doc)
    tr, out, ok, out_dir, files = run_case(system, case, doc, args)
    t = np.asarray(tr.ts)[ok]
    cols, data = columns(out, _KEYS, ok)
    write_csv(files[0], t, cols, data)
    T = np.asarray(out["tether_force"])[ok]
    h = -np.asarray(out["position_ned"])[ok][:, 2]
    summary = {
        "system": case.name, "kind": case.kind, "t_end_s": float(tr.t_end),
        "impacted": bool(tr.impacted), "num_steps": int(tr.num_steps),
        "tether_model": type(system.links[0].tether).__name__,
        "max_ground_tension_N": float(T.max()), "min_ground_tension_N": float(T.min()),
        "mean_ground_tension_N": float(T.mean()), "min_height_m": float(h.min()),
        "max_height_m": float(h.max()),
    }  # fmt: skip
    atomic_write_text(files[1], json.dumps(summary, indent=2) + "\n")
    if not getattr(args, "no_plot", False):
        with stage("figures"):
            _plot(files[2], t, out, ok, case.name)
    print(f"simulated {case.name} to t = {summary['t_end_s']:.2f} s; wrote {out_dir}")
    return 0


def _plot(path, t, out, ok, name):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _figure(t, out, ok, name)
    atomic_savefig(fig, path)
    plt.close(fig)


def _figure(t, out, ok, name):
    """Path and tether shapes in 3-D, tensions, airspeed and altitude, and the
    controls (depower, steering, reel-out speed) of one simulated ground-kite flight."""
    import matplotlib.pyplot as plt

    from .._figures import TIME_LABEL, controls_panel, widen_3d

    fig = plt.figure(figsize=(11, 10))
    gs = fig.add_gridspec(3, 2, height_ratios=(1.0, 1.0, 0.7))
    ax = fig.add_subplot(gs[0:2, 0], projection="3d")
    p = np.asarray(out["position_ned"])[ok]
    ax.plot(p[:, 1], p[:, 0], -p[:, 2], label="kite (bridle point)")
    nodes = np.asarray(out["tether.nodes_ned"])[ok] if "tether.nodes_ned" in out else None
    if nodes is not None:
        for k in np.linspace(0, len(t) - 1, 4).astype(int):
            ax.plot(nodes[k, :, 1], nodes[k, :, 0], -nodes[k, :, 2], "k-", lw=0.6,
                    label="tether (4 times)" if k == 0 else None)  # fmt: skip
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("altitude h (m)")
    ax.legend(fontsize=8)
    widen_3d(ax)
    ax = fig.add_subplot(gs[0, 1])
    ax.plot(t, np.asarray(out["tether_force"])[ok], label="at the winch")
    ax.plot(t, np.asarray(out["tether_force_b"])[ok], "--", label="at the kite")
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel("tether tension (N)")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(gs[1, 1])
    ax.plot(t, np.asarray(out["airspeed"])[ok], color="C0")
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel("airspeed (m/s)", color="C0")
    tw = ax.twinx()
    tw.plot(t, -p[:, 2], color="C1")
    tw.set_ylabel("altitude h (m)", color="C1")
    controls_panel(fig.add_subplot(gs[2, :]), t, np.asarray(out["delta"])[ok],
                   np.asarray(out["delta_delta"])[ok],
                   reel_speed=np.asarray(out["reel_speed"])[ok],
                   names=("delta: depower (symmetric)",
                          "deltaDelta: steering (differential)"))  # fmt: skip
    fig.suptitle(f"{name}: simulated flight")
    fig.tight_layout()
    return fig
