"""Descent records: the start state estimated from the log is the motion the log
records.

Written to kill planted bugs the older tests missed. The log is written here from a
known motion, a steady descent drifting with the wind, so the position and velocity
at the record's start are known exactly.
"""

import numpy as np
import pytest

import kitejax as kj
from kitejax.logs._flightlog import Channel, FlightLog


def _drift_log():
    """600 m -> 0 at 6 m/s, drifting 3 m/s east and 1 m/s south from (40, -20) m."""
    t = np.arange(0.0, 90.0, 0.5)
    h = 600.0 - 6.0 * t
    north, east = 40.0 - 1.0 * t, -20.0 + 3.0 * t
    gnss = np.stack([north, east, -h], axis=1)
    return FlightLog(
        channels={
            "baro": Channel("baro", "altitude", t, h[:, None], sigma=[1.0]),
            "gnss": Channel("gnss", "position_ned", t, gnss, sigma=[2.0, 2.0, 4.0]),
        },
        source="drift.csv",
    )


def test_start_state_is_the_logged_motion_at_t0():
    system = kj.PointMassDescent(5.0, [kj.DescentPhase("main", 2.0, "time", -50.0)])
    t0 = 20.0
    _, rec, info = kj.descent_record(system, _drift_log(), t0=t0, t1=60.0)
    assert info["t0"] == t0
    y0 = np.asarray(rec.y0)
    np.testing.assert_allclose(
        y0[:3], [40.0 - t0, -20.0 + 3.0 * t0, -(600.0 - 6.0 * t0)], atol=1e-8
    )
    np.testing.assert_allclose(y0[3:6], [-1.0, 3.0, 6.0], atol=1e-9)


def test_start_state_without_gnss_has_no_horizontal_motion():
    log = _drift_log()
    log = FlightLog(channels={"baro": log["baro"]}, source="baro.csv")
    system = kj.PointMassDescent(5.0, [kj.DescentPhase("main", 2.0, "time", -50.0)])
    _, rec, _ = kj.descent_record(system, log, t0=10.0, t1=60.0)
    y0 = np.asarray(rec.y0)
    np.testing.assert_allclose(y0[:6], [0.0, 0.0, -540.0, 0.0, 0.0, 6.0], atol=1e-8)
    assert y0[2] == pytest.approx(-(600.0 - 60.0))


def _report(log, t1):
    """`descent_report` of a fit that left the drag area of a short main phase free
    (the fit result reduced to what the report reads)."""
    from types import SimpleNamespace

    from kitejax.identify._records import FitRecord

    system = kj.PointMassDescent(5.0, [kj.DescentPhase("main", 2.0, "time", 10.0)])
    result = SimpleNamespace(system=system, names=["main.CdS"], uncertainty=None)
    record = FitRecord(log=log, y0=np.zeros(6), t0=0.0, t1=t1)
    return kj.descent_report(
        result, {"changes": {"main": 10.0}, "t0": 0.0, "t1": t1}, record
    )


def test_descent_report_flags_a_phase_too_short_for_steady_descent():
    """v_t = sqrt(2 m g / (rho CdS)) = 6.3 m/s needs 3 v_t / g = 1.9 s plus t_fill to
    settle: a main phase fitted over 1.5 s is flagged, one over 50 s is not."""
    notes = _report(_drift_log(), 11.5)
    assert any("phase 'main': fitted over 1.5 s" in n for n in notes), notes
    assert not any("fitted over" in n for n in _report(_drift_log(), 60.0))


def test_descent_report_of_a_pressure_only_log():
    """No altitude or GNSS channel to judge the phase length by: no length note, and
    no failure."""
    t = np.arange(0.0, 60.0, 0.5)
    p = 101325.0 * np.exp(-(600.0 - 6.0 * t) / 8400.0)
    log = FlightLog(
        channels={"p": Channel("p", "pressure", t, p[:, None], sigma=[5.0])},
        source="p.csv",
    )
    notes = _report(log, 11.5)
    assert not any("fitted over" in n for n in notes)
    assert any("vertical-only channels" in n for n in notes)
