"""The planar parachute-load model (report eqs 22-24): conversions, an independent numpy
right-hand side, scipy DOP853, solver convergence, small-amplitude agreement with the
linear closed form, and gradients against central finite differences."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import kitejax as kj

FT = 0.3048
SLUG = 14.59390294
EQ62 = dict(
    m_p=0.475,
    m_ax=0.1257,
    m_ay=0.1257,
    m_L=93.204,
    I_cm=4.36,
    I_a=2.13,
    L1=2.94,
    L2=2.94,
    dCN_dalpha=-0.676,
    C_T=1.08,
)
SCALES = dict(r=2.5 * FT, rho=2.378e-3 * SLUG / FT**3, g=32.17 * FT)


@pytest.fixture(scope="module")
def dimless():
    return kj.PlanarParachuteLoad(**EQ62)


@pytest.fixture(scope="module")
def si():
    return kj.PlanarParachuteLoad(**EQ62, **SCALES)


def rhs_si_numpy(t, y, p):
    """Eqs 22-24 in SI written directly from the report (independent of kitejax):
    the three momentum equations as a linear system in (vx', vy', omega')."""
    vx, vy, w, th = y
    area = np.pi * p["r"] ** 2
    vcy = vy - w * p["L2"]  # centre of volume at -L2 on the axis (eq 11)
    q = 0.5 * p["rho"] * (vx**2 + vcy**2)
    alpha_p = np.arctan2(-vcy, vx)
    n = p["dCN_dalpha"] * alpha_p * q * area
    tang = p["C_T"] * q * area
    weight = (p["m_p"] + p["m_L"]) * p["g"]
    m1 = p["m_p"] + p["m_ax"] + p["m_L"]
    m2 = p["m_p"] + p["m_ay"] + p["m_L"]
    mass = np.array(
        [
            [m1, 0.0, 0.0],
            [0.0, m2, -p["m_ay"] * p["L2"]],
            [0.0, 0.0, p["I_cm"] + p["I_a"]],
        ]
    )
    rhs = np.array(
        [
            m1 * vy * w - p["m_ax"] * p["L2"] * w**2 - tang + weight * np.cos(th),
            -m2 * vx * w - n - weight * np.sin(th),
            p["L1"] * n,
        ]
    )
    acc = np.linalg.solve(mass, rhs)
    return np.array([acc[0], acc[1], acc[2], w])


def _si_dict(system):
    return {k: float(v) for k, v in system.to_si().items()}


# One compiled simulation shared by the tests (rtol traced: no recompiles), on one grid
# of dimensionless times.
TAU = np.linspace(0.0, 60.0, 61)


@eqx.filter_jit
@eqx.debug.assert_max_traces(max_traces=1)
def _theta_history(system, y0, ts, rtol):
    traj = kj.simulate(system, y0, ts[0], ts[-1], ts=ts, rtol=rtol, atol=1e-3 * rtol)
    return traj.ys, traj.success


# ------------------------------------------------------------------ construction


def test_validation_errors():
    bad = dict(EQ62, m_L=-1.0)
    with pytest.raises(ValueError, match="m_L must be > 0"):
        kj.PlanarParachuteLoad(**bad)
    with pytest.raises(ValueError, match="m_ay must be >= 0"):
        kj.PlanarParachuteLoad(**dict(EQ62, m_ay=-0.1))
    with pytest.raises(ValueError, match="C_T must be > 0"):
        kj.PlanarParachuteLoad(**dict(EQ62, C_T=0.0))
    with pytest.raises(ValueError, match="missing"):
        kj.PlanarParachuteLoad(**EQ62, r=1.0)
    with pytest.raises(ValueError, match="shape"):
        kj.PlanarParachuteLoad(**dict(EQ62, L1=[1.0, 2.0]))
    with pytest.raises(ValueError, match="needs the SI scales"):
        kj.PlanarParachuteLoad(**EQ62).to_si()


def test_si_conversion_exact_roundtrip(si):
    d = si.to_si()
    back = kj.PlanarParachuteLoad.from_si(
        **{k: d[k] for k in kj.PLANAR_PARAMETER_NAMES}, r=d["r"], rho=d["rho"], g=d["g"]
    )
    for name in kj.PLANAR_PARAMETER_NAMES:
        np.testing.assert_allclose(getattr(back, name), EQ62[name], rtol=1e-14)
    # The 350 lb load of the report (m_L = 93.204 with the printed rho, r, g).
    np.testing.assert_allclose(d["m_L"] * d["g"] / 4.4482216152605, 350.0, rtol=1e-4)
    # v0 from eq 36 with W = (m_p + m_L) g, by hand in ft/s: 118.12 ft/s.
    w_lb = (0.475 + 93.204) * np.pi * 2.378e-3 * 2.5**3 * 32.17
    v0_ft = np.sqrt(2 * w_lb / (1.08 * 2.378e-3 * np.pi * 2.5**2))
    np.testing.assert_allclose(d["v0"] / FT, v0_ft, rtol=1e-12)
    np.testing.assert_allclose(d["time_scale"], d["r"] / d["v0"], rtol=1e-15)
    y = jnp.array([30.0, -2.0, 0.3, 0.1])
    np.testing.assert_allclose(
        si.from_dimensionless_state(si.to_dimensionless_state(y)), y, rtol=1e-15
    )
    assert si.dimensionless().r is None and not si.dimensionless().is_dimensional
    values = si.get_parameters(si.parameter_names())
    assert dict(zip(si.parameter_names(), map(float, values), strict=True)) == (
        pytest.approx(EQ62)
    )
    assert si.positive_parameters() == frozenset(
        {"m_p", "m_ax", "m_ay", "m_L", "I_cm", "I_a", "C_T"}
    )
    assert len(si.state_names()) == 4 and "(m/s)" in si.state_names()[0]


def test_equilibrium_is_a_fixed_point(dimless, si):
    for system in (dimless, si):
        eq = kj.equilibrium(system)
        np.testing.assert_array_equal(system.vector_field(0.0, eq.y, None), 0.0)
        assert system.termination_height(0.0, eq.y) is None


def test_vector_field_matches_independent_numpy_rhs(si, dimless):
    rng = np.random.default_rng(0)
    p = _si_dict(si)
    v0 = p["v0"]
    for _ in range(20):
        y = np.array(
            [
                v0 * rng.uniform(0.5, 1.5),
                v0 * rng.uniform(-0.5, 0.5),
                rng.uniform(-3, 3),
                rng.uniform(-1, 1),
            ]
        )
        ref = rhs_si_numpy(0.0, y, p)
        got = np.asarray(si.vector_field(0.0, jnp.asarray(y), None))
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        # The dimensionless system is the same dynamics in units (v0, r/v0).
        ybar = np.asarray(si.to_dimensionless_state(jnp.asarray(y)))
        scale = np.array([v0, v0, v0 / p["r"], 1.0]) * v0 / p["r"]
        np.testing.assert_allclose(
            np.asarray(dimless.vector_field(0.0, jnp.asarray(ybar), None)) * scale,
            ref,
            rtol=1e-12,
            atol=1e-12 * np.abs(ref).max(),
        )


def test_outputs(si):
    y = si.initial_state(np.radians(10.0), np.radians(2.0), 0.0)
    out = si.outputs(0.0, y, None)
    np.testing.assert_allclose(np.degrees(out["alpha"]), 10.0, rtol=1e-13)
    np.testing.assert_allclose(np.degrees(out["beta"]), 2.0, rtol=1e-12)
    np.testing.assert_allclose(np.degrees(out["alpha_plus_beta"]), 12.0, rtol=1e-13)
    v0 = float(si.v0())
    np.testing.assert_allclose(out["speed"], v0, rtol=1e-14)
    # The velocity makes the angle beta with the vertical.
    np.testing.assert_allclose(out["descent_rate"], v0 * np.cos(np.radians(2.0)))
    np.testing.assert_allclose(out["horizontal_speed"], v0 * np.sin(np.radians(2.0)))
    # No rotation: canopy and cm see the same angle of attack; the normal force is
    # C_N q pi r^2 with the linear C_N of eq 29.
    np.testing.assert_allclose(out["alpha_p"], out["alpha"], rtol=1e-14)
    d = _si_dict(si)
    q = 0.5 * d["rho"] * v0**2
    np.testing.assert_allclose(
        out["normal_force"], -0.676 * np.radians(10.0) * q * np.pi * d["r"] ** 2
    )
    np.testing.assert_allclose(out["tangent_force"], d["weight"], rtol=1e-13)


# ------------------------------------------------------------------ integration


def test_agrees_with_scipy_dop853_and_converges(si):
    """Same equations, independent right-hand side, scipy's DOP853 at rtol 1e-12."""
    p = _si_dict(si)
    ts = TAU * p["time_scale"]  # tau = 0..60 (same grid as below: one compilation)
    t1 = ts[-1]
    y0 = np.asarray(si.initial_state(np.radians(10.0)))
    ref = solve_ivp(
        rhs_si_numpy,
        (0.0, t1),
        y0,
        method="DOP853",
        t_eval=ts,
        rtol=1e-13,
        atol=1e-13,
        args=(p,),
    ).y.T
    scale = np.array([p["v0"], p["v0"], p["v0"] / p["r"], 1.0])
    errors = []
    for rtol in (1e-5, 1e-7, 1e-9, 1e-11):
        ys, ok = _theta_history(si, jnp.asarray(y0), jnp.asarray(ts), jnp.asarray(rtol))
        assert bool(ok)
        errors.append(np.max(np.abs((np.asarray(ys) - ref) / scale)))
    errors = np.array(errors)
    # Agreement with DOP853 at the tightest tolerance (dimensionless state units).
    assert errors[-1] < 1e-9, errors
    # Tolerance proportionality of the adaptive controller: each factor 100 in rtol
    # divides the global error by 10..1000 (measured: about 100).
    ratios = errors[:-1] / errors[1:]
    assert np.all(ratios > 10) and np.all(ratios < 1000), (errors, ratios)


@eqx.filter_jit
def _fixed_step_final(system, solver, dt):
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: system.vector_field(t, y, args)),
        solver,
        0.0,
        20.0,
        dt,
        system.initial_state(jnp.radians(10.0)),
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=512,
    )
    return sol.ys[-1]


