"""Equation-error estimates of a virtual drop against the parameters it was made with.

Written to kill planted bugs the older tests missed in the default selection (the
full recovery test is slow): on a short virtual drop the well-excited yaw-moment
weights come back close to their truth, independently of the start values.
"""

import os

import numpy as np

from kitejax import scenario_from_doc
from kitejax._toml import load_toml
from kitejax.config._system_file import load_system
from kitejax.identify._equation_error import equation_error_values
from kitejax.identify._fit import FitRecord
from kitejax.identify._virtual import make_virtual_log

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SYSTEM_FILE = os.path.join(ROOT, "data", "virtual", "canopy_drop_60s", "system.toml")


def test_yaw_moment_weights_come_back_from_a_short_drop():
    system = load_system(SYSTEM_FILE)
    y0, _, _, controls = scenario_from_doc(system, load_toml(SYSTEM_FILE))
    t1 = 20.0
    log, truth = make_virtual_log(
        system, y0, 0.0, t1, ["gnss-10hz", "imu-100hz", "ahrs-50hz"], controls=controls,
        seed=5,
    )  # fmt: skip
    names = ["m_z[const]", "m_z[a1]"]
    true = np.array([truth["parameters"][n] for n in names])
    assert np.all(np.abs(true) > 0)
    start = system.with_parameters(names, 1.5 * true)
    rec = FitRecord(log, y0, t0=0.0, t1=t1, controls=controls)
    ee = equation_error_values(start, [rec], names)
    est = np.array([ee[n] for n in names])
    np.testing.assert_allclose(est, true, rtol=0.1)
