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


def ram_air(wind_speed=0.0, wind_dir=270.0):
    """The ram-air test article of data/systems/canopy_payload.toml, built in Python."""
    Cx = np.zeros((4, 4))
    Cx[0, 0], Cx[1, 0], Cx[0, 1] = 1.6645, -1.0, 0.25
    Cy = np.zeros((5, 5))
    Cy[0, 0], Cy[1, 0], Cy[0, 1] = -0.6896, 0.6, 0.3
    aero = seed_main_canopy_aero(
        30.0, l_D=5.8, C_x=Cx, C_x4=0.1, C_y=Cy, C_z0=0.4, C_z1=0.0,
        m_x={"b1": 0.04, "dd1": 0.08}, m_y={"b1": 0.0, "dd1": 0.0},
        m_z={"const": -1.2893, "a1": 1.0, "d1": -0.05}, beta="smooth",
    )  # fmt: skip
    canopy = MassProperties(6.0, [-4.5, 0, 0], [43.5, 161.5, 129.5, 0, 0, 0])
    body = compose_mass_properties(
        canopy, rigid_payload(100.0, [0.4, 0, 0], [4.17, 7.4, 7.4, 0, 0, 0])
    )
    return CanopyPayload(
        body, ApparentMass.one_plane(**LAMBDAS), aero, ISA(),
        ConstantWind(wind_speed, wind_dir),
    )  # fmt: skip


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


def _planar_model(system):
    """Hand-derived 3-DOF Kirchhoff model in the glide plane (no wind, delta = 0).

    States (u, v, r, theta): velocity of O in body x (down the axis) and y (forward),
    pitch rate about body z, and theta the angle of body x from NED down (x_b =
    sin(theta) e_N + cos(theta) e_D, y_b = cos(theta) e_N - sin(theta) e_D, z_b = e_E,
    so theta' = r). Momenta P = M3 (u, v, r) with the 3x3 (u, v, r) block of
    M_RB + Lambda; Kirchhoff in the plane:
        P_u' - r P_v = F_u,   P_v' + r P_u = F_v,   P_r' + u P_v - v P_u = M_r.
    Gravity m g (cos theta, -sin theta) at r_c; aerodynamics at r_D = (-l_D, 0, 0) with
    alpha = atan2(|v_Dy|, v_Dx), v_D = (u, v - l_D r), beta = 0, monomials by hand.
    """
    idx = [0, 1, 5]
    Mt = np.asarray(system.mass_matrix())[np.ix_(idx, idx)]
    m = float(system.body.mass)
    xc, yc = (float(x) for x in np.asarray(system.body.r_c)[:2])
    aero = system.aero
    lD = -float(aero.r_D[0])
    S, L = float(aero.S), float(aero.L)
    g = float(system.g)

    def coeff(c, alpha):
        val = 0.0
        for (i, j, k, l_), w in zip(c.exponents, c.weights, strict=True):
            if j == 0 and k == 0 and l_ == 0:  # beta = delta = deltaDelta = 0
                val = val + w * alpha**i
        return val

    def f(x, rho):
        u, v, r, th = x
        vDy = v - lD * r
        V2 = u**2 + vDy**2
        alpha = jnp.arctan2(jnp.sqrt(vDy**2), u)
        q = 0.5 * rho * V2
        Fx = -q * S * coeff(aero.C_x, alpha)
        Fy = -q * S * coeff(aero.C_y, alpha)
        Mz = -lD * Fy + q * S * L * coeff(aero.m_z, alpha)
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
    f3 = _planar_model(SYS)
    np.testing.assert_allclose(np.asarray(f3(x3, rho)[:3]), 0.0, atol=1e-9)
    A3 = np.asarray(jax.jacfwd(f3)(x3, rho))
    lam3 = np.linalg.eigvals(A3)
    for lam in lam3:
        assert np.min(np.abs(lam6 - lam)) < 1e-8 * max(1.0, abs(lam)), (lam, lam6)
    # The remaining 6-DOF modes are lateral (heading included: one zero root).
    assert np.sum(np.abs(lam6) < 1e-9) == 1


