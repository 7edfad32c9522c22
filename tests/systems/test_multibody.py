"""The tethered multi-body assembly: the wind-kite system with the rigid link against an
independent scipy integration (a saddle-point formulation written here), system files,
trajectory gradients against finite differences, vmap against a loop."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import kitejax as kj

ROOT = pathlib.Path(__file__).resolve().parents[2]
G = 9.80665
RHO = 1.2
WIND = np.array([2.0, -3.0, 0.0])

# A small wind-kite: main canopy (one-plane apparent mass, a few seed-type weights),
# braking parachute (axisymmetric), rigid link between the koushes.
MAIN = dict(
    m=20.0,
    r_c=np.array([-2.0, 0.0, 0.0]),
    J=np.array([12.0, 90.0, 85.0]),
    S=8.0,
    l_D=3.0,
    Cx=(1.2, -0.4),
    Cy=(-0.3, 0.5),
    Cz0=0.3,
    mz=(-0.2, 0.3),
)
LAM = dict(
    lambda_11=6.0,
    lambda_12=-0.8,
    lambda_16=2.0,
    lambda_22=2.0,
    lambda_26=-4.0,
    lambda_66=30.0,
    lambda_33=1.5,
    lambda_34=0.3,
    lambda_35=3.0,
    lambda_44=8.0,
    lambda_45=1.0,
    lambda_55=40.0,
)
BRAKE = dict(
    m=1.5,
    l3=1.2,
    Jx=0.2,
    J3=0.4,
    S=1.5,
    CT=0.8,
    CN=0.6,
    lam=dict(lambda_11=0.8, lambda_22=0.4, lambda_26=-0.48, lambda_55=0.7),
)
L_TETHER = 12.0
CTRL = (0.1, 0.05)
OMEGA_B = 20.0


def _system():
    main_mp = kj.MassProperties(
        MAIN["m"],
        MAIN["r_c"],
        [MAIN["J"][0], MAIN["J"][1], MAIN["J"][2], 0.0, 0.0, 0.0],
    )
    aero = kj.seed_main_canopy_aero(
        MAIN["S"],
        l_D=MAIN["l_D"],
        C_x=np.array(
            [[MAIN["Cx"][0], 0, 0, 0], [MAIN["Cx"][1], 0, 0, 0], [0] * 4, [0] * 4]
        ),
        C_y=np.pad([[MAIN["Cy"][0]], [MAIN["Cy"][1]]], ((0, 3), (0, 4))),
        C_z0=MAIN["Cz0"],
        m_x={},
        m_y={},
        m_z={"const": MAIN["mz"][0], "a1": MAIN["mz"][1]},
        beta="smooth",
    )
    main = kj.Body(main_mp, kj.ApparentMass.one_plane(**LAM), aero, prefix="")
    l3 = BRAKE["l3"]
    inertia = np.array(
        [
            BRAKE["Jx"],
            BRAKE["J3"] + BRAKE["m"] * l3**2,
            BRAKE["J3"] + BRAKE["m"] * l3**2,
            0,
            0,
            0,
        ]
    )
    bp = kj.Body(
        kj.MassProperties(BRAKE["m"], [-l3, 0.0, 0.0], inertia),
        kj.ApparentMass.axisymmetric(**BRAKE["lam"]),
        kj.AxisymmetricAero(BRAKE["S"], [BRAKE["CT"]], [BRAKE["CN"]], r_D=[-l3, 0, 0]),
        prefix="bp.",
        controlled=False,
    )
    link = kj.Link(
        kj.RigidLink(L_TETHER, baumgarte_omega=OMEGA_B), kj.BodyPoint(0), kj.BodyPoint(1)
    )
    wind = kj.ConstantWind(
        float(np.hypot(*WIND[:2])), float(np.degrees(np.arctan2(-WIND[1], -WIND[0])))
    )
    np.testing.assert_allclose(wind.velocity(0.0), WIND, atol=1e-12)
    return kj.TetheredBodies([main, bp], [link], kj.ConstantDensity(RHO), wind, G)


def _y0(system):
    main = kj.canopy_initial_state(
        [0, 0, -500.0],
        seed_angles=[0.1, 0.05, 0.0],
        velocity_ned=[1.0, 9.0, 4.0],
        omega_body=[0.0, 0.02, 0.1],
    )
    direction = np.array([0.0, -0.5, 0.866]) / np.linalg.norm([0.0, -0.5, 0.866])
    bp = kj.canopy_initial_state(
        np.array([0, 0, -500.0]) + L_TETHER * direction,
        euler321=kj.euler321_along(-direction + [0.0, 0.1, 0.0]),
        velocity_ned=[1.0, 9.0, 4.0],
    )
    return system.assemble_state([main, bp])


# ------------------------------------------- independent reference (numpy + scipy)
def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _dcm(q):
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _qdot(q, w):
    qw, qv = q[0], q[1:]
    dq = 0.5 * np.r_[-qv @ w, qw * w + np.cross(qv, w)]
    return dq - 1.0 * (q @ q - 1.0) * q


def _mrb(m, rc, J):
    S = _skew(rc)
    return np.block([[m * np.eye(3), -m * S], [m * S, J]])


def _lam(entries):
    L = np.zeros((6, 6))
    for k, v in entries.items():
        i, j = int(k[7]) - 1, int(k[8]) - 1
        L[i, j] = L[j, i] = v
    return L


def _C(p, nu):
    v, w = nu[:3], nu[3:]
    return np.r_[np.cross(w, p[:3]), np.cross(w, p[3:]) + np.cross(v, p[:3])]


def _main_aero(vrel, w, delta, dd):
    S, lD = MAIN["S"], MAIN["l_D"]
    L = np.sqrt(4 * S / np.pi)
    r_D = np.array([-lD, 0, 0])
    vD = vrel + np.cross(w, r_D)
    V = np.linalg.norm(vD)
    alpha = np.arctan2(np.hypot(vD[1], vD[2]), vD[0])
    beta = np.arcsin(vD[2] / V)
    C = np.array(
        [
            MAIN["Cx"][0] + MAIN["Cx"][1] * alpha,
            MAIN["Cy"][0] + MAIN["Cy"][1] * alpha,
            MAIN["Cz0"] * (beta + dd),
        ]
    )
    q = 0.5 * RHO * V**2
    F = -q * S * C
    M = np.cross(r_D, F) + q * S * L * np.array(
        [0, 0, MAIN["mz"][0] + MAIN["mz"][1] * alpha]
    )
    return np.r_[F, M]


def _brake_aero(vrel, w):
    l3, S = BRAKE["l3"], BRAKE["S"]
    vD = vrel + np.cross(w, [-l3, 0, 0])
    r = np.hypot(vD[1], vD[2])
    alpha = np.arctan2(r, vD[0])
    C = np.array(
        [BRAKE["CT"], BRAKE["CN"] * alpha * vD[1] / r, BRAKE["CN"] * alpha * vD[2] / r]
    )
    F = -0.5 * RHO * (vD @ vD) * S * C
    return np.r_[F, np.cross([-l3, 0, 0], F)]


def _reference_rhs(t, y):
    """Two bodies in Kirchhoff form (uniform wind), the link as a Lagrange multiplier
    of a saddle-point system [[M, -G^T], [G, 0]] (13 x 13 solve)."""
    l3 = BRAKE["l3"]
    J3 = BRAKE["J3"] + BRAKE["m"] * l3**2
    lam_b = dict(
        BRAKE["lam"],
        lambda_33=BRAKE["lam"]["lambda_22"],
        lambda_35=-BRAKE["lam"]["lambda_26"],
        lambda_66=BRAKE["lam"]["lambda_55"],
    )
    r3 = np.array([-l3, 0, 0])
    bodies = [
        (
            _mrb(MAIN["m"], MAIN["r_c"], np.diag(MAIN["J"])),
            _lam(LAM),
            MAIN["m"],
            MAIN["r_c"],
        ),
        (
            _mrb(BRAKE["m"], r3, np.diag([BRAKE["Jx"], J3, J3])),
            _lam(lam_b),
            BRAKE["m"],
            r3,
        ),
    ]
    Ms, rhss, Rs, nus, dys = [], [], [], [], []
    for k, (Mrb, Lam, m, rc) in enumerate(bodies):
        yb = y[13 * k : 13 * k + 13]
        q, nu = yb[3:7], yb[7:13]
        R = _dcm(q)
        wb = R.T @ WIND
        wbd = -np.cross(nu[3:], wb)
        vrel = nu[:3] - wb
        tau = _main_aero(vrel, nu[3:], *CTRL) if k == 0 else _brake_aero(vrel, nu[3:])
        Fg = m * R.T @ np.array([0, 0, G])
        tau = tau + np.r_[Fg, np.cross(rc, Fg)]
        nur = np.r_[vrel, nu[3:]]
        rhs = tau - _C(Mrb @ nu, nu) - _C(Lam @ nur, nur) + Lam[:, :3] @ wbd
        Ms.append(Mrb + Lam)
        rhss.append(rhs)
        Rs.append(R)
        nus.append(nu)
        dys.append((R @ nu[:3], _qdot(q, nu[3:])))
    d = y[13:16] - y[0:3]
    dv = Rs[1] @ nus[1][:3] - Rs[0] @ nus[0][:3]
    dist = np.linalg.norm(d)
    e = d / dist
    Gs = [np.r_[Rs[k].T @ e, np.zeros(3)] for k in range(2)]  # H = [I, 0] at O
    cs = [np.cross(nus[k][3:], nus[k][:3]) for k in range(2)]
    perp2 = dv @ dv - (e @ dv) ** 2
    gdot = e @ dv
    target = -perp2 / dist - 2 * OMEGA_B * gdot - OMEGA_B**2 * (dist - L_TETHER)
    K = np.zeros((13, 13))
    K[:6, :6], K[6:12, 6:12] = Ms
    K[:6, 12], K[6:12, 12] = -Gs[0], Gs[1]  # +T e on body 1, -T e on body 2
    K[12, :6], K[12, 6:12] = -Gs[0], Gs[1]
    b = np.r_[rhss[0], rhss[1], target - (Rs[1].T @ e) @ cs[1] + (Rs[0].T @ e) @ cs[0]]
    sol = np.linalg.solve(K, b)
    out = []
    for k in range(2):
        out += [dys[k][0], dys[k][1], sol[6 * k : 6 * k + 6]]
    return np.concatenate(out + [[max(-sol[12], 0.0)]])


def test_wind_kite_rigid_link_matches_independent_scipy_integration():
    system = _system()
    y0 = _y0(system)
    # 0.6 s of a release transient (the tension stays positive; this ad-hoc canopy
    # is not trimmed and later lets the link go slack)
    ts = jnp.linspace(0.0, 0.6, 13)
    sol = kj.simulate(
        system,
        y0,
        0.0,
        0.6,
        ts=ts,
        controls=kj.ConstantControl(*CTRL),
        rtol=1e-10,
        atol=1e-10,
    )
    assert bool(sol.success)
    ref = solve_ivp(
        _reference_rhs,
        (0.0, 0.6),
        np.asarray(y0),
        method="DOP853",
        t_eval=np.asarray(ts),
        rtol=1e-11,
        atol=1e-11,
    )
    assert ref.success
    ys = np.asarray(sol.ys)
    np.testing.assert_allclose(ys[:, :26], ref.y.T[:, :26], atol=2e-6)
    out = sol.outputs(system, kj.ConstantControl(*CTRL))
    assert float(jnp.min(out["tether.tension_a"][1:])) > 0.0
    d = out["bp.position_ned"] - out["position_ned"]
    np.testing.assert_allclose(jnp.linalg.norm(d, axis=1), L_TETHER, atol=1e-6)


# ------------------------------------------------------------------ system files
def test_bundled_wind_kite_file_loads_with_named_parameters():
    from kitejax.config._tethered_io import load_case

    case = load_case(kj.load_toml(ROOT / "data/systems/wind_kite.toml"))
    names = case.system.parameter_names()
    for n in (
        "lambda_26",
        "C_x[a1]",
        "bp.lambda_22",
        "bp.C_T[const]",
        "tether.L0",
        "mass",
    ):
        assert n in names
    assert case.y0.shape == (len(case.system.state_names()),)
    out = jax.jit(lambda y: case.system.outputs(0.0, y, case.controls))(case.y0)
    for k in ("seed_angles", "bp.seed_angles", "tether.tension_a", "tether.tension_b"):
        assert k in out


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ('model = "rigid"', 'model = "chain"', "model"),
        ("length = 30.0", "length = -1.0", "length"),
        ("\nl_3 = 1.5\n", "\nl_3 = 1.5\nfoo = 1\n", "foo"),
        ("n_segments = 10", "n_segments = 0", "n_segments"),
        ("lambda_22 = 0.65", "lambda_23 = 0.65", "lambda_23"),
    ],
)
def test_bad_wind_kite_file_names_file_line_and_key(tmp_path, old, new, match):
    text = (ROOT / "data/systems/wind_kite.toml").read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(kj.ConfigError, match=rf"bad\.toml:\d+.*{match}"):
        kj.load_system(p)


# ------------------------------------------------------------- gradients and vmap
def _thread_kite():
    main = kj.Body(
        kj.MassProperties(20.0, [-2.0, 0, 0], [12.0, 90.0, 85.0, 0, 0, 0]),
        kj.ApparentMass.two_plane(
            lambda_11=6.0, lambda_22=2.0, lambda_33=1.5, lambda_55=40.0, lambda_66=30.0
        ),
        kj.AxisymmetricAero(8.0, [0.9], [0.5], r_D=[-3.0, 0, 0]),
    )
    th = kj.LumpedThread(20.0, 5e3, 0.02, 0.005, 1.1, 0.01, 50.0, n_segments=3)
    reel = kj.ReelSchedule([0.0, 1.0], [0.3, 0.3])
    link = kj.Link(th, kj.GroundPoint([0, 0, 0.0], reel), kj.BodyPoint(0))
    return kj.TetheredBodies([main], [link], wind=kj.ConstantWind(6.0, 180.0))


def _kite_y0(system):
    b = kj.canopy_initial_state(
        [8.0, 0.0, -18.4], seed_angles=[0, 0.0, 0.0], velocity_ned=[0.5, 0.0, 0.0]
    )
    return system.assemble_state([b])


_KITE = _thread_kite()
_NAMES = [
    "tether.EA",
    "tether.c_d",
    "tether.C_N",
    "tether.m_T0",
    "tether.reel_speed[1]",
    "lambda_11",
    "C_T[const]",
]
_BASE = _KITE.get_parameters(_NAMES)


@jax.jit
def _loss(values):
    system = _KITE.with_parameters(_NAMES, values)
    sol = kj.simulate(
        system,
        _kite_y0(system),
        0.0,
        0.5,
        ts=jnp.linspace(0, 0.5, 6),
        rtol=1e-10,
        atol=1e-10,
        max_steps=20000,
    )
    out = sol.outputs(system)
    return jnp.sum(out["tether.tension_b"] ** 2) * 1e-4 + jnp.sum(
        out["position_ned"] ** 2
    )


@pytest.mark.slow
def test_trajectory_gradients_match_finite_differences():
    g = jax.grad(_loss)(_BASE)
    for i in range(_BASE.shape[0]):
        h = 1e-5 * abs(float(_BASE[i]))
        e = jnp.zeros(_BASE.shape[0]).at[i].set(h)
        fd = (_loss(_BASE + e) - _loss(_BASE - e)) / (2 * h)
        np.testing.assert_allclose(
            g[i], fd, rtol=2e-4, atol=1e-8 * abs(float(_loss(_BASE)))
        )


@pytest.mark.slow
def test_ensemble_over_tether_parameters_equals_loop():
    system = _KITE
    names = ["tether.EA", "wind.speed", "tether.c_d"]
    values = jnp.array([[5e3, 6.0, 50.0], [8e3, 4.0, 80.0], [3e3, 7.0, 30.0]])
    batched = kj.batch_parameters(system, names, values)
    y0 = _kite_y0(system)
    ts = jnp.linspace(0.0, 0.4, 5)
    ens = kj.simulate_ensemble(
        batched, y0, 0.0, 0.4, ts=ts, rtol=1e-9, atol=1e-9, method="vmap"
    )
    for b in range(3):
        one = kj.simulate(
            system.with_parameters(names, values[b]),
            y0,
            0.0,
            0.4,
            ts=ts,
            rtol=1e-9,
            atol=1e-9,
        )
        np.testing.assert_allclose(ens.ys[b], one.ys, rtol=1e-7, atol=1e-8)


@pytest.mark.slow
def test_cli_simulates_the_bundled_tethered_kinds(tmp_path):
    import json

    from kitejax.cli._main import main

    for name in ("wind_kite", "canopy_riser_payload"):
        out = tmp_path / name
        rc = main(["simulate", str(ROOT / f"data/systems/{name}.toml"), "--t1", "1.0",
                   "--out", str(out), "--no-plot"])  # fmt: skip
        assert rc == 0
        summary = json.loads((out / "summary.json").read_text())
        assert summary["t_end_s"] == 1.0 and summary["min_tension_N"] >= 0.0
        header = (out / "trajectory.csv").read_text().splitlines()[0]
        assert "tension_a" in header and "seed_angles[0]" in header


def test_tether_force_channel_reads_the_load_cell_at_either_end():
    from kitejax.identify._measurement import measurement_for
    from kitejax.logs._flightlog import Channel

    system = _system()
    y0 = _y0(system)
    out = jax.jit(lambda y: system.outputs(0.0, y, None))(y0)
    for kind, key in (("tether_force", "tether.tension_a"),
                      ("output:tether_force_b", "tether.tension_b")):  # fmt: skip
        ch = Channel(name="load", kind=kind, t=np.zeros(1), values=np.zeros((1, 1)))
        m = measurement_for(ch, system)
        np.testing.assert_allclose(m(system, 0.0, y0, None), [out[key]])


@pytest.mark.slow
def test_make_drop_records_tether_force_at_both_koushes(tmp_path):
    from kitejax.cli._main import main

    sensors = tmp_path / "sensors.toml"
    sensors.write_text(
        '[sensors.gnss]\nkind = "position_ned"\nrate = 10.0\nsigma = [0.5, 0.5, 1.0]\n'
        '[sensors.load_main]\nkind = "tether_force"\nrate = 20.0\nsigma = [2.0]\n'
        '[sensors.load_brake]\nkind = "output:tether_force_b"\nrate = 20.0\n'
        'sigma = [2.0]\nunits = ["N"]\n'
    )
    out = tmp_path / "drop"
    rc = main(["make-drop", str(ROOT / "data/systems/wind_kite.toml"), "--out", str(out),
               "--t1", "2.0", "--sensors", str(sensors)])  # fmt: skip
    assert rc == 0
    header = (out / "log.csv").read_text().splitlines()[0]
    assert "load_main" in header and "load_brake" in header


def test_closed_form_mass_matrix_inverse_matches_numpy():
    from kitejax.systems._multibody import inv_spd6

    rng = np.random.default_rng(3)
    for _ in range(5):
        A = rng.normal(size=(6, 6))
        M = A @ A.T + 0.5 * np.eye(6)  # SPD, condition up to ~1e3
        np.testing.assert_allclose(
            np.asarray(inv_spd6(jnp.asarray(M))), np.linalg.inv(M), rtol=1e-9, atol=1e-12
        )
    # a body-like matrix: masses ~100 kg, inertias ~10-1000 kg m^2, offsets ~5 m
    H = np.concatenate(
        [np.eye(3), -np.array([[0, -0.1, 0], [0.1, 0, 4.5], [0, -4.5, 0]])], 1
    )
    M = 106.0 * H.T @ H + np.diag([80.0, 18.0, 15.0, 120.0, 900.0, 600.0])
    np.testing.assert_allclose(
        np.asarray(inv_spd6(jnp.asarray(M))) @ M, np.eye(6), atol=1e-10
    )
