"""Every figure kitejax writes, rendered on a small case (Agg backend): each axes has
an x and y label with a unit in parentheses (or is a categorical axis of names), the
altitude axis increases upward with the altitude positive, angles and rates are shown
in degrees, titles carry no internal dotted keys, a controls panel sits under every
trajectory with controls, the held-out span is shaded, the descent figure's drag
areas are written on it, Sobol intervals are inside the y limits and the footprint
has its wind arrow and CEP circle."""

import math
import re
import types

import matplotlib

matplotlib.use("Agg")

import jax.numpy as jnp  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from kitejax._figures import (  # noqa: E402
    CATEGORY_LABELS,
    CONTROLS_YLABEL,
    channel_display,
    display_unit,
    quantity_label,
    record_title,
)
from kitejax.analysis._montecarlo import MonteCarloResult, summarise_montecarlo  # noqa: E402
from kitejax.analysis._sampling import Uniform, Variable, sample_design  # noqa: E402
from kitejax.cli import _canopy, _descent, _groundkite, _planar, _tethered  # noqa: E402
from kitejax.cli._montecarlo import footprint_figure, histograms_figure  # noqa: E402
from kitejax.cli._sensitivity import sobol_figure, tornado_figure  # noqa: E402
from kitejax.identify._descent import descent_figure  # noqa: E402
from kitejax.identify._validate import Validation, _figure  # noqa: E402
from kitejax.logs._flightlog import Channel, FlightLog  # noqa: E402
from kitejax.physics._wind import ConstantWind  # noqa: E402
from kitejax.systems._descent import DescentPhase, PointMassDescent  # noqa: E402

UNIT = re.compile(r"\(([^()]+)\)$")
# An internal key: identifier.identifier (not a file name such as log.csv).
DOTTED = re.compile(r"\b[A-Za-z_]\w*\.(?!csv\b|toml\b|json\b|png\b)[A-Za-z_]\w*\b")


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _axes(fig):
    return [a for a in fig.axes if a.get_visible() and a.axison]


def _has_shared_label(ax, which: str) -> bool:
    """A label on this axis, or on an axes sharing it (stacked panels, twins)."""
    get = "get_xlabel" if which == "x" else "get_ylabel"
    shared = ax.get_shared_x_axes() if which == "x" else ax.get_shared_y_axes()
    return any(getattr(s, get)() for s in shared.get_siblings(ax))


def _unit_ok(label: str) -> bool:
    return label in CATEGORY_LABELS or bool(UNIT.search(label.strip()))


def check_labels(fig):
    """Every axes: x and y (and z) labels with a unit; titles without dotted keys."""
    for ax in _axes(fig):
        if ax.get_label() == "<colorbar>":
            assert _unit_ok(ax.get_ylabel() or ax.get_xlabel()), "colorbar label"
            continue
        labels = {"x": ax.get_xlabel(), "y": ax.get_ylabel()}
        if hasattr(ax, "get_zlabel"):
            labels["z"] = ax.get_zlabel()
        for which, lab in labels.items():
            if not lab and which in "xy" and _has_shared_label(ax, which):
                continue
            if not lab and which == "x" and ax.get_shared_x_axes().get_siblings(ax):
                # a twin axes: its x axis is its parent's
                assert any(
                    s.get_xlabel()
                    for s in fig.axes
                    if s is not ax and s.bbox.bounds == ax.bbox.bounds
                )
                continue
            assert _unit_ok(lab), f"{which} label {lab!r} of {ax.get_title()!r}"
    for text in [ax.get_title() for ax in fig.axes] + [fig.get_suptitle()]:
        assert not DOTTED.search(text), f"internal key in title {text!r}"


def _panel(fig, title_start: str):
    got = [a for a in fig.axes if a.get_title().startswith(title_start)]
    assert got, f"no panel titled {title_start!r}: {[a.get_title() for a in fig.axes]}"
    return got[0]


def _controls_panels(fig):
    return [a for a in fig.axes if a.get_ylabel() == CONTROLS_YLABEL]


