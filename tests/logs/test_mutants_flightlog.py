"""Flight-log channels: the defaults of every channel kind are consistent with it.

Written to kill planted bugs the older tests missed: the expectations come from the
kinds' dimensions and from the SI unit of each physical quantity, not from the code's
own tables.
"""

import numpy as np
import pytest

from kitejax.logs._flightlog import KINDS, Channel, default_components

SI = {
    "position_ned": "m",
    "velocity_ned": "m/s",
    "acceleration_ned": "m/s^2",
    "altitude": "m",
    "pressure": "Pa",
    "angular_rate": "rad/s",
    "specific_force": "m/s^2",
    "attitude_quat": "1",
    "euler321": "rad",
    "seed_angles": "rad",
    "tether_force": "N",
    "control": "1",
    "reel_speed": "m/s",
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_every_kind_builds_a_channel_with_si_defaults(kind):
    d = KINDS[kind]
    t = np.arange(4.0)
    ch = Channel("x", kind, t, np.ones((4, d)))
    assert ch.dim == d
    assert len(ch.components) == d and len(set(ch.components)) == d
    assert ch.units == (SI[kind],) * d
    names, units = default_components(kind, d)
    assert len(names) == len(units) == d


def test_output_kind_defaults_name_each_component():
    names, units = default_components("output:airspeed", 1)
    assert names == ("airspeed",) and units == ("1",)
    names, _ = default_components("output:v_body", 3)
    assert names == ("v_body[0]", "v_body[1]", "v_body[2]")


def test_channel_repr_states_the_sample_rate():
    ch = Channel("gps", "altitude", np.arange(11) * 0.1, np.ones((11, 1)))
    assert "~10 Hz" in repr(ch)
    assert "n=11" in repr(ch)


def test_channel_repr_of_a_single_sample_has_no_rate():
    ch = Channel("one", "altitude", np.array([3.0]), np.ones((1, 1)))
    assert "~nan Hz" in repr(ch) and "n=1" in repr(ch)
