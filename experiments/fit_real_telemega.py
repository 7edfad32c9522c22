"""Effective drag area of the Prometheus drogue and main from the real TeleMega log.

Data: ../shared/data/rocketpy-prometheus-2022 (RocketPy, MIT licence). The log has no
usable IMU during the descent (frozen) and GPS at ~1 Hz, so the 6-DOF canopy model is
not identifiable from it (no attitude, no rates, no accelerations): the model here is a
point mass under a canopy in vertical descent,

    D' = v,   v' = g - rho(h) C_D S v |v| / (2 m),   h = -D,

with rho(h) from the ISA above the pad (1394 m MSL), m = 16.91 kg (RocketPy's value),
fitted to the barometric height above the pad (the TeleMega's own conversion). Free:
C_D S and the initial state (height and sink rate at the start of the window). The
residuals are strongly coloured (swinging under the canopy, gusts, the baro's own
filtering), so the Morelli-Klein corrected standard error is the one to quote.

Run: .venv/bin/python experiments/fit_real_telemega.py  (writes experiments/out/
fit_real_telemega/).
"""

from __future__ import annotations

import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import kitejax  # noqa: E402
from kitejax import (  # noqa: E402
    ISA,  # noqa: E402
    FitRecord,
    ParameterSpec,
    fit,
    format_table,
    telemega_log,  # noqa: E402
    write_report,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CSV = os.path.join(
    ROOT,
    "..",
    "shared",
    "data",
    "rocketpy-prometheus-2022",
    "2022-06-24-serial-6583-flight-0003-TeleMega.csv",
)
OUT = os.path.join(ROOT, "experiments", "out", "fit_real_telemega")
MASS = 16.91  # kg under the canopies (RocketPy example)
NOMINAL = {"drogue": 0.467, "main": 5.78}  # m^2, C_D S from RocketPy's notebook
# Windows inside each phase: the first seconds after each deployment (opening shock,
# ejection-charge pressure spike) and the last before landing are left out.
WINDOWS = {"drogue": (40.0, 150.0), "main": (165.0, 215.0)}


class VerticalDescent(kitejax.AbstractSystem):
    """Point mass under a canopy, vertical motion only (state: z_D, v_D)."""

    CdS: jax.Array
    mass: jax.Array
    g: jax.Array
    atmosphere: ISA

    def state_names(self):
        return ("z_D (m)", "v_D (m/s)")

    def vector_field(self, t, y, controls):
        h = -y[0]
        rho = self.atmosphere.density(h)
        drag = 0.5 * rho * self.CdS * y[1] * jnp.abs(y[1]) / self.mass
        return jnp.stack([y[1], self.g - drag])

    def outputs(self, t, y, controls):
        z = jnp.zeros((), y.dtype)
        return {
            "position_ned": jnp.stack([z, z, y[0]]),
            "altitude": -y[0],
            "velocity_ned": jnp.stack([z, z, y[1]]),
            "quat": jnp.array([1.0, 0.0, 0.0, 0.0], y.dtype),
            "omega_body": jnp.zeros(3, y.dtype),
            "sink_rate": y[1],
        }

    def termination_height(self, t, y):
        return -y[0]

    def parameter_refs(self):
        return {
            "CdS": kitejax.ParamRef(lambda s: s.CdS, positive=True),
            "mass": kitejax.ParamRef(lambda s: s.mass, positive=True),
        }


def main() -> int:
    if not os.path.isfile(CSV):
        print(f"real log not found at {CSV}; nothing to do", file=sys.stderr)
        return 0
    os.makedirs(OUT, exist_ok=True)
    print(f"writing to {OUT}")
    summary = {}
    for phase, (t0, t1) in WINDOWS.items():
        log = telemega_log(CSV, phases=[phase]).restrict(t0, t1).select(["height"])
        ch = log["height"]
        ok = np.isfinite(ch.values[:, 0])
        h0 = float(ch.values[ok][0, 0])
        # Start sink rate and drag area from a straight line through the first 5 s.
        m5 = ok & (ch.t < ch.t[ok][0] + 5.0)
        v0 = -float(np.polyfit(ch.t[m5], ch.values[m5, 0], 1)[0])
        system = VerticalDescent(
            CdS=jnp.asarray(NOMINAL[phase]),
            mass=jnp.asarray(MASS),
            g=jnp.asarray(9.80665),
            atmosphere=ISA(h_ground_msl=1394.0),
        )
        y0 = np.array([-h0, v0])
        free = [ParameterSpec("CdS"), "y0[0]", "y0[1]"]
        res = fit(system, FitRecord(log, y0, t0=float(ch.t[0])), free, progress=True)
        out_dir = os.path.join(OUT, phase)
        write_report(res, out_dir, inputs={"log": CSV})
        print(f"\n== {phase}: window {t0:.0f}-{t1:.0f} s, {int(ok.sum())} samples")
        print(format_table(res))
        u = res.uncertainty
        i = res.names.index("CdS")
        cds, s, sc = res.values[i], u.std[i], u.std_coloured[i]
        # Equivalent steady sink rate at 500 m above the pad for comparison.
        rho500 = float(ISA(h_ground_msl=1394.0).density(500.0))
        v_ss = float(np.sqrt(2 * MASS * 9.80665 / (rho500 * cds)))
        summary[phase] = dict(
            window_s=[t0, t1],
            samples=int(ok.sum()),
            CdS=float(cds),
            std_plain=float(s),
            std_coloured=float(sc),
            ci95=[float(cds - 1.96 * sc), float(cds + 1.96 * sc)],
            nominal=NOMINAL[phase],
            ratio_to_nominal=float(cds / NOMINAL[phase]),
            residual_rms_m=float(np.sqrt(np.nanmean(res.residuals[0]["height"] ** 2))),
            sink_rate_500m_implied=v_ss,
            status=res.status,
            iterations=res.n_iterations,
            wall_time_s=res.wall_time,
        )
        print(
            f"{phase}: C_D S = {cds:.4f} m^2, std {s:.2e} (plain) / {sc:.2e} "
            f"(coloured), nominal {NOMINAL[phase]} -> ratio {cds / NOMINAL[phase]:.3f}; "
            f"implied steady sink at 500 m {v_ss:.2f} m/s"
        )
    kitejax.atomic_write_text(
        os.path.join(OUT, "summary.json"), json.dumps(summary, indent=1) + "\n"
    )
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