def _spans(ax):
    """x extents of the axvspan rectangles of `ax`."""
    out = []
    for p in ax.patches:
        if hasattr(p, "get_x") and hasattr(p, "get_width"):
            out.append((p.get_x(), p.get_x() + p.get_width()))
    return out


# ------------------------------------------------------------------------------------
# The shared tables
# ------------------------------------------------------------------------------------


def test_display_units_and_channel_labels():
    assert display_unit("rad/s") == ("deg/s", pytest.approx(180 / math.pi))
    assert display_unit("rad") == ("deg", pytest.approx(180 / math.pi))
    assert display_unit("1") == ("-", 1.0) and display_unit("m") == ("m", 1.0)
    title, ylab, f = channel_display("gnss", "position_ned", "D", "m")
    assert f == -1.0 and ylab.startswith("altitude") and ylab.endswith("(m)")
    title, ylab, f = channel_display("gyro", "angular_rate", "q", "rad/s")
    assert f == pytest.approx(180 / math.pi) and "pitch rate" in title
    assert ylab.endswith("(deg/s, logged in rad/s)") and "[gyro]" in title
    # An output channel named like its key is not shown as "omega.omega".
    title, ylab, _ = channel_display("omega", "output:omega", "omega", "rad/s")
    assert "omega.omega" not in title and "pitch rate" in title
    title, ylab, _ = channel_display(
        "descent_rate", "output:descent_rate", "descent_rate", "m/s"
    )
    assert title == "descent rate" and ylab == "descent rate (m/s)"
    # A second body's output names the body in words, with no dotted key.
    title, ylab, _ = channel_display("bp_aoa", "output:bp.alpha1", "bp.alpha1", "rad")
    assert title == "angle of attack alpha_1 of the braking parachute (bp) [bp_aoa]"
    assert ylab == "angle of attack alpha_1 of the braking parachute (deg, logged in rad)"
    assert quantity_label("time_of_flight") == "time of flight (s)"
    assert quantity_label("swing_max_deg").endswith("(deg)")
    assert quantity_label("descent_rate_mean", dimensional=False).endswith("(v0)")
    assert quantity_label("swing_max_deg", dimensional=False).endswith("(deg)")
    assert record_title("/data/flights/drop_3.csv", 0) == "flights/drop_3.csv"
    assert record_title("/data/drop_4/log.csv", 1, 2) == "drop_4/log.csv (record 1)"
    assert record_title("", 2) == "record 2"


# ------------------------------------------------------------------------------------
# Fit, validation and descent figures
# ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_fit():
    """The closed-form test system's fit (tests/identify/test_identify.py) with a
    logged control channel and a held-out span [3, 4] s."""
    from kitejax.identify._fit import FitRecord, fit
    from kitejax.identify._validate import holdout_split

    from .identify.test_identify import FREE, TRUE, Y0, _log

    log = _log(0)
    t = log["x"].t
    ctl = Channel("sticks", "control", t, np.stack([0.1 * t, -0.05 * t], 1))
    log = FlightLog(
        {**{c.name: c for c in log}, "sticks": ctl}, source="/flights/drop_7.csv"
    )
    fit_log, held = holdout_split(log, 3.0, 4.0)
    res = fit(TRUE, FitRecord(fit_log, Y0 * 0.8), FREE)
    assert res.converged, res.message
    return res, held


@pytest.mark.parametrize("what", ["fit", "residuals", "autocorr"])
def test_fit_series_figures(small_fit, what):
    from kitejax.identify._report import _figure_series

    res, _ = small_fit
    fig = _figure_series(res, 0, what, (3.0, 4.0))
    check_labels(fig)
    assert fig.get_suptitle().startswith("flights/drop_7.csv: ")
    titles = [a.get_title() for a in fig.axes]
    assert "x.x" not in " ".join(titles) and "x" in titles and "v" in titles
    if what == "autocorr":
        assert not _controls_panels(fig)
        return
    (cax,) = _controls_panels(fig)
    np.testing.assert_allclose(cax.lines[0].get_ydata(), 0.1 * res.records[0].log["x"].t)
    for ax in fig.axes:
        if ax.get_title() in ("x", "v", "controls"):
            assert (3.0, 4.0) in _spans(ax), ax.get_title()