@pytest.mark.parametrize(
    "solver, dts, lo, hi",
    [
        # Heun is order 2. Tsit5 is order 5, but its leading error coefficient is
        # tuned small, so at measurable step sizes the observed order is 5.5-6.
        (diffrax.Heun(), (0.2, 0.1, 0.05), 1.8, 2.2),
        (diffrax.Tsit5(), (1.0, 0.5, 0.25), 4.5, 6.5),
    ],
    ids=["heun", "tsit5"],
)
def test_fixed_step_convergence_order(dimless, solver, dts, lo, hi):
    """With constant steps the error at tau = 20 (against DOP853 on the independent
    numpy right-hand side) falls at the solver's order."""
    p = _si_dict(dimless.with_scales(**SCALES))
    y0 = np.asarray(dimless.initial_state(np.radians(10.0)))
    ref = solve_ivp(
        lambda t, y: rhs_si_numpy(t, y, _unit_params(p)),
        (0.0, 20.0),
        y0,
        method="DOP853",
        rtol=1e-13,
        atol=1e-14,
    ).y[:, -1]
    errs = np.array(
        [
            np.max(np.abs(np.asarray(_fixed_step_final(dimless, solver, dt)) - ref))
            for dt in map(jnp.asarray, dts)
        ]
    )
    order = np.log2(errs[:-1] / errs[1:])
    assert np.all((order > lo) & (order < hi)), (errs, order)


