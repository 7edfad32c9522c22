"""Ties and admissibility of the tethered kinds through the one mechanism of every
system (`parameter_ties`, `admissible`): the braking parachute's axisymmetric ties
under its prefix, and the refusal of a body whose mass matrix is not physical."""

import pathlib

import jax
import numpy as np
import pytest

import kitejax as kj
from kitejax.identify._fit import FitRecord, fit
from kitejax.identify._parameters import make_unknowns, resolve_parameters, resolve_ties
from kitejax.identify._problem import _set_unknowns, make_root
from kitejax.logs._channel_map import load_log

ROOT = pathlib.Path(__file__).resolve().parents[2]
KITE = kj.load_system(str(ROOT / "data/systems/wind_kite.toml"))
GROUND = kj.load_system(str(ROOT / "data/systems/ground_kite_kitepower.toml"))
CRP = kj.load_system(str(ROOT / "data/systems/canopy_riser_payload.toml"))


def test_braking_parachute_axisymmetric_ties_under_its_prefix():
    assert KITE.parameter_ties() == {
        "bp.lambda_22": {"bp.lambda_22": 1.0, "bp.lambda_33": 1.0},
        "bp.lambda_55": {"bp.lambda_55": 1.0, "bp.lambda_66": 1.0},
        "bp.lambda_26": {"bp.lambda_26": 1.0, "bp.lambda_35": -1.0},
    }
    # every tied name is a parameter of the system
    refs = KITE.parameter_refs()
    assert all(n in refs for t in KITE.parameter_ties().values() for n in t)


def _tied_root(free):
    resolved = resolve_parameters(KITE, [None], free)
    links, notes = resolve_ties(KITE, resolved, None)
    y0 = np.zeros(len(KITE.state_names()))
    root = make_root(KITE, [{}], [y0], [np.zeros((0, y0.size))])
    return make_unknowns(resolved, root, [], [], links), root


def test_freeing_a_driving_entry_moves_the_tied_ones():
    unknowns, root = _tied_root(["bp.lambda_22", "bp.lambda_26"])
    new = _set_unknowns(root, unknowns, jax.numpy.array([0.9, -1.2]))
    lam = np.asarray(new.system.bodies[1].apparent_mass.matrix())
    # axisymmetric about x: the (v, w) and (q, r) blocks mirror each other
    assert lam[1, 1] == lam[2, 2] == 0.9
    assert lam[1, 5] == -1.2 and lam[2, 4] == 1.2
    main = np.asarray(new.system.bodies[0].apparent_mass.matrix())
    np.testing.assert_array_equal(main, np.asarray(KITE.bodies[0].apparent_mass.matrix()))


def test_freeing_a_tied_entry_separately_warns():
    resolved = resolve_parameters(KITE, [None], ["bp.lambda_22", "bp.lambda_33"])
    links, notes = resolve_ties(KITE, resolved, None)
    assert "bp.lambda_22" not in links
    assert any("'bp.lambda_33' is free separately" in n for n in notes)
    resolved = resolve_parameters(KITE, [None], ["bp.lambda_33"])
    _, notes = resolve_ties(KITE, resolved, None)
    assert any("'bp.lambda_22' stays fixed" in n for n in notes)


def test_bundled_tethered_systems_are_admissible():
    for system in (KITE, GROUND, CRP):
        assert bool(system.admissible())
        assert system.inadmissible_bodies() == []


def _eig_min(system, k):
    b = system.bodies[k]
    M = np.asarray(b.body.matrix()) + np.asarray(b.apparent_mass.matrix())
    return np.linalg.eigvalsh(M)[0]


def test_an_indefinite_apparent_mass_of_either_body_is_refused():
    # the braking parachute: a coupling term far beyond what its inertia allows
    # (the total matrix is then indefinite, its diagonal still positive)
    bad_bp = KITE.with_parameters(["bp.lambda_26"], np.array([-40.0]))
    assert _eig_min(bad_bp, 1) < 0 and _eig_min(bad_bp, 0) > 0
    assert not bool(bad_bp.admissible())
    assert bad_bp.inadmissible_bodies() == ["bp."]
    # the main canopy: a negative diagonal
    bad_main = KITE.with_parameters(["lambda_33"], np.array([-1.0]))
    assert not bool(bad_main.admissible())
    assert bad_main.inadmissible_bodies() == [""]
    # a small coupling keeps it physical: the check is not a blanket refusal
    ok = KITE.with_parameters(["bp.lambda_26"], np.array([-1.1]))
    assert _eig_min(ok, 1) > 0 and bool(ok.admissible())
    # traceable (a fit evaluates it under jit)
    f = jax.jit(lambda v: KITE.with_parameters(["bp.lambda_26"], v).admissible())
    assert bool(f(np.array([-1.1]))) and not bool(f(np.array([-40.0])))


def test_fit_refuses_an_inadmissible_start_naming_the_body():
    bad = KITE.with_parameters(["bp.lambda_26"], np.array([-40.0]))
    case = kj.load_tethered_case(str(ROOT / "data/systems/wind_kite.toml"))
    log = load_log(ROOT / "data/virtual/wind_kite").restrict(0.0, 0.5)
    rec = FitRecord(log, np.asarray(case.y0), controls=case.controls)
    with pytest.raises(ValueError, match=r"inadmissible TetheredBodies, body 'bp'"):
        fit(bad, rec, ["bp.C_T[const]"], uncertainty=False)
