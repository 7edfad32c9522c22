"""Release conditions by name: initial-state entries a Monte Carlo may spread.

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

A name `release.X` replaces one user-level quantity of the nominal initial state and
rebuilds the flat state (one member; vmap for batches):

- canopy-payload: `release.altitude` (m), `release.x_N`, `release.y_E` (m),
  `release.theta_deg`, `release.gamma_deg`, `release.phi_deg` (the paper's swing
  angles, docs/model/frames.md), `release.speed` (m/s: magnitude of the ground-relative
  velocity, its NED direction kept), `release.p`, `release.q`, `release.r` (rad/s).
  Changing the attitude keeps the NED velocity (the koush's motion at release).
- planar: `release.alpha_deg`, `release.beta_deg`, `release.theta_rate_deg` (per the
  system's time unit), `release.speed_ratio` (speed / v_0 of the member's system).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax.numpy as jnp

from ..physics._frames import quat_to_dcm, seed_angles_from_quat
from ..systems._base import AbstractSystem
from ..systems._canopy import CanopyPayload, canopy_initial_state
from ..systems._planar import PlanarParachuteLoad

__all__ = ["RELEASE_PREFIX", "apply_release", "release_names", "release_values"]

RELEASE_PREFIX = "release."
_CANOPY = ("altitude", "x_N", "y_E", "theta_deg", "gamma_deg", "phi_deg", "speed",
           "p", "q", "r")  # fmt: skip
_PLANAR = ("alpha_deg", "beta_deg", "theta_rate_deg", "speed_ratio")


def release_names(system: AbstractSystem) -> tuple[str, ...]:
    """The release-condition names available for this kind of system."""
    if isinstance(system, CanopyPayload):
        return tuple(RELEASE_PREFIX + n for n in _CANOPY)
    if isinstance(system, PlanarParachuteLoad):
        return tuple(RELEASE_PREFIX + n for n in _PLANAR)
    return ()


def check_release_names(system: AbstractSystem, names: Sequence[str]) -> None:
    known = release_names(system)
    bad = [n for n in names if n not in known]
    if bad:
        raise ValueError(
            f"unknown release condition(s) {bad} for {type(system).__name__}; known: "
            f"{list(known)}"
        )


def _canopy_release(y0, given):
    q = y0[3:7] / jnp.linalg.norm(y0[3:7])
    pos = y0[:3]
    angles = jnp.stack(seed_angles_from_quat(q))
    v_ned = quat_to_dcm(q) @ y0[7:10]
    omega = y0[10:13]
    if "altitude" in given:
        pos = pos.at[2].set(-given["altitude"])
    for i, k in ((0, "x_N"), (1, "y_E")):
        if k in given:
            pos = pos.at[i].set(given[k])
    for i, k in enumerate(("theta_deg", "gamma_deg", "phi_deg")):
        if k in given:
            angles = angles.at[i].set(jnp.deg2rad(given[k]))
    if "speed" in given:
        v_ned = v_ned * (given["speed"] / jnp.linalg.norm(v_ned))
    for i, k in enumerate(("p", "q", "r")):
        if k in given:
            omega = omega.at[i].set(given[k])
    return canopy_initial_state(
        pos, seed_angles=angles, velocity_ned=v_ned, omega_body=omega
    )


def _planar_release(system, y0, given):
    vx, vy, w, theta = y0[0], y0[1], y0[2], y0[3]
    alpha = jnp.arctan2(-vy, vx)
    beta = theta - alpha
    ratio = jnp.sqrt(vx**2 + vy**2) / system.v0()
    if "alpha_deg" in given:
        alpha = jnp.deg2rad(given["alpha_deg"])
    if "beta_deg" in given:
        beta = jnp.deg2rad(given["beta_deg"])
    if "theta_rate_deg" in given:
        w = jnp.deg2rad(given["theta_rate_deg"])
    if "speed_ratio" in given:
        ratio = given["speed_ratio"]
    return system.initial_state(alpha, beta, w, ratio * system.v0())


def apply_release(system: AbstractSystem, y0, names: Sequence[str], values):
    """The initial state with the named release conditions replaced (one member).

    **Arguments:**

    - `system`: the member's system (the planar speed ratio needs its `v_0`).
    - `y0`: the nominal flat initial state.
    - `names`: release names (`release.*`, see the module notes).
    - `values`: their values, shape `(len(names),)`.

    **Returns:** the new flat state (`y0` itself when `names` is empty).
    """
    if not names:
        return jnp.asarray(y0)
    check_release_names(system, names)
    y0 = jnp.asarray(y0, dtype=float)
    given = {n[len(RELEASE_PREFIX) :]: values[i] for i, n in enumerate(names)}
    if isinstance(system, CanopyPayload):
        return _canopy_release(y0, given)
    return _planar_release(system, y0, given)


def _canopy_values(y0):
    q = y0[3:7] / jnp.linalg.norm(y0[3:7])
    th, ga, ph = seed_angles_from_quat(q)
    v_ned = quat_to_dcm(q) @ y0[7:10]
    return {
        "altitude": -y0[2], "x_N": y0[0], "y_E": y0[1],
        "theta_deg": jnp.rad2deg(th), "gamma_deg": jnp.rad2deg(ga),
        "phi_deg": jnp.rad2deg(ph), "speed": jnp.linalg.norm(v_ned),
        "p": y0[10], "q": y0[11], "r": y0[12],
    }  # fmt: skip


def _planar_values(system, y0):
    vx, vy, w, theta = y0[0], y0[1], y0[2], y0[3]
    alpha = jnp.arctan2(-vy, vx)
    return {
        "alpha_deg": jnp.rad2deg(alpha),
        "beta_deg": jnp.rad2deg(theta - alpha),
        "theta_rate_deg": jnp.rad2deg(w),
        "speed_ratio": jnp.sqrt(vx**2 + vy**2) / system.v0(),
    }


def release_values(system: AbstractSystem, y0, names: Sequence[str]):
    """The named release conditions of a state (the inverse of [`apply_release`][]).

    **Returns:** an array of shape `(len(names),)`.
    """
    check_release_names(system, names)
    if not names:
        return jnp.zeros((0,))
    y0 = jnp.asarray(y0, dtype=float)
    if isinstance(system, CanopyPayload):
        vals = _canopy_values(y0)
    else:
        vals = _planar_values(system, y0)
    return jnp.stack([vals[n[len(RELEASE_PREFIX) :]] for n in names])
