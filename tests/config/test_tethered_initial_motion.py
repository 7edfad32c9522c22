"""`[initial]` of the two-body tethered kinds: the second body's own velocity
(`other_velocity_ned` or `other_v_body`) and rates (`other_omega_body`), instead of
always the main koush's velocity and zero rate; bad values name file:line."""

import pathlib

import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import loads_toml
from kitejax.physics._frames import quat_to_dcm

ROOT = pathlib.Path(__file__).resolve().parents[2]
FILES = {
    "wind-kite": ROOT / "data/systems/wind_kite.toml",
    "canopy-riser-payload": ROOT / "data/systems/canopy_riser_payload.toml",
}


def _case(kind, extra=""):
    text = FILES[kind].read_text()
    text = text.replace("[initial]", "[initial]\n" + extra, 1)
    return kj.load_tethered_case(loads_toml(text, "sys.toml")), text


def _bodies(case):
    """(position, R body->NED, v_body, omega) of each body of the case's y0."""
    out = []
    for k in range(2):
        b = np.asarray(case.system.body_state(case.y0, k))
        R = np.asarray(quat_to_dcm(b[3:7] / np.linalg.norm(b[3:7])))
        out.append((b[:3], R, b[7:10], b[10:13]))
    return out


@pytest.mark.parametrize("kind", list(FILES))
def test_default_second_body_moves_with_the_main_koush_without_rotation(kind):
    (_, R0, v0, _), (_, R1, v1, w1) = _bodies(_case(kind)[0])
    np.testing.assert_allclose(R1 @ v1, R0 @ v0, atol=1e-12)
    np.testing.assert_array_equal(w1, 0.0)


@pytest.mark.parametrize("kind", list(FILES))
def test_second_body_velocity_ned_and_rates(kind):
    case, _ = _case(
        kind,
        "other_velocity_ned = [1.0, 17.5, 6.0]\nother_omega_body = [0.1, -0.2, 0.3]\n",
    )
    (_, R0, v0, w0), (_, R1, v1, w1) = _bodies(case)
    np.testing.assert_allclose(R1 @ v1, [1.0, 17.5, 6.0], atol=1e-12)
    np.testing.assert_allclose(w1, [0.1, -0.2, 0.3], atol=0)
    # the main body keeps its own
    base = _bodies(_case(kind)[0])[0]
    np.testing.assert_allclose(R0 @ v0, base[1] @ base[2], atol=1e-12)
    np.testing.assert_array_equal(w0, base[3])


def test_second_body_velocity_in_its_body_axes():
    case, _ = _case("wind-kite", "other_v_body = [-2.0, 0.5, 19.0]\n")
    (_, _, _, _), (_, _, v1, w1) = _bodies(case)
    np.testing.assert_allclose(v1, [-2.0, 0.5, 19.0], atol=1e-12)
    np.testing.assert_array_equal(w1, 0.0)


def test_the_tether_state_follows_the_bodies():
    """A thread's nodes start with velocities between the two koushes' (the second
    body's given velocity, not the main's)."""
    text = FILES["wind-kite"].read_text().replace('model = "rigid"', 'model = "thread"')
    text = text.replace("[initial]", "[initial]\nother_velocity_ned = [0.0, 25.0, 5.0]\n")
    case = kj.load_tethered_case(loads_toml(text, "sys.toml"))
    X = case.system.link_state(case.y0, 0)
    n = X.shape[0] // 6
    v_nodes = np.asarray(X[3 * n :]).reshape(n, 3)
    (_, R0, v0, _), (_, R1, v1, _) = _bodies(case)
    # every node's east velocity lies between the two ends'
    lo, hi = sorted([(R0 @ v0)[1], (R1 @ v1)[1]])
    assert hi == pytest.approx(25.0)
    assert np.all((v_nodes[:, 1] > lo - 1e-9) & (v_nodes[:, 1] < hi + 1e-9))
    assert np.ptp(v_nodes[:, 1]) > 1.0


@pytest.mark.parametrize(
    "extra, match",
    [
        ("other_velocity_ned = [1.0, 2.0, 3.0]\nother_v_body = [1.0, 2.0, 3.0]\n",
         r"sys\.toml:\d+ key 'initial\.other_v_body': give other_velocity_ned or "
         r"other_v_body, not both"),
        ("other_omega_body = [0.1, 0.2]\n",
         r"sys\.toml:\d+ key 'initial\.other_omega_body': expected 3 numbers"),
        ('other_velocity_ned = "fast"\n',
         r"sys\.toml:\d+ key 'initial\.other_velocity_ned': expected a list of numbers"),
        ("other_omega = [0.0, 0.0, 0.0]\n", r"sys\.toml:\d+.*other_omega"),
    ],
)  # fmt: skip
def test_bad_second_body_motion_names_file_line_and_key(extra, match):
    with pytest.raises(kj.ConfigError, match=match):
        _case("wind-kite", extra)
