"""Acceptance: apparent masses of an axisymmetric canopy from a virtual drop
(`data/virtual/axisym_drop/`), fitted from a poor start with the preset's ties, the
aerodynamic weights, the wind, the IMU biases and the whole initial state free. Runs
`experiments/fit_axisym_drop.py` (one fit, about 8 minutes on 2 loaded cores)."""

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:record 0. the initial velocity")
def test_axisymmetric_drop_recovers_the_apparent_masses(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "fit_axisym_drop", ROOT / "experiments" / "fit_axisym_drop.py"
    )
    exp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(exp)
    s = exp.run(tmp_path)
    assert s["status"] == "converged"
    assert set(s["ties"]) == {"lambda_22", "lambda_26", "lambda_55"}
    rows = {r["name"]: r for r in s["parameters"]}
    # Every parameter, the initial attitude included, within 3 standard errors of the
    # truth (run after the fix of the start-state miscompilation in
    # kitejax/identify/_problem.py: worst |z| 2.0, y0.attitude[1] at -0.9, the cost
    # 11 below the cost at the truth; before it the attitude sat 5 standard errors
    # off, held here only to 1 deg).
    for n, r in rows.items():
        assert abs(r["z"]) <= 3, (n, r)