def _numpy_rhs(system):
    """Independent numpy implementation of the canopy equations (no wind, ISA)."""
    M = np.asarray(system.mass_matrix())
    Lam = np.asarray(system.apparent_mass.matrix())
    m = float(system.body.mass)
    rc = np.asarray(system.body.r_c)
    aero = system.aero
    rD = np.asarray(aero.r_D)
    S, L = float(aero.S), float(aero.L)
    g = float(system.g)
    coeffs = [aero.C_x, aero.C_y, aero.C_z, aero.m_x, aero.m_y, aero.m_z]

    def isa_rho(h):
        H = 6356766.0 * h / (6356766.0 + h)  # geopotential altitude (US 1976)
        T = 288.15 - 0.0065 * H
        p = 101325.0 * (T / 288.15) ** (9.80665 / (287.05287 * 0.0065))
        return p / (287.05287 * T)

    def dcm(q):
        w, x, y, z = q / np.linalg.norm(q)
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip

    def C(p, nu):
        v, w = nu[:3], nu[3:]
        return np.concatenate(
            [np.cross(w, p[:3]), np.cross(w, p[3:]) + np.cross(v, p[:3])]
        )

    def rhs(t, y):
        q, nu = y[3:7], y[7:]
        v, w = nu[:3], nu[3:]
        R = dcm(q)
        rho = isa_rho(-y[2])
        vD = v + np.cross(w, rD)
        V = np.linalg.norm(vD)
        alpha = math.atan2(math.hypot(vD[1], vD[2]), vD[0])
        beta = math.asin(vD[2] / V)
        c = [sum(wt * alpha**i * beta**j for (i, j, k, l_), wt in
                 zip(cc.exponents, np.asarray(cc.weights), strict=True) if k == l_ == 0)
             for cc in coeffs]  # fmt: skip
        qd = 0.5 * rho * V * V
        F = -qd * S * np.array(c[:3])
        Mo = np.cross(rD, F) + qd * S * L * np.array(c[3:])
        Fg = m * g * (R.T @ np.array([0.0, 0, 1]))
        tau = np.concatenate([F + Fg, Mo + np.cross(rc, Fg)])
        M_RB = M - Lam
        nud = np.linalg.solve(M, tau - C(M_RB @ nu, nu) - C(Lam @ nu, nu))
        w0, x, yq, z = q
        qdot = 0.5 * np.array([
            -x * w[0] - yq * w[1] - z * w[2],
            w0 * w[0] + yq * w[2] - z * w[1],
            w0 * w[1] + z * w[0] - x * w[2],
            w0 * w[2] + x * w[1] - yq * w[0],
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


def test_dop853_independent_rhs_tumbling():
    rhs = _numpy_rhs(SYS)
    y0 = np.asarray(Y_TUMBLE)
    # The jax vector field equals the numpy one at the start.
    f = np.asarray(SYS.vector_field(0.0, Y_TUMBLE, None))
    np.testing.assert_allclose(f, rhs(0.0, y0), rtol=1e-11, atol=1e-11)
    ts = jnp.linspace(0.0, 15.0, 41)
    tr = sim_main(SYS, Y_TUMBLE, CTRL0, ts)
    ref = scipy.integrate.solve_ivp(
        rhs,
        (0.0, 15.0),
        y0,
        method="DOP853",
        t_eval=np.asarray(ts),
        rtol=1e-12,
        atol=1e-12,
    )
    np.testing.assert_allclose(np.asarray(tr.ys), ref.y.T, rtol=1e-6, atol=1e-6)
    # A real oscillation: swing and lateral swing change sign.
    out = tr.outputs(SYS)
    sa = np.asarray(out["seed_angles"])
    assert np.ptp(sa[:, 0]) > 0.5 and np.ptp(sa[:, 1]) > 0.3
    assert bool(tr.success)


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
        _numpy_rhs(SYS),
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
    component nonzero) of a trajectory loss started in purely axial flow."""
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
    # Non-SPD parameters set later under with_parameters: NaN rates -> success False.
    s_bad = SYS.with_parameters(["lambda_22"], jnp.array([-200.0]))
    tr = sim_main(s_bad, Y_GLIDE, CTRL0, jnp.linspace(0.0, 1.0, 41))
    assert not bool(tr.success)
