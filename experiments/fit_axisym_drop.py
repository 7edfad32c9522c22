"""Apparent masses of a round canopy from a virtual drop.

The record `data/virtual/axisym_drop/` (an axisymmetric canopy with a 48 kg payload
released with an 18 deg swing in a steady wind, made with `kitejax make-drop`) is
fitted from a poor start: `lambda_22`, `lambda_26`, `lambda_55` (the axisymmetric
preset's ties move `lambda_33`, `lambda_35`, `lambda_66` with them), the aerodynamic
weights, the constant wind, the IMU biases and the whole initial state (attitude off
by 10 deg, speed off by 10 %, position off by 3 m). Every estimate is compared with
`truth.json` (z = (estimate - truth) / standard error).

Usage: `python experiments/fit_axisym_drop.py [--out DIR]`; writes `fit.json`, the
figures and `recovery.json` under `experiments/out/fit_axisym_drop/` and prints the
folder.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "virtual" / "axisym_drop"
FREE_SYSTEM = [
    "lambda_22",
    "lambda_26",
    "lambda_55",
    "C_T[const]",
    "C_T[a2]",
    "C_N[a1]",
    "C_m[a1]",
    "wind.speed",
    "wind.direction_deg",
]
FREE_MEAS = [f"{s}.bias[{i}]" for s in ("gyro", "accel") for i in range(3)]
START = {
    "lambda_22": 30.0,
    "lambda_26": -80.0,
    "lambda_55": 500.0,
    "C_T[const]": 0.7,
    "C_T[a2]": -0.2,
    "C_N[a1]": 0.15,
    "C_m[a1]": 0.08,
    "wind.speed": 3.0,
    "wind.direction_deg": 240.0,
}
ATTITUDE_OFFSET = np.radians(10.0) * np.array([0.0, 0.6, 0.8])  # body axes


def poor_start(truth: dict):
    """(system, y0) of the poor start: START values, y0 rotated by ATTITUDE_OFFSET,
    the body velocity 10 % high and the position 3 m off."""
    system = kj.load_system(str(DATA / "system.toml"))
    system = system.with_parameters(list(START), np.array(list(START.values())))
    y0 = np.array(truth["y0"], float)
    q = kj.quat_multiply(y0[3:7], kj.quat_from_rotation_vector(ATTITUDE_OFFSET))
    y0[3:7] = np.asarray(q)
    y0[7:10] *= 1.1
    y0[:3] += np.array([2.0, -2.0, 1.0])
    return system, y0


def truth_values(truth: dict, names) -> dict:
    """The true value of every free name (the attitude: the rotation back)."""
    params = {**truth["parameters"], **truth["measurement_parameters"]}
    aliases = ["x_N", "y_E", "z_D", "q0", "q1", "q2", "q3", "u", "v", "w", "p", "q", "r"]
    out = {}
    for n in names:
        if n.startswith("y0.attitude["):
            out[n] = float(-ATTITUDE_OFFSET[int(n[12])])
        elif n.startswith("y0."):
            out[n] = float(truth["y0"][aliases.index(n[3:])])
        else:
            out[n] = float(params[n])
    return out


def _cost_at(res, values) -> float:
    """The fit's cost (final weights) at the given physical values: below `res.cost`
    would mean the fit stopped in a local minimum."""
    problem = res.extra["problem"]  # the fit's residual function theta -> r
    theta = np.array(
        [u.to_theta(v) for u, v in zip(problem.unknowns, values, strict=True)]
    )
    residual = eqx.filter_jit(lambda p, th, w: p(th, w))
    r = np.asarray(residual(problem, jax.numpy.asarray(theta), res.extra["weights"]))
    return 0.5 * float(r @ r)


def run(out: pathlib.Path) -> dict:
    truth = json.loads((DATA / "truth.json").read_text())
    system, y0 = poor_start(truth)
    log = kj.load_log(str(DATA))
    record = kj.FitRecord(log=log, y0=y0)
    t = time.perf_counter()
    res = kj.fit(
        system, record, FREE_SYSTEM + FREE_MEAS, free_initial=True, progress=True
    )
    wall = time.perf_counter() - t
    tv = truth_values(truth, res.names[: res.n_physical])
    rows = []
    for i, n in enumerate(res.names[: res.n_physical]):
        se = float(res.uncertainty.std_coloured[i])
        z = (float(res.values[i]) - tv[n]) / se
        rows.append(dict(name=n, estimate=float(res.values[i]), truth=tv[n], std=se, z=z))
    worst = max(rows, key=lambda r: abs(r["z"]))
    cost_truth = _cost_at(res, [tv[n] for n in res.names[: res.n_physical]])
    summary = dict(
        status=res.status,
        iterations=res.n_iterations,
        model_evaluations=res.n_evaluations,
        wall_time_s=wall,
        worst_z=worst["z"],
        worst_parameter=worst["name"],
        all_within_3_std=all(abs(r["z"]) <= 3 for r in rows),
        cost=res.cost,
        cost_at_truth=cost_truth,
        ties=res.ties,
        warnings=res.warnings,
        parameters=rows,
    )
    out.mkdir(parents=True, exist_ok=True)
    kj.write_report(res, out, plots=True)
    kj.atomic_write_text(out / "recovery.json", json.dumps(summary, indent=1))
    print(kj.format_table(res))
    for r in rows:
        print(
            f"{r['name']:<20} {r['estimate']:>12.6g} {r['truth']:>12.6g} z {r['z']:+.2f}"
        )
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(ROOT / "experiments" / "out" / "fit_axisym_drop"))
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    s = run(out)
    print(f"cost {s['cost']:.6g}, at the truth {s['cost_at_truth']:.6g}")
    print(
        f"worst z {s['worst_z']:+.2f} ({s['worst_parameter']}); {s['iterations']} "
        f"iterations, {s['model_evaluations']} evaluations, {s['wall_time_s']:.0f} s"
    )
    print(out)
    return 0 if s["all_within_3_std"] and s["status"] == "converged" else 1


if __name__ == "__main__":
    sys.exit(main())
