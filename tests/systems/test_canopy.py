"""The 6-DOF canopy-with-payload system against independent references.

- conservation of kinetic energy 0.5 nu^T (M_RB + Lambda) nu and of the impulse (linear
  and angular, inertial frame) with no gravity, aerodynamics or wind;
- mirror symmetry through the glide plane;
- steady vertical descent of an axisymmetric canopy -> sqrt(2 W / (rho S C_T0));
- Galilean invariance in uniform wind;
- planar restriction: modes of the 6-DOF linearisation == a hand-derived 3-DOF
  Kirchhoff model;
- scipy DOP853 with an independent numpy right-hand side on a tumbling case, and the
  convergence order of a fixed-step solve;
- gradients of a trajectory loss w.r.t. every lambda_ij, aero weight, mass property,
  wind parameter and control value vs central finite differences (start in axial flow);
- vmap (ensemble) == loop, no retrace for new parameter values, and input errors.

All runs of the main test system share jitted functions (one compile each).
"""

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import kitejax as kj
from kitejax.analysis._ensemble import batch_parameters, simulate_ensemble
from kitejax.analysis._linearise import linearise, trim
from kitejax.physics._aero import AxisymmetricAero, seed_main_canopy_aero
from kitejax.physics._atmosphere import ISA, ConstantDensity
from kitejax.physics._bodies import LAMBDA_NAMES, ApparentMass, MassProperties
from kitejax.physics._controls import ControlSchedule
from kitejax.physics._frames import dcm_to_quat, quat_to_dcm
from kitejax.physics._payload import compose_mass_properties, rigid_payload
from kitejax.physics._wind import ConstantWind
from kitejax.systems._canopy import CanopyPayload, canopy_initial_state

LAMBDAS = dict(
    lambda_11=82.03, lambda_12=-14.26, lambda_16=58.10, lambda_22=17.97,
    lambda_26=-99.98, lambda_33=14.95, lambda_34=4.49, lambda_35=86.72,
    lambda_44=123.47, lambda_45=97.10, lambda_55=944.44, lambda_66=609.35,
)  # fmt: skip

# The ram-air test article of data/systems/canopy_payload.toml as plain numbers: the
# project builds its system from them (`_build`), the numpy reference (`_numpy_rhs`)
# builds its own mass matrices and coefficients from the same numbers.
RAM_AIR = dict(
    canopy=(6.0, (-4.5, 0.0, 0.0), (43.5, 161.5, 129.5, 0.0, 0.0, 0.0)),  # J about O
    payload=(100.0, (0.4, 0.0, 0.0), (4.17, 7.4, 7.4, 0.0, 0.0, 0.0)),  # J about its cm
    lambdas=LAMBDAS,
    S=30.0, l_D=5.8,
    # Coefficient terms {(alpha, beta, delta, deltaDelta) exponents: weight}.
    C_x={(0, 0, 0, 0): 1.6645, (1, 0, 0, 0): -1.0, (0, 0, 1, 0): 0.25,
         (0, 2, 0, 0): 0.1},
    C_y={(0, 0, 0, 0): -0.6896, (1, 0, 0, 0): 0.6, (0, 0, 1, 0): 0.3},
    C_z={(0, 1, 0, 0): 0.4, (0, 0, 0, 1): 0.4},  # (C_z0 + 0 alpha)(beta + deltaDelta)
    m_x={(0, 1, 0, 0): 0.04, (0, 0, 0, 1): 0.08},
    m_y={(0, 1, 0, 0): 0.0, (0, 0, 0, 1): 0.0},
    m_z={(0, 0, 0, 0): -1.2893, (1, 0, 0, 0): 1.0, (0, 0, 1, 0): -0.05},
)  # fmt: skip


def _build(inp, wind):
    """The project's CanopyPayload from the plain numbers of `RAM_AIR`-like inputs."""
    Cx, Cy = np.zeros((4, 4)), np.zeros((5, 5))
    for (i, j, k, _), w in inp["C_x"].items():
        if j == 0:
            Cx[i, k] = w
    for (i, _, k, _), w in inp["C_y"].items():
        Cy[i, k] = w
    name = kj.monomial_name
    aero = seed_main_canopy_aero(
        inp["S"], l_D=inp["l_D"], C_x=Cx, C_x4=inp["C_x"].get((0, 2, 0, 0), 0.0),
        C_y=Cy, C_z0=inp["C_z"][(0, 1, 0, 0)], C_z1=inp["C_z"].get((1, 1, 0, 0), 0.0),
        m_x={name(e): w for e, w in inp["m_x"].items()},
        m_y={name(e): w for e, w in inp["m_y"].items()},
        m_z={name(e): w for e, w in inp["m_z"].items()}, beta="smooth",
    )  # fmt: skip
    body = compose_mass_properties(
        MassProperties(*inp["canopy"]), rigid_payload(*inp["payload"])
    )
    lam = ApparentMass.from_entries(**inp["lambdas"])
    return CanopyPayload(body, lam, aero, ISA(), wind)


def ram_air(wind_speed=0.0, wind_dir=270.0):
    """The ram-air test article of data/systems/canopy_payload.toml, built in Python."""
    return _build(RAM_AIR, ConstantWind(wind_speed, wind_dir))


SYS = ram_air()
CTRL0 = ControlSchedule([0.0, 2.0, 4.0, 60.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])
Y_GLIDE = canopy_initial_state(
    (0.0, 0.0, -1000.0), seed_angles=(0.3, 0.1, 0.0), v_body=(4.5, 10.0, 0.5),
    omega_body=(0.05, -0.1, 0.2),
)  # fmt: skip


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=1)
def sim_main(system, y0, controls, ts):
    return kj.simulate(system, y0, ts[0], ts[-1], ts=ts, controls=controls,
                       rtol=1e-10, atol=1e-10)  # fmt: skip


def _no_forces(system):
    names = [n for n in system.parameter_names()
             if n.startswith(("C_", "m_x", "m_y", "m_z"))]  # fmt: skip
    return system.with_parameters(names + ["g"], jnp.zeros(len(names) + 1))


