"""Descent fits that say what they do not know: phase changes in data gaps, event
changes that follow the fitted model, landings whose horizontal position only a fixed
wind sets, the fixed parameters a spread leaves out, phases too short to determine a
parameter, feet read as metres, a landing far from the log's, a main deployment
altitude above apogee.

Expectations come from the data and the physics: the samples either side of a gap,
the uniform distribution over it, a dense simulation's crossing of the deployment
altitude (not the trigger clock the code reads), free fall `g t^2 / 2` and the exact
fall under quadratic drag, the 0.3048 m foot, the sink rate `sqrt(2 m g / (rho C_D S))`.
"""

import math
import pathlib
from types import SimpleNamespace

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.identify._descent_checks import descent_checks
from kitejax.logs._channel_map import channel_map_from_text, read_csv_text

ROOT = pathlib.Path(__file__).resolve().parents[2]
DROP = ROOT / "data" / "virtual" / "descent_drop"
G = 9.80665
FT = 0.3048


# -- the bundled virtual descent (truth: main opens at 400 m) --------------------------


def _drop_text(cut=None, scale=1.0, state_at=None):
    """The virtual log's CSV text: rows with `cut[0] < t < cut[1]` removed, heights
    (baro, GNSS down) times `scale`, a `state` column (drogue/main at `state_at`)."""
    lines = (DROP / "log.csv").read_text().splitlines()
    head, rows = lines[0], lines[1:]
    out = []
    for r in rows:
        f = r.split(",")
        t = float(f[0])
        if cut is not None and cut[0] < t < cut[1]:
            continue
        for i in (3, 7):  # gnss_pos_D, baro
            if f[i] != "nan":
                f[i] = repr(float(f[i]) * scale)
        if state_at is not None:
            f.append("drogue" if t < state_at else "main")
        out.append(",".join(f))
    head += ",state" if state_at is not None else ""
    return "\n".join([head] + out) + "\n"


def _drop_log(cut=None, scale=1.0, state_at=None):
    text = (DROP / "map.toml").read_text()
    if state_at is not None:
        text = text.replace("[time]", '[phases]\ncolumn = "state"\n\n[time]')
    cmap = channel_map_from_text(text)
    return read_csv_text(_drop_text(cut, scale, state_at), "log.csv", cmap)


def _truth():
    case = kj.load_descent_case(DROP / "system.toml")
    return case.system, np.asarray(case.y0)


def _design():
    return kj.load_descent_case(DROP / "design.toml").system


@pytest.fixture(scope="module")
def true_crossing():
    """The truth's crossing of its 400 m deployment altitude, from a dense simulation's
    altitude (linear interpolation between 1 ms saves)."""
    system, y0 = _truth()
    ts = jnp.linspace(40.0, 50.0, 10001)
    tr = kj.simulate(system, y0, 0.0, 50.0, ts=ts, stop_at_ground=False)
    h = np.asarray(tr.outputs(system)["altitude"])
    i = int(np.flatnonzero(h < 400.0)[0])
    t = np.asarray(ts)
    return float(t[i - 1] + (h[i - 1] - 400.0) / (h[i - 1] - h[i]) * (t[i] - t[i - 1]))


def _as_fitted(system, y0):
    """What a fit that found `system` would hand back (enough for the descent code)."""
    return SimpleNamespace(system=system, y0s=[np.asarray(y0)], names=[], values=[],
                           uncertainty=None, value=lambda n: float(
                               system.get_parameters([n])[0]))  # fmt: skip


def _refit_nothing(system, record):
    """A refit stand-in that returns the system it is given at the record's start."""
    return _as_fitted(system, record.y0)


def _baro_crossing(log, at):
    ch = log["baro"]
    t, h = ch.t, ch.values[:, 0]
    i = int(np.flatnonzero(h < at)[0])
    return float(t[i - 1] + (h[i - 1] - at) / (h[i - 1] - h[i]) * (t[i] - t[i - 1]))


