"""The virtual-log sensor presets are the sensors the documentation describes.

Written to kill planted bugs the older tests missed: a preset's noise level is what a
user reads in the README ("gnss-10hz: position 0.8/0.8/1.5 m white + 0.3/0.3/0.5 m
Gauss-Markov over 20 s, velocity 0.08/0.08/0.1 m/s, latency 0.1 s, antenna 1 m below
the koush"; "imu-100hz: gyro 0.5 deg/s white with a 0.2 deg/s random bias;
accelerometer 0.1 m/s^2 with a 0.03 m/s^2 random bias"; "baro-20hz: altitude 0.5 m
white + 0.3 m Gauss-Markov over 60 s"), and the written map states it.
"""

import math

import numpy as np
import pytest

from kitejax.identify._virtual import SENSOR_PRESETS

DEG = math.pi / 180.0


def _spec(preset, name):
    (spec,) = [s for s in SENSOR_PRESETS[preset] if s.name == name]
    return spec


def test_gnss_preset_matches_its_description():
    pos, vel = _spec("gnss-10hz", "gnss_pos"), _spec("gnss-10hz", "gnss_vel")
    assert pos.rate == vel.rate == 10.0
    np.testing.assert_allclose(pos.sigma, [0.8, 0.8, 1.5])
    np.testing.assert_allclose(pos.markov_sigma, [0.3, 0.3, 0.5])
    assert pos.markov_tau == 20.0
    np.testing.assert_allclose(vel.sigma, [0.08, 0.08, 0.1])
    assert pos.latency == vel.latency == 0.1
    for s in (pos, vel):
        np.testing.assert_allclose(s.sensor.position, [1.0, 0.0, 0.0])  # 1 m below O


def test_imu_and_baro_presets_match_their_description():
    gyro = [s for s in SENSOR_PRESETS["imu-100hz"] if s.kind == "angular_rate"]
    acc = [s for s in SENSOR_PRESETS["imu-100hz"] if s.kind == "specific_force"]
    assert len(gyro) == len(acc) == 1
    np.testing.assert_allclose(gyro[0].sigma, [0.5 * DEG] * 3)
    np.testing.assert_allclose(gyro[0].bias_sigma, [0.2 * DEG] * 3)
    np.testing.assert_allclose(acc[0].sigma, [0.1] * 3)
    np.testing.assert_allclose(acc[0].bias_sigma, [0.03] * 3)
    (baro,) = SENSOR_PRESETS["baro-20hz"]
    assert baro.rate == 20.0
    assert baro.sigma[0] == pytest.approx(0.5) and baro.markov_sigma[0] == pytest.approx(
        0.3
    )
    assert baro.markov_tau == 60.0