def _unit_params(p):
    """SI parameters rescaled so that r = 1, v0 = 1: the dimensionless system."""
    r, rho = p["r"], p["rho"]
    mass, inertia = np.pi * rho * r**3, np.pi * rho * r**5
    out = {k: p[k] / mass for k in ("m_p", "m_ax", "m_ay", "m_L")}
    out |= {k: p[k] / inertia for k in ("I_cm", "I_a")}
    out |= {"L1": p["L1"] / r, "L2": p["L2"] / r, "C_T": p["C_T"]}
    out |= {"dCN_dalpha": p["dCN_dalpha"], "r": 1.0, "rho": 1.0 / np.pi}
    # With pi rho r^3 = 1 the weight (m_p + m_L) g must equal C_T/2 (eq 36, v0 = 1).
    out["g"] = 0.5 * p["C_T"] / (out["m_p"] + out["m_L"])
    return out


# ------------------------------------------------------------------ linear vs nonlinear


def _nonlinear_minus_linear(system, amplitude_deg):
    y0 = system.initial_state(np.radians(amplitude_deg))
    ts = jnp.asarray(TAU) * system.time_scale()
    ys, ok = _theta_history(system, y0, ts, jnp.asarray(1e-11))
    assert bool(ok)
    modal = kj.modal_response(system, np.radians(amplitude_deg))
    return np.asarray(ys[:, 3]) - np.asarray(modal.theta(TAU))


