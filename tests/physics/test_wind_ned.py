"""The wind by its NED components (`CartesianWind`, `[wind] north/east/down`): the same
profiles as the polar ones, a nonzero Jacobian column at a zero-wind start (where the
polar direction's column is zero), and bad files named by file:line."""

import pathlib
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import loads_toml
from kitejax.config._canopy_io import load_case

ROOT = pathlib.Path(__file__).resolve().parents[2]
H = np.array([-5.0, 0.0, 0.01, 0.5, 3.0, 10.0, 47.0, 300.0, 1200.0])


def _components(speed, direction_deg):
    """North and east of a wind of `speed` from `direction_deg` (by hand)."""
    d = np.radians(direction_deg)
    return -speed * np.cos(d), -speed * np.sin(d)


@pytest.mark.parametrize("direction", [0.0, 45.0, 200.0, 270.0, 333.0])
@pytest.mark.parametrize("profile", ["constant", "power-law", "log"])
def test_components_equal_the_polar_profile(profile, direction):
    speed = 7.3
    n, e = _components(speed, direction)
    polar = {
        "constant": kj.ConstantWind(speed, direction),
        "power-law": kj.PowerLawWind(speed, 12.0, 0.16, direction),
        "log": kj.LogWind(speed, 12.0, 0.05, direction),
    }[profile]
    cart = kj.CartesianWind(n, e, profile=profile, h_ref=12.0, exponent=0.16, z0=0.05)
    for h in H:
        np.testing.assert_allclose(cart.velocity(h), polar.velocity(h), atol=1e-12)
        np.testing.assert_allclose(cart.gradient(h), polar.gradient(h), atol=1e-12)


def test_gradient_against_finite_differences_and_the_vertical_component():
    w = kj.CartesianWind(-2.0, 6.0, 0.4, profile="power-law", h_ref=10.0, exponent=0.2)
    for h in (3.0, 40.0, 900.0):
        fd = (np.asarray(w.velocity(h + 1e-5)) - np.asarray(w.velocity(h - 1e-5))) / 2e-5
        np.testing.assert_allclose(w.gradient(h), fd, rtol=1e-7, atol=1e-10)
        assert float(w.velocity(h)[2]) == 0.4 and float(w.gradient(h)[2]) == 0.0
    # at h_ref the horizontal components are the given ones
    np.testing.assert_allclose(w.velocity(10.0), [-2.0, 6.0, 0.4], atol=1e-14)


def _with_wind(path, wind_text):
    text = (ROOT / path).read_text()
    text = re.sub(r"\[wind\].*?\n\n", wind_text + "\n", text, count=1, flags=re.S)
    doc = loads_toml(text, "sys.toml")
    if "canopy_payload" in path:
        return load_case(doc)
    return kj.load_tethered_case(doc)


def _rate_jacobian(case, names):
    """d(state rate)/d(named parameters) at the file's initial state."""
    values = case.system.get_parameters(names)

    def rate(v):
        s = case.system.with_parameters(names, v)
        return s.vector_field(0.0, case.y0, case.controls)

    return np.asarray(jax.jit(jax.jacfwd(rate))(values))


def test_zero_wind_start_has_nonzero_component_columns():
    polar = _with_wind(
        "data/systems/canopy_payload.toml",
        '[wind]\nmodel = "power-law"\nspeed_ref = 0.0\ndirection_deg = 270.0\n',
    )
    J = _rate_jacobian(polar, ["wind.speed_ref", "wind.direction_deg"])
    assert np.all(J[:, 1] == 0.0)  # the direction does nothing in still air
    cart = _with_wind(
        "data/systems/canopy_payload.toml",
        '[wind]\nmodel = "power-law"\nnorth = 0.0\neast = 0.0\n',
    )
    assert {"wind.north", "wind.east", "wind.down", "wind.h_ref", "wind.exponent"} <= set(
        cart.system.parameter_refs()
    )
    J = _rate_jacobian(cart, ["wind.north", "wind.east", "wind.down"])
    assert np.all(np.linalg.norm(J, axis=0) > 1e-3)
    assert np.linalg.matrix_rank(J) == 3
    # still air either way: the same rates
    np.testing.assert_allclose(
        polar.system.vector_field(0.0, polar.y0, polar.controls),
        cart.system.vector_field(0.0, cart.y0, cart.controls),
        atol=1e-12,
    )


def test_system_rates_agree_with_the_polar_file():
    polar = _with_wind(
        "data/systems/wind_kite.toml",
        '[wind]\nmodel = "log"\nspeed_ref = 6.0\nh_ref = 10.0\nz0 = 0.1\n'
        "direction_deg = 250.0\n",
    )
    n, e = _components(6.0, 250.0)
    cart = _with_wind(
        "data/systems/wind_kite.toml",
        f'[wind]\nmodel = "log"\nnorth = {float(n)!r}\neast = {float(e)!r}\n'
        "h_ref = 10.0\nz0 = 0.1\n",
    )
    np.testing.assert_allclose(
        cart.system.vector_field(0.0, cart.y0, cart.controls),
        polar.system.vector_field(0.0, polar.y0, polar.controls),
        rtol=1e-12,
        atol=1e-12,
    )


@pytest.mark.parametrize(
    "wind, match",
    [
        ('model = "constant"\nspeed = 3.0\nnorth = 1.0\neast = 0.0\n',
         r"sys\.toml:\d+ key 'wind\.speed': give the wind as components"),
        ('model = "constant"\nnorth = 1.0\n', r"sys\.toml:\d+.*needs 'east' too"),
        ('model = "table"\nnorth = 1.0\neast = 0.0\nheights = [0.0]\nspeeds = [1.0]\n'
         'directions_deg = [0.0]\n', r"sys\.toml:\d+ key 'wind\.north'.*not of 'table'"),
        ('model = "constant"\nnorth = 1.0\neast = "x"\n',
         r"sys\.toml:\d+ key 'wind\.east'"),
        ('model = "log"\nnorth = 1.0\neast = 0.0\nh_ref = 0.01\nz0 = 0.1\n',
         r"sys\.toml:\d+.*h_ref = 0\.01 m must exceed z0"),
        ('model = "constant"\nnorth = 1.0\neast = 0.0\nexponent = 0.1\n',
         r"sys\.toml:\d+.*exponent"),
    ],
)  # fmt: skip
def test_bad_component_tables_name_file_and_line(wind, match):
    with pytest.raises(kj.ConfigError, match=match):
        _with_wind("data/systems/wind_kite.toml", "[wind]\n" + wind)


def test_constructor_checks():
    with pytest.raises(ValueError, match="profile must be one of"):
        kj.CartesianWind(1.0, 0.0, profile="table")
    with pytest.raises(ValueError, match="north must be finite"):
        kj.CartesianWind(float("nan"), 0.0)
    w = jax.jit(lambda n: kj.CartesianWind(n, 1.0).velocity(5.0))(jnp.asarray(2.0))
    np.testing.assert_allclose(w, [2.0, 1.0, 0.0])
