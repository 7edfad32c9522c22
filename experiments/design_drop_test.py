"""Validation of drop-test design by simulation.

For the bundled one-plane canopy (`data/systems/canopy_payload.toml`, released as in
the bundled virtual drop `data/virtual/canopy_drop_60s`, swinging 20 deg), design a
control schedule for the named apparent masses with `kitejax.optimise_schedule`, then
fly virtual drops with the designed and with the bundled schedule (same duration,
sensors and white noise), fit each over N noise realisations (`kitejax.fit`, started
at the truth, noise re-estimated as usual) and print, per parameter, the predicted
standard error beside the realised scatter of the estimates.

    python experiments/design_drop_test.py --n 30 --duration 60

The bundled schedule is cut at the duration (its brake step starts at 20 s, its
steering doublet at 40 s). Sensors: GNSS position and velocity 10 Hz, gyro and
accelerometer 100 Hz, barometer 20 Hz, white noise only (the noise model the fit and
the prediction assume). `--json FILE` writes the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402
from kitejax._toml import load_toml, loads_toml  # noqa: E402
from kitejax.config._canopy_io import _controls  # noqa: E402
from kitejax.config._scenario import scenario_from_doc  # noqa: E402

SENSORS = """
[sensors.gnss_pos]
kind = "position_ned"
rate = 10.0
sigma = [0.8, 0.8, 1.5]
[sensors.gnss_pos.sensor]
position = [1.0, 0.0, 0.0]
[sensors.gnss_vel]
kind = "velocity_ned"
rate = 10.0
sigma = [0.08, 0.08, 0.1]
[sensors.gnss_vel.sensor]
position = [1.0, 0.0, 0.0]
[sensors.gyro]
kind = "angular_rate"
rate = 100.0
sigma = [0.00873, 0.00873, 0.00873]
[sensors.gyro.sensor]
position = [1.1, 0.05, 0.0]
[sensors.accel]
kind = "specific_force"
rate = 100.0
sigma = [0.1, 0.1, 0.1]
[sensors.accel.sensor]
position = [1.1, 0.05, 0.0]
[sensors.baro]
kind = "altitude"
rate = 20.0
sigma = [0.5]
"""

FREE = ["lambda_11", "lambda_22", "lambda_26", "lambda_33", "lambda_44", "lambda_16"]


def bundled(system):
    """Release state and schedule of the bundled virtual drop."""
    src = load_toml("data/virtual/sources/canopy_drop_60s.toml")
    sc = src.root().sub("scenario")
    ini = sc.data["initial"]
    y0 = system.initial_state(
        position_ned=np.array(ini["position_ned"]),
        seed_angles=np.deg2rad(ini["seed_angles_deg"]),
        velocity_ned=np.array(ini["velocity_ned"]),
        omega_body=np.array(ini["omega_body"]),
    )
    c = sc.data["controls"]
    text = "[controls]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in c.items())
    return np.asarray(y0), _controls(loads_toml(text, "bundled schedule"))


def scatter(system, y0, controls, suite, duration, free, n, seed0):
    """Fitted estimates (n, p) over n noise realisations."""
    est = []
    for k in range(n):
        log, _ = kj.make_virtual_log(
            system, y0, 0.0, duration, suite, controls=controls, seed=seed0 + k
        )
        rec = kj.FitRecord(log=log, y0=y0, t0=0.0, t1=duration, controls=controls)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = kj.fit(system, rec, free, uncertainty=False, max_steps=30)
        est.append([res.value(nm) for nm in free])
        print(f"  realisation {k}: {res.status}", file=sys.stderr, flush=True)
    return np.array(est)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--breakpoints", type=int, default=16)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--criterion", default="d")
    ap.add_argument("--free", nargs="+", default=FREE)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    doc = load_toml("data/systems/canopy_payload.toml")
    system = kj.load_system(doc)
    scenario_from_doc(system, doc)
    y0, reference = bundled(system)
    suite = kj.parse_sensors(loads_toml(SENSORS, "sensors"))
    T = args.duration
    t = time.perf_counter()
    problem = kj.design_problem(system, y0, T, suite, args.free)
    space = kj.ScheduleSpace.uniform(T, args.breakpoints)
    res = kj.optimise_schedule(
        problem,
        space,
        criterion=args.criterion,
        reference=reference,
        steps=args.steps,
        progress=lambda m: print(m, file=sys.stderr, flush=True),
    )
    print(f"design: {time.perf_counter() - t:.0f} s", file=sys.stderr)
    print(space.to_toml(res.u))
    print("envelope margins:", res.designed.margins)
    rows = {}
    for label, ctrl, pred in (
        ("designed", res.controls, res.designed),
        ("bundled", reference, res.reference),
    ):
        t = time.perf_counter()
        est = scatter(system, y0, ctrl, suite, T, args.free, args.n, 1000)
        print(f"{label}: {args.n} fits in {time.perf_counter() - t:.0f} s",
              file=sys.stderr)  # fmt: skip
        rows[label] = dict(
            predicted=pred.std.tolist(),
            realised=est.std(axis=0, ddof=1).tolist(),
            mean_error=(est.mean(axis=0) - pred.values).tolist(),
        )
    print(f"\nN = {args.n}, duration {T:g} s, criterion {args.criterion}")
    print(f"{'parameter':<12} {'designed: predicted':>20} {'realised':>10} {'ratio':>6}"
          f" {'bundled: predicted':>19} {'realised':>10} {'ratio':>6}")  # fmt: skip
    for i, nm in enumerate(args.free):
        d, b = rows["designed"], rows["bundled"]
        print(
            f"{nm:<12} {d['predicted'][i]:>20.4g} {d['realised'][i]:>10.4g} "
            f"{d['realised'][i] / d['predicted'][i]:>6.2f} {b['predicted'][i]:>19.4g} "
            f"{b['realised'][i]:>10.4g} {b['realised'][i] / b['predicted'][i]:>6.2f}"
        )
    worst_d = max(rows["designed"]["predicted"])
    worst_b = max(rows["bundled"]["predicted"])
    print(f"worst predicted SE: designed {worst_d:.4g}, bundled {worst_b:.4g} "
          f"({worst_b / worst_d:.2f}x)")  # fmt: skip
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(n=args.n, duration=T, free=args.free, rows=rows), f, indent=1)
    return rows


if __name__ == "__main__":
    main()