def test_small_amplitude_follows_linear_closed_form(si):
    """The nonlinear remainder of eqs 22-24 about the equilibrium is odd in the
    amplitude eps (mirror symmetry y -> -y), and the speed perturbation it excites is
    O(eps^2), so nonlinear minus linear is O(eps^3) absolute, O(eps^2) relative.
    At 0.5 deg (eps = 8.7e-3 rad) that bounds it at a few 1e-5 of the amplitude; we
    check the bound (2e-4 of the amplitude, solver error being ~1e-10) and the cubic
    scaling itself: halving the amplitude divides the difference by 8."""
    d1 = _nonlinear_minus_linear(si, 1.0)
    d05 = _nonlinear_minus_linear(si, 0.5)
    rel05 = np.max(np.abs(d05)) / np.radians(0.5)
    assert rel05 < 2e-4, rel05
    ratio = np.max(np.abs(d1)) / np.max(np.abs(d05))
    assert 7.0 < ratio < 9.0, ratio
    # At the report's 10 deg the difference is larger but still small: measured
    # 2.8e-3 of the amplitude, which is the O(eps^2) relative law carried up from
    # 0.5 deg (a factor 20^2 = 400) to 0.15 %.
    d10 = _nonlinear_minus_linear(si, 10.0)
    rel10 = np.max(np.abs(d10)) / np.radians(10.0)
    print(
        f"max |nonlinear - linear| / amplitude: 0.5 deg {rel05:.3g}, "
        f"10 deg {rel10:.3g} ({np.degrees(np.max(np.abs(d10))):.4f} deg)"
    )
    assert 0.9 < rel10 / (400.0 * rel05) < 1.1, (rel10, rel05)


# ------------------------------------------------------------------ gradients

FREE = ("dCN_dalpha", "C_T", "m_ay", "I_a")
TS_GRAD = np.linspace(0.0, 0.4, 9)  # seconds (tau 0 .. 19)


def _loss(system, values, adjoint):
    sysm = system.with_parameters(FREE, values)
    y0 = sysm.initial_state(jnp.radians(10.0))
    traj = kj.simulate(
        sysm,
        y0,
        0.0,
        TS_GRAD[-1],
        ts=jnp.asarray(TS_GRAD),
        rtol=1e-12,
        atol=1e-12,
        adjoint=adjoint,
        max_steps=4096,
    )
    out = traj.outputs(sysm)
    # A trajectory loss mixing the swing angle and the descent speed.
    return jnp.sum(out["alpha_plus_beta"] ** 2) + 1e-4 * jnp.sum(out["speed"] ** 2)


_loss_and_grad = eqx.filter_jit(jax.value_and_grad(lambda v, s: _loss(s, v, "recursive")))
_loss_jacfwd = eqx.filter_jit(jax.jacfwd(lambda v, s: _loss(s, v, "forward")))


def test_trajectory_gradients_match_central_differences(si):
    """Reverse mode (recursive checkpointing) and jax.jacfwd through
    diffrax.ForwardMode (as the identification uses it) against central differences
    of the same loss. The parameters enter through with_parameters, C_T also through
    v0 = sqrt(2 W / (C_T rho pi r^2)) since the system is in SI."""
    x0 = si.get_parameters(FREE)
    _, g_rev = _loss_and_grad(x0, si)
    g_rev = np.asarray(g_rev)
    g_fwd = np.asarray(_loss_jacfwd(x0, si))
    eye = jnp.eye(len(FREE))
    fd = np.zeros(len(FREE))
    for i in range(len(FREE)):
        h = 1e-5 * abs(float(x0[i]))
        f_plus = float(_loss_and_grad(x0 + h * eye[i], si)[0])
        f_minus = float(_loss_and_grad(x0 - h * eye[i], si)[0])
        fd[i] = (f_plus - f_minus) / (2 * h)
    np.testing.assert_allclose(g_rev, fd, rtol=2e-5)
    np.testing.assert_allclose(g_fwd, g_rev, rtol=1e-8)
    assert np.all(np.abs(fd) > 0)


def test_vector_field_parameter_jacobian_at_axial_flow(si):
    """d(dy/dt)/d(params) at the equilibrium descent (purely axial flow, where the
    angle of attack's atan2 is evaluated at v_y = 0): finite and equal to central
    differences, away from it too."""
    names = kj.PLANAR_PARAMETER_NAMES

    @jax.jit
    def f(values, y):
        return si.with_parameters(names, values).vector_field(0.0, y, None)

    jac_f = jax.jit(jax.jacfwd(f))

    x0 = si.get_parameters(names)
    for y in (kj.equilibrium(si).y, si.initial_state(0.2, 0.05, 0.3)):
        jac = np.asarray(jac_f(x0, y))
        assert np.all(np.isfinite(jac))
        for i in range(len(names)):
            h = 1e-6 * max(abs(float(x0[i])), 1e-3)
            e = jnp.zeros(len(names)).at[i].set(h)
            fd = (np.asarray(f(x0 + e, y)) - np.asarray(f(x0 - e, y))) / (2 * h)
            np.testing.assert_allclose(jac[:, i], fd, rtol=1e-6, atol=1e-6)
