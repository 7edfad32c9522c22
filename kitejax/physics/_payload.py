"""Compose the mass properties of a canopy and its payload at the koush.

The payload rides the main canopy's koush O (docs/model/kirchhoff.md); its mass is part
of the canopy body's mass properties. Everything is expressed about O in the canopy's
body axes (x from the canopy towards the koush, so a payload hanging below the koush
sits at `+x`). Inertia vectors are `[J_xx, J_yy, J_zz, J_xy, J_xz, J_yz]` with products
of inertia `J_xy = integral x y dm` (see `kitejax.physics._bodies`).

All functions are differentiable in every input (use them inside a fit to make the
payload mass a parameter).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from .._custom_types import Vec6
from ._bodies import MassProperties

__all__ = [
    "compose_mass_properties",
    "point_mass",
    "point_mass_inertia",
    "rigid_payload",
    "shift_inertia_to_point",
]


def point_mass_inertia(
    mass: Float[ArrayLike, ""], position: Float[ArrayLike, " 3"]
) -> Vec6:
    """Inertia vector about O of a point mass at `position` (body axes).

    **Returns:** `m [y^2 + z^2, x^2 + z^2, x^2 + y^2, x y, x z, y z]`.
    """
    m = jnp.asarray(mass, dtype=float)
    x, y, z = (jnp.asarray(position, dtype=float)[k] for k in range(3))
    return m * jnp.stack(
        [y * y + z * z, x * x + z * z, x * x + y * y, x * y, x * z, y * z]
    )


def shift_inertia_to_point(
    mass, inertia_cm: Float[ArrayLike, " 6"], position_cm: Float[ArrayLike, " 3"]
) -> Vec6:
    """Parallel-axis theorem: inertia about O of a body whose centre of mass is at
    `position_cm` and whose inertia about its centre of mass is `inertia_cm` (both in
    the canopy's body axes)."""
    return jnp.asarray(inertia_cm, dtype=float) + point_mass_inertia(mass, position_cm)


def point_mass(mass, position=(0.0, 0.0, 0.0)) -> _Part:
    """A point-mass payload at `position` (m, body axes; default: at the koush)."""
    position = jnp.asarray(position, dtype=float)
    if position.shape != (3,):
        raise ValueError(f"payload position must have shape (3,), got {position.shape}")
    m = jnp.asarray(mass, dtype=float)
    # A point mass at O has zero inertia about O: MassProperties requires positive
    # moments, so point masses are composed through `compose_mass_properties` only.
    return _Part(m, position, point_mass_inertia(m, position))


def rigid_payload(mass, position_cm, inertia_cm) -> _Part:
    """A rigid payload: mass, centre of mass (body axes) and its inertia about its own
    centre of mass `[J_xx, J_yy, J_zz, J_xy, J_xz, J_yz]` (body axes)."""
    position_cm = jnp.asarray(position_cm, dtype=float)
    inertia_cm = jnp.asarray(inertia_cm, dtype=float)
    if inertia_cm.shape != (6,):
        raise ValueError(f"payload inertia must have shape (6,), got {inertia_cm.shape}")
    m = jnp.asarray(mass, dtype=float)
    return _Part(m, position_cm, shift_inertia_to_point(m, inertia_cm, position_cm))


class _Part:
    """Mass properties of one part about O (unvalidated; becomes a MassProperties when
    composed). Plain class so that a point mass at O (zero inertia) is allowed."""

    def __init__(self, mass, r_c, inertia):
        self.mass, self.r_c, self.inertia = mass, r_c, inertia


def compose_mass_properties(*parts) -> MassProperties:
    """Total mass properties about O of several parts (canopy, payload, ...).

    **Arguments:**

    - `parts`: [`MassProperties`][] or parts from [`point_mass`][] /
      [`rigid_payload`][], all about the same O in the same axes.

    **Returns:** a validated [`MassProperties`][]: total mass, combined centre of mass
    `sum(m_k r_k) / sum(m_k)` and the sum of the inertias about O.
    """
    if not parts:
        raise ValueError("compose_mass_properties needs at least one part")
    mass = sum(jnp.asarray(p.mass) for p in parts)
    moment = sum(jnp.asarray(p.mass) * jnp.asarray(p.r_c) for p in parts)
    inertia = sum(jnp.asarray(p.inertia) for p in parts)
    return MassProperties(mass, moment / mass, inertia)
