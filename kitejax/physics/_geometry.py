"""Canopy geometry of the 1964 report's ribless guide surface parachute (eqs 55-61).

The idealised canopy is a spherical cap on a truncated cone (report Fig 4). With the
characteristic radius `r` (radius of the cap's base circle, where the cone starts):

- cap: sphere radius `R = 3 r / 2`, height `h1 = (3 - sqrt 5) r / 2` (so that its base
  circle has radius exactly `r`: `h1 (2R - h1) = r^2`);
- cone: from radius `r` down to the mouth radius `r1 = 0.7 r`, height `h2 = 0.3 r`.

The OCR of Fig 4's dimensions is damaged; these values are the ones that reproduce every
printed coefficient of eq 57 (`V_cone = 0.219 pi r^3`, `S_cone = 0.51 sqrt 2 pi r^2`,
`S_cap = 3 (3 - sqrt 5)/2 pi r^2`, `V_cap = (27 - 11 sqrt 5)/12 pi r^3`) and the totals
`V = 0.419 pi r^3`, `S = 1.867 pi r^2`. Volume and surface come from the standard cap
and frustum formulas (eqs 55-56); enclosed air mass `m_e = rho V`, cloth mass
`m_p = sigma S` (sigma: cloth mass per area), apparent mass `m_a = K m_e` (eq 60).

All functions work in any consistent unit system and are plain `jax.numpy` (so
differentiable in `r`, `rho`, `sigma`, `K`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "CanopyGeometry",
    "OZ_PER_SQYD_IN_KG_PER_M2",
    "apparent_mass",
    "apparent_moment_of_inertia",
    "canopy_surface",
    "canopy_volume",
    "cloth_mass",
    "enclosed_air_mass",
    "ribless_guide_surface",
]

#: 1 oz/yd^2 of cloth in kg/m^2 (avoirdupois ounce 28.349523125 g, yard 0.9144 m).
OZ_PER_SQYD_IN_KG_PER_M2 = 0.028349523125 / 0.9144**2

_SQRT5 = 5.0**0.5


def _cap_dimensions(r):
    big_r = 1.5 * r
    h1 = 0.5 * (3.0 - _SQRT5) * r
    return big_r, h1


def _cone_dimensions(r):
    return 0.7 * r, 0.3 * r  # mouth radius r1, height h2


def _cap_volume(r):
    big_r, h1 = _cap_dimensions(r)
    return jnp.pi / 3.0 * h1**2 * (3.0 * big_r - h1)  # eq 55a


def _cap_surface(r):
    big_r, h1 = _cap_dimensions(r)
    return 2.0 * jnp.pi * big_r * h1  # eq 55b


def _cone_volume(r):
    r1, h2 = _cone_dimensions(r)
    return jnp.pi / 3.0 * h2 * (r**2 + r * r1 + r1**2)  # eq 56a


def _cone_surface(r):
    r1, h2 = _cone_dimensions(r)
    return jnp.pi * (r + r1) * jnp.sqrt(h2**2 + (r - r1) ** 2)  # eq 56b (lateral)


def canopy_volume(r: ArrayLike) -> Float[Array, ""]:
    """Enclosed volume `V = V_cap + V_cone = 0.41932 pi r^3` (eqs 55a, 56a, 57).

    **Arguments:** `r`: characteristic radius. **Returns:** the volume (`r^3` units).
    """
    r = jnp.asarray(r)
    return _cap_volume(r) + _cone_volume(r)


def canopy_surface(r: ArrayLike) -> Float[Array, ""]:
    """Cloth surface `S = S_cap + S_cone = 1.86718 pi r^2` (eqs 55b, 56b, 57).

    **Arguments:** `r`: characteristic radius. **Returns:** the area (`r^2` units).
    """
    r = jnp.asarray(r)
    return _cap_surface(r) + _cone_surface(r)


def enclosed_air_mass(r: ArrayLike, rho: ArrayLike) -> Float[Array, ""]:
    """Mass of the enclosed air `m_e = rho V` (report after eq 57)."""
    return jnp.asarray(rho) * canopy_volume(r)


def cloth_mass(r: ArrayLike, sigma: ArrayLike) -> Float[Array, ""]:
    """Canopy cloth mass `m_p = sigma S`, sigma the cloth mass per unit area."""
    return jnp.asarray(sigma) * canopy_surface(r)


def apparent_mass(r: ArrayLike, rho: ArrayLike, K: ArrayLike) -> Float[Array, ""]:
    """Apparent mass `m_a = K m_e` (eq 60); the report takes `K = 0.3` for a cloth
    porosity of 70 ft^3/ft^2/min and `m_ax = m_ay = m_a` (Ref 10)."""
    return jnp.asarray(K) * enclosed_air_mass(r, rho)


def apparent_moment_of_inertia(L_over_r: ArrayLike, A: ArrayLike) -> Float[Array, ""]:
    """Dimensionless apparent moment of inertia `I_a / (pi rho r^5) = (4/3) A L^2/r^2`.

    From the report's section VI: `I_a = A I_R` with `I_R = (4/3) pi r^3 rho L^2` (a
    point mass of the air in a sphere of radius `r` at the centre of volume, distance
    `L` from the centre of mass) and the measured factor `A` (0.187 for the ribless
    guide surface canopy, Ref 11).
    """
    return 4.0 / 3.0 * jnp.asarray(A) * jnp.asarray(L_over_r) ** 2


class CanopyGeometry(NamedTuple):
    """Geometry and masses of a ribless guide surface canopy (units of the inputs).

    `volume`, `surface`, `enclosed_air_mass` (`m_e`), `cloth_mass` (`m_p`),
    `apparent_mass` (`m_a = K m_e`), and the report's dimensionless masses
    `m_p_bar = m_p / (pi rho r^3)`, `m_e_bar`, `m_a_bar` (eqs 58-61).
    """

    volume: Float[Array, ""]
    surface: Float[Array, ""]
    enclosed_air_mass: Float[Array, ""]
    cloth_mass: Float[Array, ""]
    apparent_mass: Float[Array, ""]
    m_p_bar: Float[Array, ""]
    m_e_bar: Float[Array, ""]
    m_a_bar: Float[Array, ""]


def ribless_guide_surface(
    r: ArrayLike, rho: ArrayLike, sigma: ArrayLike, K: ArrayLike = 0.3
) -> CanopyGeometry:
    """All of eqs 55-61 for one canopy.

    **Arguments:**

    - `r`: characteristic radius (m).
    - `rho`: air density (kg/m^3).
    - `sigma`: cloth mass per area (kg/m^2; `7 * OZ_PER_SQYD_IN_KG_PER_M2` for the
      report's 7 oz/yd^2 nylon).
    - `K`: apparent-mass factor of eq 60.

    **Returns:** a [`CanopyGeometry`][]. For the report's example (r = 2.5 ft,
    rho = 2.378e-3 slug/ft^3, 7 oz/yd^2, K = 0.3) it gives m_p_bar = 0.4746,
    m_e_bar = 0.4193, m_a_bar = 0.1258 (printed: 0.475, 0.419, 0.1257).
    """
    r = jnp.asarray(r)
    rho = jnp.asarray(rho)
    unit = jnp.pi * rho * r**3
    m_e = enclosed_air_mass(r, rho)
    m_p = cloth_mass(r, sigma)
    m_a = apparent_mass(r, rho, K)
    return CanopyGeometry(
        volume=canopy_volume(r),
        surface=canopy_surface(r),
        enclosed_air_mass=m_e,
        cloth_mass=m_p,
        apparent_mass=m_a,
        m_p_bar=m_p / unit,
        m_e_bar=m_e / unit,
        m_a_bar=m_a / unit,
    )
