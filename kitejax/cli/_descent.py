"""`kitejax simulate` for the `point-mass-descent` kind.

Writes `trajectory.csv` (position, velocity, altitude, sink rate, drag area, phase),
`summary.json` (landing time, point and speed, the time of every phase change) and
`trajectory.png` (altitude, sink rate and drag area against time).
"""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._stages import stage
from ..analysis._simulate import simulate as run_simulation
from ..config._descent_io import load_case
from ._case import OUTPUT_FILES, columns, write_csv

__all__ = ["simulate_command"]

_KEYS = ("position_ned", "velocity_ned", "altitude", "sink_rate", "airspeed",
         "drag_area", "phase")  # fmt: skip


def _changes(system, t, out) -> dict[str, float | None]:
    """First saved time at which each phase is half open (None if never)."""
    res = {}
    for p in system.phases:
        s = np.asarray(out[f"{p.name}.opening"])
        i = np.flatnonzero(s >= 0.5)
        res[p.name] = float(t[i[0]]) if i.size else None
    return res


def simulate_command(system, doc, args) -> int:
    """Simulate the file's `[initial]` state from its `t0` to `[simulate] t1` (or
    `--t1`, or the ground)."""
    case = load_case(doc)
    if case.y0 is None:
        raise ValueError(f"{doc.path}: simulate needs an [initial] table (altitude, ...)")
    t1 = args.t1 if getattr(args, "t1", None) is not None else case.t1
    t1 = case.t0 + 3600.0 if t1 is None else float(t1)
    if not t1 > case.t0:
        raise ValueError(f"--t1 must be > the start time {case.t0}, got {t1!r}")
    out_dir = args.out or os.path.join("out", case.name)
    files = [os.path.join(out_dir, n) for n in OUTPUT_FILES]
    check_not_input(files, [doc.path])
    ts = jnp.linspace(case.t0, t1, case.n_save)
    tr = run_simulation(system, case.y0, case.t0, t1, ts=ts, rtol=case.rtol,
                        atol=case.atol, max_steps=case.max_steps,
                        throw=False)  # fmt: skip
    if not bool(tr.success):
        raise ValueError(f"{doc.path}: the simulation failed ({tr.result})")
    out, ok = tr.outputs(system), np.asarray(tr.valid)
    t = np.asarray(tr.ts)[ok]
    cols, data = columns(out, _KEYS, ok)
    write_csv(files[0], t, cols, data)
    ye = np.asarray(tr.y_end)
    summary = {
        "system": case.name, "kind": case.kind, "t0_s": case.t0,
        "t_end_s": float(tr.t_end), "landed": bool(tr.impacted),
        "landing_north_m": float(ye[0]), "landing_east_m": float(ye[1]),
        "landing_speed_m_s": float(np.linalg.norm(ye[3:6])),
        "landing_sink_rate_m_s": float(ye[5]),
        "phase_changes_s": _changes(system, t, {k: np.asarray(v)[ok] for k, v in
                                                out.items()}),
        "num_steps": int(tr.num_steps),
    }  # fmt: skip
    atomic_write_text(files[1], json.dumps(summary, indent=2) + "\n")
    if not getattr(args, "no_plot", False):
        with stage("figures"):
            _plot(files[2], t, out, ok, case.name)
    end = "landed" if summary["landed"] else "ended"
    print(f"simulated {case.name}: {end} at t = {summary['t_end_s']:.2f} s, "
          f"{summary['landing_speed_m_s']:.2f} m/s; wrote {out_dir}")  # fmt: skip
    return 0


def _plot(path, t, out, ok, name):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _figure(t, out, ok, name)
    atomic_savefig(fig, path)
    plt.close(fig)


def _figure(t, out, ok, name):
    """Altitude, sink rate and drag area of one simulated descent."""
    import matplotlib.pyplot as plt

    from .._figures import TIME_LABEL

    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    for a, key, label in zip(ax, ("altitude", "sink_rate", "drag_area"),
                             ("altitude above ground h (m)", "sink rate (m/s)",
                              "drag area C_D S (m^2)"), strict=True):  # fmt: skip
        a.plot(t, np.asarray(out[key])[ok])
        a.set_ylabel(label)
        a.grid(alpha=0.3)
    ax[-1].set_xlabel(TIME_LABEL)
    fig.suptitle(f"{name}: simulated descent")
    fig.tight_layout()
    return fig


simulate = simulate_command