def test_controls_of_a_record_from_its_schedule():
    """Without a control channel, the controls panel draws the record's schedule;
    an uncontrolled record has none."""
    from kitejax.identify._report import _record_controls
    from kitejax.physics._controls import ControlSchedule, NoControl

    from .identify.test_identify import _log

    log = _log(0)  # channels over [0, 4] s, no control channel
    sched = ControlSchedule([0.0, 2.0, 4.0], [0.0, 0.3, 0.3], [0.0, 0.0, -0.1])
    t, d, dd = _record_controls(types.SimpleNamespace(log=log, controls=sched))
    assert t[0] == 0.0 and t[-1] == 4.0
    np.testing.assert_allclose(d, np.minimum(0.15 * t, 0.3), atol=1e-12)
    np.testing.assert_allclose(dd, np.where(t > 2, -0.05 * (t - 2), 0.0), atol=1e-12)
    assert _record_controls(types.SimpleNamespace(log=log, controls=NoControl())) is None
    assert _record_controls(types.SimpleNamespace(log=log, controls=None)) is None


def test_correlation_figure(small_fit):
    from kitejax.identify._report import _figure_correlation

    fig = _figure_correlation(small_fit[0])
    check_labels(fig)
    title = fig.axes[0].get_title()
    assert "yellow" not in title and "red" in title and "blue" in title
    assert fig.axes[0].images[0].get_cmap().name == "RdBu_r"


def _rigid_log():
    t = np.linspace(10.0, 20.0, 51)
    pos = np.stack([t, 0 * t, -800.0 + 6.0 * (t - 10.0)], 1)  # descending from 800 m
    gyro = np.stack([0 * t, 0.1 * np.sin(t), 0 * t], 1)  # rad/s
    return (
        FlightLog(
            {
                "gnss": Channel("gnss", "position_ned", t, pos),
                "gyro": Channel("gyro", "angular_rate", t, gyro),
            },
            source="/logs/flight_12.csv",
        ),
        pos,
        gyro,
    )


def test_validation_figure_altitude_degrees_and_span():
    log, pos, gyro = _rigid_log()
    preds = {"gnss": pos + 1.0, "gyro": gyro * 1.1}
    val = Validation(log, (10.0, 20.0), 5.0, preds, {}, [], True, [])
    fig = _figure(val)
    check_labels(fig)
    assert fig.get_suptitle().startswith("logs/flight_12.csv: validation")
    alt = _panel(fig, "altitude")
    measured, predicted = alt.lines[0].get_ydata(), alt.lines[1].get_ydata()
    np.testing.assert_allclose(measured, -pos[:, 2])  # h = -D, positive, decreasing
    np.testing.assert_allclose(predicted, -(pos[:, 2] + 1.0))
    assert measured[0] > measured[-1] > 0
    lo, hi = alt.get_ylim()
    assert hi > lo and alt.get_ylabel() == "altitude h = -D (m)"
    q = _panel(fig, "pitch rate")
    np.testing.assert_allclose(q.lines[0].get_ydata(), np.degrees(gyro[:, 1]))
    np.testing.assert_allclose(q.lines[1].get_ydata(), np.degrees(1.1 * gyro[:, 1]))
    assert "deg/s" in q.get_ylabel()
    assert (10.0, 20.0) in _spans(alt)
    # a tenth of the span before it, unshaded (the prediction starts at t = 5 s)
    assert alt.get_xlim() == pytest.approx((9.0, 20.0))


