"""Sensitivities: autodiff Jacobians of quantities of interest against central finite
differences (planar swing amplitude; canopy landing point and time of flight through
the ground event), forward == reverse mode, batches; Sobol indices on the Ishigami
function and a linear Gaussian model against their analytic values."""

import math
import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj

ROOT = pathlib.Path(__file__).resolve().parents[2]
TS = jnp.linspace(0.0, 30.0, 61)
TOL = dict(rtol=1e-10, atol=1e-12)


def _fd(fun, v, steps):
    """Central differences with two step sizes: the estimate and its own error."""
    cols, errs = [], []
    for j, h in enumerate(steps):
        e = np.zeros_like(v)
        e[j] = 1.0
        d1 = (fun(v + h * e) - fun(v - h * e)) / (2 * h)
        d2 = (fun(v + 2 * h * e) - fun(v - 2 * h * e)) / (4 * h)
        cols.append(d1)
        errs.append(np.abs(d2 - d1))
    return np.stack(cols, 1), np.stack(errs, 1)


def _planar_q(system, y0, names, qnames):
    @eqx.filter_jit
    def q_jit(v):
        s = system.with_parameters(names[:2], v[:2])
        y = kj.apply_release(s, y0, names[2:], v[2:])
        tr = kj.simulate(s, y, 0.0, 30.0, ts=TS, **TOL)
        d = kj.quantities(s, tr, 0.0, smooth=True)
        return jnp.stack([d[k] for k in qnames])

    return lambda v: np.asarray(q_jit(jnp.asarray(v)))


def test_planar_swing_amplitude_against_fd():
    system = kj.load_system(ROOT / "data" / "systems" / "planar_1964.toml")
    y0 = system.initial_state(math.radians(10.0))
    names = ["C_T", "dCN_dalpha", "release.alpha_deg"]
    qn = ["swing_amplitude_deg", "swing_max_deg", "descent_rate_mean"]
    nominal = kj.nominal_values(system, y0, names)
    np.testing.assert_allclose(nominal, [1.08, -0.676, 10.0], rtol=1e-12)
    batch = np.stack([nominal, nominal * np.array([1.05, 0.9, 1.5])])
    res = kj.local_sensitivities(system, y0, 0.0, 30.0, names, values=batch,
                                 quantities=qn, ts=TS, **TOL)  # fmt: skip
    assert res.mode == "forward" and res.jacobian.shape == (2, 3, 3)
    assert res.success.all()
    q = _planar_q(system, y0, names, qn)
    for b in range(2):
        J_fd, err = _fd(q, batch[b], [1e-5, 1e-5, 1e-4])
        np.testing.assert_allclose(res.q[b], q(batch[b]), rtol=1e-12)
        # Agreement to the FD's own error estimate, with floors for its relative
        # truncation and its round-off (eps |q| / h ~ 1e-10 here).
        tol = 10 * err + 1e-6 * np.abs(J_fd) + 1e-9
        assert np.all(np.abs(res.jacobian[b] - J_fd) <= tol)
    # The amplitude grows with the release angle; a stiffer dCN_dalpha damps it.
    assert res.jacobian[0, 0, 2] > 0


