"""Monte Carlo: reproducible from its seed (and changing with it), members equal to
single runs, a failing member counted and kept out of the statistics (no NaN), canopy
landing summaries consistent with the per-member landing points."""

import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj

ROOT = pathlib.Path(__file__).resolve().parents[2]

PLANAR = "data/systems/planar_1964.toml"
CANOPY = "data/systems/canopy_payload.toml"
TS = jnp.linspace(0.0, 30.0, 61)
OPTS = dict(ts=TS, rtol=1e-7, atol=1e-9)
VARS = [
    kj.Variable("C_T", kj.Normal(1.08, 0.05)),
    kj.Variable("dCN_dalpha", kj.TruncatedNormal(-0.676, 0.05, -0.9, -0.5)),
    kj.Variable("release.alpha_deg", kj.Uniform(5.0, 15.0)),
]


@pytest.fixture(scope="module")
def planar():
    system = kj.load_system(ROOT / PLANAR)
    return system, system.initial_state(math.radians(10.0))


def _run(planar, design, **kw):
    system, y0 = planar
    return kj.run_montecarlo(system, y0, design, 0.0, 30.0, chunk_size=4,
                             progress=False, **OPTS, **kw)  # fmt: skip


def test_reproducible_from_seed(planar, capsys):
    d1 = kj.sample_design(VARS, 6, 42)
    r1 = _run(planar, d1)
    r2 = _run(planar, kj.sample_design(VARS, 6, 42))
    r3 = _run(planar, kj.sample_design(VARS, 6, 43))
    for k, v in r1.quantities.items():
        np.testing.assert_array_equal(v, r2.quantities[k])
        assert not np.allclose(v, r3.quantities[k])
    # Members equal single runs of the same parameters and release: the vmapped
    # diffrax solves exactly, the default (lock-step) solver within the tolerance.
    rv = _run(planar, d1, method="vmap")
    for k, v in r1.quantities.items():
        np.testing.assert_allclose(v, rv.quantities[k], rtol=1e-4, atol=1e-6)
    system, y0 = planar
    for b in (0, 5):
        s = system.with_parameters(["C_T", "dCN_dalpha"], d1.values[b, :2])
        y = s.initial_state(math.radians(d1.values[b, 2]))
        tr = kj.simulate(s, y, 0.0, 30.0, **OPTS)
        q = kj.quantities(s, tr, 0.0)
        for k, v in q.items():
            np.testing.assert_allclose(rv.quantities[k][b], float(v), rtol=1e-10)
    # The progress bar goes to stderr and ends at the member count.
    kj.run_montecarlo(system, y0, d1, 0.0, 30.0, chunk_size=4, **OPTS)
    err = capsys.readouterr().err
    assert "6/6 members, 0 failed" in err


def test_failed_member_counted_no_nan(planar):
    d = kj.sample_design(VARS[:1] + [kj.Variable("I_cm", kj.Normal(4.36, 0.1))], 5, 0)
    vals = d.values.copy()
    vals[2, 1] = -2.13  # I_cm + I_a = 0: the pitch equation divides by zero
    bad = kj.Design(d.names, vals, d.seed)
    res = _run(planar, bad)
    assert res.n_failed == 1 and not res.success[2] and res.success.sum() == 4
    s = kj.summarise_montecarlo(res)
    assert s["failed"] == 1 and s["failed_members"] == [2]
    text = json.dumps(s, allow_nan=False)  # raises on NaN or inf
    assert "NaN" not in text
    ok = _run(planar, kj.Design(d.names, np.delete(vals, 2, axis=0), d.seed))
    for k, v in s["quantities"].items():
        assert v["count"] == 4
        np.testing.assert_allclose(v["mean"], np.mean(ok.quantities[k]), rtol=1e-12)
    assert "landed" not in s and "footprint" not in s  # no ground in the planar system


def test_unknown_names(planar):
    system, y0 = planar
    for name, match in (("C_X", "unknown parameter"), ("release.alt", "release")):
        d = kj.sample_design([kj.Variable(name, kj.Normal(1.0, 0.1))], 2, 0)
        with pytest.raises(ValueError, match=match):
            kj.run_montecarlo(system, y0, d, 0.0, 1.0, progress=False)


