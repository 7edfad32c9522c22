"""FlightLog / Channel / SensorPlacement: validation, selection, restriction, spans."""

import dataclasses

import numpy as np
import pytest

from kitejax.logs._flightlog import (
    KINDS,
    Channel,
    FlightLog,
    SensorPlacement,
    kind_dimension,
)


def _ch(name="gps", kind="position_ned", n=11, t0=0.0, dt=0.1, d=3, **kw):
    t = t0 + dt * np.arange(n)
    return Channel(name, kind, t, np.arange(n * d, dtype=float).reshape(n, d), **kw)


def test_kind_dimensions():
    assert KINDS["attitude_quat"] == 4 and KINDS["control"] == 2
    assert kind_dimension("output:alpha") is None
    with pytest.raises(ValueError, match="unknown channel kind 'gnss'"):
        kind_dimension("gnss")
    with pytest.raises(ValueError, match="unknown channel kind"):
        kind_dimension("output:")


def test_channel_defaults_and_conversion():
    ch = _ch(sigma=0.5)
    assert ch.components == ("N", "E", "D") and ch.units == ("m", "m", "m")
    np.testing.assert_array_equal(ch.sigma, [0.5, 0.5, 0.5])
    assert ch.dim == 3 and ch.latency == 0.0
    assert not ch.values.flags.writeable and not ch.t.flags.writeable
    one = Channel("h", "altitude", [0.0, 1.0], [10.0, 9.0])
    assert one.values.shape == (2, 1)
    out = Channel("a", "output:alpha", [0.0, 1.0], [[0.1, 0.2], [0.3, 0.4]])
    assert out.components == ("alpha[0]", "alpha[1]")


def test_channel_model_times_latency():
    ch = _ch(latency=0.2)
    np.testing.assert_allclose(ch.model_times, ch.t - 0.2)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(t=[0.0, 0.1, 0.1], values=np.zeros((3, 3))),
            r"duplicate time stamps at samples 1->2",
        ),
        (dict(t=[0.0, 0.2, 0.1], values=np.zeros((3, 3))), r"non-increasing time stamps"),
        (
            dict(t=[0.0, np.nan], values=np.zeros((2, 3))),
            r"non-finite time stamps at samples \[1\]",
        ),
        (dict(t=[0.0, 0.1], values=np.full((2, 3), np.nan)), r"all values are NaN"),
        (dict(t=[0.0, 0.1], values=np.zeros((2, 2))), r"has 3 components, got 2"),
        (dict(t=[0.0, 0.1], values=np.zeros((3, 3))), r"must have shape \(2, d\)"),
        (dict(t=[], values=np.zeros((0, 3))), r"no samples"),
        (dict(t=[0.0, 1.0], values=np.zeros((2, 3)), sigma=[1.0, -1.0, 1.0]), r"sigma"),
        (dict(t=[0.0, 1.0], values=[[0, 0, np.inf], [0, 0, 0]]), r"infinite"),
    ],
)
def test_channel_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Channel("gps", "position_ned", **kwargs)


def test_sensor_placement_validation():
    s = SensorPlacement(position=[0.0, 1.0, 2.0])
    assert s.body == "canopy" and s.orientation.shape == (3, 3)
    with pytest.raises(ValueError, match="proper rotation"):
        SensorPlacement(orientation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="proper rotation"):
        SensorPlacement(orientation=2 * np.eye(3))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        SensorPlacement(position=[0.0, 1.0])


def test_log_select_restrict_span_check():
    log = FlightLog(
        {"gps": _ch(), "baro": _ch("baro", "altitude", n=21, dt=0.05, d=1, t0=0.5)},
        source="x.csv",
    )
    assert log.span() == (0.0, pytest.approx(1.5))
    assert log.names() == ("gps", "baro")
    assert log.select(["baro"]).names() == ("baro",)
    r = log.restrict(0.0, 0.45)
    assert r.names() == ("gps",) and r["gps"].t[-1] == pytest.approx(0.4)
    with pytest.raises(ValueError, match=r"no samples in x.csv in \[5.0, 6.0\]"):
        log.restrict(5.0, 6.0)
    log.check_within(0.0, 1.5)
    with pytest.raises(ValueError, match=r"'baro' spans \[0.5, 1.5\] s"):
        log.check_within(0.0, 1.2)
    lat = FlightLog({"g": dataclasses.replace(_ch(), name="g", latency=0.1)})
    with pytest.raises(ValueError, match=r"latency 0.1 s"):
        lat.check_within(0.0, 1.0)
    with pytest.raises(KeyError, match="no channel 'nope' in x.csv"):
        log["nope"]


def test_log_rejects_mismatched_names():
    with pytest.raises(ValueError, match="stored as 'a' is named 'gps'"):
        FlightLog({"a": _ch()})
    with pytest.raises(ValueError, match="has no channels"):
        FlightLog({})