def _impulse_inertial(system, y):
    R = np.asarray(quat_to_dcm(y[3:7] / np.linalg.norm(y[3:7])))
    P = np.asarray(system.mass_matrix()) @ np.asarray(y[7:13])
    P_lin = R @ P[:3]
    # Angular impulse about the fixed origin: R P_a + x_O x (R P_l).
    P_ang = R @ P[3:] + np.cross(np.asarray(y[:3]), P_lin)
    return P_lin, P_ang


def test_energy_and_impulse_conserved_full_lambda():
    sysm = _no_forces(SYS)
    # Full (every entry nonzero) apparent-mass matrix: 12 seed entries + the rest.
    rng = np.random.default_rng(3)
    up = np.asarray(sysm.apparent_mass.upper) + rng.uniform(-3, 3, 21)
    sysm = sysm.with_parameters(LAMBDA_NAMES, jnp.asarray(up))
    assert np.all(np.asarray(sysm.apparent_mass.upper) != 0)
    y0 = canopy_initial_state(
        (0.0, 0.0, -5000.0),
        seed_angles=(0.4, -0.3, 1.0),
        v_body=(3.0, -2.0, 1.5),
        omega_body=(1.5, -0.8, 0.6),
    )
    ts = jnp.linspace(0.0, 60.0, 41)
    tr = sim_main(sysm, y0, CTRL0, ts)
    assert bool(tr.success)
    M = np.asarray(sysm.mass_matrix())
    E = [0.5 * y[7:] @ M @ y[7:] for y in np.asarray(tr.ys)]
    # Many rotation periods: |omega| ~ 1.8 rad/s over 60 s is ~17 turns.
    np.testing.assert_allclose(E, E[0], rtol=1e-8)
    P0 = _impulse_inertial(sysm, np.asarray(tr.ys[0]))
    for y in np.asarray(tr.ys)[::8]:
        P = _impulse_inertial(sysm, y)
        np.testing.assert_allclose(P[0], P0[0], atol=1e-7 * np.linalg.norm(P0[0]))
        np.testing.assert_allclose(P[1], P0[1], atol=1e-7 * np.linalg.norm(P0[1]))
    # The motion is far from trivial: the attitude changes a lot.
    assert np.max(np.abs(np.asarray(tr.ys[:, 3:7]) - np.asarray(y0[3:7]))) > 0.5


_MI = np.diag([1.0, -1.0, 1.0])  # NED mirror y_E -> -y_E
_MB = np.diag([1.0, 1.0, -1.0])  # body mirror z -> -z


def _mirror(y):
    y = np.asarray(y)
    R = np.asarray(quat_to_dcm(y[3:7] / np.linalg.norm(y[3:7])))
    q = np.asarray(dcm_to_quat(_MI @ R @ _MB))
    if q @ y[3:7] < 0:
        q = -q
    pos = _MI @ y[:3]
    v = _MB @ y[7:10]
    w = -(_MB @ y[10:13])  # pseudo-vector: det(M) M w
    return np.concatenate([pos, q, v, w])


def _glide_plane_state():
    # Glide plane = NED N-D plane: z_b = e_E, x_b = sin(th) e_N + cos(th) e_D
    # (3-2-1 angles yaw 0, pitch th - 90 deg, roll -90 deg), here th = 0.1.
    th = 0.1
    return canopy_initial_state(
        (0.0, 0.0, -1000.0),
        euler321=(0.0, th - math.pi / 2, -math.pi / 2),
        v_body=(4.0, 9.0, 0.0),
        omega_body=(0.0, 0.0, 0.3),
    )


def test_mirror_symmetry_glide_plane():
    y0 = _glide_plane_state()
    R0 = np.asarray(quat_to_dcm(y0[3:7]))
    assert abs(R0[1, 0]) < 1e-14 and abs(R0[1, 1]) < 1e-14  # body x, y in N-D plane
    ts = jnp.linspace(0.0, 20.0, 41)
    tr = sim_main(SYS, y0, CTRL0, ts)
    ys = np.asarray(tr.ys)
    # Symmetric start: stays in the glide plane (w, p, q and y_E stay zero).
    assert np.max(np.abs(ys[:, [1, 9, 10, 11]])) < 1e-9
    # Asymmetric start and its mirror image.
    ya = canopy_initial_state(
        (10.0, 5.0, -1000.0),
        seed_angles=(0.3, 0.2, 0.5),
        v_body=(4.0, 9.0, 1.0),
        omega_body=(0.2, -0.1, 0.3),
    )
    ta = np.asarray(sim_main(SYS, ya, CTRL0, ts).ys)
    tb = np.asarray(sim_main(SYS, jnp.asarray(_mirror(ya)), CTRL0, ts).ys)
    for a, b in zip(ta, tb, strict=True):
        np.testing.assert_allclose(_mirror(a), b, atol=1e-7)
    assert np.max(np.abs(ta[:, 9] - ta[0, 9])) > 0.1  # really moving out of plane


def test_galilean_uniform_wind():
    W = 7.0
    sys_w = SYS.with_parameters(
        ["wind.speed", "wind.direction_deg"], jnp.array([W, 200.0])
    )
    Wn = np.asarray(sys_w.wind.velocity(0.0))
    ts = jnp.linspace(0.0, 20.0, 41)
    t0 = np.asarray(sim_main(SYS, Y_GLIDE, CTRL0, ts).ys)
    # Same motion relative to the air: add the wind to the ground velocity.
    R = np.asarray(quat_to_dcm(Y_GLIDE[3:7]))
    y0w = np.asarray(Y_GLIDE).copy()
    y0w[7:10] += R.T @ Wn
    tw = np.asarray(sim_main(sys_w, jnp.asarray(y0w), CTRL0, ts).ys)
    np.testing.assert_allclose(tw[:, 3:7], t0[:, 3:7], atol=1e-8)
    np.testing.assert_allclose(tw[:, 10:], t0[:, 10:], atol=1e-8)
    for k, (a, b) in enumerate(zip(tw, t0, strict=True)):
        Rk = np.asarray(quat_to_dcm(a[3:7]))
        np.testing.assert_allclose(a[7:10] - Rk.T @ Wn, b[7:10], atol=1e-7)
        np.testing.assert_allclose(a[:3] - Wn * float(ts[k]), b[:3], atol=1e-6)


