"""`kitejax stability|simulate|trim FILE` for the planar parachute-load system."""

from __future__ import annotations

import json
import math
import os

import jax.numpy as jnp
import numpy as np

from .._atomic import atomic_savefig, atomic_write_text, check_not_input
from .._stages import stage
from .._toml import ConfigError, TomlDoc
from ..analysis._simulate import simulate as _simulate
from ..config._planar_io import read_planar_file
from ..systems._planar import PlanarParachuteLoad
from ..systems._planar_stability import (
    equilibrium,
    modal_response,
    stability_summary,
)

__all__ = ["simulate", "stability", "trim"]

_DEFAULT_TAU1 = 60.0


def _fmt_complex(re: float, im: float) -> str:
    if im == 0.0:
        return f"{re:+.6g}"
    return f"{re:+.6g} {'+' if im >= 0 else '-'} {abs(im):.6g}i"


def stability(system: PlanarParachuteLoad, doc: TomlDoc, args) -> int:
    """Print the frequency equation, its roots, the jacfwd eigenvalues and Routh's
    verdict (or one JSON object with `--json`). Returns the exit code (0)."""
    with stage("stability analysis"):
        summary = stability_summary(system)
    summary["file"] = doc.path
    if getattr(args, "json", False):
        print(json.dumps(summary))
        return 0
    a, b, c, d = summary["coefficients"]
    lines = [f"planar parachute-load system: {doc.path}"]
    if system.is_dimensional:
        lines.append(
            f"equilibrium descent v0 = {summary['v0']:.6g} m/s; time unit r/v0 = "
            f"{summary['time_scale']:.6g} s"
        )
    else:
        lines.append("dimensionless units (no SI scales): tau = v0 t / r")
    lines += [
        "frequency equation (report eq 45): a l^3 + b l^2 + c l + d = 0, l per tau",
        f"  a = {a:.6g}   b = {b:.6g}   c = {c:.6g}   d = {d:.6g}",
        "roots:",
    ]
    for i, (mode, (re, im)) in enumerate(
        zip(summary["modes"], summary["roots"], strict=True), start=1
    ):
        extra = []
        if mode["period"] is not None:
            extra.append(f"period {mode['period']:.4g} tau")
        if mode["time_to_half_or_double"] is not None:
            word = "half" if re < 0 else "double"
            extra.append(f"time to {word} {mode['time_to_half_or_double']:.4g} tau")
        lines.append(f"  l{i} = {_fmt_complex(re, im)}   ({', '.join(extra)})")
    lines.append("eigenvalues of the jax.jacfwd linearisation of eqs 22-24 (per tau):")
    for re, im in summary["eigenvalues"]:
        lines.append(f"  {_fmt_complex(re, im)}")
    lines.append(
        f"  (the extra real one is the speed mode of eq 40: -C_T/(m_p+m_ax+m_L) = "
        f"{summary['speed_mode']:.6g})"
    )
    if system.is_dimensional:
        lines.append("eigenvalues per second:")
        for re, im in summary["eigenvalues_per_second"]:
            lines.append(f"  {_fmt_complex(re, im)}")
    cond = summary["routh_conditions"]
    verdict = "STABLE" if summary["routh_stable"] else "UNSTABLE"
    failed = [k for k in ("a", "b", "c", "d", "bc_minus_ad") if not cond[k] > 0]
    lines.append(
        f"Routh (eq 53: a, b, c, d > 0 and bc > ad): {verdict}; margin (bc - ad)/a^2 "
        f"= {summary['routh_margin']:.6g}"
        + (f"; violated: {', '.join(failed)}" if failed else "")
    )
    print("\n".join(lines))
    return 0


def trim(system: PlanarParachuteLoad, doc: TomlDoc, args) -> int:
    """Print the equilibrium descent (state, v0, time scale); `--json` for JSON."""
    with stage("trimming"):
        eq = equilibrium(system)
    out = {
        "file": doc.path,
        "units": "SI" if system.is_dimensional else "dimensionless",
        "state_names": list(system.state_names()),
        "state": [float(x) for x in np.asarray(eq.y)],
        "v0": float(eq.v0),
        "time_scale": float(eq.time_scale),
        "residual": float(jnp.max(jnp.abs(system.vector_field(0.0, eq.y, None)))),
    }
    if system.is_dimensional:
        si = system.to_si()
        out["weight_N"] = float(si["weight"])
    if getattr(args, "json", False):
        print(json.dumps(out))
        return 0
    print(f"equilibrium descent of {doc.path} ({out['units']}):")
    for name, value in zip(out["state_names"], out["state"], strict=True):
        print(f"  {name:22s} {value:.8g}")
    print(f"  v0 = {out['v0']:.8g}, time unit r/v0 = {out['time_scale']:.8g}")
    if "weight_N" in out:
        print(f"  weight (load + cloth) = {out['weight_N']:.8g} N")
    print(f"  max |dy/dt| at equilibrium = {out['residual']:.3g}")
    return 0


def _simulate_t1(system, pf, args) -> float:
    """End time: `--t1`, else the file's, else the default in units of tau."""
    t1 = getattr(args, "t1", None)
    if t1 is None:
        t1 = pf.t1 if pf.t1 is not None else _DEFAULT_TAU1 * float(system.time_scale())
    if not (math.isfinite(t1) and t1 > 0):
        raise ValueError(f"--t1 must be a positive number, got {t1!r}")
    return t1


