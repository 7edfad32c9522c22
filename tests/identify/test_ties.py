"""Preset ties (a named parameter as a linear map onto leaves), untying on purpose,
admissible parameter sets (never simulate an inadmissible system) and estimates on a
bound (kitejax.identify._parameters.resolve_ties, kitejax.identify._problem)."""

import pathlib
import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax.config._system_file import load_system
from kitejax.identify._fit import FitRecord, FitWarning, ParameterSpec, fit
from kitejax.identify._parameters import make_unknowns, resolve_parameters, resolve_ties
from kitejax.identify._problem import _set_unknowns, make_root
from kitejax.identify._report import fit_summary, format_table
from kitejax.logs._flightlog import Channel, FlightLog
from kitejax.physics._bodies import ApparentMass
from kitejax.systems._base import AbstractSystem, ParamRef

ROOT = pathlib.Path(__file__).resolve().parents[2]
CANOPY = load_system(ROOT / "data/virtual/canopy_drop_60s/system.toml")  # one-plane


class Pair(AbstractSystem):
    """Test double: x' = v, v' = a + b t. Preset tie `a -> a, -0.2*b` (the data obey
    it); admissible while `a + b > gate` (the vector field raises at runtime if it is
    ever evaluated outside, so a fit that finishes never simulated such a system);
    `check=False` switches the hook off (for the control experiment)."""

    a: jax.Array
    b: jax.Array
    gate: jax.Array
    check: bool = eqx.field(static=True)

    def __init__(self, a=1.0, b=-0.2, gate=-np.inf, check=True):
        self.a, self.b, self.gate = (jnp.asarray(float(v)) for v in (a, b, gate))
        self.check = check

    def state_names(self):
        return ("x (m)", "v (m/s)")

    def vector_field(self, t, y, controls):
        y = eqx.error_if(y, self.a + self.b <= self.gate, "inadmissible system")
        return jnp.stack([y[1], self.a + self.b * t])

    def outputs(self, t, y, controls):
        return {"x": y[0], "v": y[1]}

    def termination_height(self, t, y):
        return None

    def parameter_refs(self):
        return {"a": ParamRef(lambda s: s.a), "b": ParamRef(lambda s: s.b)}

    def parameter_ties(self):
        return {"a": {"a": 1.0, "b": -0.2}}

    def admissible(self):
        return (self.a + self.b > self.gate) if self.check else None


T = np.linspace(0.0, 4.0, 81)
Y0 = np.array([0.5, 2.0])


def _log(a=1.0, b=-0.2, seed=0, sigma=0.05):
    rng = np.random.default_rng(seed)
    x = Y0[0] + Y0[1] * T + a * T**2 / 2 + b * T**3 / 6
    x = x + sigma * rng.standard_normal(T.shape)
    return FlightLog({"x": Channel("x", "output:x", T, x[:, None], sigma=[sigma])})


def _fit(system, free, log=None, **kw):
    rec = FitRecord(log if log is not None else _log(), Y0)
    return fit(system, rec, free, reestimate_noise=False, **kw)


def test_a_tie_moves_every_tied_leaf_and_is_reported():
    res = _fit(Pair(1.3, 0.0), ["a"])
    assert res.converged, res.message
    a, b = float(res.system.a), float(res.system.b)
    assert b == -0.2 * a  # the tied leaf follows exactly (it started at 0)
    assert abs(a - 1.0) < 3 * res.uncertainty.std[0]
    assert res.ties == {"a": "a -> a, -0.2*b"}
    assert "tie: a -> a, -0.2*b" in format_table(res)
    assert fit_summary(res)["parameters"][0]["tie"] == "a -> a, -0.2*b"
    # The Jacobian is that of the tied model: d x / d a = t^2/2 - 0.2 t^3/6.
    col = -(T**2 / 2 - 0.2 * T**3 / 6) / 0.05
    np.testing.assert_allclose(res.jacobian[:, 0], col, rtol=1e-6, atol=1e-8)


@pytest.mark.slow  # two fits of other structures (~30 s); the warnings themselves are
# also checked without a fit in the axisymmetric-preset test
def test_freeing_a_tied_parameter_separately_unties_it_with_a_warning():
    with pytest.warns(FitWarning, match=r"'b' is free separately: this unties a -> a"):
        res = _fit(Pair(1.3, 0.0), ["a", "b"], log=_log(1.0, 0.3))
    assert res.ties == {}
    np.testing.assert_allclose([res.value("a"), res.value("b")], [1.0, 0.3], atol=0.1)
    assert any("unties" in w for w in res.warnings)
    with pytest.warns(FitWarning, match=r"ties=False: a -> a, -0.2\*b is not kept"):
        res = _fit(Pair(1.3, -0.2), ["a"], ties=False)
    assert float(res.system.b) == -0.2 and res.ties == {}


