"""`kitejax predict LOG --system FILE` without `--fit`: the system file's own values
simulated against a log, every channel judged against its stated noise (the fit's
adequacy criteria); a failed simulation says why, and a run out of steps on a stiff
thread says how many steps it needs."""

import json
import pathlib
import re

import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.analysis._simulate import failure_message
from kitejax.cli._main import main

ROOT = pathlib.Path(__file__).resolve().parents[2]
DROP = ROOT / "data/virtual/canopy_drop_60s"


def _run(capsys, argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def _edited(tmp_path, old, new):
    text = (DROP / "system.toml").read_text()
    assert old in text, old
    path = tmp_path / "edited.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_the_true_system_explains_its_own_record(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["predict", DROP, "--system", DROP / "system.toml", "--span", 0.0, 8.0]
    code, text, err = _run(capsys, argv + ["--out", out, "--no-plot"])
    assert code == 0, err
    assert "verdict: the prediction explains every channel" in text
    assert "system file's own values; initial state: system" in text
    doc = json.loads((out / "validation.json").read_text())
    assert doc["success"] and doc["failure"] is None
    assert doc["adequacy"]["misfit"] is False
    rows = {(r["channel"], r["component"]): r for r in doc["adequacy"]["channels"]}
    # the truth leaves residuals of the stated noise (the small drawn biases add a
    # little): RMS over the stated sigma near 1
    for comp in ("p", "q", "r"):
        assert 0.8 < rows[("gyro", comp)]["ratio"] < 1.4
    for comp in ("fx", "fy", "fz"):
        assert 0.8 < rows[("accel", comp)]["ratio"] < 1.4


def test_a_wrong_system_is_not_explained(tmp_path, capsys):
    # the payload 40 % heavier: faster sink, other trim
    path = _edited(tmp_path, "[payload]", "[payload]\n# heavier\n")
    text = path.read_text()
    m = re.search(r"\[payload\][^\[]*?\nmass = ([0-9.]+)", text, re.S)
    assert m, "payload mass"
    heavy = text[: m.start(1)] + f"{1.4 * float(m.group(1)):.3f}" + text[m.end(1) :]
    path.write_text(heavy)
    argv = ["predict", DROP, "--system", path, "--span", 0.0, 8.0]
    code, out, err = _run(capsys, argv + ["--out", tmp_path / "o", "--no-plot"])
    assert code == 0, err
    assert "NOT EXPLAINED" in out and "verdict: the model does not explain" in out


def test_a_failed_simulation_says_why(tmp_path, capsys):
    path = _edited(tmp_path, "[simulate]\n", "[simulate]\nmax_steps = 5\n")
    argv = ["predict", DROP, "--system", path, "--span", 0.0, 8.0]
    code, out, err = _run(capsys, argv + ["--out", tmp_path / "o", "--no-plot"])
    assert code == 1
    assert "SIMULATION FAILED" not in out
    assert "simulate failed at t = " in out and "max_steps_reached" in out
    assert "after 5 steps" in out
    assert "verdict: not judged: simulate failed" in out
    doc = json.loads((tmp_path / "o" / "validation.json").read_text())
    assert doc["success"] is False and "max_steps_reached" in doc["failure"]


def test_initial_fit_without_a_fit_is_bad_input(tmp_path, capsys):
    argv = ["predict", DROP, "--system", DROP / "system.toml", "--initial", "fit"]
    code, out, err = _run(capsys, argv + ["--out", tmp_path / "o"])
    assert code == 2
    assert err.strip().count("\n") == 0 and "--initial fit needs --fit" in err


# -------------------------------------------------- the step budget in the message
G = 9.80665


def _stiff_chain():
    L, EA, m_T0, N = 12.0, 5e4, 0.04, 6
    th = kj.LumpedThread(L, EA, m_T0, n_segments=N, free_b=True, tension_width=1e-3)
    system = kj.TetheredBodies(
        [], [kj.Link(th, kj.GroundPoint([0.0, 0.0, 0.0]), kj.FreeEnd())]
    )
    l0 = L / N
    T = m_T0 * G * (L - (np.arange(N) + 0.5) * l0)
    arc = np.cumsum(l0 * (1 + T / EA))
    ang = np.deg2rad(30.0)
    P = np.stack([arc * np.sin(ang), 0 * arc, arc * np.cos(ang)], 1)
    return system, jnp.concatenate([jnp.asarray(P).reshape(-1), jnp.zeros(3 * N)])


def test_out_of_steps_on_a_stiff_thread_says_how_many_it_needs():
    system, y0 = _stiff_chain()
    est = kj.explicit_steps_needed(system, 0.0, 1.0)
    with pytest.raises(kj.SimulationError, match="max_steps_reached") as info:
        kj.simulate(system, y0, 0.0, 1.0, max_steps=50, stop_at_ground=False)
    msg = str(info.value)
    assert f"about {est.steps:,} steps" in msg and "set max_steps to" in msg
    assert "imex_solver" in msg
    # the same words for a run with throw=False (what `predict` prints)
    traj = kj.simulate(system, y0, 0.0, 1.0, max_steps=50, stop_at_ground=False,
                       throw=False)  # fmt: skip
    assert f"about {est.steps:,} steps" in failure_message(traj, system, 0.0, 1.0)
    # an implicit solver's run is not held by the explicit stability bound
    assert est.message not in failure_message(
        traj, system, 0.0, 1.0, solver=kj.imex_solver()
    )


def test_failure_message_is_none_on_success():
    system, y0 = _stiff_chain()
    traj = kj.simulate(system, y0, 0.0, 0.01, max_steps=10_000, stop_at_ground=False)
    assert failure_message(traj, system, 0.0, 0.01) is None
