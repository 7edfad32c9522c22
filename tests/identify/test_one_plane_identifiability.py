"""Acceptance: the twelve apparent masses of a one-plane canopy from the
bundled virtual drop (`data/virtual/canopy_drop_60s/`: swings, a brake step, a steering
doublet and a held turn), freed together with the thirteen nonzero aerodynamic weights
and the IMU biases. Runs `experiments/identify_one_plane.py` (one fit from the truth;
about 2 CPU minutes, 12 wall minutes on 2 loaded cores)."""

import importlib.util
import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_one_plane_canopy_twelve_apparent_masses(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "identify_one_plane", ROOT / "experiments" / "identify_one_plane.py"
    )
    exp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(exp)
    s = exp.run(tmp_path)
    assert s["status"] == "converged"
    names = [r["name"] for r in s["parameters"]]
    assert set(exp.LAMBDAS) <= set(names) and len(names) == 31
    # The record determines every one (measured: worst z +1.76, lambda_34; the
    # lambda_34 / lambda_44 / lambda_45 triple correlated at 0.99 but each within
    # 6-9 % of its size): no unidentifiable combination ...
    for r in s["parameters"]:
        assert abs(r["z"]) <= 3, r
    assert s["unidentifiable"] == []
    # ... and the weak ones the report names are in fit.json with their terms.
    d = json.loads((tmp_path / "fit.json").read_text())
    combos = d["identifiability"]["combinations"]
    assert len(combos) == len(s["weak"])
    for c in combos:
        assert c["identifiable"] and 0.3 < c["relative_std"] <= 1.0
        assert all(t["name"] in names for t in c["terms"])
        assert any(c["terms"][0]["name"] in w for w in d["identifiability"]["warnings"])
