"""Descent fit records from altimeter logs: phase times from a log's phase column,
from events, exclusion windows, bad input; the Prometheus drag areas (slow)."""

import math

import numpy as np
import pytest

import kitejax as kj
from kitejax.logs._channel_map import channel_map_from_text, read_csv_text

M, G = 16.91, 9.80665


def _csv(states=("coast", "drogue", "main", "landed")):
    """A synthetic altimeter log: climb to 1000 m at t = 10 s, 25 m/s to 300 m, 6 m/s to
    the ground; a state column naming the phases."""
    t = np.arange(0.0, 100.0, 0.5)
    h = np.where(t < 10, 1000 - 5 * (10 - t) ** 2, 1000 - 25 * (t - 10))
    t_main = 10 + 700 / 25
    h = np.where(t > t_main, 300 - 6 * (t - t_main), h).clip(0, None)
    names = np.where(t < 10, states[0], np.where(t < t_main, states[1], states[2]))
    names = np.where(h <= 0, states[3], names)
    rows = [f"{a:.2f},{b:.3f},{c}" for a, b, c in zip(t, h, names, strict=True)]
    return "time,altitude,state\n" + "\n".join(rows) + "\n", t_main


def _log(states=("coast", "drogue", "main", "landed")):
    text, t_main = _csv(states)
    cmap = channel_map_from_text(kj.altimeter_map_text(phase_column="state"))
    return read_csv_text(text, "synthetic.csv", cmap), t_main


def _system(trigger="log", **kw):
    ex = kw.pop("exclude", (2.0, 2.0))
    if trigger == "log":
        ph = [
            kj.DescentPhase("drogue", 0.5, "log", t_fill=1.0, exclude=ex[0]),
            kj.DescentPhase("main", 7.5, "log", t_fill=2.0, exclude=ex[1]),
        ]
    else:
        ph = [
            kj.DescentPhase("drogue", 0.5, "apogee", at=0.0, t_fill=1.0, exclude=ex[0]),
            kj.DescentPhase("main", 7.5, "altitude", at=300.0, t_fill=2.0, exclude=ex[1]),
        ]
    return kj.PointMassDescent(M, ph, atmosphere=kj.ISA(h_ground_msl=1394.0), **kw)


def test_phases_from_the_log_column_exclusion_windows_and_start():
    log, t_main = _log()
    assert [lab for lab, _ in log.meta["phases"]] == ["coast", "drogue", "main", "landed"]
    system, rec, info = kj.descent_record(_system("log"), log)
    assert info["changes"] == {"drogue": 10.0, "main": pytest.approx(t_main, abs=0.5)}
    assert float(system.phases[1].at) == info["changes"]["main"]
    assert rec.t0 == 12.0  # after the drogue's 2 s exclusion window
    # the end: "landed" (88 s) or, earlier, the first sample below 5 m (87.5 s: 3 m)
    assert log.meta["phases"][3] == ["landed", 88.0] and rec.t1 == 87.5
    ch = rec.log["altitude"]
    gap = (ch.t >= info["changes"]["main"]) & (ch.t < info["changes"]["main"] + 2.0)
    assert gap.sum() == 4 and np.all(np.isnan(ch.values[gap]))
    assert info["excluded"]["altitude"] == 4
    np.testing.assert_allclose(np.asarray(rec.y0)[[2, 5]], [-950.0, 25.0], atol=1e-6)


def test_phases_from_events_apogee_and_deployment_altitude():
    log, t_main = _log()
    system, rec, info = kj.descent_record(_system("events"), log)
    assert info["changes"]["drogue"] == pytest.approx(10.0)
    assert info["changes"]["main"] == pytest.approx(t_main, abs=0.5)
    # the start: 2 s after apogee, the main's clock closed
    y0 = np.asarray(rec.y0)
    assert system.state_names()[6:] == ("[apogee] clock (s)", "[main] clock (s)")
    np.testing.assert_allclose(y0[6:], [2.0, 0.0], atol=1e-9)


def test_log_whose_phase_column_lacks_a_named_phase():
    log, _ = _log(states=("coast", "drogue", "drogue", "landed"))
    with pytest.raises(
        ValueError,
        match=r"phases \['coast', 'drogue', 'landed'\], "
        r"not \['main'\]",
    ):
        kj.descent_record(_system("log"), log)


def test_phase_without_samples_after_its_exclusion_window():
    log, _ = _log()
    with pytest.raises(ValueError, match="phase 'main' has no samples left"):
        kj.descent_record(_system("log", exclude=(2.0, 80.0)), log)


