"""Canopy geometry of the report's ribless guide surface parachute (eqs 55-61)."""

import jax
import numpy as np

import kitejax as kj

FT = 0.3048
SLUG = 14.59390294
R = 2.5 * FT
RHO = 2.378e-3 * SLUG / FT**3


def test_shape_coefficients_of_eq57():
    r = 1.7  # any radius: all results scale as r^3 and r^2
    s5 = np.sqrt(5.0)
    v = float(kj.canopy_volume(r))
    s = float(kj.canopy_surface(r))
    # Closed forms of eq 57: V_cap = (27 - 11 sqrt 5)/12 pi r^3, V_cone = 0.219 pi r^3,
    # S_cap = 3 (3 - sqrt 5)/2 pi r^2, S_cone = 0.51 sqrt 2 pi r^2.
    v_ref = ((27 - 11 * s5) / 12 + 0.219) * np.pi * r**3
    s_ref = (1.5 * (3 - s5) + 0.51 * np.sqrt(2.0)) * np.pi * r**2
    np.testing.assert_allclose(v, v_ref, rtol=1e-13)
    np.testing.assert_allclose(s, s_ref, rtol=1e-13)
    # The report's rounded totals: V = 0.419 pi r^3, S = 1.867 pi r^2.
    assert abs(v / (np.pi * r**3) - 0.419) < 5e-4
    assert abs(s / (np.pi * r**2) - 1.867) < 5e-4


def test_cap_closes_on_the_characteristic_radius():
    # The cap (sphere radius 3r/2, height (3 - sqrt 5) r/2) has base radius r, where
    # the cone starts: h (2R - h) = r^2.
    r = 1.0
    big_r, h = 1.5 * r, 0.5 * (3 - np.sqrt(5.0)) * r
    np.testing.assert_allclose(h * (2 * big_r - h), r**2, rtol=1e-15)


def test_reproduces_report_masses():
    sigma = 7 * kj.OZ_PER_SQYD_IN_KG_PER_M2
    # The report's cloth mass per area: 1.51107e-3 slug/ft^2 (7 oz weight / 32.17).
    np.testing.assert_allclose(sigma / SLUG * FT**2, 1.51107e-3, rtol=2e-4)
    geo = kj.ribless_guide_surface(R, RHO, sigma, K=0.3)
    # eq 59: m_p = 0.475; eq 61: m_e = 0.419; m_a = K m_e = 0.1257 (eq 60).
    assert abs(float(geo.m_p_bar) - 0.475) < 5e-4
    assert abs(float(geo.m_e_bar) - 0.419) < 5e-4
    # 0.3 * 0.41932 = 0.12580: the report's 0.1257 is 0.3 * 0.419 (the rounded m_e).
    np.testing.assert_allclose(float(geo.m_a_bar), 0.3 * float(geo.m_e_bar), rtol=1e-15)
    assert abs(float(geo.m_a_bar) - 0.1257) < 1.5e-4
    # m_p = 2.821e-3 pi r^2 slug/ft^2 (text before eq 58).
    m_p_slug = float(geo.cloth_mass) / SLUG
    np.testing.assert_allclose(m_p_slug / (np.pi * 2.5**2), 2.821e-3, rtol=3e-4)
    # Dimensional consistency: masses over pi rho r^3.
    np.testing.assert_allclose(
        float(geo.m_e_bar), float(geo.enclosed_air_mass) / (np.pi * RHO * R**3)
    )


def test_apparent_moment_of_inertia():
    # I_a = (4/3) A L^2 / r^2 with A = 0.187, L = 2.936 r: 2.149 (the report prints 2.13).
    i_a = float(kj.apparent_moment_of_inertia(2.936, 0.187))
    np.testing.assert_allclose(i_a, 4 / 3 * 0.187 * 2.936**2, rtol=1e-15)
    assert 0.015 < i_a - 2.13 < 0.025


def test_geometry_is_differentiable():
    # d m_e / d r = 3 m_e / r (volume scales as r^3).
    grad = jax.grad(lambda r: kj.enclosed_air_mass(r, RHO))(R)
    np.testing.assert_allclose(
        float(grad), 3 * float(kj.enclosed_air_mass(R, RHO)) / R, rtol=1e-12
    )
