"""Logged controls: a channel map's `interpolation = "previous"` (zero-order hold)
makes a step in the log a step in the simulated input, at the sample where it was
logged; the default stays linear; bad values are errors naming the file and line."""

from pathlib import Path

import jax
import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import ConfigError
from kitejax.logs import controls_from_log
from kitejax.logs._channel_map import load_log

DT = 0.01  # 100 Hz
ROOT = Path(__file__).resolve().parents[2]


def _write(tmp_path, interp_line, rows=None):
    t = np.round(np.arange(0.0, 2.0 + DT / 2, DT), 10)
    sym = np.where(t >= 1.0 - 1e-9, 0.5, 0.0)  # a step logged at t = 1.00
    asym = np.where(t >= 1.5 - 1e-9, -0.2, 0.1)
    lines = ["time,sym,asym,alt"]
    for i, ti in enumerate(t):
        a = "nan" if rows is not None and i in rows else f"{asym[i]:.6g}"
        lines.append(f"{ti:.2f},{sym[i]:.6g},{a},{100.0 - ti:.6g}")
    (tmp_path / "log.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "map.toml").write_text(
        f"""[time]
column = "time"

[channels.baro]
kind = "altitude"
columns = ["alt"]
units = "m"

[channels.lines]
kind = "control"
columns = ["sym", "asym"]
units = "1"
{interp_line}
"""
    )
    return t, sym, asym


def _load(tmp_path):
    return load_log(tmp_path / "log.csv", tmp_path / "map.toml")


def _held(t_log, v_log, t):
    """Zero-order hold by hand: the last logged value at or before `t`."""
    i = np.searchsorted(t_log, t + 1e-12, side="right") - 1
    return v_log[np.clip(i, 0, len(v_log) - 1)]


def test_zero_order_hold_is_a_step_at_the_logged_sample(tmp_path):
    t_log, sym, asym = _write(tmp_path, 'interpolation = "previous"')
    ctl = controls_from_log(_load(tmp_path))
    assert ctl.interpolation == "previous"
    tq = np.array([0.5, 0.991, 0.995, 0.9999, 1.0, 1.004, 1.4999, 1.5, 1.7, 2.5])
    got = np.array([np.asarray(ctl(t)) for t in tq])
    np.testing.assert_array_equal(got[:, 0], _held(t_log, sym, tq))
    np.testing.assert_array_equal(got[:, 1], _held(t_log, asym, tq))
    # half a sample before the step the input is still the old value (a linear reading
    # would be half way up), and the step is a discontinuity the integrator stops on
    assert float(ctl(0.995)[0]) == 0.0 and float(ctl(1.0)[0]) == 0.5
    np.testing.assert_allclose(np.asarray(ctl.jump_times()), [1.0, 1.5], atol=1e-12)


def test_default_stays_linear(tmp_path):
    _write(tmp_path, "")
    ctl = controls_from_log(_load(tmp_path))
    assert ctl.interpolation == "linear"
    # the 10 ms ramp of a linear reading: half way up half a sample early
    np.testing.assert_allclose(float(ctl(0.995)[0]), 0.25, atol=1e-12)
    assert ctl.jump_times() is None


def test_explicit_linear_is_the_default(tmp_path):
    _write(tmp_path, 'interpolation = "linear"')
    ctl = controls_from_log(_load(tmp_path))
    np.testing.assert_allclose(float(ctl(0.995)[0]), 0.25, atol=1e-12)


def test_dropouts_hold_the_last_valid_value(tmp_path):
    t_log, _, asym = _write(tmp_path, 'interpolation = "previous"', rows={151, 152})
    ctl = controls_from_log(_load(tmp_path))
    # the step of asym at 1.50 fell into the dropout (1.51, 1.52 missing): the value
    # logged at 1.50 is held through it
    for t in (1.5, 1.512, 1.525, 1.6):
        assert float(ctl(t)[1]) == pytest.approx(-0.2, abs=0)
    assert float(ctl(1.49)[1]) == pytest.approx(0.1, abs=0)


def test_simulated_input_steps_at_the_logged_sample(tmp_path):
    """Through a simulation: the system's `delta` output at save times either side
    of the step, and the integrator's state continuous across it."""
    _write(tmp_path, 'interpolation = "previous"')
    ctl = controls_from_log(_load(tmp_path))
    system = kj.load_system(ROOT / "data/systems/canopy_payload.toml")
    y0 = kj.canopy_initial_state(
        [0.0, 0.0, -500.0], seed_angles=[0.0, 0.0, 0.0], v_body=[10.0, 0.0, 3.0]
    )
    ts = np.array([0.9, 0.99, 0.995, 0.999, 1.0, 1.001, 1.2])
    sol = kj.simulate(system, y0, 0.9, 1.2, ts=ts, controls=ctl,
                      jump_ts=ctl.jump_times())  # fmt: skip
    deltas = jax.vmap(lambda t, y: system.outputs(t, y, ctl)["delta"])(sol.ts, sol.ys)
    np.testing.assert_array_equal(np.asarray(deltas), [0, 0, 0, 0, 0.5, 0.5, 0.5])


def test_unknown_interpolation_names_file_and_line(tmp_path):
    _write(tmp_path, 'interpolation = "cubic"')
    with pytest.raises(ConfigError, match=r"map\.toml:\d+.*interpolation.*'cubic'"):
        _load(tmp_path)


def test_interpolation_on_a_measured_channel_is_an_error(tmp_path):
    _write(tmp_path, "")
    text = (tmp_path / "map.toml").read_text()
    text = text.replace('units = "m"\n', 'units = "m"\ninterpolation = "previous"\n', 1)
    (tmp_path / "map.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"map\.toml:\d+.*control channels"):
        _load(tmp_path)


def test_not_a_string_is_an_error(tmp_path):
    _write(tmp_path, "interpolation = 0")
    with pytest.raises(ConfigError, match=r"map\.toml:\d+.*unknown interpolation 0"):
        _load(tmp_path)


def test_named_channel_must_be_a_control(tmp_path):
    _write(tmp_path, "")
    with pytest.raises(ValueError, match="'baro' has kind 'altitude'"):
        controls_from_log(_load(tmp_path), "baro")
