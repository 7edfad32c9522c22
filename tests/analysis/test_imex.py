"""IMEX (KenCarp + DenseChord) integration of tethered systems: the split, agreement
with the explicit solver, gradients through it against finite differences."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj


def _body_on_thread(EA=2e4, N=3, L=5.0):
    body = kj.Body(
        kj.MassProperties(5.0, [0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0, 0, 0]),
        kj.ApparentMass.zeros(),
        kj.AxisymmetricAero.plain_drag(0.2, 1.0),
    )
    th = kj.LumpedThread(L, EA, 0.01, 0.003, 1.1, 0.01, 0.02 * np.sqrt(EA), n_segments=N)
    link = kj.Link(th, kj.GroundPoint([0, 0, -100.0]), kj.BodyPoint(0))
    system = kj.TetheredBodies([body], [link], wind=kj.ConstantWind(6.0, 180.0))
    # hanging 37 deg off the vertical below an anchor 100 m up, in a 6 m/s wind
    b = kj.canopy_initial_state([0.6 * L, 0.0, -100.0 + 0.8 * L], seed_angles=[0, 0, 0])
    return system, system.assemble_state([b])


def test_split_sums_to_the_vector_field_and_the_implicit_part_is_the_tension():
    system, y0 = _body_on_thread()
    y = y0.at[7].add(0.3).at[11].add(0.2)  # some body velocity and rate
    fe = eqx.filter_jit(system.vector_field_explicit)(0.1, y, None)
    fi = eqx.filter_jit(system.vector_field_implicit)(0.1, y, None)
    f = eqx.filter_jit(system.vector_field)(0.1, y, None)
    np.testing.assert_allclose(
        fe + fi, f, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(f)))
    )
    # implicit: no quaternion rate; node positions move with the node velocities
    np.testing.assert_array_equal(fi[3:7], 0.0)
    n = system.links[0].tether.n_state_nodes
    ys = system.link_state(y, 0)
    np.testing.assert_allclose(fi[13 : 13 + 3 * n], ys[3 * n :])
    # the explicit part of the thread's node accelerations: gravity and drag only, so
    # it does not change with EA
    stiffer, _ = _body_on_thread(EA=2e5)
    fe2 = eqx.filter_jit(stiffer.vector_field_explicit)(0.1, y, None)
    np.testing.assert_allclose(fe2[13 + 3 * n :], fe[13 + 3 * n :], atol=1e-9)


@pytest.mark.slow  # ~30 s idle (two solver compilations), 116 s at load 12
@pytest.mark.parametrize("name", ["KenCarp4", "RosenbrockW"])
def test_imex_agrees_with_the_explicit_solver_and_steps_over_the_axial_modes(name):
    system, y0 = _body_on_thread(EA=2e5, N=3)
    ts = jnp.linspace(0.0, 1.0, 6)
    ref = kj.simulate(system, y0, 0.0, 1.0, ts=ts, rtol=1e-10, atol=1e-10)
    solver = kj.imex_solver() if name == "KenCarp4" else kj.RosenbrockW()
    imex = kj.simulate(system, y0, 0.0, 1.0, ts=ts, solver=solver, rtol=1e-6, atol=1e-6)
    assert bool(ref.success) and bool(imex.success)
    # body position within 1 mm, thread tension at the body within 0.5 % of its mean
    err = float(jnp.max(jnp.abs(imex.ys[:, :3] - ref.ys[:, :3])))
    assert err < 1e-3, err
    T_ref = ref.outputs(system)["tether.tension_b"]
    T_imex = imex.outputs(system)["tether.tension_b"]
    assert float(jnp.max(jnp.abs(T_imex[1:] - T_ref[1:]))) < 5e-3 * float(
        jnp.mean(T_ref[1:])
    )
    tsit = kj.simulate(system, y0, 0.0, 1.0, ts=ts, rtol=1e-6, atol=1e-6)
    # the explicit solver is held to the axial modes' stability limit; IMEX is not
    # (the third-order W-method needs far more steps than the fourth-order KenCarp4
    # at this tolerance: measured 1961 against Tsit5's 2327 and KenCarp4's ~400)
    factor = 5 if name == "KenCarp4" else 1
    assert int(imex.num_steps) * factor < int(tsit.num_steps)


def test_imex_rejects_a_system_without_a_split():
    system = kj.load_system("data/systems/planar_1964.toml")
    with pytest.raises(ValueError, match="no vector_field_explicit"):
        kj.simulate(system, system.initial_state(0.1), 0.0, 0.1, solver=kj.imex_solver())
    with pytest.raises(ValueError, match="order"):
        kj.imex_solver(order=2)


@pytest.mark.slow  # forward-mode sensitivities through the KenCarp solve: ~30-110 s
def test_gradient_through_imex_matches_finite_differences():
    system, y0 = _body_on_thread(EA=2e4, N=2, L=3.0)
    ts = jnp.linspace(0.0, 0.3, 4)

    def loss(log_EA, c_d):
        s = eqx.tree_at(
            lambda s: (s.links[0].tether.EA, s.links[0].tether.c_d),
            system,
            (jnp.exp(log_EA), c_d),
        )
        sol = kj.simulate(
            s, y0, 0.0, 0.3, ts=ts, solver=kj.imex_solver(), rtol=1e-9, atol=1e-9,
            adjoint="forward",
        )  # fmt: skip
        return jnp.sum(sol.ys[:, :3] ** 2)

    x = (jnp.log(2e4), jnp.asarray(0.02 * np.sqrt(2e4)))
    g = jax.jacfwd(loss, argnums=(0, 1))(*x)
    for k, h in ((0, 1e-4), (1, 1e-3)):
        xp = list(x)
        xm = list(x)
        xp[k] = xp[k] + h
        xm[k] = xm[k] - h
        fd = (loss(*xp) - loss(*xm)) / (2 * h)
        np.testing.assert_allclose(float(g[k]), float(fd), rtol=2e-3, atol=1e-6)


class _Relaxation(eqx.Module):
    """`y' = -k (y - cos t)` (exact solution known), split into a stiff part
    `-split k y` (`split = 1`: the exact Jacobian; `0`: the W-method's matrix is
    zero). Array leaves, so that every case shares one compilation."""

    k: jax.Array
    split: jax.Array

    def __init__(self, k=50.0, split=1.0):
        self.k, self.split = jnp.asarray(k), jnp.asarray(split)

    def vector_field(self, t, y, controls):
        return -self.k * (y - jnp.cos(t))

    def vector_field_implicit(self, t, y, controls):
        return -self.split * self.k * y

    def exact(self, t, y0):
        k = self.k
        particular = (k * k * jnp.cos(t) + k * jnp.sin(t)) / (k * k + 1.0)
        return particular + (y0 - k * k / (k * k + 1.0)) * jnp.exp(-k * t)


@eqx.filter_jit
def _fixed_step_errors(system, dts, y0=1.0, t1=0.5):
    """End-point errors of fixed-step RosenbrockW runs, one per step in `dts`."""
    import diffrax

    def one(dt):
        sol = diffrax.diffeqsolve(
            diffrax.ODETerm(lambda t, y, args: args[0].vector_field(t, y, args[1])),
            kj.RosenbrockW(),
            0.0, t1, dt, jnp.array([y0]), args=(system, None),
            stepsize_controller=diffrax.ConstantStepSize(), max_steps=1024,
        )  # fmt: skip
        return jnp.abs(sol.ys[-1, 0] - system.exact(t1, y0))

    return jax.vmap(one)(dts)


def test_rosenbrock_w_is_third_order_with_the_stiff_jacobian_and_with_none():
    # A W-method keeps its order whatever matrix replaces the Jacobian: the exact one
    # (implicit part -k y) and none at all (zero) both converge at order 3 against
    # the closed-form solution; the coefficients are those of ROS34PW2.
    dts = jnp.array([0.01, 0.005, 0.0025])
    for split in (1.0, 0.0):
        errs = np.asarray(_fixed_step_errors(_Relaxation(split=split), dts))
        orders = np.log2(errs[:-1] / errs[1:])
        assert np.all((orders > 2.7) & (orders < 3.4)), (split, errs, orders)
    # k = 1e5 with h = 0.01: far outside any explicit stability region; the frozen
    # stiff Jacobian keeps it stable and accurate (the fast mode is gone by t = 0.5)
    err = _fixed_step_errors(_Relaxation(k=1e5), jnp.array([0.01, 0.01, 0.01]))
    assert float(err[0]) < 1e-6
