"""Fit dCN_dalpha, C_T, m_ay and I_a of the 1964 report's planar system from virtual
records.

Two records of the 1964 report's worked example in SI (data/systems/
planar_1964_si.toml, released at alpha = 10 deg):

- the bundled `data/virtual/planar_1964` (1.5 s: one damped swing), and
- a longer one made here with `kitejax make-drop ... --t1 6` (same sensors, seed 2),

each fitted from a start +-30 % off the truth, with the gyro bias `omega.bias[0]` free
as well. Prints estimate, truth, standard errors (plain and coloured), z-scores,
correlations and the identifiability warnings.

Run: .venv/bin/python experiments/fit_planar.py  (writes experiments/out/fit_planar/).
"""

from __future__ import annotations

import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from kitejax import (  # noqa: E402
    FitRecord,
    atomic_write_text,  # noqa: E402
    fit,
    format_table,
    load_log,  # noqa: E402
    load_system,  # noqa: E402
    write_report,
)
from kitejax.cli import main as cli  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUNDLED = os.path.join(ROOT, "data", "virtual", "planar_1964")
OUT = os.path.join(ROOT, "experiments", "out", "fit_planar")
NAMES = ["dCN_dalpha", "C_T", "m_ay", "I_a"]


def run(folder: str, label: str) -> dict:
    with open(os.path.join(folder, "truth.json")) as f:
        truth = json.load(f)
    system = load_system(os.path.join(folder, "system.toml"))
    log = load_log(folder)
    true = np.array([truth["parameters"][n] for n in NAMES])
    start = system.with_parameters(NAMES, true * np.array([1.3, 0.7, 1.3, 0.7]))
    free = NAMES + ["omega.bias[0]"]
    res = fit(start, FitRecord(log, np.array(truth["y0"])), free, progress=True)
    write_report(res, os.path.join(OUT, label), inputs={"log": folder})
    print(f"\n== {label}: {folder}")
    print(format_table(res))
    u = res.uncertainty
    tv = np.append(true, truth["measurement_parameters"]["omega.bias[0]"])
    z = (res.values - tv) / u.std_coloured
    print("parameter        truth       estimate    std(col)   z")
    for i, n in enumerate(free):
        print(
            f"{n:<14} {tv[i]:>10.5g} {res.values[i]:>12.5g} {u.std_coloured[i]:>10.3g} "
            f"{z[i]:>6.2f}"
        )
    return dict(
        record=folder,
        t1=truth["t1"],
        status=res.status,
        iterations=res.n_iterations,
        wall_time_s=res.wall_time,
        estimates=dict(zip(free, map(float, res.values), strict=True)),
        truth=dict(zip(free, map(float, tv), strict=True)),
        std_coloured=dict(zip(free, map(float, u.std_coloured), strict=True)),
        z=dict(zip(free, map(float, z), strict=True)),
        condition_number=float(u.condition_number),
        warnings=u.warnings,
    )


def main() -> int:
    os.makedirs(OUT, exist_ok=True)
    print(f"writing to {OUT}")
    long_dir = os.path.join(OUT, "planar_6s")
    code = cli(
        [
            "make-drop",
            os.path.join(ROOT, "data", "systems", "planar_1964_si.toml"),
            "--out",
            long_dir,
            "--seed",
            "2",
            "--t1",
            "6",
            "--sensors",
            os.path.join(ROOT, "data", "virtual", "sources", "planar_sensors.toml"),
        ]
    )
    if code != 0:
        return code
    summary = {
        "bundled_1.5s": run(BUNDLED, "bundled_1.5s"),
        "long_6s": run(long_dir, "long_6s"),
    }
    atomic_write_text(
        os.path.join(OUT, "summary.json"), json.dumps(summary, indent=1) + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
