"""Quantities of interest of one trajectory, shared by Monte Carlo and sensitivities.

One function per system family computes, for one member, a dict of scalars from a
[`Trajectory`][]; batching is vmap's job. All of them are differentiable in the
parameters where the quantity is:

- landing point and time of flight come from the ground event (`t_end`, `y_end`: the
  event's root is found by Newton, so `d t_end / d theta` is exact, see `simulate`);
- means and amplitudes are weighted sums over the saved points;
- peaks are maxima over the saved points (and the end point). With `smooth=True` they
  are the log-sum-exp smooth maximum `m + tau log sum_i w_i exp((x_i - m) / tau)`,
  `tau = smooth_rel |m|` (`m` the plain maximum), which lies within `tau log(points)`
  above the plain maximum and has a gradient that averages the near-maximal points
  instead of jumping between them.

Peaks and amplitudes are sampled at the saved times: use enough save points (the
[`simulate`][] default is 201) to resolve the oscillations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..physics._frames import quat_to_dcm
from ..systems._base import AbstractSystem
from ..systems._canopy import CanopyPayload
from ..systems._descent import PointMassDescent
from ..systems._planar import PlanarParachuteLoad
from ._simulate import Trajectory

__all__ = ["quantities", "quantity_names"]

CANOPY_QUANTITIES = (
    "landing_x_N",
    "landing_y_E",
    "time_of_flight",
    "descent_rate_mean",
    "descent_rate_final",
    "load_factor_peak",
    "swing_max_deg",
    "swing_amplitude_deg",
)
PLANAR_QUANTITIES = (
    "descent_rate_mean",
    "swing_max_deg",
    "swing_amplitude_deg",
    "tangent_force_peak",
    "normal_force_peak",
)
GENERIC_QUANTITIES = ("t_end",)
# point-mass descent: the canopy's landing quantities, the peak drag load
DESCENT_QUANTITIES = CANOPY_QUANTITIES[:6]


def quantity_names(system: AbstractSystem) -> tuple[str, ...]:
    """Names of the quantities [`quantities`][] gives for this kind of system."""
    if isinstance(system, CanopyPayload):
        return CANOPY_QUANTITIES
    if isinstance(system, PlanarParachuteLoad):
        return PLANAR_QUANTITIES
    if isinstance(system, PointMassDescent):
        return DESCENT_QUANTITIES
    return GENERIC_QUANTITIES


def _peak(x, w, smooth: bool, smooth_rel: float):
    """Max of `x` over the points with `w > 0` (plain or log-sum-exp smooth)."""
    masked = jnp.where(w > 0, x, -jnp.inf)
    peak = jnp.max(masked)
    if not smooth:
        return peak
    # The shift m cancels exactly (held constant for stability); the temperature
    # follows the plain peak, so derivatives are those of the function evaluated.
    m = jax.lax.stop_gradient(peak)
    tau = smooth_rel * jnp.maximum(jnp.abs(peak), 1e-12)
    z = jnp.where(w > 0, (x - m) / tau, -jnp.inf)
    return m + tau * jnp.log(jnp.sum(jnp.exp(z)))


def _late_weights(traj: Trajectory, t0, late_fraction: float):
    """Weights of the saved points in the last `late_fraction` of the flight (a
    smooth step two save intervals wide, so the window moves smoothly with t_end)."""
    ts = jnp.where(traj.valid, traj.ts, traj.t_end)
    t_start = traj.t_end - late_fraction * (traj.t_end - t0)
    width = 2.0 * (traj.ts[1] - traj.ts[0])
    return jnp.where(traj.valid, jax.nn.sigmoid((ts - t_start) / width), 0.0)


def _weighted_mean(x, w):
    return jnp.sum(w * x) / jnp.maximum(jnp.sum(w), 1e-300)


def _amplitude(x2_mean):
    """`sqrt(2 mean(x^2))`, with a finite (zero) gradient when there is no swing."""
    ok = x2_mean > 0
    return jnp.where(ok, jnp.sqrt(2.0 * jnp.where(ok, x2_mean, 1.0)), 0.0)


def _swing_angle(quat):
    """Angle of the body x axis (the lines) from the vertical (rad); the double-where
    keeps its gradient finite when hanging straight (angle zero)."""
    R = quat_to_dcm(quat / jnp.linalg.norm(quat))
    hh = R[0, 0] ** 2 + R[1, 0] ** 2
    ok = hh > 0
    s = jnp.arctan2(jnp.sqrt(jnp.where(ok, hh, 1.0)), R[2, 0])
    return jnp.where(ok, s, jnp.where(R[2, 0] >= 0, 0.0, jnp.pi))


def _canopy(system, traj, t0, controls, smooth, smooth_rel, late_fraction):
    out = traj.outputs(system, controls)
    end = system.outputs(traj.t_end, traj.y_end, controls)
    w = traj.valid.astype(traj.ys.dtype)
    tof = traj.t_end - t0
    h0 = -traj.ys[0, 2]
    load = jnp.concatenate([out["load_factor"], end["load_factor"][None]])
    w_end = jnp.concatenate([w, jnp.ones(1, w.dtype)])
    ys = jnp.where(traj.valid[:, None], traj.ys, traj.ys[0][None, :])
    swing = jax.vmap(_swing_angle)(ys[:, 3:7])
    wl = _late_weights(traj, t0, late_fraction)
    return {
        "landing_x_N": traj.y_end[0],
        "landing_y_E": traj.y_end[1],
        "time_of_flight": tof,
        "descent_rate_mean": (h0 + traj.y_end[2]) / tof,
        "descent_rate_final": end["velocity_ned"][2],
        "load_factor_peak": _peak(load, w_end, smooth, smooth_rel),
        "swing_max_deg": jnp.degrees(_peak(swing, w, smooth, smooth_rel)),
        "swing_amplitude_deg": jnp.degrees(_amplitude(_weighted_mean(swing**2, wl))),
    }


def _descent(system, traj, t0, controls, smooth, smooth_rel, late_fraction):
    out = traj.outputs(system, controls)
    end = system.outputs(traj.t_end, traj.y_end, controls)
    w = traj.valid.astype(traj.ys.dtype)
    tof = traj.t_end - t0
    sf = jnp.concatenate([out["specific_force_body"], end["specific_force_body"][None]])
    load = jnp.sqrt(jnp.sum(sf**2, axis=1)) / system.g
    w_end = jnp.concatenate([w, jnp.ones(1, w.dtype)])
    return {
        "landing_x_N": traj.y_end[0],
        "landing_y_E": traj.y_end[1],
        "time_of_flight": tof,
        "descent_rate_mean": (-traj.ys[0, 2] + traj.y_end[2]) / tof,
        "descent_rate_final": traj.y_end[5],
        "load_factor_peak": _peak(load, w_end, smooth, smooth_rel),
    }


def _planar(system, traj, t0, controls, smooth, smooth_rel, late_fraction):
    out = traj.outputs(system, controls)
    w = traj.valid.astype(traj.ys.dtype)
    wl = _late_weights(traj, t0, late_fraction)
    theta = out["alpha_plus_beta"]
    return {
        "descent_rate_mean": _weighted_mean(out["descent_rate"], wl),
        "swing_max_deg": jnp.degrees(_peak(jnp.abs(theta), w, smooth, smooth_rel)),
        "swing_amplitude_deg": jnp.degrees(_amplitude(_weighted_mean(theta**2, wl))),
        "tangent_force_peak": _peak(out["tangent_force"], w, smooth, smooth_rel),
        "normal_force_peak": _peak(jnp.abs(out["normal_force"]), w, smooth, smooth_rel),
    }


def quantities(
    system: AbstractSystem,
    traj: Trajectory,
    t0,
    controls=None,
    *,
    smooth: bool = False,
    smooth_rel: float = 1e-3,
    late_fraction: float = 0.5,
) -> dict[str, jax.Array]:
    """Quantities of interest of one trajectory of `system`.

    **Arguments:**

    - `system`, `traj`: the member's system and its [`Trajectory`][] from `t0`.
    - `controls`: the controls it was simulated with.
    - `smooth`: smooth (log-sum-exp) peaks, for derivatives; `smooth_rel` sets their
      temperature relative to the peak (bias at most `smooth_rel |peak| log(points)`).
    - `late_fraction`: the last fraction of the flight over which amplitudes and
      mean rates of the planar system are taken (past the release transient).

    **Returns:** a dict of scalars, names from [`quantity_names`][]:

    - canopy-payload: `landing_x_N`, `landing_y_E` (m, NED, where the ground event
      stopped the run), `time_of_flight` (s), `descent_rate_mean` (height lost / time
      of flight), `descent_rate_final` (m/s at impact), `load_factor_peak` (peak
      |specific force| / g at the koush, the peak load the risers carry),
      `swing_max_deg` (peak angle of the lines from the vertical), `swing_amplitude_deg`
      (`sqrt(2 mean(swing^2))` over the late flight: the amplitude of a planar swing);
    - planar: `descent_rate_mean` (late flight), `swing_max_deg` (peak |theta|, the
      axis from the vertical), `swing_amplitude_deg` (`sqrt(2 mean(theta^2))`, late),
      `tangent_force_peak`, `normal_force_peak` (system units);
    - point-mass descent: the canopy's first six (`load_factor_peak`: the peak drag
      over the weight, the opening shock);
    - other systems: `t_end`.

    Landing quantities of a member that did not reach the ground are those of its end
    point; callers mask them with `traj.impacted`.
    """
    t0 = jnp.asarray(t0, traj.ys.dtype)
    args = (system, traj, t0, controls, smooth, smooth_rel, late_fraction)
    if isinstance(system, CanopyPayload):
        return _canopy(*args)
    if isinstance(system, PlanarParachuteLoad):
        return _planar(*args)
    if isinstance(system, PointMassDescent):
        return _descent(*args)
    return {"t_end": traj.t_end}
