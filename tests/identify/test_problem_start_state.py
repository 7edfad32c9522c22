"""The fit's simulation of a record from a free initial attitude (`y0.attitude`):
the solve must start from the rotated start state, and its forward-mode derivatives
w.r.t. the rotation must equal central differences.

Regression (the last test): on jax 0.10.2 (CPU) the rotated start state, computed
inside the jitted residual of the axisymmetric-drop fit and concatenated with the
(empty) segment states, was miscompiled into the vmapped solve: the solve started from
a non-unit quaternion, and the Jacobian of the gyro rows w.r.t. `y0.attitude` differed
from central differences by ~6 % (the acceptance fit then held the attitude 5 standard
errors off). The first two tests (a hand-built root, 2 s) pass with and without the
fix: they guard the same path where the miscompilation did not show."""

import json
import pathlib
from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import kitejax as kj
from kitejax.identify._problem import _SimConfig, _simulate_record, make_root

DATA = pathlib.Path(__file__).resolve().parents[2] / "data" / "virtual" / "axisym_drop"
OFFSET = np.radians(10.0) * np.array([0.0, 0.6, 0.8])  # the acceptance fit's offset
T1 = 2.0


def _setup():
    system = kj.load_system(str(DATA / "system.toml"))
    y_true = np.array(json.loads((DATA / "truth.json").read_text())["y0"], float)
    y_poor = y_true.copy()
    y_poor[3:7] = np.asarray(
        kj.quat_multiply(y_true[3:7], kj.quat_from_rotation_vector(OFFSET))
    )
    n = y_true.shape[0]
    root = make_root(system, [{}], [y_poor], [np.zeros((0, n))], [True])
    data = SimpleNamespace(
        controls=None,
        jump_ts=None,
        tb=jnp.array([0.0, T1]),
        tsave=jnp.linspace(0.0, T1, 21)[None, :],
    )
    cfg = _SimConfig(rtol=1e-9, atol=1e-11)

    free = [i for i in range(n) if not 3 <= i < 7]  # the fit's y0.* unknowns
    values = jnp.asarray(y_true[free])

    def states(att):
        # As the fit's residual sets its unknowns: entry by entry, then the rotation.
        y0 = root.y0s[0]
        for j, i in enumerate(free):
            y0 = y0.at[i].set(att[3 + j])
        r = eqx.tree_at(lambda r: (r.y0s[0], r.attitudes[0]), root, (y0, att[:3]))
        return _simulate_record(r, 0, data, cfg)[0]

    return y_true, lambda att: states(jnp.concatenate([att, values]))


def test_solve_starts_from_the_rotated_attitude():
    y_true, states = _setup()
    ys = np.asarray(eqx.filter_jit(states)(jnp.asarray(-OFFSET)))
    # rotating the offset start back gives the true start, in the jitted residual too
    np.testing.assert_allclose(ys[0], y_true, rtol=0, atol=1e-12)


def test_attitude_jacobian_matches_central_differences():
    _, states = _setup()

    def gyro(att):
        return states(att)[:, 10:13].ravel()

    g = eqx.filter_jit(gyro)
    a0 = jnp.asarray(-OFFSET)
    J = np.asarray(eqx.filter_jit(jax.jacfwd(gyro))(a0))
    for h in (1e-4, 1e-5):
        fd = np.stack(
            [(g(a0.at[i].add(h)) - g(a0.at[i].add(-h))) / (2 * h) for i in range(3)],
            axis=1,
        )
        err = np.linalg.norm(J - fd, axis=0) / np.linalg.norm(fd, axis=0)
        assert np.all(err < 1e-5), (h, err)


def test_fit_residual_simulates_from_the_true_start():
    # The whole fit set-up of the acceptance test (its records, channels and unknowns),
    # evaluated at the truth: the jitted simulation must start from the true state.
    import importlib.util

    from kitejax.identify import _fit as F

    root_dir = DATA.parents[2]
    spec = importlib.util.spec_from_file_location(
        "fit_axisym_drop", root_dir / "experiments" / "fit_axisym_drop.py"
    )
    exp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(exp)
    truth = json.loads((DATA / "truth.json").read_text())
    system, y0 = exp.poor_start(truth)
    records = F._check_records(kj.FitRecord(log=kj.load_log(str(DATA)), y0=y0))
    free = F._free_list(system, exp.FREE_SYSTEM + exp.FREE_MEAS, True)
    rs = F.prepare_records(system, records)
    resolved = F.resolve_parameters(system, records, free, measurements=rs.measurements)
    links, _ = F.resolve_ties(system, resolved, None)
    opts = F._FitOptions.make(
        method="lm",
        jac="fwd",
        max_steps=1,
        outer_iterations=1,
        reestimate_noise=False,
        tol=F._Tolerances(1e-7, 1e-6, 1e-4, 1e-3),
        divergence_factor=1e4,
        max_rejections=1,
        learning_rate=None,
        fd_step=None,
        horizons=(),
        start="given",
        uncertainty=False,
        throw=False,
    )
    setup = F._set_up(system, rs, resolved, links, F._SimConfig(), opts)
    P = setup.problem
    names = [u.name for u in P.unknowns]
    tv = exp.truth_values(truth, names[: setup.n_phys])
    theta = jnp.array(
        [
            u.to_theta(tv[u.name]) if u.name in tv else setup.theta0[i]
            for i, u in enumerate(P.unknowns)
        ]
    )

    def first_state(th):
        return _simulate_record(P.root_at(th), 0, P.data[0], P.cfg)[0][0]

    y_sim = np.asarray(eqx.filter_jit(first_state)(theta))
    np.testing.assert_allclose(y_sim, truth["y0"], rtol=0, atol=1e-12)