def test_fit_figure_of_a_rigid_body_record():
    """Altitude up and gyro rates in deg/s in the fit and residual figures, measured
    and simulated alike (a result carrying what the figures read)."""
    from kitejax.identify._report import _figure_series
    from kitejax.physics._controls import ControlSchedule

    log, pos, gyro = _rigid_log()
    pred = {"gnss": pos + 2.0, "gyro": 0.9 * gyro}
    res = types.SimpleNamespace(
        records=[types.SimpleNamespace(log=log, controls=ControlSchedule([10.0], [0.2]))],
        channel_names=[["gnss", "gyro"]],
        predictions=[pred],
        residuals=[{c: log[c].values - pred[c] for c in pred}],
        extra={},
        residual_layout=[],
    )
    fit = _figure_series(res, 0, "fit")
    check_labels(fit)
    alt = _panel(fit, "altitude")
    np.testing.assert_allclose(alt.lines[0].get_ydata(), -pos[:, 2])
    np.testing.assert_allclose(alt.lines[1].get_ydata(), -(pos[:, 2] + 2.0))
    q = _panel(fit, "pitch rate q")
    np.testing.assert_allclose(q.lines[1].get_ydata(), np.degrees(0.9 * gyro[:, 1]))
    assert q.get_ylabel() == "pitch rate q (deg/s, logged in rad/s)"
    (cax,) = _controls_panels(fit)
    np.testing.assert_allclose(cax.lines[0].get_ydata(), 0.2)
    resid = _figure_series(res, 0, "residuals")
    alt = _panel(resid, "altitude")
    np.testing.assert_allclose(alt.lines[0].get_ydata(), 2.0)  # h - h_sim = -(D - D_sim)
    q = _panel(resid, "pitch rate q")
    np.testing.assert_allclose(q.lines[0].get_ydata(), np.degrees(0.1 * gyro[:, 1]))


def test_descent_figure_time_axis_and_drag_areas():
    phases = [
        DescentPhase("drogue", 0.8, "time", at=-100.0, t_fill=1.0),
        DescentPhase("main", 12.0, "time", at=30.0, t_fill=2.0, exclude=4.0),
    ]
    system = PointMassDescent(25.0, phases)
    # The log starts 40 s before the launch (pad time), the fit at t = 0.
    t = np.linspace(-40.0, 60.0, 201)
    h = np.where(t < 0, 0.0, 1500.0 - 20.0 * np.clip(t, 0, None))
    log = FlightLog(
        {"baro": Channel("baro", "altitude", t, h[:, None])}, source="/logs/rocket.csv"
    )
    result = types.SimpleNamespace(
        system=system,
        y0s=[jnp.array([0.0, 0.0, -1500.0, 0.0, 0.0, 20.0])],
        names=["drogue.CdS", "main.CdS"],
        uncertainty=types.SimpleNamespace(std_coloured=np.array([0.01, 0.3])),
    )
    info = dict(
        t0=0.0,
        t1=60.0,
        changes={"drogue": -100.0, "main": 30.0},
        windows={"drogue": (-100.0, -100.0), "main": (30.0, 34.0)},
    )
    fig = descent_figure(result, types.SimpleNamespace(log=log), info)
    check_labels(fig)
    lo, hi = fig.axes[2].get_xlim()
    assert -0.05 * 60.0 < lo <= 0.0 and hi >= 60.0
    notes = [c.get_text() for c in fig.axes[2].texts]
    assert "main: C_D S = 12 +- 0.3 m^2" in notes
    assert "drogue: C_D S = 0.8 +- 0.01 m^2" in notes
    assert fig.axes[0].get_ylabel().startswith("altitude")
    assert fig.get_suptitle().startswith("logs/rocket.csv\npoint-mass descent fit")


# ------------------------------------------------------------------------------------
# Trajectory figures of `kitejax simulate` (outputs as the systems name them)
# ------------------------------------------------------------------------------------

T = np.linspace(0.0, 20.0, 101)
ALL = np.ones(T.size, bool)


def _vec3(a, b, c):
    return np.stack([a + 0 * T, b + 0 * T, c + 0 * T], 1)


def _controls(out):
    out["delta"] = 0.2 + 0 * T
    out["delta_delta"] = np.where(T > 10, 0.3, 0.0)
    return out


def _check_controls(fig):
    (cax,) = _controls_panels(fig)
    np.testing.assert_allclose(cax.lines[1].get_ydata(), np.where(T > 10, 0.3, 0.0))
    assert cax.get_xlabel() == "time t (s)"
    return cax


