"""Drag areas of the Prometheus drogue and main from the real TeleMega log: one CLI call.

Data: data/flights/prometheus-2022 (RocketPy, MIT licence). The log has
barometric height, pressure and 1 Hz GPS but no usable IMU during the descent, so the
system is the `point-mass-descent` kind (`data/systems/prometheus_descent.toml`): a
16.91 kg point mass under the drogue, then the main, both phase changes read from the
TeleMega's `state_name` column, ISA above the 1394 m pad, a constant wind fitted from
the GPS drift, the first 11.5 s and 7 s after each change left out (ejection charge,
opening shock). This script runs exactly the README's command,

    kitejax fit <log> --system data/systems/prometheus_descent.toml \
        --map data/systems/telemega_prometheus.map.toml --out <dir>

and then prints the drag areas with their coloured-noise corrected standard errors,
the ratio to RocketPy's nominal values, the steady sink rates they imply and the
landing prediction against the GPS landing point.

Run: .venv/bin/python experiments/fit_real_telemega.py (writes experiments/out/
fit_real_telemega/: fit.json, descent.json, descent.png and the fit figures).
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import kitejax as kj  # noqa: E402
from kitejax.cli import main as kitejax_cli  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
CSV = (ROOT / "data" / "flights" / "prometheus-2022" /
       "2022-06-24-serial-6583-flight-0003-TeleMega.csv")  # fmt: skip
SYSTEM = ROOT / "data" / "systems" / "prometheus_descent.toml"
MAP = ROOT / "data" / "systems" / "telemega_prometheus.map.toml"
OUT = ROOT / "experiments" / "out" / "fit_real_telemega"
NOMINAL = {"drogue": 0.467, "main": 5.78}  # m^2, RocketPy's notebook
MASS, G0 = 16.91, 9.80665


def _gps_landing(log) -> tuple[float, float]:
    gps = log["gps"]
    ok = np.all(np.isfinite(gps.values), axis=1)
    return tuple(float(v) for v in gps.values[ok][-1, :2])


def main() -> int:
    if not CSV.is_file():
        print(f"real log not found at {CSV}; nothing to do", file=sys.stderr)
        return 0
    print(f"writing to {OUT}")
    t = time.perf_counter()
    c = time.process_time()
    rc = kitejax_cli(["fit", str(CSV), "--system", str(SYSTEM), "--map", str(MAP),
                      "--out", str(OUT), "--quiet"])  # fmt: skip
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    d = json.loads((OUT / "descent.json").read_text())
    isa = kj.ISA(h_ground_msl=1394.0)
    summary = {"exit_code": rc, "wall_s": wall, "cpu_s": cpu, "phases": {}}
    for name, row in d["phases"].items():
        cds, sc = row["CdS"], row["std_coloured"]
        v500 = float(kj.terminal_velocity(MASS, G0, isa.density(500.0), cds))
        summary["phases"][name] = dict(
            CdS=cds, std_plain=row["std"], std_coloured=sc,
            ci95=[cds - 1.96 * sc, cds + 1.96 * sc], nominal=NOMINAL[name],
            ratio_to_nominal=cds / NOMINAL[name], sink_rate_500m=v500,
        )  # fmt: skip
        print(f"{name}: C_D S = {cds:.4f} +- {sc:.4f} m^2 (coloured; plain "
              f"{row['std']:.4f}), nominal {NOMINAL[name]} -> x{cds / NOMINAL[name]:.3f};"
              f" steady sink at 500 m {v500:.2f} m/s")  # fmt: skip
    log = kj.telemega_log(CSV, origin_lla=[32.9395109, -106.9114318, 1394.0],
                          ground_altitude_msl=1394.0)  # fmt: skip
    north, east = _gps_landing(log)
    land = d["landing"]
    summary["landing"] = dict(predicted=land, gps_last_fix_ne=[north, east])
    print(f"landing: predicted north {land['nominal']['north']:.0f} +- "
          f"{land['std']['north']:.0f} m, east {land['nominal']['east']:.0f} +- "
          f"{land['std']['east']:.0f} m at t = {land['nominal']['t']:.1f} s; GPS last "
          f"fix north {north:.0f} m, east {east:.0f} m")  # fmt: skip
    kj.atomic_write_text(str(OUT / "summary.json"), json.dumps(summary, indent=1) + "\n")
    print(f"fit: {wall:.0f} s wall, {cpu:.0f} s CPU; wrote {OUT}")
    return 0 if rc in (0, 1) else rc


if __name__ == "__main__":
    sys.exit(main())