def _round(atmosphere):
    body = compose_mass_properties(
        MassProperties(8.0, [-6.0, 0, 0], [30.0, 330.0, 330.0, 0, 0, 0]),
        rigid_payload(90.0, [0.3, 0, 0], [3.0, 5.0, 5.0, 0, 0, 0]),
    )
    aero = AxisymmetricAero(50.0, [0.8, 0.0, -0.4], [0.5], [0.3], r_D=(-6.5, 0.0, 0.0))
    lam = ApparentMass.axisymmetric(
        lambda_11=60.0, lambda_22=20.0, lambda_26=-120.0, lambda_55=900.0
    )
    return CanopyPayload(body, lam, aero, atmosphere)


@pytest.mark.parametrize("atm", ["constant", pytest.param("isa", marks=pytest.mark.slow)])
def test_steady_vertical_descent_axisymmetric(atm):
    atmosphere = ConstantDensity(1.0) if atm == "constant" else ISA()
    sysm = _round(atmosphere)
    y0 = canopy_initial_state(
        (0.0, 0.0, -3000.0), seed_angles=(0.05, -0.03, 0.0), v_body=(2.0, 0.3, 0.0)
    )
    ts = jnp.linspace(0.0, 80.0, 81)
    tr = kj.simulate(sysm, y0, 0.0, 80.0, ts=ts, rtol=1e-10, atol=1e-10)
    out = tr.outputs(sysm)
    W = float(sysm.body.mass) * 9.80665
    rho = np.asarray(out["density"][-1])
    v_ref = math.sqrt(2 * W / (rho * 50.0 * 0.8))
    v_sink = float(out["velocity_ned"][-1, 2])
    if atm == "constant":
        np.testing.assert_allclose(v_sink, v_ref, rtol=1e-8)
    else:
        # ISA: the density grows as it descends, so the canopy decelerates slowly
        # (quasi-steady, about 2e-4 from the formula); with that deceleration u' the
        # axial balance (m + lambda_11) u' = W - q S C_T0 holds exactly.
        np.testing.assert_allclose(v_sink, v_ref, rtol=5e-4)
        u_dot = float(sysm.vector_field(0.0, tr.ys[-1], None)[7])
        assert u_dot < 0
        W_eff = W - (float(sysm.body.mass) + 60.0) * u_dot
        np.testing.assert_allclose(
            v_sink, math.sqrt(2 * W_eff / (rho * 50.0 * 0.8)), rtol=1e-7
        )
    # And it settled to hanging vertically (swing damped).
    assert abs(float(out["seed_angles"][-1, 0])) < 1e-4
    if atm == "isa":
        assert abs(float(out["velocity_ned"][0, 2]) - v_ref) > 1.0


def _planar_model(inp):
    """Hand-derived 3-DOF Kirchhoff model in the glide plane (no wind, delta = 0).

    States (u, v, r, theta): velocity of O in body x (down the axis) and y (forward),
    pitch rate about body z, and theta the angle of body x from NED down (x_b =
    sin(theta) e_N + cos(theta) e_D, y_b = cos(theta) e_N - sin(theta) e_D, z_b = e_E,
    so theta' = r). Momenta P = M3 (u, v, r) with the 3x3 (u, v, r) block of
    M_RB + Lambda (assembled in the test from the inputs); Kirchhoff in the plane:
        P_u' - r P_v = F_u,   P_v' + r P_u = F_v,   P_r' + u P_v - v P_u = M_r.
    Gravity m g (cos theta, -sin theta) at r_c; aerodynamics at r_D = (-l_D, 0, 0) with
    alpha = atan2(|v_Dy|, v_Dx), v_D = (u, v - l_D r), beta = 0, monomials by hand.
    """
    idx = [0, 1, 5]
    M_RB, Lam, m, rc = _numpy_matrices(inp)
    Mt = (M_RB + Lam)[np.ix_(idx, idx)]
    xc, yc = rc[:2]
    lD, S = inp["l_D"], inp["S"]
    L = math.sqrt(4 * S / math.pi)
    g = 9.80665

    def coeff(name, alpha):
        # beta = delta = deltaDelta = 0 in the plane
        return sum(w * alpha**i for (i, j, k, l_), w in inp[name].items()
                   if j == k == l_ == 0)  # fmt: skip

    def f(x, rho):
        u, v, r, th = x
        vDy = v - lD * r
        V2 = u**2 + vDy**2
        alpha = jnp.arctan2(jnp.sqrt(vDy**2), u)
        q = 0.5 * rho * V2
        Fx = -q * S * coeff("C_x", alpha)
        Fy = -q * S * coeff("C_y", alpha)
        Mz = -lD * Fy + q * S * L * coeff("m_z", alpha)
        gx, gy = m * g * jnp.cos(th), -m * g * jnp.sin(th)
        Mz = Mz + (xc * gy - yc * gx)
        P = jnp.asarray(Mt) @ jnp.stack([u, v, r])
        rhs = jnp.stack(
            [Fx + gx + r * P[1], Fy + gy - r * P[0], Mz - u * P[1] + v * P[0]]
        )
        nud = jnp.linalg.solve(jnp.asarray(Mt), rhs)
        return jnp.concatenate([nud, r[None]])

    return f


def test_planar_restriction_modes():
    y0 = _glide_plane_state()
    eq = trim(SYS, y0)
    assert bool(eq.success)
    y = np.asarray(eq.y)
    assert np.max(np.abs(y[[9, 10, 11]])) < 1e-10  # in-plane trim
    lin = linearise(SYS, eq.y)
    lam6 = np.linalg.eigvals(np.asarray(lin.A))
    # The same trim in the 3-DOF model's variables.
    R = np.asarray(quat_to_dcm(eq.y[3:7]))
    theta = math.atan2(R[0, 0], R[2, 0])  # x_b = sin(th) e_N + cos(th) e_D
    assert abs(R[1, 0]) < 1e-12
    x3 = jnp.array([y[7], y[8], y[12], theta])
    rho = float(SYS.atmosphere.density(-y[2]))
    f3 = _planar_model(RAM_AIR)
    np.testing.assert_allclose(np.asarray(f3(x3, rho)[:3]), 0.0, atol=1e-9)
    A3 = np.asarray(jax.jacfwd(f3)(x3, rho))
    lam3 = np.linalg.eigvals(A3)
    for lam in lam3:
        assert np.min(np.abs(lam6 - lam)) < 1e-8 * max(1.0, abs(lam)), (lam, lam6)
    # The remaining 6-DOF modes are lateral (heading included: one zero root).
    assert np.sum(np.abs(lam6) < 1e-9) == 1