def test_altitude_trigger_follows_the_fitted_model(true_crossing):
    """The record starts at the log's crossing of the design's 380 m; once the fitted
    model opens the main at 400 m, the change time and the samples left out are the
    model's crossing, not the log's crossing of the start value."""
    log = _drop_log()
    system, rec, info = kj.descent_record(_design(), log)
    t380 = _baro_crossing(log, 380.0)
    assert info["changes"]["main"] == pytest.approx(t380, abs=1e-9)
    assert t380 - true_crossing > 0.5  # far enough apart to tell which one is used
    truth, y0 = _truth()
    result, rec, info = kj.follow_fitted_changes(
        _as_fitted(truth, y0), rec, info, _refit_nothing
    )
    assert info["refits"] == 1 and info["unsettled"] == []
    assert info["changes"]["main"] == pytest.approx(true_crossing, abs=0.01)
    ch = rec.log["baro"]
    t = ch.t
    gone = np.isnan(ch.values[:, 0])
    window = (t >= true_crossing) & (t < true_crossing + 4.0)
    assert np.array_equal(gone, window)
    assert gone.sum() == pytest.approx(80, abs=1)  # 4 s of 20 Hz barometer
    assert info["change_source"]["main"] == "fitted model"


def test_summary_without_the_refit_reports_the_fitted_change(true_crossing):
    """A summary of a record that still follows the log's crossing of 380 m: its
    change_s is the fitted model's crossing, and a warning says that the samples
    left out do not follow it yet."""
    log = _drop_log()
    _, rec, info = kj.descent_record(_design(), log)
    truth, y0 = _truth()
    summary = kj.descent_summary(_as_fitted(truth, y0), rec, info, samples=4)
    assert summary["phases"]["main"]["change_s"] == pytest.approx(true_crossing, abs=0.01)
    t380 = _baro_crossing(log, 380.0)
    msg = f"but the samples left out follow the record's {t380:.2f} s"
    assert any(msg in w for w in summary["warnings"]), summary["warnings"]


def test_altitude_trigger_in_a_data_gap_is_said(true_crossing):
    """All rows from 44 s to 49 s gone (the main opens at 45.5 s): the log's crossing
    is interpolated across the gap (not its first sample after it), the model places
    the change inside the gap, and the warning gives the gap."""
    log = _drop_log(cut=(44.0, 49.0))
    truth, y0 = _truth()
    system, rec, info = kj.descent_record(truth, log)
    ch = log["baro"]
    before, after = np.flatnonzero(ch.t <= 44.0)[-1], np.flatnonzero(ch.t >= 49.0)[0]
    h0, h1 = ch.values[before, 0], ch.values[after, 0]
    expect = 44.0 + (h0 - 400.0) / (h0 - h1) * 5.0
    assert info["changes"]["main"] == pytest.approx(expect, abs=1e-9)
    assert info["changes"]["main"] < 49.0
    result, rec, info = kj.follow_fitted_changes(
        _as_fitted(truth, y0), rec, info, _refit_nothing
    )
    assert info["changes"]["main"] == pytest.approx(true_crossing, abs=0.01)
    g = info["gaps"]["main"]
    assert (g["start_s"], g["end_s"], g["length_s"]) == pytest.approx((44.0, 49.0, 5.0))
    checks = descent_checks(result, info, None)
    msg = [w for w in checks["warnings"] if "data gap 44.00-49.00 s (5.00 s)" in w]
    assert msg and "phase 'main'" in msg[0], checks
    assert not checks["misfit"]


def _log_phase_system(wind_speed=5.0):
    phases = [
        kj.DescentPhase("drogue", 0.8, "time", at=-100.0, t_fill=1.0),
        kj.DescentPhase("main", 12.0, "log", t_fill=3.0, exclude=4.0),
    ]
    return kj.PointMassDescent(
        25.0,
        phases,
        atmosphere=kj.ISA(h_ground_msl=600.0),
        wind=kj.ConstantWind(wind_speed, 240.0),
    )