def test_canopy_trajectory_figure():
    out = _controls(
        {
            "position_ned": _vec3(T, 0.5 * T, -500 + 5 * T),
            "altitude": 500 - 5 * T,
            "seed_angles": _vec3(0.1, 0.05, 0.0),
            "airspeed": 8 + 0 * T,
            "velocity_ned": _vec3(1, 0.5, 5),
        }
    )
    fig = _canopy._figure(T, out, ALL, "para")
    check_labels(fig)
    _check_controls(fig)
    sw = _panel(fig, "swing")
    np.testing.assert_allclose(sw.lines[0].get_ydata(), np.degrees(0.1))


def test_tethered_trajectory_figure():
    system = types.SimpleNamespace(
        bodies=[None, types.SimpleNamespace(prefix="bp.")],
        links=[types.SimpleNamespace(prefix="link.")],
    )
    out = _controls(
        {
            "position_ned": _vec3(T, 0, -300 + 3 * T),
            "bp.position_ned": _vec3(T, 1e-11 * T, -290 + 3 * T),
            "link.tension_a": 500 + 0 * T,
            "link.tension_b": 490 + 0 * T,
            "seed_angles": _vec3(0.1, 0, 0),
            "bp.seed_angles": _vec3(0.2, 0, 0),
        }
    )
    fig = _tethered._figure(T, out, ALL, system, "kite")
    check_labels(fig)
    _check_controls(fig)
    text = " ".join(a.get_title() for a in fig.axes)
    assert "braking parachute" in text and "bp:" not in text
    z = fig.axes[0].lines[0].get_data_3d()[2]
    np.testing.assert_allclose(z, 300 - 3 * T)  # altitude up
    lo, hi = fig.axes[0].get_ylim()  # north: round-off only; the axis >= 2 m wide
    assert hi - lo >= 2.0 - 1e-9


def test_groundkite_trajectory_figure():
    out = _controls(
        {
            "position_ned": _vec3(100 + T, 0, -80 - T),
            "airspeed": 20 + T,
            "tether_force": 1e3 + T,
            "tether_force_b": 9e2 + T,
            "reel_speed": 2 + 0 * T,
            "tether.nodes_ned": np.zeros((T.size, 5, 3)),
        }
    )
    fig = _groundkite._figure(T, out, ALL, "kitepower")
    check_labels(fig)
    cax = _check_controls(fig)
    assert "depower" in cax.lines[0].get_label()
    assert any(a.get_ylabel() == "reel-out speed (m/s)" for a in fig.axes)


def test_descent_simulation_figure():
    out = {"altitude": 1000 - 10 * T, "sink_rate": 10 + 0 * T, "drag_area": 1 + 0 * T}
    fig = _descent._figure(T, out, ALL, "drop")
    check_labels(fig)
    assert fig.axes[0].lines[0].get_ydata()[0] == 1000


def test_planar_history_figure():
    system = types.SimpleNamespace(time_scale=lambda: 0.02, is_dimensional=True)
    outs = {
        "tau": T,
        "alpha_plus_beta": 0.1 * np.cos(T),
        "alpha": 0.1 + 0 * T,
        "beta": 0 * T,
    }
    fig = _planar._history_figure(
        system, types.SimpleNamespace(path="/x/seed.toml"), outs, 0.1 * np.cos(T)
    )
    check_labels(fig)
    assert "eqs" not in fig.axes[1].get_ylabel()


# ------------------------------------------------------------------------------------
# Monte Carlo and sensitivity figures
# ------------------------------------------------------------------------------------


def _mc_result(n=400):
    design = sample_design([Variable("mass", Uniform(20.0, 30.0))], n, 3)
    rng = np.random.default_rng(0)
    q = {
        "landing_x_N": 50 + 30 * rng.standard_normal(n),
        "landing_y_E": -20 + 10 * rng.standard_normal(n),
        "time_of_flight": 100 + rng.standard_normal(n),
        "descent_rate_mean": 6 + 0.1 * rng.standard_normal(n),
    }
    ok = np.ones(n, bool)
    return MonteCarloResult(
        design, ok, ok, q, 100 + 0 * q["landing_x_N"], (0.0, 0.0), True
    )