def _skew(r):
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def _tensor(J):
    # [J_xx, J_yy, J_zz, J_xy, J_xz, J_yz], products of inertia (integral x y dm).
    return np.array([[J[0], -J[3], -J[4]], [-J[3], J[1], -J[5]], [-J[4], -J[5], J[2]]])


def _numpy_matrices(inp):
    """M_RB and Lambda about the koush, assembled here from the inputs: canopy (inertia
    about O) + rigid payload (inertia about its own centre, shifted by Steiner)."""
    (m1, r1, J1), (m2, r2, J2) = inp["canopy"], inp["payload"]
    r1, r2 = np.asarray(r1), np.asarray(r2)
    m = m1 + m2
    rc = (m1 * r1 + m2 * r2) / m
    J_O = _tensor(J1) + _tensor(J2) + m2 * (r2 @ r2 * np.eye(3) - np.outer(r2, r2))
    M_RB = np.block([[m * np.eye(3), -m * _skew(rc)], [m * _skew(rc), J_O]])
    Lam = np.zeros((6, 6))
    for name, val in inp["lambdas"].items():
        i, j = int(name[7]) - 1, int(name[8]) - 1
        Lam[i, j] = Lam[j, i] = val
    return M_RB, Lam, m, rc


def _isa_rho(h):
    H = 6356766.0 * h / (6356766.0 + h)  # geopotential altitude (US 1976)
    T = 288.15 - 0.0065 * H
    p = 101325.0 * (T / 288.15) ** (9.80665 / (287.05287 * 0.0065))
    return p / (287.05287 * T)


def _dcm(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _kirchhoff_C(p, nu):
    v, w = nu[:3], nu[3:]
    return np.concatenate([np.cross(w, p[:3]), np.cross(w, p[3:]) + np.cross(v, p[:3])])


def _no_wind(h):
    return np.zeros(3), np.zeros(3)


def _numpy_rhs(inp, wind=_no_wind, controls=lambda t: (0.0, 0.0)):
    """Independent numpy implementation of the canopy equations (ISA, smooth sideslip):
    matrices and coefficients from the plain inputs, `wind(h) -> (W, dW/dh)` in NED,
    `controls(t) -> (delta, deltaDelta)`."""
    M_RB, Lam, m, rc = _numpy_matrices(inp)
    M = M_RB + Lam
    rD = np.array([-inp["l_D"], 0.0, 0.0])
    S = inp["S"]
    L = math.sqrt(4 * S / math.pi)  # nominal diameter
    g = 9.80665
    names = ["C_x", "C_y", "C_z", "m_x", "m_y", "m_z"]

    def rhs(t, y):
        q, nu = y[3:7], y[7:]
        v, w = nu[:3], nu[3:]
        R = _dcm(q)
        h = -y[2]
        W, dWdh = wind(h)
        w_b = R.T @ W
        h_dot = -(R @ v)[2]
        w_b_dot = -np.cross(w, w_b) + (R.T @ dWdh) * h_dot
        d, dd = controls(t)
        vD = v - w_b + np.cross(w, rD)
        V = np.linalg.norm(vD)
        x = (math.atan2(math.hypot(vD[1], vD[2]), vD[0]), math.asin(vD[2] / V), d, dd)
        c = [sum(wt * np.prod([xi**e for xi, e in zip(x, ex, strict=True)])
                 for ex, wt in inp[n].items()) for n in names]  # fmt: skip
        qd = 0.5 * _isa_rho(h) * V * V
        F = -qd * S * np.array(c[:3])
        Mo = np.cross(rD, F) + qd * S * L * np.array(c[3:])
        Fg = m * g * (R.T @ np.array([0.0, 0, 1]))
        tau = np.concatenate([F + Fg, Mo + np.cross(rc, Fg)])
        nu_r = np.concatenate([v - w_b, w])
        rhs6 = (tau - _kirchhoff_C(M_RB @ nu, nu) - _kirchhoff_C(Lam @ nu_r, nu_r)
                + Lam[:, :3] @ w_b_dot)  # fmt: skip
        nud = np.linalg.solve(M, rhs6)
        w0, x1, y1, z1 = q
        qdot = 0.5 * np.array([
            -x1 * w[0] - y1 * w[1] - z1 * w[2],
            w0 * w[0] + y1 * w[2] - z1 * w[1],
            w0 * w[1] + z1 * w[0] - x1 * w[2],
            w0 * w[2] + x1 * w[1] - y1 * w[0],
        ]) - 1.0 * (q @ q - 1.0) * q  # fmt: skip
        return np.concatenate([R @ v, qdot, nud])

    return rhs


# A large swing with rotation about all axes. (A full tumble is outside the polynomial
# aerodynamic model's domain: at alpha1 near pi its C_x turns negative, a thrust growing
# with V^2, and both solutions blow up in finite time: a property of the model.)
Y_TUMBLE = canopy_initial_state(
    (0.0, 0.0, -1500.0),
    seed_angles=(0.7, -0.4, 0.3),
    v_body=(4.0, 9.0, -1.0),
    omega_body=(0.3, -0.5, 0.6),
)


def _dop853(rhs, y0, ts, breaks=()):
    """scipy DOP853 at 1e-12, restarted at the control breakpoints (kinks)."""
    ts = np.asarray(ts)
    edges = sorted({ts[0], ts[-1], *[b for b in breaks if ts[0] < b < ts[-1]]})
    out, y = np.empty((len(ts), len(y0))), np.asarray(y0)
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sol = scipy.integrate.solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-12,
                                        atol=1e-12, dense_output=True)  # fmt: skip
        sel = (ts >= a) & (ts <= b)
        out[sel] = sol.sol(ts[sel]).T
        y = sol.y[:, -1]
    return out