def test_tie_table_bad_input():
    with pytest.raises(ValueError, match=r"unknown tie 'nope': not a parameter"):
        _fit(Pair(), ["a"], ties={"nope": {"a": 1.0}})
    with pytest.raises(
        ValueError, match=r"tie 'a': unknown tied parameter\(s\) \['zz'\]"
    ):
        _fit(Pair(), ["a"], ties={"a": {"zz": 1.0}})
    with pytest.raises(ValueError, match=r"tie 'b': the system has no preset tie"):
        _fit(Pair(), ["a"], ties={"b": None})
    with pytest.raises(ValueError, match=r"coefficients must be finite"):
        _fit(Pair(), ["a"], ties={"a": {"b": float("nan")}})


def test_axisymmetric_preset_ties_keep_the_apparent_mass_axisymmetric():
    am = ApparentMass.axisymmetric(
        lambda_11=60.0, lambda_22=20.0, lambda_26=-110.0, lambda_55=650.0
    )
    sysm = eqx.tree_at(lambda s: s.apparent_mass, CANOPY, am)
    assert sysm.parameter_ties()["lambda_26"] == {"lambda_26": 1.0, "lambda_35": -1.0}
    assert CANOPY.parameter_ties() == {}  # one-plane: no ties
    rec = types.SimpleNamespace()
    free = ["lambda_22", "lambda_26", "lambda_55"]
    resolved = resolve_parameters(sysm, [rec], free)
    links, warns = resolve_ties(sysm, resolved)
    assert warns == []
    assert [t[:2] for t in links["lambda_22"]] == [("lambda_33", 1.0)]
    root = make_root(sysm, [{}], [jnp.zeros(13)], [jnp.zeros((0, 13))])
    data = [types.SimpleNamespace(state_scale=np.ones(13))]
    unknowns = make_unknowns(resolved, root, root.seg_states, data, links)
    new = _set_unknowns(root, unknowns, jnp.array([25.0, -90.0, 700.0]))
    L = np.asarray(new.system.apparent_mass.matrix())
    assert L[1, 1] == L[2, 2] == 25.0 and L[4, 4] == L[5, 5] == 700.0
    assert L[1, 5] == -90.0 and L[2, 4] == 90.0
    # untying one entry on purpose names the symmetry it breaks
    _, warns = resolve_ties(sysm, resolve_parameters(sysm, [rec], free + ["lambda_33"]))
    assert warns == [
        "'lambda_33' is free separately: this unties lambda_22 -> lambda_22, "
        "lambda_33, so the fitted system no longer has that preset symmetry"
    ]
    _, warns = resolve_ties(sysm, resolve_parameters(sysm, [rec], ["lambda_66"]))
    assert warns == [
        "'lambda_66' is free while 'lambda_55' stays fixed: this breaks lambda_55 -> "
        "lambda_55, lambda_66"
    ]


def test_apparent_mass_diagonals_are_kept_non_negative_by_their_transform():
    refs = CANOPY.parameter_refs()
    assert refs["lambda_22"].positive and refs["lambda_55"].positive
    assert not refs["lambda_26"].positive
    with pytest.raises(ValueError, match="unknown preset 'round'"):
        ApparentMass(np.zeros(21), preset="round")


@pytest.mark.filterwarnings("ignore:ties=False")
def test_a_fit_never_simulates_an_inadmissible_system():
    # The data want a + b = -0.2 + 0.1 < 0 = gate: the unconstrained optimum is
    # inadmissible. The guard turns such trial points into rejected steps; the
    # vector field raises if it is ever evaluated there.
    log = _log(-0.3, 0.1)
    res = _fit(Pair(1.0, 0.1, gate=0.0), ["a", "b"], log=log, ties=False)
    assert float(res.system.a + res.system.b) > 0.0
    assert np.all(np.isfinite(res.values))
    # Control: without the hook the same fit does evaluate the inadmissible system.
    with pytest.raises(Exception, match="inadmissible system"):
        _fit(Pair(1.0, 0.1, gate=0.0, check=False), ["a", "b"], log=log, ties=False)
    # An inadmissible start is refused before any simulation.
    with pytest.raises(ValueError, match="start values describe an inadmissible Pair"):
        _fit(Pair(-1.0, 0.1, gate=0.0), ["a"], log=log, ties=False)


@pytest.mark.filterwarnings("ignore:ties=False")
def test_an_estimate_on_its_bound_is_flagged_and_a_bound_excluding_the_start_is_refused():
    spec = ParameterSpec("a", lower=0.0)
    with pytest.warns(FitWarning, match="ties=False"):
        res = _fit(Pair(1.0, -0.2), [spec], log=_log(-0.5, -0.2), ties=False)
    assert res.on_bound == ["lower"]
    assert any("'a' = " in w and "sits on its lower bound 0" in w for w in res.warnings)
    assert "(on lower bound)" in format_table(res)
    assert fit_summary(res)["parameters"][0]["on_bound"] == "lower"
    with pytest.raises(ValueError, match=r"start value 1 is not strictly inside its "):
        _fit(Pair(1.0), [ParameterSpec("a", lower=2.0)], ties=False)