def test_footprint_figure_wind_arrow_and_cep():
    res = _mc_result()
    summary = summarise_montecarlo(res)
    wind = ConstantWind(5.0, 270.0)  # from the west: blows towards the east
    arrows = [(10.0, *map(float, np.asarray(wind.velocity(10.0))[:2]))]
    fig = footprint_figure(res, summary, arrows)
    check_labels(fig)
    ax = fig.axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("east (m)", "north (m)")
    (arrow,) = [c for c in ax.texts if getattr(c, "arrow_patch", None) is not None]
    dx, dy = arrow.xyann  # tail offset from the head, points: the tail is upwind
    assert dx < 0 and abs(dy) < 1e-9
    assert any("5.0 m/s from 270 deg" in c.get_text() for c in ax.texts)
    cep = [ln for ln in ax.lines if ln.get_label().startswith("CEP")]
    (cep,) = cep
    P = np.stack([res.quantities["landing_x_N"], res.quantities["landing_y_E"]], 1)
    r = np.median(np.hypot(*(P - P.mean(0)).T))
    x, y = cep.get_data()
    np.testing.assert_allclose(np.hypot(x - P[:, 1].mean(), y - P[:, 0].mean()), r)
    inside = np.hypot(*(P - P.mean(0)).T) <= r + 1e-9
    assert inside.mean() == pytest.approx(0.5, abs=0.01)


def test_histograms_figure_units():
    fig = histograms_figure(_mc_result())
    check_labels(fig)
    assert {"time of flight (s)", "mean descent rate (m/s)"} <= {
        a.get_xlabel() for a in fig.axes
    }


CFG = types.SimpleNamespace(
    names=["mass", "CdS"],
    lows=[20.0, 0.5],
    highs=[30.0, 1.0],
    quantities=["time_of_flight", "descent_rate_mean"],
)


def test_tornado_figure_units():
    tor = {
        "nominal": {"time_of_flight": 100.0, "descent_rate_mean": 6.0},
        "at_low": {
            "time_of_flight": {"mass": 105.0, "CdS": 90.0},
            "descent_rate_mean": {"mass": 5.5, "CdS": 7.0},
        },
        "at_high": {
            "time_of_flight": {"mass": 96.0, "CdS": 108.0},
            "descent_rate_mean": {"mass": 6.4, "CdS": None},
        },
    }
    local = {
        "scaled_by_half_range": {
            "time_of_flight": {"mass": -4.5, "CdS": 9.0},
            "descent_rate_mean": {"mass": 0.45, "CdS": -0.5},
        }
    }
    fig = tornado_figure(CFG, tor, local)
    check_labels(fig)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "time of flight (s)"
    assert ax.get_yticklabels()[0].get_text() == "CdS\n[0.5, 1]"  # the largest swing


def test_sobol_intervals_inside_the_axis():
    sob = {
        "rows_used": 64,
        "runs": 256,
        "indices": {
            "time_of_flight": {
                "mass": dict(S1=0.95, S1_conf=0.3, ST=1.02, ST_conf=0.25),
                "CdS": dict(S1=0.01, S1_conf=0.08, ST=0.02, ST_conf=0.04),
            },
            "descent_rate_mean": {
                "mass": dict(S1=0.4, S1_conf=0.1, ST=0.5, ST_conf=0.1),
                "CdS": dict(S1=0.5, S1_conf=0.1, ST=None, ST_conf=None),
            },
        },
    }
    fig = sobol_figure(CFG, sob)
    check_labels(fig)
    for ax, q in zip(fig.axes, CFG.quantities, strict=True):
        lo, hi = ax.get_ylim()
        for n in CFG.names:
            e = sob["indices"][q][n]
            for k in ("S1", "ST"):
                if e[k] is not None:
                    assert lo < e[k] - e[k + "_conf"] and e[k] + e[k + "_conf"] < hi
        assert lo < 0 and hi > 1
    assert fig.axes[0].get_ylim()[1] > 1.27