# Non-zero controls (same knots as CTRL0: the one trace of sim_main), so that every
# delta and deltaDelta monomial acts.
_KNOTS = [0.0, 2.0, 4.0, 60.0]
_D, _DD = [0.1, 0.3, 0.15, 0.15], [0.05, -0.1, 0.02, 0.02]
CTRL_T = ControlSchedule(_KNOTS, _D, _DD)
JUMPS = jnp.asarray(_KNOTS[1:3])  # step onto the kinks, as the reference does


def _ctrl_np(t):
    return np.interp(t, _KNOTS, _D), np.interp(t, _KNOTS, _DD)


def test_dop853_independent_rhs_tumbling():
    rhs = _numpy_rhs(RAM_AIR, controls=_ctrl_np)
    y0 = np.asarray(Y_TUMBLE)
    # The jax vector field equals the numpy one at the start and mid-ramp.
    for t in (0.0, 1.3):
        f = np.asarray(SYS.vector_field(t, Y_TUMBLE, CTRL_T))
        np.testing.assert_allclose(f, rhs(t, y0), rtol=1e-12, atol=1e-12)
    ts = jnp.linspace(0.0, 15.0, 41)
    tr = kj.simulate(SYS, Y_TUMBLE, 0.0, 15.0, ts=ts, controls=CTRL_T, rtol=1e-10,
                     atol=1e-10, jump_ts=JUMPS)  # fmt: skip
    ref = _dop853(rhs, y0, ts, _KNOTS)
    # Measured (rtol 1e-10 against 1e-12): 1.5e-8 m in position, 7e-10 elsewhere.
    err = np.abs(np.asarray(tr.ys) - ref)
    assert np.max(err[:, :3]) < 5e-7, np.max(err[:, :3])
    assert np.max(err[:, 3:]) < 1e-7, np.max(err[:, 3:])
    # A real oscillation: swing and lateral swing change sign.
    out = tr.outputs(SYS, CTRL_T)
    sa = np.asarray(out["seed_angles"])
    assert np.ptp(sa[:, 0]) > 0.5 and np.ptp(sa[:, 1]) > 0.3
    assert bool(tr.success)


# A variant with every coupling switched on: products of inertia, an off-axis payload,
# all 21 lambda_ij, mixed alpha-delta monomials, in a sheared (power-law) wind.
SHEAR = {
    **RAM_AIR,
    "canopy": (6.0, (-4.5, 0.0, 0.0), (43.5, 161.5, 129.5, 1.5, 0.0, 0.0)),
    "payload": (100.0, (0.4, 0.05, 0.03), (4.17, 7.4, 7.4, 0.1, -0.05, 0.02)),
    "lambdas": {**LAMBDAS, "lambda_13": 2.0, "lambda_14": -1.5, "lambda_15": 3.0,
                "lambda_23": 1.0, "lambda_24": -2.0, "lambda_25": 4.0,
                "lambda_36": -3.0, "lambda_46": 2.5, "lambda_56": -6.0},
    "C_x": {**RAM_AIR["C_x"], (1, 0, 1, 0): 0.2, (0, 0, 2, 0): -0.1},
    "C_y": {**RAM_AIR["C_y"], (2, 0, 1, 0): -0.1},
    "C_z": {(0, 1, 0, 0): 0.4, (0, 0, 0, 1): 0.4, (1, 1, 0, 0): 0.1,
            (1, 0, 0, 1): 0.1},
    "m_y": {(0, 1, 0, 0): 0.02, (0, 0, 0, 1): -0.03},
}  # fmt: skip
_PL = dict(speed_ref=6.0, h_ref=10.0, exponent=0.35, direction_deg=240.0)


def _power_law_np(h):
    d = math.radians(_PL["direction_deg"])
    W = -_PL["speed_ref"] * (h / _PL["h_ref"]) ** _PL["exponent"]
    W = W * np.array([math.cos(d), math.sin(d), 0.0])
    return W, W * _PL["exponent"] / h


@pytest.mark.slow  # ~30 s; the tumbling case of the same check stays in the default run
def test_dop853_independent_rhs_sheared_wind():
    """Every coupling on, in a power-law wind (the R^T dW/dh h' term of w_b')."""
    sysm = _build(SHEAR, kj.PowerLawWind(**_PL))
    rhs = _numpy_rhs(SHEAR, wind=_power_law_np, controls=_ctrl_np)
    y0 = np.array(canopy_initial_state(
        (0.0, 0.0, -300.0), seed_angles=(0.5, -0.3, 0.3), v_body=(4.0, 9.0, -1.0),
        omega_body=(0.3, -0.5, 0.6),
    ))  # fmt: skip
    y0[7:10] += _dcm(y0[3:7]).T @ _power_law_np(300.0)[0]  # start moving with the air
    for t in (0.0, 3.1):
        f = np.asarray(sysm.vector_field(t, jnp.asarray(y0), CTRL_T))
        np.testing.assert_allclose(f, rhs(t, y0), rtol=1e-12, atol=1e-12)
    # The shear term matters here: without it the accelerations differ by far more.
    no_shear = _numpy_rhs(SHEAR, wind=lambda h: (_power_law_np(h)[0], np.zeros(3)),
                          controls=_ctrl_np)  # fmt: skip
    assert np.max(np.abs(no_shear(0.0, y0) - rhs(0.0, y0))) > 1e-2
    ts = jnp.linspace(0.0, 10.0, 21)
    tr = kj.simulate(sysm, jnp.asarray(y0), 0.0, 10.0, ts=ts, controls=CTRL_T,
                     rtol=1e-10, atol=1e-10, jump_ts=JUMPS)  # fmt: skip
    assert bool(tr.success) and not bool(tr.impacted)
    ref = _dop853(rhs, y0, ts, _KNOTS)
    # Measured: 4e-9 m in position, 6e-9 elsewhere.
    err = np.abs(np.asarray(tr.ys) - ref)
    assert np.max(err[:, :3]) < 5e-7, np.max(err[:, :3])
    assert np.max(err[:, 3:]) < 1e-7, np.max(err[:, 3:])
    assert np.ptp(ref[:, 2]) > 30.0  # descends through the shear layer


@eqx.filter_jit
def _fixed_step(system, y0, dt):
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, a: system.vector_field(t, y, None)),
        diffrax.Tsit5(), 0.0, 4.0, dt, y0,
        stepsize_controller=diffrax.ConstantStepSize(), max_steps=400,
    )  # fmt: skip
    return sol.ys[-1]