def test_log_trigger_in_a_data_gap_goes_to_its_middle(true_crossing):
    """The phase column first shows `main` after a 44-49 s gap: the change is not
    taken at 49 s but at the gap's middle with the uniform std 5 / sqrt(12) s, and
    the samples up to 49 s + exclude are left out; without the gap, the first row."""
    at = true_crossing
    log = _drop_log(state_at=at)
    _, _, info = kj.descent_record(_log_phase_system(), log)
    assert info["changes"]["main"] == pytest.approx(math.ceil(at / 0.05) * 0.05)
    assert info["gaps"] == {}
    log = _drop_log(cut=(44.0, 49.0), state_at=at)
    system, rec, info = kj.descent_record(_log_phase_system(), log)
    assert info["changes"]["main"] == pytest.approx(46.5)
    assert float(system.phases[1].at) == pytest.approx(46.5)
    g = info["gaps"]["main"]
    assert g["label_s"] == pytest.approx(49.0)
    assert g["change_std_s"] == pytest.approx(5.0 / math.sqrt(12.0))
    assert info["windows"]["main"] == pytest.approx((44.0, 53.0))
    ch = rec.log["baro"]
    assert np.all(np.isnan(ch.values[(ch.t >= 49.0) & (ch.t < 53.0)]))
    assert np.all(np.isfinite(ch.values[(ch.t >= 53.0) & (ch.t < 60.0)]))
    checks = descent_checks(_as_fitted(system, rec.y0), info, None)
    assert any("gap's middle, 46.50 +- 1.44 s" in w for w in checks["warnings"])
    assert any("free main.time" in w for w in checks["warnings"])


def _baro_result(system, rec, cov=1e-4):
    """A fit result with the main's drag area as the one uncertain parameter."""
    return SimpleNamespace(
        system=system,
        names=["main.CdS"],
        values=np.array([float(system.phases[1].CdS)]),
        y0s=[np.asarray(rec.y0)],
        uncertainty=SimpleNamespace(covariance_coloured=[[cov]], covariance=[[cov]]),
    )


def test_fixed_zero_wind_landing_is_not_determined_and_fixed_are_listed():
    """A barometer-only record with the wind fixed at zero: the landing's horizontal
    position is 'not determined (wind fixed at 0 m/s ...)', never '0 +- 0'; the
    spread lists what it leaves out (hand-written: everything but main.CdS, less the
    drogue that opened long before the start); with GNSS fitted it is determined."""
    log = _drop_log(state_at=45.5)
    system, rec, info = kj.descent_record(_log_phase_system(0.0), log, channels=["baro"])
    res = kj.landing_from_fit(_baro_result(system, rec), rec, samples=32)
    assert res["horizontal"]["determined"] is False
    assert res["horizontal"]["reason"].startswith("not determined (wind fixed at 0 m/s")
    assert res["std"]["north"] is None and res["std"]["east"] is None
    line, spread = kj.landing_lines(res)
    assert "horizontal position not determined (wind fixed at 0 m/s" in line
    assert "+- 0 m" not in line and "north" not in line
    expect = ["mass", "drogue.CdS", "main.t_fill", "main.time", "h_ground_msl",
              "T0", "p0", "lapse", "wind.speed", "wind.direction_deg", "g",
              "y0[0] (x_N)", "y0[1] (y_E)", "y0[2] (z_D)", "y0[3] (v_N)",
              "y0[4] (v_E)", "y0[5] (v_D)"]  # fmt: skip
    assert res["fixed"] == expect
    assert spread == "landing spread: fixed, so not in it: " + ", ".join(expect)
    _, rec2, _ = kj.descent_record(_log_phase_system(0.0), log)
    res2 = kj.landing_from_fit(_baro_result(system, rec2), rec2, samples=32)
    assert res2["horizontal"]["determined"] is True
    assert res2["std"]["north"] is not None and "north" in kj.landing_lines(res2)[0]


