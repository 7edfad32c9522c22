"""Apparent masses and aerodynamic weights of the wind-kite paper's wind kite from a
virtual record (identification on the tethered systems).

The record `data/virtual/wind_kite/` (the main parachute on a 30 m rigid link towing
its braking parachute, released at the straight-glide trim, a brake step and steering
manoeuvres; GNSS 10 Hz, gyro and accelerometer 50 Hz on the main parachute, a load cell
at each koush 50 Hz; made with `kitejax make-drop`) is fitted from the design values of
`data/virtual/wind_kite/design.toml` (each free parameter 5-15 % off the truth): the
main parachute's lambda_ij, C_x[const], C_y[const], m_z[const], the side-force weight
C_z[b1] and the braking parachute's C_T[const]. Every estimate is compared with
`truth.json` (z = (estimate - truth) / standard error). The parameters named by
`--profile` (default lambda_16, the one whose linearised standard error is in doubt:
see the README's profile section) are also profiled (`kj.profile_interval`, the
other seventeen refitted with it held) to their delta chi-square = 1 and 9 crossings:
the one- and three-sigma intervals that do not assume the cost quadratic. The summary
also tests the eighteen deviations together (`joint_chi2`, chi-square with eighteen
degrees of freedom with the Cramer-Rao covariance, and its `joint_p`).

Usage: `python experiments/fit_wind_kite.py [--out DIR] [--t1 T] [--profile NAME...]`;
writes the fit report and `recovery.json` under `experiments/out/fit_wind_kite/` and
prints the folder.
The same fit from the command line:

    kitejax fit data/virtual/wind_kite --system data/virtual/wind_kite/design.toml \\
        --free lambda_11 ... 'bp.C_T[const]'
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import numpy as np
from scipy.stats import chi2

jax.config.update("jax_enable_x64", True)

import kitejax as kj  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "data" / "virtual" / "wind_kite"
IJ = ("11", "12", "16", "22", "26", "66", "33", "34", "35", "44", "45", "55")
LAMBDAS = [f"lambda_{ij}" for ij in IJ]
AERO = ["C_x[const]", "C_y[const]", "m_z[const]", "C_z[b1]", "C_z[dd1]", "bp.C_T[const]"]
FREE = LAMBDAS + AERO


PROFILE = ("lambda_16",)
RECORDS = ("wind_kite", "wind_kite_yaw")


def run(out: pathlib.Path, *, free=FREE, t1=None, progress=True, write=True,
        profile=PROFILE, record="wind_kite", **fit_kw):  # fmt: skip
    """Fit `free` from the design values, then profile the names in `profile`;
    returns the recovery summary (a dict; `profile`: per name its
    `kj.interval_record`; per parameter `within_3se`: the truth in the three-sigma
    profile interval for a profiled one, else |z| <= 3). `record`: the folder under
    `data/virtual/` (`wind_kite`, or the yaw-excited `wind_kite_yaw`)."""
    data = DATA.parent / record
    truth = json.loads((data / "truth.json").read_text())
    case = kj.load_tethered_case(str(data / "design.toml"))
    log = kj.load_log(str(data))
    if t1 is not None:
        log = log.restrict(0.0, t1)
    rec = kj.FitRecord(log=log, y0=case.y0, controls=case.controls, t1=t1)
    t, c = time.perf_counter(), time.process_time()
    res = kj.fit(case.system, rec, list(free), progress=progress, **fit_kw)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    start = case.system.get_parameters(list(free))
    rows = []
    for i, n in enumerate(res.names[: res.n_physical]):
        se = float(res.uncertainty.std[i])
        se_c = float(res.uncertainty.std_coloured[i])
        tv = float(truth["parameters"][n])
        est = float(res.values[i])
        rows.append(dict(name=n, start=float(start[i]), estimate=est, truth=tv, std=se,
                         std_coloured=se_c, z=(est - tv) / se,
                         z_coloured=(est - tv) / se_c))  # fmt: skip
    profiles, t, c = {}, time.perf_counter(), time.process_time()
    for name in profile:
        prof = kj.profile_interval(res, name, levels=(1.0, 9.0), progress=progress)
        profiles[name] = kj.interval_record(prof, truth["parameters"][name])
    for r in rows:
        r["within_3se"] = (profiles[r["name"]]["levels"]["9"]["holds_truth"]
                           if r["name"] in profiles else abs(r["z"]) <= 3.0)  # fmt: skip
    worst = max(rows, key=lambda r: abs(r["z"]))
    joint = _joint_chi2(res, [r["truth"] for r in rows])
    summary = dict(
        joint_chi2=joint, joint_p=float(chi2.sf(joint, len(rows))),
        profile=profiles, profile_wall_s=time.perf_counter() - t,
        profile_cpu_s=time.process_time() - c,
        status=res.status, iterations=int(res.n_iterations), wall_s=wall, cpu_s=cpu,
        record=record, t1=t1, worst=worst["name"], worst_z=worst["z"],
        worst_z_coloured=max(abs(r["z_coloured"]) for r in rows),
        warnings=list(res.warnings) + list(res.uncertainty.warnings), parameters=rows,
    )  # fmt: skip
    if write:
        out.mkdir(parents=True, exist_ok=True)
        kj.write_report(res, out)
        (out / "recovery.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _joint_chi2(res, truth) -> float:
    """The eighteen deviations together: `(est - truth)^T C^-1 (est - truth)` with the
    Cramer-Rao covariance, chi-square with as many degrees of freedom as parameters."""
    n = res.n_physical
    d = np.asarray(res.values[:n], float) - np.asarray(truth, float)
    cov = np.asarray(res.uncertainty.covariance, float)[:n, :n]
    return float(d @ np.linalg.solve(cov, d))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None)
    ap.add_argument("--t1", type=float, default=None)
    ap.add_argument("--profile", nargs="*", default=list(PROFILE))
    ap.add_argument("--record", default="wind_kite", choices=RECORDS)
    args = ap.parse_args()
    out = args.out or str(ROOT / "experiments/out" / f"fit_{args.record}")
    s = run(pathlib.Path(out), t1=args.t1, profile=args.profile, record=args.record)
    for r in s["parameters"]:
        print(f"{r['name']:>14} start {r['start']:10.4g} est {r['estimate']:10.4g} "
              f"truth {r['truth']:10.4g} se {r['std']:9.3g} "
              f"z {r['z']:+6.2f}")  # fmt: skip
    print(
        f"status {s['status']}, worst z {s['worst_z']:+.2f} ({s['worst']}), "
        f"{s['wall_s']:.0f} s wall, {s['cpu_s']:.0f} s CPU"
    )

    def g(x, fmt):  # a bound the profile did not reach is None
        return "none" if x is None else format(x, fmt)

    for name, p in s["profile"].items():
        for level, b in p["levels"].items():
            print(f"{name} profile delta_chi2 < {level}: [{g(b['lower'], '.5g')}, "
                  f"{g(b['upper'], '.5g')}] ({g(b['z_lower'], '+.2f')} / "
                  f"{g(b['z_upper'], '+.2f')} std), truth {p['truth']:.5g} inside: "
                  f"{b['holds_truth']}")  # fmt: skip
    print(f"profiles: {s['profile_cpu_s']:.0f} s CPU")
    print(f"all {len(s['parameters'])} together: chi2 {s['joint_chi2']:.2f}, "
          f"p {s['joint_p']:.3f}")  # fmt: skip
    for w in s["warnings"]:
        print("warning:", w)
    print(out)


if __name__ == "__main__":
    main()