@pytest.mark.slow
def test_convergence_order_fixed_step():
    ref = scipy.integrate.solve_ivp(
        _numpy_rhs(RAM_AIR),
        (0.0, 4.0),
        np.asarray(Y_TUMBLE),
        method="DOP853",
        rtol=1e-13,
        atol=1e-13,
    ).y[:, -1]
    errs = [np.max(np.abs(np.asarray(_fixed_step(SYS, Y_TUMBLE, dt)) - ref))
            for dt in (0.04, 0.02, 0.01)]  # fmt: skip
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 4.5) and np.all(orders < 6.0), (errs, orders)


GRAD_NAMES = (
    list(LAMBDA_NAMES)
    + [n for n in SYS.parameter_names() if n.startswith(("C_", "m_x", "m_y", "m_z"))]
    + ["mass", "r_c[0]", "r_c[1]", "J_xx", "J_yy", "J_zz", "J_xy", "J_xz", "J_yz",
       "S", "L", "r_D[0]", "wind.speed", "wind.direction_deg"]
)  # fmt: skip
TS_G = jnp.linspace(0.0, 3.0, 41)  # 41 points: the shape sim_main was traced with
_CTRL_G = ControlSchedule([0.0, 1.0, 2.0, 3.0], [0.0] * 4, [0.0] * 4)


def _with(p, ctrl_vals):
    s = SYS.with_parameters(GRAD_NAMES, p)
    # Control values are leaves of the schedule (differentiable): replace them.
    ctrl = eqx.tree_at(
        lambda c: (c.delta, c.delta_delta), _CTRL_G, (ctrl_vals[:4], ctrl_vals[4:])
    )
    return s, ctrl


def _loss_of_ys(ys, y0):
    # Positions, attitude and rates over the run (the flow angles, including the
    # safe alpha1 at the axial start, enter through the aerodynamics).
    return jnp.sum((ys[:, :3] - y0[None, :3]) ** 2) * 1e-2 + jnp.sum(jnp.sin(ys[:, 3:]))


def _loss(p, ctrl_vals, y0):
    s, ctrl = _with(p, ctrl_vals)
    tr = kj.simulate(s, y0, 0.0, 3.0, ts=TS_G, controls=ctrl, rtol=1e-10, atol=1e-10)
    return _loss_of_ys(tr.ys, y0)


_grad_jit = jax.jit(jax.grad(_loss, argnums=(0, 1)))


def _loss_fd(p, ctrl_vals, y0):
    # Same discrete solve through the already compiled sim_main (no new trace).
    s, ctrl = _with(jnp.asarray(p), jnp.asarray(ctrl_vals))
    return float(_loss_of_ys(sim_main(s, y0, ctrl, TS_G).ys, y0))


def _grad_setup(start):
    p0 = SYS.get_parameters(GRAD_NAMES).at[GRAD_NAMES.index("wind.speed")].set(4.0)
    c0 = jnp.array([0.0, 0.2, 0.3, 0.1, 0.0, 0.05, 0.1, -0.05])
    skip = set()
    if start == "axial":
        # Hanging, purely axial flow relative to the air (4 m/s wind from 270 deg):
        # alpha1 = 0 exactly at the start.
        s4 = SYS.with_parameters(["wind.speed"], jnp.array([4.0]))
        W = np.asarray(s4.wind.velocity(800.0))
        y0 = canopy_initial_state(
            (0.0, 0.0, -800.0),
            seed_angles=(0.0, 0.0, 0.0),
            velocity_ned=W + np.array([0.0, 0.0, 6.0]),
        )
        s0 = SYS.with_parameters(GRAD_NAMES, p0)
        assert float(s0.outputs(0.0, y0, None)["alpha1"]) == 0.0
    else:
        y0 = Y_GLIDE
    gp, gc = _grad_jit(p0, c0, y0)
    g = np.concatenate([np.asarray(gp), np.asarray(gc)])
    assert np.all(np.isfinite(g))
    x0 = np.concatenate([np.asarray(p0), np.asarray(c0)])
    return x0, g, y0, skip, p0.shape[0]


def _richardson(X0, D, y0, npar):
    """Directional derivatives along the rows of D by central differences with
    Richardson extrapolation (4 D(h/2) - D(h)) / 3."""
    out = []
    for d in D:
        L = [_loss_fd((X0 + f * d)[:npar], (X0 + f * d)[npar:], y0)
             for f in (1.0, 0.5, -0.5, -1.0)]  # fmt: skip
        out.append((4 * (L[1] - L[2]) - (L[0] - L[3]) / 2) / 3)
    return np.asarray(out)


GROUPS = {
    "lambda_ij": lambda n: n.startswith("lambda_"),
    "aero weights": lambda n: n.startswith(("C_", "m_x", "m_y", "m_z")),
    "mass properties": lambda n: n in ("mass", "r_c[0]", "r_c[1]") or n.startswith("J_"),
    "aero geometry": lambda n: n in ("S", "L", "r_D[0]"),
    "wind": lambda n: n.startswith("wind."),
    "control values": lambda n: n.startswith("control value"),
}