@pytest.mark.slow
def test_forward_equals_reverse_planar():
    system = kj.load_system(ROOT / "data" / "systems" / "planar_1964.toml")
    y0 = system.initial_state(math.radians(10.0))
    names = ["C_T", "dCN_dalpha", "release.alpha_deg", "m_L", "I_a"]
    kw = dict(quantities=["swing_amplitude_deg"], ts=TS, **TOL)
    rev = kj.local_sensitivities(system, y0, 0.0, 30.0, names, **kw)
    fwd = kj.local_sensitivities(system, y0, 0.0, 30.0, names, mode="forward", **kw)
    assert rev.mode == "reverse"
    np.testing.assert_allclose(rev.jacobian, fwd.jacobian, rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_canopy_landing_point_against_fd():
    system = kj.load_system(ROOT / "data" / "systems" / "canopy_payload_mc.toml")
    system = eqx.tree_at(lambda s: s.wind, system, kj.ConstantWind(5.0, 250.0))
    y0 = kj.canopy_initial_state((0.0, 0.0, -80.0), seed_angles=(0.15, 0.0, 0.0),
                                 velocity_ned=(1.7, 4.7, 6.0))  # fmt: skip
    names = ["C_T[const]", "wind.speed"]
    qn = ["landing_x_N", "landing_y_E", "time_of_flight", "load_factor_peak"]
    ts = jnp.linspace(0.0, 40.0, 201)
    tol = dict(rtol=1e-10, atol=1e-10)
    res = kj.local_sensitivities(system, y0, 0.0, 40.0, names, quantities=qn, ts=ts,
                                 **tol)  # fmt: skip
    assert res.mode == "forward" and bool(res.success)

    def q(v):
        s = system.with_parameters(names, v)
        tr = kj.simulate(s, y0, 0.0, 40.0, ts=ts, **tol)
        assert bool(tr.impacted)
        d = kj.quantities(s, tr, 0.0, smooth=True)
        return np.array([float(d[k]) for k in qn])

    J_fd, err = _fd(q, res.values, [1e-5, 1e-5])
    np.testing.assert_allclose(res.q, q(res.values), rtol=1e-10)
    assert np.all(np.abs(res.jacobian - J_fd) <= 10 * err + 1e-6 * np.abs(J_fd) + 1e-8)
    # More drag: longer flight, landing further downwind; more wind: further east.
    assert res.jacobian[2, 0] > 0 and res.jacobian[1, 1] > 0


class _Fall(kj.AbstractSystem):
    """A body falling from rest with quadratic drag k (free fall for k = 0)."""

    k: jax.Array
    g: jax.Array

    def state_names(self):
        return ("h (m)", "vz_up (m/s)")

    def vector_field(self, t, y, controls):
        return jnp.stack([y[1], -self.g + self.k * y[1] ** 2])

    def outputs(self, t, y, controls):
        return {"h": y[0]}

    def termination_height(self, t, y):
        return y[0]

    def parameter_refs(self):
        return {"k": kj.ParamRef(lambda s: s.k), "g": kj.ParamRef(lambda s: s.g)}


@pytest.mark.parametrize(
    "mode", ["forward", pytest.param("reverse", marks=pytest.mark.slow)]
)
def test_time_of_flight_through_the_event_closed_form(mode):
    # Free fall from h0: t = sqrt(2 h0 / g), dt/dg = -t / (2 g); with drag,
    # dt/dk > 0. The ground event's root is differentiated (not held fixed).
    system = _Fall(k=jnp.array(0.0), g=jnp.array(9.81))
    y0 = jnp.array([50.0, 0.0])
    res = kj.local_sensitivities(system, y0, 0.0, 10.0, ["g", "k"], mode=mode,
                                 ts=jnp.linspace(0.0, 10.0, 11), **TOL)  # fmt: skip
    assert res.quantities == ("t_end",)
    t = math.sqrt(2 * 50.0 / 9.81)
    np.testing.assert_allclose(res.q[0], t, rtol=1e-9)
    np.testing.assert_allclose(res.jacobian[0, 0], -t / (2 * 9.81), rtol=1e-7)
    # dt/dk at k = 0 by perturbation: h = g t^2 / 2 - k g^2 t^4 / 12 + O(k^2), so
    # dt/dk = g t^3 / 12.
    np.testing.assert_allclose(res.jacobian[0, 1], 9.81 * t**3 / 12, rtol=1e-7)


# ------------------------------------------------------------------ Sobol

ISHIGAMI_S1 = (0.3139, 0.4424, 0.0)
ISHIGAMI_ST = (0.5576, 0.4424, 0.2437)


def _ishigami(X, a=7.0, b=0.1):
    return np.sin(X[:, 0]) + a * np.sin(X[:, 1]) ** 2 + b * X[:, 2] ** 4 * np.sin(X[:, 0])


def test_ishigami_analytic():
    # Analytic values (Ishigami & Homma 1990; a = 7, b = 0.1): V = a^2/8 + b pi^4/5
    # + b^2 pi^8/18 + 1/2, V1 = (1 + b pi^4/5)^2 / 2, V2 = a^2/8, VT3 = 8 b^2 pi^8/225.
    a, b = 7.0, 0.1
    V = a**2 / 8 + b * math.pi**4 / 5 + b**2 * math.pi**8 / 18 + 0.5
    V1 = 0.5 * (1 + b * math.pi**4 / 5) ** 2
    V13 = 8 * b**2 * math.pi**8 / 225
    np.testing.assert_allclose(
        [V1 / V, a**2 / 8 / V, (V1 + V13) / V, V13 / V],
        [ISHIGAMI_S1[0], ISHIGAMI_S1[1], ISHIGAMI_ST[0], ISHIGAMI_ST[2]], atol=6e-5,
    )  # fmt: skip
    vs = [kj.Variable(f"x{i}", kj.Uniform(-math.pi, math.pi)) for i in range(3)]
    r = kj.sobol(_ishigami, vs, 2**14, seed=4)
    assert r.n == 2**14 and r.dropped == 0
    # Within sampling error: twice the 95 % bootstrap half-width (about 4 sigma).
    assert np.all(np.abs(r.S1[0] - ISHIGAMI_S1) < 2 * r.S1_conf[0])
    assert np.all(np.abs(r.ST[0] - ISHIGAMI_ST) < 2 * r.ST_conf[0])
    assert np.all(r.S1_conf[0] < 0.03) and np.all(r.ST_conf[0] < 0.03)


def test_linear_gaussian_and_failed_rows():
    # f = sum c_i x_i, independent x_i ~ N(m_i, s_i): S1_i = ST_i = c_i^2 s_i^2 / V.
    c = np.array([1.0, 2.0, 0.5])
    s = np.array([1.0, 0.5, 2.0])
    vs = [kj.Variable(f"x{i}", kj.Normal(1.0 + i, s[i])) for i in range(3)]
    d = kj.saltelli_design(vs, 4096, 7)
    Y = np.stack([d.values @ c, np.exp(d.values[:, 0])], 1)
    Y[5, 0] = np.nan  # one failed run in block A: its row drops out of every block
    r = kj.sobol_indices(Y, 4096, d.names, ("lin", "exp"), seed=1)
    assert r.n == 4095 and r.dropped == 1
    exact = c**2 * s**2 / np.sum(c**2 * s**2)
    assert np.all(np.abs(r.S1[0] - exact) < 2 * r.S1_conf[0] + 1e-3)
    np.testing.assert_allclose(r.ST[0], exact, atol=2 * r.ST_conf[0].max() + 1e-3)
    # A function of x0 alone: S1 = ST = 1 for x0, 0 for the others.
    np.testing.assert_allclose(r.ST[1, 1:], 0.0, atol=1e-12)  # exactly: fA == fAB_i
    assert abs(r.ST[1, 0] - 1.0) < 2 * r.ST_conf[1, 0]
    assert abs(r.S1[1, 0] - 1.0) < 2 * r.S1_conf[1, 0]
    with pytest.raises(ValueError, match="n \\(k \\+ 2\\)"):
        kj.sobol_indices(Y[:-1], 4096, d.names)