def test_log_phases_need_a_phase_column():
    text, _ = _csv()
    log = read_csv_text(
        text, "synthetic.csv", channel_map_from_text(kj.altimeter_map_text())
    )
    with pytest.raises(ValueError, match=r"add \[phases\] column"):
        kj.descent_record(_system("log"), log)


def _landing_system(wind):
    """One structure for both landing tests (one compiled ensemble)."""
    ph = [kj.DescentPhase("main", 8.0, "time", at=-100.0, t_fill=1.0)]
    return kj.PointMassDescent(
        M, ph, atmosphere=kj.ConstantDensity(1.1), wind=kj.ConstantWind(wind, 270.0)
    )


def test_predict_landing_nominal_matches_a_plain_simulation():
    """No uncertain parameters: every member is the nominal descent; with a drag area
    spread the landing time spreads as the sink rate (t ~ 1/sqrt(CdS) at fixed
    height: a 2 % std in CdS gives about 1 % in the main phase's duration)."""
    system = _landing_system(0.0)
    y0 = system.initial_state([0, 0, -300.0], velocity_ned=[0, 0, 6.0])
    vt = math.sqrt(2 * M * G / (1.1 * 8.0))
    res = kj.predict_landing(
        system, y0, 0.0, ["main.CdS"], [8.0], [[0.16**2]], samples=64, seed=1, t_max=200.0
    )
    # started near v_t: the landing time is close to 300 / v_t
    assert res["nominal"]["t"] == pytest.approx(300.0 / vt, rel=0.01)
    assert res["nominal"]["sink_rate"] == pytest.approx(vt, rel=1e-4)
    assert res["failed"] == 0
    assert res["std"]["t"] / res["nominal"]["t"] == pytest.approx(0.01, rel=0.3)


@pytest.mark.slow
# the GPS altitude is ~200 m off the barometric height at the start (fitted as a bias)
@pytest.mark.filterwarnings("ignore:record 0. the initial position")
# the point mass explains the barometric height, not the GPS track (see below)
@pytest.mark.filterwarnings("ignore:converged, but the model does not explain gps")
def test_prometheus_drogue_and_main_drag_areas(shared_data, tmp_path):
    """The bundled Prometheus fit (one CLI command). Bounds from the physics: the
    steady-descent drag area 2 m g / (rho v^2) with the ISA density above the
    1394 m pad and the sink rates of the data README (drogue 28.6 m/s at 3500-3000 m,
    25.7 m/s at 800-500 m; main 6.5 m/s at 400-200 m, 5.9 m/s at 150-50 m): the
    fitted value must lie between the smallest and largest of those, widened by 5 %
    for the sink rates' own +-0.3-0.5 m/s reading (their 95 % interval must overlap
    it too)."""
    import json

    from kitejax.cli._main import main

    csv = (
        shared_data
        / "rocketpy-prometheus-2022"
        / "2022-06-24-serial-6583-flight-0003-TeleMega.csv"
    )
    out = tmp_path / "fit"
    rc = main(
        [
            "fit",
            str(csv),
            "--system",
            "data/systems/prometheus_descent.toml",
            "--map",
            "data/systems/telemega_prometheus.map.toml",
            "--out",
            str(out),
            "--quiet",
            "--no-plot",
        ]
    )
    # Converged, but a misfit (exit 3): the GPS residuals are 16-18 times the map's
    # stated 2/2/4 m (the one-direction power-law wind and the GPS altitude's 6 %
    # scale against the ISA-converted barometric height), while the barometric
    # height is explained.
    assert rc == 3
    fj = json.loads((out / "fit.json").read_text())
    assert fj["status"] == "converged" and fj["verdict"] == "misfit"
    rows = fj["adequacy"]["channels"]
    assert all(r["explained"] for r in rows if r["channel"] == "height")
    assert not all(r["explained"] for r in rows if r["channel"] == "gps")
    isa = kj.ISA(h_ground_msl=1394.0)

    def cds(v, h):
        return 2 * M * G / (float(isa.density(h)) * v**2)

    bounds = {
        "drogue": sorted([cds(28.6, 3250.0), cds(25.7, 650.0)]),
        "main": sorted([cds(6.5, 300.0), cds(5.9, 100.0)]),
    }
    d = json.loads((out / "descent.json").read_text())
    for name, (lo, hi) in bounds.items():
        row = d["phases"][name]
        assert 0.95 * lo <= row["CdS"] <= 1.05 * hi, (name, row, lo, hi)
        assert row["std_coloured"] > row["std"]  # coloured residuals: wider
        assert row["CdS"] - 2 * row["std_coloured"] < 1.05 * hi
    land = d["landing"]
    assert land["nominal"]["t"] == pytest.approx(223.8, abs=3.0)  # height ~0 at 223.8 s