@pytest.mark.slow
def test_canopy_footprint(repo_root):
    case = kj.load_system(repo_root / CANOPY)
    y0 = kj.canopy_initial_state((0.0, 0.0, -60.0), seed_angles=(0.1, 0.0, 0.0),
                                 velocity_ned=(-1.4, 17.9, 4.5))  # fmt: skip
    vs = [kj.Variable("C_x[const]", kj.Normal(1.6645, 0.05)),
          kj.Variable("wind.speeds[2]", kj.Normal(5.0, 1.0)),
          kj.Variable("release.altitude", kj.Normal(60.0, 3.0)),
          kj.Variable("release.theta_deg", kj.Uniform(-10.0, 10.0))]  # fmt: skip
    d = kj.sample_design(vs, 8, 1, {("C_x[const]", "wind.speeds[2]"): 0.5})
    ts = jnp.linspace(0.0, 40.0, 81)
    res = kj.run_montecarlo(case, y0, d, 0.0, 40.0, chunk_size=8, progress=False,
                            ts=ts, rtol=1e-6, atol=1e-8)  # fmt: skip
    assert res.success.all() and res.impacted.all()
    s = kj.summarise_montecarlo(res)
    json.dumps(s, allow_nan=False)
    q = res.quantities
    # Altitude / time of flight is the mean descent rate; the release altitude sets it.
    np.testing.assert_allclose(
        q["descent_rate_mean"] * q["time_of_flight"], d.column("release.altitude"),
        rtol=1e-9,
    )  # fmt: skip
    P = np.stack([q["landing_x_N"], q["landing_y_E"]], 1)
    fp = s["footprint"]
    np.testing.assert_allclose(fp["ellipses"]["center"], P.mean(0), rtol=1e-12)
    np.testing.assert_allclose(fp["ellipses"]["covariance"], np.cov(P.T), rtol=1e-12)
    # Downrange + crossrange reproduce the distance from the release point.
    r = np.hypot(P[:, 0], P[:, 1])
    assert fp["downrange"]["max"] <= r.max() + 1e-9
    assert fp["downrange"]["mean"] == pytest.approx(np.hypot(*P.mean(0)), rel=1e-12)
    assert abs(fp["crossrange"]["mean"]) < 1e-9
    assert 1.0 < s["quantities"]["load_factor_peak"]["min"] < 3.0


@pytest.mark.parametrize("kind", ["canopy", "planar"])
def test_release_round_trip(kind):
    if kind == "canopy":
        system = kj.load_system(ROOT / "data" / "systems" / "canopy_payload_mc.toml")
        y0 = kj.canopy_initial_state((5.0, -3.0, -900.0), seed_angles=(0.2, -0.1, 0.05),
                                     velocity_ned=(1.0, 8.0, 6.0))  # fmt: skip
        new = {"release.altitude": 750.0, "release.theta_deg": -12.0,
               "release.phi_deg": 7.0, "release.speed": 4.0,
               "release.q": 0.3}  # fmt: skip
    else:
        system = kj.load_system(ROOT / PLANAR)
        y0 = system.initial_state(0.2, 0.1, 0.05)
        new = {"release.alpha_deg": 14.0, "release.beta_deg": -3.0,
               "release.speed_ratio": 1.2}  # fmt: skip
    names = list(kj.release_names(system))
    v0 = np.asarray(kj.release_values(system, y0, names))
    np.testing.assert_allclose(kj.apply_release(system, y0, names, v0), y0, atol=1e-12)
    y1 = kj.apply_release(system, y0, list(new), jnp.array(list(new.values())))
    v1 = dict(zip(names, np.asarray(kj.release_values(system, y1, names)), strict=True))
    for n in names:  # the named entries take their new values, the others are kept
        want = new.get(n, v0[names.index(n)])
        np.testing.assert_allclose(v1[n], want, atol=1e-10, err_msg=n)


class _FreeFall(kj.AbstractSystem):
    """A body dropped from rest: a kind with only the generic quantity `t_end`."""

    g: jax.Array

    def state_names(self):
        return ("h (m)", "vz_up (m/s)")

    def vector_field(self, t, y, controls):
        return jnp.stack([y[1], -self.g + 0.0 * y[0]])

    def outputs(self, t, y, controls):
        return {"h": y[0]}

    def termination_height(self, t, y):
        return y[0]

    def parameter_refs(self):
        return {"g": kj.ParamRef(lambda s: s.g)}


def test_generic_kind_summarised_with_its_end_time():
    # A kind with only the generic `t_end` quantity: the summary counts each member
    # once, and every time of flight is the closed form sqrt(2 h0 / g).
    design = kj.sample_design([kj.Variable("g", kj.Uniform(9.0, 10.0))], 5, 3)
    res = kj.run_montecarlo(_FreeFall(g=jnp.array(9.81)), jnp.array([20.0, 0.0]),
                            design, 0.0, 5.0, chunk_size=2, progress=False,
                            rtol=1e-10, atol=1e-10)  # fmt: skip
    expected = np.sqrt(2 * 20.0 / design.column("g"))
    np.testing.assert_allclose(res.quantities["t_end"], expected, rtol=1e-8)
    np.testing.assert_allclose(res.t_end, expected, rtol=1e-8)
    s = kj.summarise_montecarlo(res)
    assert s["quantities"]["t_end"]["count"] == 5 and s["landed"] == 5
