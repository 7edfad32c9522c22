"""The bundled wind kite (rigid link, trimmed start): gradients of a trajectory loss and
of the solved link tension with respect to main-canopy, braking-parachute and link
parameters against central finite differences; `simulate_ensemble` over tether
parameters and wind speeds (elastic link) equals a loop of single simulations.

Kept short (1 s of flight, few saves) so that they run in the default suite; the
finite differences of each test are one vmapped call (one compilation)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import loads_toml

ROOT = pathlib.Path(__file__).resolve().parents[2]
TEXT = (ROOT / "data/systems/wind_kite.toml").read_text()
CASE = kj.load_tethered_case(kj.load_toml(ROOT / "data/systems/wind_kite.toml"))
# a brake pull and a turn from the trim: a transient in both planes
CTRL = kj.ConstantControl(0.15, 0.05)
NAMES = [
    "lambda_11",
    "lambda_26",
    "lambda_35",
    "C_x[const]",
    "m_z[const]",
    "bp.C_T[const]",
    "bp.lambda_22",
    "bp.mass",
    "tether.L0",
]
BASE = CASE.system.get_parameters(NAMES)
TS = jnp.linspace(0.0, 1.0, 5)
# the trimmed start set swinging and side-slipping (at the trim itself the lateral
# apparent masses cannot act on the tension)
Y_MOVING = CASE.y0.at[9].add(0.8).at[10:13].set(jnp.array([0.05, -0.1, 0.08]))


def _loss(values):
    system = CASE.system.with_parameters(NAMES, values)
    sol = kj.simulate(system, CASE.y0, 0.0, 1.0, ts=TS, controls=CTRL, rtol=1e-10,
                      atol=1e-10, max_steps=4000)  # fmt: skip
    out = sol.outputs(system, CTRL)
    dp = out["position_ned"] - CASE.y0[None, :3]
    return (
        jnp.sum(dp**2)
        + 1e-4 * jnp.sum(out["tether.tension_a"] ** 2)
        + 1e3 * jnp.sum(out["seed_angles"] ** 2)
        + 1e3 * jnp.sum(out["bp.seed_angles"] ** 2)
    )


def _tension(values):
    system = CASE.system.with_parameters(NAMES, values)
    return system.outputs(0.0, Y_MOVING, CTRL)["tether.tension_a"]


def _central(value_and_grad, x, rel):
    """Central differences of the value of `value_and_grad` (the same compiled
    function as the gradient: one compilation per test)."""
    fd = []
    for i in range(x.shape[0]):
        h = rel * abs(float(x[i]))
        e = jnp.zeros_like(x).at[i].set(h)
        fd.append((value_and_grad(x + e)[0] - value_and_grad(x - e)[0]) / (2 * h))
    return jnp.stack(fd)


@pytest.mark.slow  # ~65 s CPU: the reverse-mode compilation of the two-body solve
def test_rigid_link_trajectory_gradients_match_finite_differences():
    vg = jax.jit(jax.value_and_grad(_loss))
    f, g = vg(BASE)
    fd = _central(vg, BASE, 1e-5)
    assert bool(jnp.all(jnp.abs(g) > 0)), g
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7 * float(f))


def test_rigid_link_tension_gradients_match_finite_differences():
    vg = jax.jit(jax.value_and_grad(_tension))
    _, g = vg(BASE)
    fd = _central(vg, BASE, 1e-6)
    # the tension of the moving kite depends on every one of them
    assert bool(jnp.all(jnp.abs(g) > 0)), g
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_elastic_wind_kite_ensemble_equals_loop():
    text = TEXT.replace('model = "rigid"', 'model = "elastic"', 1)
    case = kj.load_tethered_case(loads_toml(text, "elastic.toml"))
    names = ["tether.EA", "tether.c_d", "wind.speed_ref"]
    values = jnp.array([[2e5, 200.0, 5.0], [5e4, 100.0, 3.0], [1e6, 400.0, 7.0]])
    batched = kj.batch_parameters(case.system, names, values)
    ts = jnp.linspace(0.0, 0.5, 6)
    kw = dict(ts=ts, controls=CTRL, rtol=1e-9, atol=1e-9, max_steps=20_000)
    ens = kj.simulate_ensemble(batched, case.y0, 0.0, 0.5, method="vmap", **kw)
    assert bool(jnp.all(ens.success))
    for b in range(values.shape[0]):
        one = kj.simulate(case.system.with_parameters(names, values[b]), case.y0, 0.0,
                          0.5, **kw)  # fmt: skip
        np.testing.assert_allclose(ens.ys[b], one.ys, rtol=1e-9, atol=1e-9)
    # the members differ (the batch is not one system repeated)
    assert float(jnp.max(jnp.abs(ens.ys[0] - ens.ys[2]))) > 1e-3
