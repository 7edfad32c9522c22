"""Acceptance: the reported standard errors of the axisymmetric drop fit
are the real scatter. Runs `experiments/calibrate_axisym_drop.py`: 30 noise
realisations of `data/virtual/axisym_drop/` (seeds 100-129, the truth fixed), each
fitted from the truth with the acceptance fit's 27 unknowns (about 12 CPU s per fit
after 1-3 compilations of ~90 CPU s each; 30-60 wall minutes on 2 loaded cores).

Criterion: per parameter, the empirical std of the estimates over the realisations
over the mean reported (coloured-corrected) SE within 0.7..1.3. The sampling error of
a std from 30 samples is 1/sqrt(2 * 29) = 13 %, and with calibrated SEs a ratio falls
outside the band with probability ~2 % (0.6 of 27 parameters expected): so the test
allows a chance few outside the band (at most 3: P(>= 4) ~ 0.3 % for a Poisson mean
of 0.6) and none beyond the ratio's 99.9 % interval (0.59..1.45 for 30), and asks for
no bias (|mean z| < 3.3 / sqrt(30) = 0.6 for every parameter)."""

import math
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.mark.manual  # 30 fits: over 4.8 min CPU, unfinished after 30 min wall at load 12
@pytest.mark.filterwarnings("ignore:record 0. the initial velocity")
def test_standard_errors_match_the_scatter_over_30_noise_realisations(
    tmp_path, monkeypatch
):
    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    import calibrate_axisym_drop as exp

    try:
        s = exp.run(tmp_path, 30)
    finally:
        sys.modules.pop("calibrate_axisym_drop", None)
    assert s["n_realisations"] == 30 and s["n_not_converged"] == 0
    assert s["std_sampling_error"] == pytest.approx(1 / math.sqrt(58))
    assert len(s["outside"]) <= 3, s["outside"]
    assert s["beyond_999"] == [], s["beyond_999"]
    for p in s["parameters"]:
        assert abs(p["mean_z"]) < 3.3 / math.sqrt(30), p
    assert (tmp_path / "calibration.png").exists()
