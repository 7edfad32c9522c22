"""The `ground-kite` system (a kite with its control unit on a lumped-mass tether to a
ground winch): a simulate smoke test with a logged reel, the static tethered kite in a
steady wind (the equilibrium found by a root solve, which the simulation also settles
to: the tension at the winch equals the aerodynamic resultant minus the weights of the
kite and of the airborne tether, along the tether), the KiteAero force against an
independent evaluation, and the CLI and make-drop with a tether_force sensor at the
ground end."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import kitejax as kj
from kitejax._toml import loads_toml

ROOT = pathlib.Path(__file__).resolve().parents[2]
FILE = ROOT / "data/systems/ground_kite_kitepower.toml"


def _case(n_segments=3, drag=True, wind="power-law"):
    text = FILE.read_text().replace("n_segments = 10", f"n_segments = {n_segments}")
    if not drag:
        text = text.replace("d = 0.01 ", "d = 0.0 ")
    if wind == "constant":
        old = text[text.index('model = "power-law"') : text.index("direction_deg = 262")]
        text = text.replace(old, 'model = "constant"\nspeed = 8.0\n')
    return kj.load_ground_kite_case(loads_toml(text, "ground_kite_test.toml"))


def test_kite_aero_force_matches_an_independent_lift_drag_evaluation():
    aero = kj.KiteAero(19.75, C_L={"const": 1.6, "a1": 2.5, "d1": -5.0},
                       C_D={"const": 0.3, "a2": 0.5}, C_z={"b1": 0.8, "dd1": 0.5},
                       m_x={"b1": 0.1}, r_D=(-11.0, 0.0, 0.0),
                       rate_damping=(-0.3, -0.3, -0.5), CdA_kcu=0.25)  # fmt: skip
    v_O, w, rho, dlt, dd = (
        np.array([4.0, 19.0, 1.5]),
        np.array([0.1, -0.05, 0.2]),
        1.2,
        0.22,
        0.1,
    )
    F, M = jax.jit(lambda *a: aero.wrench(*a))(v_O, w, rho, dlt, dd)
    # independent: flow at D, lift normal to it in the symmetry plane, drag along it
    r_D = np.array([-11.0, 0.0, 0.0])
    v = v_O + np.cross(w, r_D)
    V = np.linalg.norm(v)
    a_w, beta = np.arctan2(v[0], v[1]), np.arcsin(v[2] / V)
    CL, CD = 1.6 + 2.5 * a_w - 5.0 * dlt, 0.3 + 0.5 * a_w**2
    lift = np.cross([0.0, 0.0, 1.0], v / V)
    lift /= np.linalg.norm(lift)
    q, S, L = 0.5 * rho * V**2, 19.75, np.sqrt(4 * 19.75 / np.pi)
    F_D = q * S * (CL * lift - CD * v / V) - q * S * (0.8 * beta + 0.5 * dd) * np.array(
        [0, 0, 1.0]
    )
    F_ref = F_D - 0.5 * rho * 0.25 * np.linalg.norm(v_O) * v_O
    M_ref = np.cross(r_D, F_D) + q * S * L * (
        np.array([0.1 * beta, 0, 0]) + np.array([-0.3, -0.3, -0.5]) * w * L / (2 * V)
    )
    np.testing.assert_allclose(F, F_ref, rtol=1e-12)
    np.testing.assert_allclose(M, M_ref, rtol=1e-12)
    # lift is normal to the flow, and the coefficients are linear in the weights
    np.testing.assert_allclose(np.dot(lift, v), 0.0, atol=1e-12)
    np.testing.assert_allclose(aero.feature_matrix(v, dlt, dd) @ aero.weight_vector(),
                               aero.coefficients(v, dlt, dd), rtol=1e-12)  # fmt: skip


@pytest.mark.slow
def test_ground_kite_simulates_with_a_logged_reel_and_reads_the_load_cell_at_the_winch():
    import equinox as eqx

    case = _case(n_segments=3)
    ts = np.arange(0.0, 2.01, 0.1)
    speed = 1.0 + 0.5 * np.sin(2.0 * ts)
    system = eqx.tree_at(lambda s: s.links[0].end_a.reel, case.system,
                         kj.LoggedReel(ts, speed))  # fmt: skip
    tr = kj.simulate(system, case.y0, 0.0, 1.0, ts=jnp.linspace(0.0, 1.0, 11),
                     controls=case.controls, rtol=1e-6, atol=1e-8)  # fmt: skip
    assert bool(tr.success)
    out = tr.outputs(system, case.controls)
    np.testing.assert_allclose(out["tether_force"], out["tether.tension_a"])
    np.testing.assert_allclose(out["tether.end_a_ned"], np.zeros((11, 3)), atol=1e-12)
    reel = system.links[0].end_a.reel
    L, v, _ = jax.vmap(reel.payout)(jnp.linspace(0.0, 1.0, 11))
    np.testing.assert_allclose(out["reel_speed"], v, rtol=1e-12)
    np.testing.assert_allclose(out["tether.length"], float(system.links[0].tether.L0) + L)
    assert np.all(np.asarray(out["tether_force"]) >= 0.0)
    assert np.all(np.asarray(out["altitude"]) > 150.0)


def _static_equilibrium(case, n):
    """Root of the kite's and the nodes' accelerations with every velocity zero.

    The guess puts the kite (the tether's end at the bridle point O) at the tether's
    static stretch for a 1 kN pull, `L0 (1 + 1000 N / EA)`, the nodes evenly on the
    straight line: a cable carries no load while slack, and at zero strain its
    tension and the tension's derivatives are zero, so a guess at the unstretched
    length would give the solver no tether stiffness to work with."""
    s = case.system
    tether = s.links[0].tether
    L = float(tether.L0) * (1.0 + 1000.0 / float(tether.EA))
    el, az = np.radians(70.0), np.radians(82.0)  # a guess: downwind, high
    u = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    x = -u
    y = -np.array([np.cos(az), np.sin(az), 0.0])
    y = (y - np.dot(y, x) * x) / np.linalg.norm(y - np.dot(y, x) * x)
    R = np.stack([x, y, np.cross(x, y)], axis=1)
    yb = kj.canopy_initial_state(
        L * u, euler321=jnp.asarray(kj.dcm_to_euler321(jnp.asarray(R)))
    )
    y0 = s.assemble_state([yb])
    m = 3 * (n - 1)

    def unpack(z):
        q = kj.quat_multiply(y0[3:7], kj.quat_from_rotation_vector(z[3:6]))
        return jnp.concatenate([z[:3], q, jnp.zeros(6), z[6:], jnp.zeros(m)])

    def residual(z, args):
        f = s.vector_field(0.0, unpack(z), case.controls)
        return jnp.concatenate([f[7:13], f[13 + m :]])

    z0 = jnp.concatenate([y0[:3], jnp.zeros(3), y0[13 : 13 + m]])
    sol = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10),
                             z0, max_steps=200, throw=False)  # fmt: skip
    return unpack(sol.value), float(jnp.linalg.norm(residual(sol.value, None)))


@pytest.mark.slow
def test_static_kite_tension_at_the_winch_is_aerodynamic_resultant_minus_weights():
    n = 2
    case = _case(n_segments=n, drag=False, wind="constant")
    s = case.system
    y, res = _static_equilibrium(case, n)
    assert res < 1e-8
    out = jax.jit(lambda yy: s.outputs(0.0, yy, case.controls))(y)
    R = kj.quat_to_dcm(out["quat"])
    F_aero = R @ out["aero_force_body"]  # wing at D and the KCU's drag at O
    # airborne weight: the kite and the tether less its half-segment at the winch
    m_air = float(s.bodies[0].body.mass) + float(s.links[0].tether.m_T0) * float(
        out["tether.length"]) * (1.0 - 0.5 / n)  # fmt: skip
    pull = np.asarray(F_aero) + np.array([0.0, 0.0, m_air * float(s.g)])
    X = np.asarray(out["tether.nodes_ned"])
    e1 = (X[1] - X[0]) / np.linalg.norm(X[1] - X[0])
    T = float(out["tether_force"])
    np.testing.assert_allclose(T * e1, pull, rtol=1e-6, atol=1e-6 * T)
    # a physical state: downwind of the winch (the wind blows towards 82 deg), high up,
    # the kite lifting (aerodynamic resultant upwards and larger than the weights)
    p = np.asarray(out["position_ned"])
    assert p[1] > 0 and -p[2] > 150.0 and F_aero[2] < -m_air * float(s.g)
    assert 200.0 < T < 2000.0


@pytest.mark.slow
def test_cli_simulate_and_make_drop_record_the_tension_at_the_winch(tmp_path):
    import json

    from kitejax.cli._main import main

    out = tmp_path / "sim"
    rc = main(["simulate", str(FILE), "--t1", "0.5", "--out", str(out), "--no-plot"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kind"] == "ground-kite" and summary["min_ground_tension_N"] >= 0.0
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert "tether_force" in header and "reel_speed" in header
    sensors = tmp_path / "sensors.toml"
    sensors.write_text(
        '[sensors.load_cell]\nkind = "tether_force"\nrate = 10.0\nsigma = [20.0]\n'
        '[sensors.reel]\nkind = "reel_speed"\nrate = 10.0\nsigma = [0.02]\n'
        '[sensors.gnss]\nkind = "position_ned"\nrate = 10.0\nsigma = [0.5, 0.5, 1.0]\n'
    )
    drop = tmp_path / "drop"
    rc = main(["make-drop", str(FILE), "--out", str(drop), "--t1", "0.5",
               "--sensors", str(sensors)])  # fmt: skip
    assert rc == 0
    truth = json.loads((drop / "truth.json").read_text())
    assert truth["t_end"] == pytest.approx(0.5)
    header = (drop / "log.csv").read_text().splitlines()[0]
    assert "load_cell" in header and "reel" in header


def test_kite_aero_gradients_match_finite_differences_and_stay_finite_at_rest():
    names = ["C_L[const]", "C_L[a1]", "C_D[const]", "C_z[dd1]", "m_p", "kcu.CdA"]

    import equinox as eqx

    base = kj.KiteAero(19.75, C_L={"const": 1.0, "a1": 1.0},
                       C_D={"const": 0.1, "a2": 0.5}, C_z={"dd1": 0.1}, r_D=(-11.0, 0, 0),
                       rate_damping=(0.0, -0.3, -0.5), CdA_kcu=0.1)  # fmt: skip
    refs = base.parameter_refs(lambda s: s)

    def wrench(theta, v):
        aero = base
        for k, name in enumerate(names):
            ref = refs[name]
            leaf = ref.where(aero)
            aero = eqx.tree_at(ref.where, aero, leaf.at[ref.index].set(theta[k]))
        F, M = aero.wrench(v, jnp.array([0.2, -0.1, 0.3]), 1.2, 0.22, 0.15)
        return jnp.concatenate([F, M])

    theta = jnp.array([1.6, 2.5, 0.3, 0.5, -0.3, 0.25])
    v = jnp.array([4.0, 19.0, 1.5])
    jac = jax.jit(jax.jacfwd(wrench, argnums=(0, 1)))
    wj = jax.jit(wrench)
    J_theta, J_v = jac(theta, v)
    eps = 1e-6
    for k, name in enumerate(names):
        e = jnp.zeros(6).at[k].set(eps)
        fd = (wj(theta + e, v) - wj(theta - e, v)) / (2 * eps)
        np.testing.assert_allclose(J_theta[:, k], fd, rtol=1e-6, atol=1e-6, err_msg=name)
    for k in range(3):
        e = jnp.zeros(3).at[k].set(eps)
        fd = (wj(theta, v + e) - wj(theta, v - e)) / (2 * eps)
        np.testing.assert_allclose(J_v[:, k], fd, rtol=1e-6, atol=1e-5)
    # at rest relative to the air (v_O = 0, w x r_D = 0 with zero rate): finite
    rest = jax.jacrev(lambda vv: kj.KiteAero(19.75, C_L={"const": 1.0}, CdA_kcu=0.25,
                                             r_D=(-11.0, 0.0, 0.0)).wrench(
        vv, jnp.zeros(3), 1.2, 0.2, 0.0)[0])(jnp.zeros(3))  # fmt: skip
    assert np.all(np.isfinite(np.asarray(rest)))
    names_model = kj.KiteAero(19.75, C_L={"const": 1.0}).parameter_refs(lambda s: s)
    assert {"C_L[const]", "m_p", "m_q", "m_r", "kcu.CdA", "S", "r_D[0]"} <= set(
        names_model
    )
