"""Atmosphere (ISA table values, inverse, gradients) and wind profiles (closed forms,
direction convention, parameter gradients and height gradients vs finite differences)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax._atmosphere import (
    EARTH_RADIUS,
    ISA,
    AbstractAtmosphere,
    AbstractThermodynamicAtmosphere,
    ConstantDensity,
)
from kitejax._wind import (
    ConstantWind,
    LogWind,
    NoWind,
    PowerLawWind,
    TabulatedWind,
)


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
    np.testing.assert_allclose(atm.temperature(z), T, rtol=1e-6)
    np.testing.assert_allclose(atm.pressure(z), p, rtol=2e-5)
    np.testing.assert_allclose(atm.density(z), rho, rtol=5e-5)
    # Barometric inverse.
    np.testing.assert_allclose(atm.altitude(atm.pressure(z)), z, atol=1e-6)


@pytest.mark.parametrize("z, rho", ISA_TABLE_GEOMETRIC)
def test_isa_table_values_geometric(z, rho):
    np.testing.assert_allclose(ISA().density(z), rho, rtol=1e-4)


def test_isa_ground_offset_and_continuity():
    atm = ISA(h_ground_msl=1000.0)
    ref = ISA()
    for h in [0.0, 250.0, 3000.0]:
        np.testing.assert_allclose(atm.density(h), ref.density(h + 1000.0), rtol=1e-14)
        np.testing.assert_allclose(atm.altitude(atm.pressure(h)), h, atol=1e-7)
    # Continuity of p, T, rho at the tropopause.
    zt = geometric(11000.0)
    for f in (ref.pressure, ref.temperature, ref.density):
        np.testing.assert_allclose(f(zt - 1e-6), f(zt + 1e-6), rtol=1e-9)


def test_isa_hydrostatic_balance():
    # dp/dh = -rho g(h), g = g0 (r0 / (r0 + h))^2 (geometric height, inverse-square).
    atm = ISA()
    for h in [100.0, 4000.0, 12000.0, 18000.0]:
        dpdh = jax.grad(atm.pressure)(h)
        g = 9.80665 * (EARTH_RADIUS / (EARTH_RADIUS + h)) ** 2
        np.testing.assert_allclose(dpdh, -atm.density(h) * g, rtol=1e-10)


def test_isa_parameter_gradients_vs_finite_differences():
    h = 2500.0
    atm = ISA()
    steps = {"T0": 1e-3, "p0": 1.0, "lapse": 1e-7, "h_ground_msl": 1e-2}
    for name, step in steps.items():

        def rho_of(v, name=name):
            return eqx.tree_at(lambda a: getattr(a, name), atm, v).density(h)

        v0 = getattr(atm, name)
        np.testing.assert_allclose(
            jax.grad(rho_of)(v0), fd(rho_of, v0, step), rtol=1e-6, atol=1e-12
        )
    # Gradient of the barometric inverse in p.
    atm = ISA()
    p = 70000.0
    np.testing.assert_allclose(
        jax.grad(atm.altitude)(p), fd(atm.altitude, p, 1.0), rtol=1e-7
    )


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
    out = f(jnp.array([280.0, 288.15]), jnp.array([0.0, 5000.0]))
    np.testing.assert_allclose(out[1], 0.73643, rtol=1e-4)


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


def test_power_law_closed_form():
    w = PowerLawWind(8.0, h_ref=10.0, exponent=0.2, direction_deg=180.0)
    for h in [1.0, 10.0, 57.0, 400.0]:
        s = 8.0 * (h / 10.0) ** 0.2
        np.testing.assert_allclose(w.velocity(h), [s, 0, 0], atol=1e-12)
        np.testing.assert_allclose(
            w.gradient(h), [0.2 * s / h, 0, 0], rtol=1e-12, atol=1e-15
        )
    for h in [0.0, -5.0]:
        assert np.all(np.asarray(w.velocity(h)) == 0.0)
        assert np.all(np.isfinite(np.asarray(w.gradient(h))))
        g = jax.grad(lambda p, h=h: PowerLawWind(p, 10.0, 0.2, 180.0).velocity(h)[0])(8.0)
        assert np.isfinite(g)


def test_log_law_closed_form_and_safe_below_z0():
    w = LogWind(6.0, h_ref=10.0, z0=0.05, direction_deg=90.0)
    for h in [0.5, 10.0, 120.0]:
        s = 6.0 * np.log(h / 0.05) / np.log(10.0 / 0.05)
        np.testing.assert_allclose(w.velocity(h), [0, -s, 0], atol=1e-12)
        np.testing.assert_allclose(
            w.gradient(h),
            [0, -6.0 / (h * np.log(10.0 / 0.05)), 0],
            rtol=1e-12,
            atol=1e-15,
        )
    for h in [0.05, 0.01, 0.0, -1.0]:
        assert np.all(np.asarray(w.velocity(h)) == 0.0)
        assert np.all(np.isfinite(np.asarray(w.gradient(h))))

        def e(p, h=h):
            return LogWind(p[0], p[1], p[2], p[3]).velocity(h)[1]

        assert np.all(np.isfinite(jax.grad(e)(jnp.array([6.0, 10.0, 0.05, 90.0]))))


def test_tabulated_interpolation_and_hold():
    w = TabulatedWind([0.0, 100.0, 300.0], [2.0, 6.0, 10.0], [270.0, 270.0, 180.0])
    np.testing.assert_allclose(w.velocity(50.0), [0, 4.0, 0], atol=1e-12)
    # Components, not angles, are interpolated: halfway between (0, 6) and (10, 0).
    np.testing.assert_allclose(w.velocity(200.0), [5.0, 3.0, 0], atol=1e-12)
    np.testing.assert_allclose(w.velocity(-10.0), [0, 2.0, 0], atol=1e-12)
    np.testing.assert_allclose(w.velocity(1e4), [10.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(w.gradient(150.0), [10.0 / 200, -6.0 / 200, 0], rtol=1e-12)
    np.testing.assert_allclose(w.gradient(500.0), [0, 0, 0], atol=1e-15)
    single = TabulatedWind([50.0], [3.0], 0.0)
    np.testing.assert_allclose(single.velocity(7.0), [-3.0, 0, 0], atol=1e-12)


WIND_CASES = {
    "constant": ConstantWind(4.0, 250.0),
    "power": PowerLawWind(7.0, 10.0, 0.16, 300.0),
    "log": LogWind(5.0, 10.0, 0.1, 20.0),
    "table": TabulatedWind(
        [0.0, 80.0, 200.0, 600.0], [1.0, 5.0, 7.0, 9.0], [200, 240, 260, 300]
    ),
}


@pytest.mark.parametrize("name", list(WIND_CASES))
def test_wind_parameter_gradients_vs_finite_differences(name):
    wind = WIND_CASES[name]
    refs = wind.parameter_refs(lambda s: s)
    assert all(n.startswith("wind.") for n in refs)
    h = 137.0
    leaves = {}
    for n, r in refs.items():
        leaves.setdefault(id(r.where(wind)), (r, []))[1].append((n, r.index))

    def vel(values, where):
        return eqx.tree_at(where, wind, values).velocity(h)

    for r, _names in leaves.values():
        x0 = jnp.asarray(r.where(wind))
        J = jax.jacfwd(vel)(x0, r.where)
        Jr = jax.jacrev(vel)(x0, r.where)
        e = jnp.ones_like(x0) if x0.ndim == 0 else None
        if x0.ndim == 0:
            step = 1e-6 * max(1.0, abs(float(x0)))
            num = fd(lambda v, r=r: vel(v, r.where), x0, step)
            np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(Jr, num, rtol=1e-6, atol=1e-9)
        else:
            for i in range(x0.shape[0]):
                e = jnp.zeros_like(x0).at[i].set(1e-6 * max(1.0, abs(float(x0[i]))))
                num = (vel(x0 + e, r.where) - vel(x0 - e, r.where)) / (2 * e[i])
                np.testing.assert_allclose(J[:, i], num, rtol=1e-6, atol=1e-9)
                np.testing.assert_allclose(Jr[:, i], num, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", list(WIND_CASES))
@pytest.mark.parametrize("h", [0.3, 37.0, 250.0])
def test_wind_height_gradient_vs_finite_differences(name, h):
    wind = WIND_CASES[name]
    num = fd(wind.velocity, h, 1e-5)
    np.testing.assert_allclose(wind.gradient(h), num, rtol=1e-6, atol=1e-8)
    assert float(wind.velocity(h)[2]) == 0.0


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
