"""The point-mass descent system against closed forms and its documented limits.

Written to kill planted bugs the older tests missed: the dynamics are checked against
`m dv/dt = m g e_D - 0.5 rho |u| u C_D S` written out here, the switches against their
definitions, and the input checks at both sides of each documented boundary.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.systems._descent import DescentPhase, PointMassDescent

G = 9.80665


def _system(phases, **kw):
    return PointMassDescent(12.0, phases, **kw)


# ------------------------------------------------------------- documented limits
@pytest.mark.parametrize(
    "kwargs, ok",
    [
        (dict(CdS=0.0), True),  # CdS >= 0: a phase may drag nothing
        (dict(CdS=-0.1), False),
        (dict(CdS=float("nan")), False),
        (dict(t_fill=1e-3), True),
        (dict(t_fill=0.0), False),
        (dict(exclude=0.0), True),
        (dict(exclude=-0.5), False),
    ],
)
def test_phase_limits(kwargs, ok):
    args = dict(name="main", CdS=2.0, trigger="time", at=3.0, t_fill=0.5) | kwargs
    exclude = args.pop("exclude", 0.0)
    if ok:
        DescentPhase(**args, exclude=exclude)
    else:
        with pytest.raises(ValueError, match="phase 'main'"):
            DescentPhase(**args, exclude=exclude)


def test_trigger_value_limits():
    DescentPhase("main", 2.0, "log")  # a log trigger needs no time
    with pytest.raises(ValueError, match="main.time must be finite"):
        DescentPhase("main", 2.0, "time")
    DescentPhase("drogue", 0.5, "apogee", 0.0)  # at apogee
    with pytest.raises(ValueError, match="delay must be >= 0"):
        DescentPhase("drogue", 0.5, "apogee", -1.0)
    with pytest.raises(ValueError, match="mass must be > 0"):
        PointMassDescent(0.0, [DescentPhase("drogue", 0.5, "apogee", 1.0)])


def test_time_phases_must_not_overlap_and_may_touch():
    a = DescentPhase("drogue", 0.5, "time", 2.0, 1.0)
    _system([a, DescentPhase("main", 5.0, "time", 3.0, 1.0)])  # opens as a is open
    _system([a, DescentPhase("main", 5.0, "log", 3.5, 1.0)])  # time and log: checked
    with pytest.raises(ValueError, match="overlapping phases: 'main' starts at 2.9 s"):
        _system([a, DescentPhase("main", 5.0, "time", 2.9, 1.0)])
    with pytest.raises(ValueError, match="overlapping phases"):
        _system([a, DescentPhase("main", 5.0, "log", 2.5, 1.0)])


def test_altitude_phases_open_downwards():
    a = DescentPhase("drogue", 0.5, "altitude", 800.0)
    _system([a, DescentPhase("main", 5.0, "altitude", 300.0)])
    with pytest.raises(ValueError, match="opens at 800 m, not below"):
        _system([a, DescentPhase("main", 5.0, "altitude", 800.0)])
    # different kinds of trigger cannot be ordered: no check
    _system(
        [DescentPhase("drogue", 0.5, "apogee", 1.0), DescentPhase("m", 5.0, "time", 0.0)]
    )


def test_duplicate_names_and_labels_are_refused():
    with pytest.raises(ValueError, match="duplicate phase name"):
        _system([DescentPhase("a", 1.0, "log"), DescentPhase("a", 2.0, "log", label="x")])
    with pytest.raises(ValueError, match="duplicate log label"):
        _system(
            [
                DescentPhase("a", 1.0, "log", label="m"),
                DescentPhase("b", 2, "log", label="m"),
            ]
        )


# ------------------------------------------------------------------- dynamics
def test_vector_field_is_gravity_and_quadratic_drag_against_the_air():
    rho, m, CdS = 1.1, 12.0, 3.0
    wind = kj.ConstantWind(5.0, 270.0)  # from the west: the air moves east
    W = np.asarray(wind.velocity(0.0))
    system = PointMassDescent(
        m,
        [DescentPhase("main", CdS, "time", -10.0, 0.5)],
        atmosphere=kj.ConstantDensity(rho),
        wind=wind,
    )
    v = np.array([1.0, -2.0, 7.0])
    y = system.initial_state([10.0, 20.0, -500.0], velocity_ned=v)
    rate = np.asarray(system.vector_field(0.0, y, None))
    u = v - W
    a = np.array([0.0, 0.0, G]) - 0.5 * rho * np.linalg.norm(u) * u * CdS / m
    np.testing.assert_allclose(rate[:3], v, rtol=1e-14)
    np.testing.assert_allclose(rate[3:6], a, rtol=1e-9)
    out = system.outputs(0.0, y, None)
    q = 0.5 * rho * (u @ u)
    assert float(out["dynamic_pressure"]) == pytest.approx(q, rel=1e-12)
    assert float(out["drag_force"]) == pytest.approx(q * CdS, rel=1e-9)
    assert float(out["airspeed"]) == pytest.approx(np.linalg.norm(u), rel=1e-12)
    assert float(out["altitude"]) == 500.0 and float(out["sink_rate"]) == 7.0
    # an accelerometer reads the drag alone (gravity is not a contact force)
    np.testing.assert_allclose(out["specific_force_body"], a - [0, 0, G], rtol=1e-9)
    np.testing.assert_allclose(out["v_air_ned"], u, rtol=1e-14)


def test_terminal_velocity_is_an_equilibrium():
    rho, m, CdS = 1.2, 12.0, 3.0
    system = PointMassDescent(
        m,
        [DescentPhase("main", CdS, "time", -10.0, 0.5)],
        atmosphere=kj.ConstantDensity(rho),
    )
    vt = math.sqrt(2 * m * G / (rho * CdS))
    y = system.initial_state([0.0, 0.0, -300.0], velocity_ned=[0.0, 0.0, vt])
    rate = np.asarray(system.vector_field(0.0, y, None))
    assert abs(rate[5]) < 1e-9 * G
    y = system.initial_state([0.0, 0.0, -300.0], velocity_ned=[0.0, 0.0, 2 * vt])
    assert float(system.vector_field(0.0, y, None)[5]) == pytest.approx(-3 * G, rel=1e-9)


def test_drag_area_moves_from_the_previous_phase_over_the_fill_time():
    body, d, mn = 0.2, 1.0, 6.0
    phases = [
        DescentPhase("drogue", d, "time", 2.0, 1.0),
        DescentPhase("main", mn, "time", 5.0, 2.0),
    ]
    system = _system(phases, body_CdS=body)
    y = system.initial_state()

    def area(t):
        return float(system.drag_area(t, y))

    assert area(1.0) == pytest.approx(body)
    assert area(2.5) == pytest.approx(body + 0.5 * (d - body))  # half way: x = 1/2
    assert area(4.0) == pytest.approx(d)
    assert area(6.0) == pytest.approx(d + 0.5 * (mn - d))
    assert area(8.0) == pytest.approx(mn)
    s = np.asarray(system.fractions(6.0, y))
    np.testing.assert_allclose(s, [1.0, 0.5])
    assert float(system.outputs(6.0, y, None)["phase"]) == pytest.approx(1.5)


def test_clocks_run_only_descending_and_below_their_altitude():
    phases = [
        DescentPhase("drogue", 1.0, "apogee", 1.0),
        DescentPhase("main", 6.0, "altitude", 300.0),
    ]
    system = _system(phases)
    names = system.state_names()
    assert names[6:] == ("[apogee] clock (s)", "[main] clock (s)")

    def rates(h, vd):
        y = system.initial_state(
            [0.0, 0.0, -h], velocity_ned=[0.0, 0.0, vd], clocks={"main": 0.0}
        )
        return np.asarray(system.vector_field(0.0, y, None))[6:]

    np.testing.assert_allclose(rates(500.0, 20.0), [1.0, 0.0], atol=1e-12)  # above 300 m
    np.testing.assert_allclose(rates(200.0, 20.0), [1.0, 1.0], atol=1e-12)  # below
    np.testing.assert_allclose(rates(200.0, -20.0), [0.0, 0.0], atol=1e-12)  # climbing
    # the default start: below the altitude and descending, the main opened long ago
    y = system.initial_state([0.0, 0.0, -200.0], velocity_ned=[0.0, 0.0, 5.0])
    assert float(system.fractions(0.0, y)[1]) == 1.0
    y = system.initial_state([0.0, 0.0, -400.0], velocity_ned=[0.0, 0.0, 5.0])
    assert float(system.fractions(0.0, y)[1]) == 0.0
    # the apogee clock: the drogue opens `delay` after apogee, over its fill time
    y = system.initial_state([0.0, 0.0, -400.0], time_since_apogee=1.25)
    assert float(system.fractions(0.0, y)[0]) == pytest.approx(0.5)


def test_state_is_the_position_and_velocity_given():
    system = _system([DescentPhase("main", 6.0, "time", 1.0)])
    y = system.initial_state([1.0, 2.0, -3.0], velocity_ned=jnp.array([4.0, 5.0, 6.0]))
    np.testing.assert_array_equal(np.asarray(y), [1.0, 2.0, -3.0, 4.0, 5.0, 6.0])


def test_two_altitude_phases_have_a_clock_each():
    phases = [
        DescentPhase("drogue", 1.0, "altitude", 800.0),
        DescentPhase("main", 6.0, "altitude", 300.0),
    ]
    system = _system(phases)
    assert system.state_names()[6:] == ("[drogue] clock (s)", "[main] clock (s)")
    y = system.initial_state([0.0, 0.0, -500.0], velocity_ned=[0.0, 0.0, 10.0])
    assert y.shape == (8,)
    np.testing.assert_allclose(system.fractions(0.0, y), [1.0, 0.0])  # below 800 m only
    y = system.initial_state(
        [0.0, 0.0, -500.0], velocity_ned=[0.0, 0.0, 10.0], clocks={"drogue": 0.25}
    )
    np.testing.assert_allclose(system.fractions(0.0, y), [0.5, 0.0])
    rates = np.asarray(system.vector_field(0.0, y, None))[6:]
    np.testing.assert_allclose(rates, [1.0, 0.0], atol=1e-12)  # only the drogue's runs
