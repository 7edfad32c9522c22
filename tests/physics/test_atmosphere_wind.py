"""Atmosphere (ISA table values, inverse, gradients) and wind profiles (closed forms,
direction convention, parameter gradients and height gradients vs finite differences)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from kitejax.physics._atmosphere import (
    EARTH_RADIUS,
    ISA,
    AbstractAtmosphere,
    AbstractThermodynamicAtmosphere,
    ConstantDensity,
)
from kitejax.physics._wind import (
    ConstantWind,
    LogWind,
    NoWind,
    PowerLawWind,
    TabulatedWind,
)


def _compiled_method(method):
    # One compile per model type: the height is passed as an array (filter_jit would
    # treat a Python float as static and recompile for every value).
    f = eqx.filter_jit(lambda model, x: getattr(model, method)(x))
    return lambda model, x: f(model, jnp.asarray(x, dtype=float))


j_vel = _compiled_method("velocity")
j_grad = _compiled_method("gradient")
j_density = _compiled_method("density")
j_pressure = _compiled_method("pressure")
j_temperature = _compiled_method("temperature")
j_altitude = _compiled_method("altitude")


def geometric(H):
    """Geometric altitude of a geopotential altitude (independent of the module)."""
    return EARTH_RADIUS * H / (EARTH_RADIUS - H)


def fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


# US Standard Atmosphere 1976 / ICAO tables, by geopotential altitude (m'):
# (H, T [K], p [Pa], rho [kg/m^3]).
ISA_TABLE_GEOPOTENTIAL = [
    (0.0, 288.15, 101325.0, 1.2250),
    (1000.0, 281.65, 89874.6, 1.11164),
    (5000.0, 255.65, 54019.9, 0.73612),
    (11000.0, 216.65, 22632.1, 0.36392),
    (15000.0, 216.65, 12044.6, 0.19367),
    (20000.0, 216.65, 5474.89, 0.088035),
]
# Same tables by geometric altitude (m): checks the geometric -> geopotential conversion.
ISA_TABLE_GEOMETRIC = [
    (1000.0, 1.1117),
    (5000.0, 0.73643),
    (10000.0, 0.41351),
    (11000.0, 0.36480),
    (20000.0, 0.088910),
]


@pytest.mark.parametrize("H, T, p, rho", ISA_TABLE_GEOPOTENTIAL)
def test_isa_table_values_geopotential(H, T, p, rho):
    atm = ISA()
    z = geometric(H)
    np.testing.assert_allclose(j_temperature(atm, z), T, rtol=1e-6)
    np.testing.assert_allclose(j_pressure(atm, z), p, rtol=2e-5)
    np.testing.assert_allclose(j_density(atm, z), rho, rtol=5e-5)
    # Barometric inverse.
    np.testing.assert_allclose(j_altitude(atm, j_pressure(atm, z)), z, atol=1e-6)


@pytest.mark.parametrize("z, rho", ISA_TABLE_GEOMETRIC)
def test_isa_table_values_geometric(z, rho):
    np.testing.assert_allclose(j_density(ISA(), z), rho, rtol=1e-4)


def test_isa_ground_offset_and_continuity():
    atm = ISA(h_ground_msl=1000.0)
    ref = ISA()
    for h in [0.0, 250.0, 3000.0]:
        np.testing.assert_allclose(
            j_density(atm, h), j_density(ref, h + 1000.0), rtol=1e-14
        )
        np.testing.assert_allclose(j_altitude(atm, j_pressure(atm, h)), h, atol=1e-7)
    # Continuity of p, T, rho at the tropopause.
    zt = geometric(11000.0)
    for f in (j_pressure, j_temperature, j_density):
        np.testing.assert_allclose(f(ref, zt - 1e-6), f(ref, zt + 1e-6), rtol=1e-9)


def test_isa_from_ground_conditions():
    atm = ISA.from_ground(T_ground=295.0, p_ground=95000.0, h_ground_msl=450.0)
    np.testing.assert_allclose(j_temperature(atm, 0.0), 295.0, rtol=1e-14)
    np.testing.assert_allclose(j_pressure(atm, 0.0), 95000.0, rtol=1e-13)
    np.testing.assert_allclose(j_altitude(atm, 95000.0), 0.0, atol=1e-8)
    # With standard ground values it is the standard atmosphere.
    ref = ISA(h_ground_msl=450.0)
    std = ISA.from_ground(j_temperature(ref, 0.0), j_pressure(ref, 0.0), 450.0)
    np.testing.assert_allclose(std.T0, 288.15, rtol=1e-13)
    np.testing.assert_allclose(std.p0, 101325.0, rtol=1e-12)


def test_isa_hydrostatic_balance():
    # dp/dh = -rho g(h), g = g0 (r0 / (r0 + h))^2 (geometric height, inverse-square).
    atm = ISA()
    dp = eqx.filter_jit(lambda a, h: jax.grad(a.pressure)(h))
    for h in [100.0, 4000.0, 12000.0, 18000.0]:
        g = 9.80665 * (EARTH_RADIUS / (EARTH_RADIUS + h)) ** 2
        np.testing.assert_allclose(
            dp(atm, jnp.asarray(h)), -j_density(atm, h) * g, rtol=1e-10
        )


def test_isa_parameter_gradients_vs_finite_differences():
    h = 2500.0
    names = ("h_ground_msl", "T0", "p0", "lapse")
    steps = np.array([1e-2, 1e-3, 1.0, 1e-7])

    def rho_of(x):
        return ISA(*x).density(h)

    x0 = np.array([float(getattr(ISA(), n)) for n in names])
    vg = jax.jit(jax.value_and_grad(rho_of))
    g = np.asarray(vg(x0)[1])
    for i in range(4):
        e = np.zeros(4)
        e[i] = steps[i]
        num = (float(vg(x0 + e)[0]) - float(vg(x0 - e)[0])) / (2 * steps[i])
        np.testing.assert_allclose(g[i], num, rtol=1e-6, atol=1e-12)
    # Gradient of the barometric inverse in p.
    alt = jax.jit(jax.value_and_grad(lambda p: ISA().altitude(p)))
    p = 70000.0
    num = (float(alt(p + 1.0)[0]) - float(alt(p - 1.0)[0])) / 2.0
    np.testing.assert_allclose(alt(p)[1], num, rtol=1e-7)


def test_constant_density_and_refs():
    atm = ConstantDensity(1.1)
    assert isinstance(atm, AbstractAtmosphere)
    assert not isinstance(atm, AbstractThermodynamicAtmosphere)
    np.testing.assert_allclose(atm.density(1234.0), 1.1)
    refs = atm.parameter_refs(lambda s: s)
    assert set(refs) == {"rho"} and refs["rho"].positive
    assert float(refs["rho"].where(atm)) == 1.1
    refs = ISA().parameter_refs(lambda s: s["atm"], prefix="atmosphere.")
    assert set(refs) == {
        "atmosphere.T0",
        "atmosphere.p0",
        "atmosphere.lapse",
        "atmosphere.h_ground_msl",
    }
    assert float(refs["atmosphere.p0"].where({"atm": ISA()})) == 101325.0


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ConstantDensity(0.0), "ConstantDensity.rho must be > 0"),
        (lambda: ConstantDensity(float("nan")), "must be finite"),
        (lambda: ISA(T0=-1.0), "ISA.T0 must be > 0"),
        (lambda: ISA(lapse=0.0), "ISA.lapse must be > 0"),
        (lambda: ISA(T0=50.0), "non-positive tropopause temperature"),
        (lambda: ISA(p0=[1.0, 2.0]), "must be a scalar"),
    ],
)
def test_atmosphere_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_atmosphere_under_jit_and_vmap():
    f = jax.jit(jax.vmap(lambda T0, h: ISA(T0=T0).density(h)))
    T0s = jnp.array([280.0, 288.15, 300.0, 288.15])
    hs = jnp.array([0.0, 5000.0, 3000.0, 11000.0])
    out = np.asarray(f(T0s, hs))
    # Every member equals its own unbatched evaluation ...
    loop = [
        float(ISA(T0=float(T)).density(float(h))) for T, h in zip(T0s, hs, strict=True)
    ]
    np.testing.assert_allclose(out, loop, rtol=1e-14)
    # ... and the closed form of the troposphere, rho = p0/(R T0) (T/T0)^(g/(R L) - 1)
    # with T = T0 - L H (H geopotential), for each member's own T0.
    R, L, g = 287.05287, 0.0065, 9.80665
    H = 6356766.0 * np.asarray(hs) / (6356766.0 + np.asarray(hs))
    T = np.asarray(T0s) - L * H
    rho = 101325.0 / (R * np.asarray(T0s)) * (T / np.asarray(T0s)) ** (g / (R * L) - 1)
    np.testing.assert_allclose(out, rho, rtol=1e-12)
    np.testing.assert_allclose(out[1], 0.73643, rtol=1e-4)  # US 1976 table


# ----------------------------------------------------------------------------- wind


def test_direction_convention():
    # From 270 deg (westerly) blows towards +E; from north (0 deg) blows towards -N.
    np.testing.assert_allclose(
        ConstantWind(5.0, 270.0).velocity(10.0), [0, 5.0, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        ConstantWind(5.0, 0.0).velocity(10.0), [-5.0, 0, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        ConstantWind(2.0, 45.0).velocity(0.0), [-np.sqrt(2), -np.sqrt(2), 0], atol=1e-12
    )
    np.testing.assert_allclose(NoWind().velocity(3.0), np.zeros(3))
    np.testing.assert_allclose(NoWind().gradient(3.0), np.zeros(3))


j_power_speed_grad = jax.jit(
    jax.grad(lambda p, h: PowerLawWind(p, 10.0, 0.2, 180.0).velocity(h)[0])
)
j_log_param_grad = jax.jit(
    jax.grad(lambda p, h: LogWind(p[0], p[1], p[2], p[3]).velocity(h)[1])
)


def test_power_law_closed_form():
    w = PowerLawWind(8.0, h_ref=10.0, exponent=0.2, direction_deg=180.0)
    for h in [1.0, 10.0, 57.0, 400.0]:
        s = 8.0 * (h / 10.0) ** 0.2
        np.testing.assert_allclose(j_vel(w, h), [s, 0, 0], atol=1e-12)
        np.testing.assert_allclose(
            j_grad(w, h), [0.2 * s / h, 0, 0], rtol=1e-12, atol=1e-15
        )
    for h in [0.0, -5.0]:
        assert np.all(np.asarray(j_vel(w, h)) == 0.0)
        assert np.all(np.isfinite(np.asarray(j_grad(w, h))))
        assert np.isfinite(j_power_speed_grad(8.0, h))


def test_log_law_closed_form_and_safe_below_z0():
    w = LogWind(6.0, h_ref=10.0, z0=0.05, direction_deg=90.0)
    for h in [0.5, 10.0, 120.0]:
        s = 6.0 * np.log(h / 0.05) / np.log(10.0 / 0.05)
        np.testing.assert_allclose(j_vel(w, h), [0, -s, 0], atol=1e-12)
        np.testing.assert_allclose(
            j_grad(w, h),
            [0, -6.0 / (h * np.log(10.0 / 0.05)), 0],
            rtol=1e-12,
            atol=1e-15,
        )
    for h in [0.05, 0.01, 0.0, -1.0]:
        assert np.all(np.asarray(j_vel(w, h)) == 0.0)
        assert np.all(np.isfinite(np.asarray(j_grad(w, h))))
        assert np.all(
            np.isfinite(j_log_param_grad(jnp.array([6.0, 10.0, 0.05, 90.0]), h))
        )


def test_tabulated_interpolation_and_hold():
    w = TabulatedWind([0.0, 100.0, 300.0], [2.0, 6.0, 10.0], [270.0, 270.0, 180.0])
    np.testing.assert_allclose(j_vel(w, 50.0), [0, 4.0, 0], atol=1e-12)
    # Components, not angles, are interpolated: halfway between (0, 6) and (10, 0).
    np.testing.assert_allclose(j_vel(w, 200.0), [5.0, 3.0, 0], atol=1e-12)
    np.testing.assert_allclose(j_vel(w, -10.0), [0, 2.0, 0], atol=1e-12)
    np.testing.assert_allclose(j_vel(w, 1e4), [10.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(j_grad(w, 150.0), [10.0 / 200, -6.0 / 200, 0], rtol=1e-12)
    np.testing.assert_allclose(j_grad(w, 500.0), [0, 0, 0], atol=1e-15)
    single = TabulatedWind([50.0], [3.0], 0.0)
    np.testing.assert_allclose(j_vel(single, 7.0), [-3.0, 0, 0], atol=1e-12)


WIND_CASES = {
    "constant": ConstantWind(4.0, 250.0),
    "power": PowerLawWind(7.0, 10.0, 0.16, 300.0),
    "log": LogWind(5.0, 10.0, 0.1, 20.0),
    "table": TabulatedWind(
        [0.0, 80.0, 200.0, 600.0], [1.0, 5.0, 7.0, 9.0], [200, 240, 260, 300]
    ),
}


_COMPILED = {}


def compiled_wind(name):
    """Per wind case, jitted functions of (flat parameter vector, h), compiled once:
    velocity, its Jacobians in the parameters (forward, reverse) and its gradient in h."""
    if name not in _COMPILED:
        wind = WIND_CASES[name]
        params, static = eqx.partition(wind, eqx.is_inexact_array)
        flat, unravel = ravel_pytree(params)

        def vel(x, h):
            return eqx.combine(unravel(x), static).velocity(h)

        def grad_h(x, h):
            return eqx.combine(unravel(x), static).gradient(h)

        _COMPILED[name] = (
            np.asarray(flat),
            jax.jit(vel),
            jax.jit(jax.jacfwd(vel)),
            jax.jit(jax.jacrev(vel)),
            jax.jit(grad_h),
        )
    return _COMPILED[name]


@pytest.mark.parametrize("name", list(WIND_CASES))
def test_wind_parameter_gradients_vs_finite_differences(name):
    x0, vel, jfwd, jrev, _ = compiled_wind(name)
    refs = WIND_CASES[name].parameter_refs(lambda s: s)
    assert refs and all(n.startswith("wind.") for n in refs)
    for h in (0.3, 137.0):
        num = np.zeros((3, x0.size))
        for i in range(x0.size):
            e = np.zeros_like(x0)
            e[i] = 1e-6 * max(1.0, abs(x0[i]))
            num[:, i] = (np.asarray(vel(x0 + e, h)) - np.asarray(vel(x0 - e, h))) / (
                2 * e[i]
            )
        np.testing.assert_allclose(jfwd(x0, h), num, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(jrev(x0, h), num, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", list(WIND_CASES))
def test_wind_height_gradient_vs_finite_differences(name):
    x0, vel, _, _, grad_h = compiled_wind(name)
    for h in (0.3, 37.0, 250.0):
        num = (np.asarray(vel(x0, h + 1e-5)) - np.asarray(vel(x0, h - 1e-5))) / 2e-5
        np.testing.assert_allclose(grad_h(x0, h), num, rtol=1e-6, atol=1e-8)
        assert float(vel(x0, h)[2]) == 0.0


def test_tabulated_refs_names():
    w = WIND_CASES["table"]
    names = list(w.parameter_refs(lambda s: s))
    assert "wind.speeds[3]" in names and "wind.directions_deg[0]" in names
    assert len(names) == 8


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ConstantWind(-1.0, 0.0), r"ConstantWind.speed must be >= 0"),
        (lambda: PowerLawWind(5.0, h_ref=0.0), r"PowerLawWind.h_ref must be > 0"),
        (lambda: LogWind(5.0, h_ref=0.01, z0=0.03), r"h_ref = 0.01 m must exceed"),
        (lambda: LogWind(5.0, z0=0.0), r"LogWind.z0 must be > 0"),
        (
            lambda: TabulatedWind([0.0, 50.0, 50.0], [1, 2, 3], 0.0),
            r"strictly increasing: heights\[1\] = 50.0",
        ),
        (lambda: TabulatedWind([0.0, 50.0], [1, 2, 3], 0.0), r"speeds has shape"),
        (lambda: TabulatedWind([0.0, 50.0], [1, -2], 0.0), r"speeds\[1\] = -2.0"),
        (lambda: TabulatedWind([0.0, np.nan], [1, 2], 0.0), r"heights\[1\] = nan"),
        (lambda: TabulatedWind([], [], []), r"at least one height"),
    ],
)
def test_wind_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_wind_vmap_over_parameters():
    speeds = jnp.array([1.0, 3.0, 5.0])
    out = jax.jit(jax.vmap(lambda s: PowerLawWind(s, 10.0, 0.2, 270.0).velocity(40.0)))(
        speeds
    )
    loop = np.stack(
        [PowerLawWind(float(s), 10.0, 0.2, 270.0).velocity(40.0) for s in speeds]
    )
    np.testing.assert_allclose(out, loop, rtol=1e-14)