def test_gap_uncertainty_enters_the_landing_spread():
    """A `log` change placed in a 5 s gap, its time not free: the landing spread draws
    it (std 5 / sqrt(12) s). Opening the main `d` s later keeps the drogue's faster
    sink `v_d` for `d` s, covering `d v_d` that the main would have taken `d v_d / v_m`
    s over: the landing comes `d (v_d / v_m - 1)` s earlier, the expected spread of the
    landing time (the drag area held nearly exact)."""
    log = _drop_log(cut=(44.0, 49.0), state_at=45.5)
    system, rec, info = kj.descent_record(_log_phase_system(0.0), log, channels=["baro"])
    sd = info["gaps"]["main"]["change_std_s"]
    res = kj.landing_from_fit(_baro_result(system, rec, 1e-12), rec, samples=200,
                              extra_sigma={"main.time": sd})  # fmt: skip
    isa = kj.ISA(h_ground_msl=600.0)
    v_d = float(kj.terminal_velocity(25.0, G, float(isa.density(400.0)), 0.8))
    v_m = float(kj.terminal_velocity(25.0, G, float(isa.density(200.0)), 12.0))
    assert res["std"]["t"] == pytest.approx(sd * (v_d / v_m - 1), rel=0.2)
    assert "main.time" not in res["fixed"]


# -- short phases ---------------------------------------------------------------------


def _fake_fit(system, names, std, corr=None):
    n = len(names)
    corr = np.eye(n) if corr is None else np.asarray(corr)
    u = SimpleNamespace(names=list(names), std=np.asarray(std),
                        std_coloured=np.asarray(std), correlation=corr)  # fmt: skip
    return SimpleNamespace(
        system=system,
        names=list(names),
        uncertainty=u,
        value=lambda k: float(system.get_parameters([k])[0]),
    )


def test_short_phase_flags_a_fill_time_it_cannot_determine():
    """The main fitted over 6 s after its 4 s exclusion window with its 3 s fill time
    free: 2 fill times, the opening inside the window, the drag area and the fill time
    correlated at 0.99 and the fill time +- 2.4 s: each said. The same parameters with
    the whole main phase and small errors: nothing said."""
    log = _drop_log()
    truth, _ = _truth()
    system, rec, info = kj.descent_record(truth, log, t1=45.5 + 4.0 + 6.0)
    names = ["main.CdS", "main.t_fill"]
    fake = _fake_fit(system, names, [1.0, 2.4], [[1, 0.99], [0.99, 1]])
    w = descent_checks(fake, info, None)["warnings"]
    assert any("does not determine main.t_fill: 3 +- 2.4 (80 %)" in x for x in w), w
    assert any("only 2.0 fill times long" in x and "too short" in x for x in w)
    assert any("lies inside the 4 s exclusion window" in x for x in w)
    assert any("correlate at +0.990" in x for x in w)
    assert not any("main.CdS:" in x for x in w)  # 1.0 of 12 is 8 %
    system, rec, info = kj.descent_record(truth, log)
    fake = _fake_fit(system, ["main.CdS"], [0.05])
    assert descent_checks(fake, info, None)["warnings"] == []


# -- units and plausibility -----------------------------------------------------------


def test_feet_as_metres_in_the_virtual_log():
    """Heights in feet declared as metres (x 1/0.3048), the phases from the log's state
    column: every phase sinks about 3.28x faster than its stated drag area allows
    (less the thinner ISA air at the 3.28x heights: within 20 %), flagged with the
    unit; a fit that matches it with drag areas near 1/3.28^2 of the stated ones is a
    misfit."""
    system = _log_phase_system()
    with pytest.warns(kj.LogWarning, match="times the integral of velocity"):
        log = _drop_log(scale=1.0 / FT, state_at=45.5)  # the log's own check
    _, _, info = kj.descent_record(system, log)
    plaus = info["plausibility"]
    for name in ("drogue", "main"):
        assert plaus["phases"][name]["ratio"] == pytest.approx(1 / FT, rel=0.2)
    assert sum("feet declared as metres" in w for w in plaus["warnings"]) == 2
    fitted = eqx.tree_at(
        lambda s: (s.phases[0].CdS, s.phases[1].CdS), system,
        (jnp.asarray(0.8 * FT**2), jnp.asarray(12.0 * FT**2)),
    )  # fmt: skip
    checks = descent_checks(_fake_fit(fitted, [], []), info, None)
    assert len(checks["misfit"]) == 2
    assert all("feet declared as metres" in m for m in checks["misfit"])
    # the same log in metres: nothing
    _, _, info = kj.descent_record(system, _drop_log(state_at=45.5))
    assert info["plausibility"]["warnings"] == []
    assert descent_checks(_fake_fit(system, [], []), info, None)["misfit"] == []