def test_gradients_vs_finite_differences_axial_start():
    """Directional derivatives (two random directions per parameter group, every
    component nonzero) of a trajectory loss started in purely axial flow. (The aero
    weights and lambda_ij are also checked one by one in
    test_gradient_of_every_aero_weight_and_lambda.)"""
    x0, g, y0, skip, npar = _grad_setup("axial")
    names = GRAD_NAMES + [f"control value {k}" for k in range(8)]
    rng = np.random.default_rng(5)
    dirs, labels = [], []
    for label, pred in GROUPS.items():
        mask = np.array([pred(n) and k not in skip for k, n in enumerate(names)])
        assert mask.any(), label
        for _ in range(2):
            sign = rng.choice([-1.0, 1.0], x0.shape)
            d = np.where(mask, rng.uniform(0.5, 1.5, x0.shape) * sign, 0.0)
            dirs.append(d * 2e-3 * np.maximum(1.0, np.abs(x0)))
            labels.append(label)
    D = np.stack(dirs)
    fd = _richardson(x0, D, y0, npar)
    ad = D @ g
    for k, label in enumerate(labels):
        np.testing.assert_allclose(
            ad[k],
            fd[k],
            rtol=1e-4,
            atol=1e-9,
            err_msg=f"directional derivative over {label}",
        )
    assert np.all(np.abs(ad) > 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("start", ["axial", "glide"])
def test_gradients_vs_finite_differences_every_parameter(start):
    x0, g, y0, skip, npar = _grad_setup(start)
    n = x0.shape[0]
    # Steps of 2e-3 and 2e-4 of each value or of its group's scale (apparent masses
    # and inertias ~100); the better of the two Richardson estimates is compared.
    # (One step does not fit all: lambda_14 agrees to 2e-5 at h = 0.2 but drowns in
    # the adaptive solver's noise at h = 0.002; lambda_13, 160 times more
    # sensitive, needs the smaller step.)
    names = GRAD_NAMES + [f"control value {k}" for k in range(8)]
    scale = np.array([100.0 if nm.startswith(("lambda_", "J_")) else 1.0
                      for nm in names])  # fmt: skip
    base = np.maximum(scale, np.abs(x0))
    fds = [
        _richardson(x0, np.diag(f * base), y0, npar) / (f * base) for f in (2e-3, 2e-4)
    ]
    # The finite-difference reference itself is good to ~1e-4 (adaptive-step noise),
    # hence the tolerance.
    bad = []
    for k in range(n):
        if k in skip:
            continue
        # Allowed: 5e-4 relative plus the finite differences' own error estimate
        # (the spread of the two step sizes).
        err = min(abs(g[k] - fd[k]) for fd in fds)
        if err > 5e-4 * abs(g[k]) + 2e-6 + 2 * abs(fds[0][k] - fds[1][k]):
            bad.append((names[k], g[k], [fd[k] for fd in fds]))
    assert not bad, bad
    assert np.sum(np.abs(g) > 1e-6) > 60  # the test sees real sensitivities


AERO_NAMES = [
    n for n in SYS.parameter_names() if n.startswith(("C_", "m_x", "m_y", "m_z"))
]
FIX_NAMES = list(LAMBDA_NAMES) + AERO_NAMES
_TS_FIX = jnp.linspace(0.0, 1.0, 6)


def _fixed_loss(p):
    """Non-quadratic loss of a fixed-step (dt = 0.05) solve from the glide start with
    non-zero controls: a smooth function of the parameters, so central differences
    of it converge and the AD derivative of the same discrete map must match."""
    s = SYS.with_parameters(FIX_NAMES, p)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, a: s.vector_field(t, y, CTRL_T)),
        diffrax.Tsit5(), 0.0, 1.0, 0.05, Y_GLIDE,
        saveat=diffrax.SaveAt(ts=_TS_FIX), stepsize_controller=diffrax.ConstantStepSize(),
        adjoint=diffrax.ForwardMode(), max_steps=20,
    )  # fmt: skip
    return _loss_of_ys(sol.ys, Y_GLIDE)


def test_gradient_of_every_aero_weight_and_lambda():
    """Per-parameter check of every aero weight (53) and every lambda_ij (21): forward
    mode (one jvp per parameter) against central differences with Richardson
    extrapolation, all in one vmapped batch (one compilation)."""
    p0 = np.asarray(SYS.get_parameters(FIX_NAMES))
    n = p0.size
    scale = np.array([100.0 if nm.startswith("lambda_") else 1.0 for nm in FIX_NAMES])
    h = 1e-4 * np.maximum(scale, np.abs(p0))
    steps = np.array([1.0, 0.5, -0.5, -1.0])
    P = (p0[None, None, :] + steps[:, None, None] * np.diag(h)[None]).reshape(-1, n)
    # Rows: n tangents e_k at p0, then the 4 n finite-difference points (no tangent).
    primals = np.concatenate([np.tile(p0, (n, 1)), P])
    tangents = np.concatenate([np.eye(n), np.zeros_like(P)])
    jvp = jax.jit(jax.vmap(lambda p, t: jax.jvp(_fixed_loss, (p,), (t,))))
    L, dL = (np.asarray(x) for x in jvp(jnp.asarray(primals), jnp.asarray(tangents)))
    ad, L = dL[:n], L[n:].reshape(4, n)
    fd = (4 * (L[1] - L[2]) / h - (L[0] - L[3]) / (2 * h)) / 3
    # Measured: 3e-7 relative at worst (round-off of the differences).
    err = np.abs(ad - fd) / np.maximum(np.abs(ad), np.abs(fd))
    bad = [(FIX_NAMES[k], ad[k], fd[k]) for k in np.flatnonzero(err > 1e-5)]
    assert not bad, bad
    # Every parameter has a real sensitivity here (controls and sideslip non-zero).
    assert np.all(np.abs(ad) > 1e-4), [FIX_NAMES[k] for k in np.argsort(np.abs(ad))[:5]]


def test_ensemble_vmap_equals_loop_and_no_retrace():
    names = ["lambda_11", "C_x[const]", "mass", "wind.speed"]
    vals = np.asarray(SYS.get_parameters(names))[None, :] * np.array(
        [[1.0, 1.0, 1.0, 1.0], [1.3, 0.95, 1.1, 1.0], [0.7, 1.05, 0.9, 1.0]]
    )
    vals[:, 3] = [0.0, 3.0, 6.0]
    ts = jnp.linspace(0.0, 10.0, 41)  # same shape as every sim_main call (one trace)
    ens = simulate_ensemble(
        batch_parameters(SYS, names, vals),
        Y_GLIDE,
        0.0,
        10.0,
        ts=ts,
        controls=CTRL0,
        rtol=1e-10,
        atol=1e-10,
        method="vmap",
    )
    for b in range(3):
        tr = sim_main(
            SYS.with_parameters(names, jnp.asarray(vals[b])), Y_GLIDE, CTRL0, ts
        )
        np.testing.assert_allclose(
            np.asarray(ens.ys[b]), np.asarray(tr.ys), rtol=1e-8, atol=1e-8
        )
    assert np.all(np.asarray(ens.success))
    # sim_main carries assert_max_traces(1): every call above with new parameter
    # values (and every other test's call) reused the one trace.


