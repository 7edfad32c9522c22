"""The stability summary's modes against the definitions of period and halving time.

Written to kill planted bugs the older tests missed: for a root `lambda = s + i w`
(in units of the time scale) an oscillation has the period `2 pi / |w|` and its
amplitude halves (or doubles) in `ln 2 / |s|`.
"""

import math

import pytest

import kitejax as kj
from kitejax.systems._planar_stability import stability_summary

EQ62 = dict(
    m_p=0.475, m_ax=0.1257, m_ay=0.1257, m_L=93.204, I_cm=4.36, I_a=2.13,
    L1=2.94, L2=2.94, dCN_dalpha=-0.676, C_T=1.08,
)  # fmt: skip


def test_modes_carry_positive_periods_and_halving_times_of_their_roots():
    summary = stability_summary(kj.PlanarParachuteLoad(**EQ62))
    modes = summary["modes"]
    assert len(modes) == 3
    oscillatory = 0
    for mode in modes:
        s, w = mode["root"]
        if w != 0:
            oscillatory += 1
            assert mode["period"] == pytest.approx(2 * math.pi / abs(w), rel=1e-12)
            assert mode["period"] > 0
        else:
            assert mode["period"] is None
        assert mode["time_to_half_or_double"] == pytest.approx(math.log(2) / abs(s))
    assert oscillatory == 2  # a complex pair: the pendulum mode
    # the roots are those of the frequency polynomial a x^3 + b x^2 + c x + d
    a, b, c, d = summary["coefficients"]
    for s, w in summary["roots"]:
        z = complex(s, w)
        assert abs(a * z**3 + b * z**2 + c * z + d) < 1e-9 * max(abs(a), abs(d))
    # the roots are listed by decreasing real part, then decreasing imaginary part
    keys = [(round(s, 10), w) for s, w in summary["roots"]]
    assert keys == sorted(keys, reverse=True)