def _apogee_csv(scale=1.0, offset=0.0, v_t=25.0, landed=True):
    """A climb to 1000 m at 10 s, then the exact fall from rest under quadratic drag
    (`v_t^2 / g ln cosh(g t / v_t)`), then 6 m/s below 300 m, to the ground."""
    t = np.arange(0.0, 140.0, 0.1)
    s = t - 10.0
    fall = v_t**2 / G * np.log(np.cosh(G * np.clip(s, 0, None) / v_t))
    h = np.where(s < 0, 1000.0 - 4.0 * s**2, 1000.0 - fall)
    below = h < 300.0
    t_main = float(t[np.flatnonzero(below)[0]]) if below.any() else math.inf
    h = np.where(t > t_main, 300.0 - 6.0 * (t - t_main), h).clip(0.0, None)
    state = np.where(s < 0, "coast", np.where(t < t_main, "drogue", "main"))
    if landed:
        state = np.where(h <= 0, "landed", state)
    h = h * scale + offset
    rows = [f"{a:.2f},{b:.3f},{c}" for a, b, c in zip(t, h, state, strict=True)]
    return "time,altitude,state\n" + "\n".join(rows) + "\n"


def _apogee_log(**kw):
    cmap = channel_map_from_text(kj.altimeter_map_text(phase_column="state"))
    return read_csv_text(_apogee_csv(**kw), "apogee.csv", cmap)


def _apogee_system(main_at=300.0):
    """Drag areas `2 m g / (rho v_t^2)` that sink at 25 m/s and 6 m/s."""
    phases = [
        kj.DescentPhase("drogue", 2 * 16.91 * G / (1.225 * 25.0**2), "apogee",
                        at=0.0, t_fill=0.5, exclude=1.0),
        kj.DescentPhase("main", 2 * 16.91 * G / (1.225 * 6.0**2), "altitude",
                        at=main_at, t_fill=1.0, exclude=2.0),
    ]  # fmt: skip
    return kj.PointMassDescent(16.91, phases)


def test_free_fall_is_the_judge_of_the_altitude_unit():
    """An exact fall under drag is never faster than free fall; the same log in feet
    read as metres is (3.28 x the drop of a fall that starts near free fall)."""
    _, _, info = kj.descent_record(_apogee_system(), _apogee_log())
    assert info["plausibility"]["free_fall"] is None
    assert info["plausibility"]["warnings"] == []
    with pytest.warns(kj.LogWarning, match="unit 'ft'"):  # the log's own check
        log = _apogee_log(scale=1 / FT)
    _, _, info = kj.descent_record(_apogee_system(300.0 / FT), log)
    ff = info["plausibility"]["free_fall"]
    assert ff is not None and ff["drop"] > ff["free_fall"]
    assert ff["t_apogee"] == pytest.approx(10.0, abs=0.05)
    # the worst point: 1 s after apogee at most 4.9 m of free fall, 3.28x the fall
    assert any("faster than free fall" in m and "feet declared as metres" in m
               for m in info["plausibility"]["misfit"])  # fmt: skip


def _landing(t, std=1.0):
    return dict(nominal=dict(t=t), std=dict(t=std))