def test_outputs_contract_and_kinematics():
    out = SYS.outputs(0.0, Y_GLIDE, CTRL0)
    for key, shape in [("position_ned", (3,)), ("altitude", ()), ("velocity_ned", (3,)),
                       ("v_body", (3,)), ("omega_body", (3,)), ("quat", (4,)),
                       ("euler321", (3,)), ("seed_angles", (3,)), ("alpha1", ()),
                       ("beta1", ()), ("sideslip", ()), ("airspeed", ()),
                       ("dynamic_pressure", ()), ("aero_force_body", (3,)),
                       ("aero_moment_body", (3,)), ("accel_body", (3,)),
                       ("specific_force_body", (3,)), ("omega_dot_body", (3,)),
                       ("delta", ()), ("delta_delta", ())]:  # fmt: skip
        assert out[key].shape == shape, key
    np.testing.assert_allclose(
        np.asarray(out["seed_angles"]), [0.3, 0.1, 0.0], atol=1e-12
    )
    np.testing.assert_allclose(float(out["altitude"]), 1000.0)
    # accel_body: inertial acceleration of O == d/dt (R v) rotated to body axes.
    f = SYS.vector_field(0.0, Y_GLIDE, CTRL0)
    _, dvel = jax.jvp(
        lambda y: SYS.outputs(0.0, y, CTRL0)["velocity_ned"], (Y_GLIDE,), (f,)
    )
    R = quat_to_dcm(Y_GLIDE[3:7])
    np.testing.assert_allclose(
        np.asarray(R.T @ dvel), np.asarray(out["accel_body"]), rtol=1e-10, atol=1e-10
    )
    g_b = np.asarray(R.T @ jnp.array([0.0, 0.0, 9.80665]))
    np.testing.assert_allclose(
        np.asarray(out["specific_force_body"]),
        np.asarray(out["accel_body"]) - g_b,
        atol=1e-12,
    )
    names = SYS.parameter_names()
    for n in ["mass", "r_c[0]", "J_xx", "J_yz", "lambda_11", "lambda_66", "C_x[a1d2]",
              "S", "L", "r_D[0]", "g", "wind.speed"]:  # fmt: skip
        assert n in names, n
    pos = SYS.positive_parameters()
    assert {"mass", "J_xx", "J_yy", "J_zz", "S"} <= pos and "J_xy" not in pos


def test_bad_inputs():
    body = SYS.body
    bad = ApparentMass.one_plane(**{**LAMBDAS, "lambda_22": -200.0})
    with pytest.raises(
        ValueError, match=r"total mass matrix M_RB \+ Lambda is not posit"
    ):
        CanopyPayload(body, bad, SYS.aero)
    with pytest.raises(ValueError, match="g must be finite and >= 0, got -1.0"):
        CanopyPayload(body, SYS.apparent_mass, SYS.aero, g=-1.0)
    with pytest.raises(ValueError, match="exactly one of seed_angles"):
        canopy_initial_state((0, 0, -10.0))
    with pytest.raises(ValueError, match="position_ned must have 3 entries"):
        canopy_initial_state((0, -10.0), seed_angles=(0, 0, 0))
    # Traced construction: runtime error instead of ValueError.
    f = eqx.filter_jit(lambda up: CanopyPayload(body, ApparentMass(up), SYS.aero).g)
    up = np.asarray(bad.upper)
    with pytest.raises(Exception, match="not symmetric positive definite"):
        jax.block_until_ready(f(jnp.asarray(up)))
    # Non-SPD parameters set later under with_parameters: NaN rates -> the simulation
    # raises (sim_main is jitted: equinox's runtime error, with the reason), or with
    # throw=False reports success False.
    s_bad = SYS.with_parameters(["lambda_22"], jnp.array([-200.0]))
    with pytest.raises(Exception, match="simulate failed: max_steps_reached"):
        jax.block_until_ready(sim_main(s_bad, Y_GLIDE, CTRL0, jnp.linspace(0.0, 1.0, 41)))
    tr = kj.simulate(s_bad, Y_GLIDE, 0.0, 1.0, controls=CTRL0, throw=False)
    assert not bool(tr.success)


def test_prepared_vector_field_is_bit_identical():
    """`prepare()` (what `simulate` integrates) holds the mass matrices and the factor
    of their sum and gives the same rates, bit for bit, as Kirchhoff's equations with
    the factor computed in place (`kirchhoff_accelerations`), under jit."""
    root = __import__("pathlib").Path(__file__).resolve().parents[2]
    system = kj.load_system(root / "data/systems/canopy_payload.toml")
    ctrl = ControlSchedule([0.0, 10.0], [0.1, 0.3], [0.0, 0.05])
    prep = system.prepare()
    assert isinstance(prep, kj.PreparedCanopyPayload)
    np.testing.assert_array_equal(prep.M_RB, system.body.matrix())
    np.testing.assert_array_equal(prep.Lam, system.apparent_mass.matrix())
    rng = np.random.default_rng(3)

    @jax.jit
    def both(s, t, y):
        p = s.prepare()
        e = p.evaluate(t, y, ctrl)
        w = y[10:13]
        R = e["R"]
        W, dWdh = s.wind.velocity(e["h"]), s.wind.gradient(e["h"])
        w_b_dot = -jnp.cross(w, e["w_b"]) + (R.T @ dWdh) * (-e["vel_ned"][2])
        F_g = s.body.mass * e["g_b"]
        tau = jnp.concatenate([e["F_a"] + F_g, e["M_a"] + jnp.cross(s.body.r_c, F_g)])
        ref = kj.kirchhoff_accelerations(
            s.body.matrix(), s.apparent_mass.matrix(), y[7:13], R.T @ W, w_b_dot, tau
        )
        return p.vector_field(t, y, ctrl), ref

    for _ in range(3):
        y = canopy_initial_state(
            (0.0, 0.0, -float(rng.uniform(100, 1500))),
            seed_angles=rng.uniform(-0.5, 0.5, 3),
            v_body=(4.5, 10.0, 0.0) + rng.normal(0, 1, 3),
            omega_body=rng.normal(0, 0.3, 3),
        )
        f, ref = both(system, jnp.asarray(rng.uniform(0, 10)), y)
        np.testing.assert_array_equal(np.asarray(f[7:13]), np.asarray(ref))