def test_telemega_phase_column(shared_data):
    """The TeleMega preset reads state_name as the log's phase column: the changes at
    the times of the data README (drogue 28.5 s, main 158.0 s)."""
    log = kj.telemega_log(
        shared_data
        / "rocketpy-prometheus-2022"
        / "2022-06-24-serial-6583-flight-0003-TeleMega.csv"
    )
    phases = dict((lab, t) for lab, t in log.meta["phases"])
    assert list(phases) == ["boost", "coast", "drogue", "main", "landed"]
    assert phases["drogue"] == pytest.approx(28.5, abs=0.1)
    assert phases["main"] == pytest.approx(158.0, abs=0.1)


@pytest.mark.slow
def test_cli_simulate_descent_file(tmp_path):
    """`kitejax simulate` of the bundled Prometheus file from apogee: it lands, with
    the main's steady sink rate at the ground (ISA at the pad)."""
    import json

    from kitejax.cli._main import main

    rc = main(
        [
            "simulate",
            "data/systems/prometheus_descent.toml",
            "--out",
            str(tmp_path),
            "--no-plot",
        ]
    )
    assert rc == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    rho = float(kj.ISA(h_ground_msl=1394.0).density(0.0))
    assert s["landed"]
    assert s["landing_sink_rate_m_s"] == pytest.approx(
        float(kj.terminal_velocity(M, G, rho, 5.78)), rel=1e-3
    )
    assert s["phase_changes_s"]["main"] == pytest.approx(158.0 + 1.0, abs=0.5)


def test_identifiability_notes_wind_and_unsteady_main():
    """Vertical-only channels with the wind free, and a main fitted over 2 s (it needs
    3 v_t / g + t_fill, about 4 s at v_t = 6.6 m/s, to become steady): both said."""
    from types import SimpleNamespace

    log, t_main = _log()
    system, rec, info = kj.descent_record(_system("log"), log, t1=t_main + 4.0)
    result = SimpleNamespace(
        system=system, names=["wind.speed", "main.CdS"], uncertainty=None
    )
    notes = kj.descent_report(result, info, rec)
    assert any("not identifiable" in n and "wind.speed" in n for n in notes)
    assert any(n.startswith("phase 'main': fitted over 2.0 s") for n in notes)
    assert not any(n.startswith("phase 'drogue'") for n in notes)
    # with the whole main phase, no such note
    system, rec, info = kj.descent_record(_system("log"), log)
    notes = kj.descent_report(
        SimpleNamespace(system=system, names=["main.CdS"], uncertainty=None), info, rec
    )
    assert not any(n.startswith("phase") for n in notes)
    assert any("do not depend on a steady wind" in n for n in notes)


def test_landing_spread_from_an_unfitted_wind():
    """A wind the fit did not free, given as an extra uncertainty: the landing point
    spreads by about the wind speed's std times the time aloft (drifting with it)."""
    from types import SimpleNamespace

    system = _landing_system(4.0)
    y0 = system.initial_state([0, 0, -300.0], velocity_ned=[0, 4.0, 6.0])
    result = SimpleNamespace(
        system=system,
        names=["main.CdS"],
        values=np.array([8.0]),
        y0s=[np.asarray(y0)],
        uncertainty=SimpleNamespace(covariance_coloured=[[1e-4]], covariance=[[1e-4]]),
    )
    rec = SimpleNamespace(t0=0.0)
    res = kj.landing_from_fit(result, rec, samples=64, extra_sigma={"wind.speed": 1.0})
    t = res["nominal"]["t"]
    assert res["nominal"]["east"] == pytest.approx(4.0 * t, rel=1e-3)
    assert res["std"]["east"] == pytest.approx(1.0 * t, rel=0.3)
    assert res["std"]["north"] < 1e-6


@pytest.mark.slow
def test_virtual_descent_recovery(repo_root, tmp_path):
    """The bundled virtual descent from its design values (one CLI command): both drag
    areas, the event-defined deployment altitude, the wind and the start position
    within 3 coloured-corrected standard errors of the truth."""
    import json

    from kitejax.cli._main import main

    folder = repo_root / "data" / "virtual" / "descent_drop"
    rc = main(
        [
            "fit",
            str(folder),
            "--system",
            str(folder / "design.toml"),
            "--out",
            str(tmp_path),
            "--quiet",
            "--no-plot",
        ]
    )
    assert rc == 0
    rec = json.loads((tmp_path / "recovery.json").read_text())
    z = {r["name"]: r["z"] for r in rec}
    assert {"drogue.CdS", "main.CdS", "main.altitude", "wind.speed"} <= set(z)
    assert len(z) == 8 and max(abs(v) for v in z.values()) < 3.0, rec