def test_landing_far_past_the_logs_end_is_a_misfit():
    """The log reaches the ground (first sample below 5 m); a model landing 230 s
    later is a misfit, one 2 s later is not. A log whose altitude is above sea level
    ends steady far above ground: said."""
    log = _apogee_log()
    system, rec, info = kj.descent_record(_apogee_system(), log)
    t_log = info["plausibility"]["landing"]["t"]
    h = log["altitude"].values[:, 0]
    assert t_log == pytest.approx(float(log["altitude"].t[np.flatnonzero(
        (log["altitude"].t > 10) & (h < 5.0))[0]]))  # fmt: skip
    fake = _fake_fit(system, [], [])
    assert descent_checks(fake, info, _landing(t_log + 2.0))["misfit"] == []
    m = descent_checks(fake, info, _landing(t_log + 230.0))["misfit"]
    assert len(m) == 1 and "230 s after the log's end of descent" in m[0]
    assert "its first sample below 5 m" in m[0]
    with pytest.warns(kj.LogWarning, match="above MSL"):  # the log's own check
        log = _apogee_log(offset=1394.0)
    system, rec, info = kj.descent_record(_apogee_system(1694.0), log)
    assert info["plausibility"]["landing"]["how"] == "its 'landed' state"
    assert any("ends steady at 1394 m above ground" in w
               for w in info["plausibility"]["warnings"])  # fmt: skip


def test_main_deployment_above_apogee_names_the_main_and_the_apogee():
    with pytest.raises(ValueError) as e:
        kj.descent_record(_apogee_system(5000.0), _apogee_log())
    msg = str(e.value)
    assert msg.startswith("phase 'main': deployment altitude 5000 m is at or above")
    assert "apogee (1000 m above ground at 10 s)" in msg and "drogue" not in msg


def test_log_plausibility_takes_the_stated_drag_areas():
    """The ratio is the log's sink rate to the stated area's (checked by hand for the
    drogue of the exact-fall log: 25 m/s against sqrt(2 m g / (rho C_D S)))."""
    system = _apogee_system()
    _, _, info = kj.descent_record(system, _apogee_log())
    r = info["plausibility"]["phases"]["drogue"]
    rho = 1.225
    v = math.sqrt(2 * 16.91 * G / (rho * float(system.phases[0].CdS)))
    assert r["sink_stated"] == pytest.approx(v, rel=1e-6)
    assert r["sink_log"] == pytest.approx(25.0, rel=0.01)


# -- slow: real fits -----------------------------------------------------------------


@pytest.mark.slow
def test_short_main_with_a_free_fill_time_is_flagged_in_a_real_fit():
    """The virtual main fitted over 6 s after its exclusion window with its drag area
    and fill time free (barometer only): the fit itself cannot separate them, and the
    descent checks say so."""
    log = _drop_log()
    truth, _ = _truth()
    system, rec, info = kj.descent_record(truth, log, t1=55.5, channels=["baro"])
    result = kj.fit(system, rec, ["main.CdS", "main.t_fill", "y0[2]"], max_steps=30,
                    outer_iterations=2)  # fmt: skip
    w = descent_checks(result, info, None)["warnings"]
    assert any("phase 'main'" in x and "main.t_fill" in x for x in w), w


@pytest.mark.slow
def test_free_change_time_in_a_gap_is_placed_by_the_data(true_crossing):
    """The virtual main's `log` change inside a 44-49 s gap with main.time free: the
    data after the gap place it at the true crossing (45.5 s, not the gap's end nor
    its middle), and the drag area is the truth's, both within 3 standard errors."""
    log = _drop_log(cut=(44.0, 49.0), state_at=true_crossing)
    system, rec, info = kj.descent_record(_log_phase_system(), log)
    free = ["drogue.CdS", "main.CdS", "main.time", "y0[0]", "y0[1]", "y0[2]"]
    result = kj.fit(system, rec, free, max_steps=40, outer_iterations=2)
    result, rec, info = kj.follow_fitted_changes(
        result, rec, info, lambda s, r: kj.fit(s, r, free)
    )
    std = dict(zip(result.names, result.uncertainty.std_coloured, strict=True))
    t = result.value("main.time")
    # the time the model opens the main: its trigger (the truth's crossing) is where
    # the true smoothstep starts too
    assert abs(t - true_crossing) < 3 * std["main.time"] + 0.05, (t, std)
    assert abs(result.value("main.CdS") - 12.0) < 3 * std["main.CdS"]
    assert info["changes"]["main"] == pytest.approx(t)
    w = descent_checks(result, info, None)["warnings"]
    assert any("main.time is free and fitted at" in x for x in w), w