def _history_csv(system, doc, traj, outs, theta_lin) -> tuple[str, int]:
    """The CSV time history text and its number of rows."""
    ys = np.asarray(traj.ys)
    time_name = "t_s" if system.is_dimensional else "t_tau"
    header = [time_name, "tau"]
    header += [
        n.split(" ")[0] + ("_si" if system.is_dimensional else "_bar")
        for n in system.state_names()[:3]
    ]
    header += [
        "theta_rad",
        "alpha_deg",
        "beta_deg",
        "alpha_plus_beta_deg",
        "alpha_plus_beta_linear_deg",
        "alpha_p_deg",
        "speed",
        "descent_rate",
        "horizontal_speed",
    ]
    cols = [np.asarray(traj.ts), outs["tau"], ys[:, 0], ys[:, 1], ys[:, 2], ys[:, 3]]
    cols += [np.degrees(outs[k]) for k in ("alpha", "beta", "alpha_plus_beta")]
    cols += [np.degrees(theta_lin), np.degrees(outs["alpha_p"])]
    cols += [outs[k] for k in ("speed", "descent_rate", "horizontal_speed")]
    table = np.stack(cols, axis=1)
    lines = [
        f"# kitejax simulate {doc.path}; units: "
        + ("SI (m, s, rad)" if system.is_dimensional else "dimensionless (v0, tau)"),
        ",".join(header),
    ]
    lines += [",".join(f"{x:.10g}" for x in row) for row in table]
    return "\n".join(lines) + "\n", len(table)


def _history_plot(system, doc, outs, theta_lin, png_path) -> None:
    """PNG of alpha + beta (nonlinear and linear) and of alpha, beta over tau."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _history_figure(system, doc, outs, theta_lin)
    atomic_savefig(fig, png_path, dpi=120)
    plt.close(fig)


def _history_figure(system, doc, outs, theta_lin):
    """alpha + beta (nonlinear and the linear closed form) and alpha, beta against the
    dimensionless time tau (and t in seconds on top for a dimensional system)."""
    import matplotlib.pyplot as plt

    tau = outs["tau"]
    ts_unit = float(system.time_scale())
    fig, ax = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    ax[0].plot(tau, np.degrees(outs["alpha_plus_beta"]), label="nonlinear (eqs 22-24)")
    ax[0].plot(tau, np.degrees(theta_lin), "--", label="linear closed form (eqs 47-52)")
    ax[0].set_ylabel("alpha + beta: axis from vertical (deg)", fontsize=9)
    ax[0].legend()
    ax[0].grid(True, alpha=0.3)
    ax[1].plot(tau, np.degrees(outs["alpha"]), label="alpha: velocity from the axis")
    ax[1].plot(tau, np.degrees(outs["beta"]), label="beta: velocity from the vertical")
    ax[1].set_xlabel("dimensionless time tau = v0 t / r (-)")
    ax[1].set_ylabel("angle (deg)")
    ax[1].legend()
    ax[1].grid(True, alpha=0.3)
    if system.is_dimensional:
        top = ax[0].secondary_xaxis(
            "top", functions=(lambda x: x * ts_unit, lambda x: x / ts_unit)
        )
        top.set_xlabel("time t (s)")
    fig.suptitle(f"planar parachute-load system: {os.path.basename(doc.path)}")
    fig.tight_layout()
    return fig


def simulate(system: PlanarParachuteLoad, doc: TomlDoc, args) -> int:
    """Integrate eqs 22-24 from the file's `[initial]` state; write a CSV time history
    and a PNG (atomically, into `--out`, default `out/<file stem>/`). Returns 0 on
    success, 1 if the solver failed."""
    pf = read_planar_file(doc)
    if pf.initial is None:
        raise ConfigError(
            f"{doc.path}: 'kitejax simulate' needs an [initial] table (alpha_deg, "
            "beta_deg, theta_rate_deg, speed_ratio)"
        )
    alpha0, beta0, rate0, speed_ratio = pf.initial
    ts_unit = float(system.time_scale())
    t1 = _simulate_t1(system, pf, args)
    stem = os.path.splitext(os.path.basename(doc.path))[0]
    out_dir = getattr(args, "out", None) or os.path.join("out", stem)
    csv_path = os.path.join(out_dir, f"{stem}_history.csv")
    png_path = os.path.join(out_dir, f"{stem}_history.png")
    no_plot = bool(getattr(args, "no_plot", False))
    check_not_input([csv_path] + ([] if no_plot else [png_path]), [doc.path])

    y0 = system.initial_state(alpha0, beta0, rate0, speed_ratio * system.v0())
    ts = jnp.linspace(0.0, t1, pf.n_save)
    with stage("simulating"):
        traj = _simulate(
            system, y0, 0.0, t1, ts=ts, rtol=pf.rtol, atol=pf.atol, throw=False
        )
        ok = bool(traj.success)
    if not ok:
        print(f"kitejax simulate: solver failed ({traj.result})")
        return 1
    with stage("outputs along the trajectory"):
        outs = {k: np.asarray(v) for k, v in traj.outputs(system).items()}
        # Linear closed form (eqs 47-52) from the same initial angles, for comparison.
        modal = modal_response(system, alpha0, beta0, rate0 * ts_unit)
        theta_lin = np.asarray(modal.theta(jnp.asarray(outs["tau"])))
    with stage("writing"):
        text, n_rows = _history_csv(system, doc, traj, outs, theta_lin)
        atomic_write_text(csv_path, text)
    print(f"wrote {csv_path} ({n_rows} rows, t1 = {t1:.6g})")
    if not no_plot:
        with stage("figures"):
            _history_plot(system, doc, outs, theta_lin, png_path)
        print(f"wrote {png_path}")
    final = np.degrees(outs["alpha_plus_beta"][-1])
    print(
        f"alpha + beta at the end: {final:.6g} deg "
        f"(linear: {np.degrees(theta_lin[-1]):.6g})"
    )
    return 0
