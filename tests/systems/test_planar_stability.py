"""Stability of the planar parachute-load system: closed-form linearisation (eqs 37-45)
against jax.jacfwd, roots against eigenvalues, Routh (eq 53) against eigenvalue signs
on random systems, the modal closed form (47-52) against a matrix exponential, and the
report's printed numbers (eqs 63, 65, 63a, 66, Table 1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import kitejax as kj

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
FT = 0.3048
SCALES = dict(r=2.5 * FT, rho=2.378e-3 * 14.59390294 / FT**3, g=32.17 * FT)


@pytest.fixture(scope="module")
def seed():
    return kj.PlanarParachuteLoad(**EQ62)


# Compiled once for every parameter set of the same structure (hypothesis examples).
_jac = jax.jit(lambda s: kj.linearise(s, dimensionless=True))
_hand = jax.jit(lambda s: kj.hand_linearisation(s, dimensionless=True))
_coeffs = jax.jit(kj.frequency_coefficients)
_jac_si = jax.jit(kj.linearise)
_hand_si = jax.jit(kj.hand_linearisation)


@jax.jit
def _routh(system):
    coeffs = kj.frequency_coefficients(system)
    routh = kj.routh_criteria(coeffs)
    return routh.stable, kj.routh_hurwitz_closed_form(system), kj.speed_mode(system)


def _sorted(z):
    z = np.asarray(z)
    return z[np.lexsort((z.imag, np.round(z.real, 9)))]


def test_jacfwd_equals_hand_coefficients(seed):
    for system in (seed, seed.with_scales(**SCALES)):
        jac = np.asarray(_jac_si(system))
        hand = np.asarray(_hand_si(system))
        np.testing.assert_allclose(jac, hand, rtol=1e-12, atol=1e-14 * np.abs(hand).max())


def test_determinant_is_the_frequency_polynomial(seed):
    """det of eqs 42-43 equals eq 45's cubic at arbitrary complex lambda."""
    coeffs = np.asarray(kj.frequency_coefficients(seed))
    for lam in (0.3, -1.2 + 0.7j, 2.0 - 3.0j, 0.01j):
        det = np.linalg.det(np.asarray(kj.characteristic_matrix(seed, lam)))
        np.testing.assert_allclose(det, np.polyval(coeffs, lam), rtol=1e-12)


def test_roots_equal_jacobian_eigenvalues(seed):
    roots = np.asarray(kj.frequency_roots(kj.frequency_coefficients(seed)))
    eig = np.linalg.eigvals(np.asarray(kj.linearise(seed, dimensionless=True)))
    expected = np.concatenate([roots, [float(kj.speed_mode(seed))]])
    np.testing.assert_allclose(_sorted(eig), _sorted(expected), rtol=1e-10)
    np.testing.assert_allclose(
        np.polyval(kj.frequency_coefficients(seed), roots), 0, atol=1e-11
    )
    # In SI the eigenvalues are the same per second, scaled by v0 / r.
    si = seed.with_scales(**SCALES)
    eig_si = np.linalg.eigvals(np.asarray(kj.linearise(si)))
    np.testing.assert_allclose(
        _sorted(eig_si), _sorted(expected) / float(si.time_scale()), rtol=1e-10
    )


_params = st.fixed_dictionaries(
    dict(
        m_p=st.floats(0.0, 5.0),
        m_ax=st.floats(0.0, 5.0),
        m_ay=st.floats(0.0, 5.0),
        m_L=st.floats(0.5, 200.0),
        I_cm=st.floats(0.1, 20.0),
        I_a=st.floats(0.0, 10.0),
        L1=st.floats(-1.0, 4.0),
        L2=st.floats(-1.0, 4.0),
        dCN_dalpha=st.floats(-2.0, 0.5),
        C_T=st.floats(0.2, 2.0),
    )
)


def test_routh_verdict_matches_eigenvalues_on_random_systems():
    """Routh's criteria (eq 53) against the sign of the jacfwd eigenvalues' real parts,
    and jacfwd against the hand matrix, on random physical parameter sets. Both stable
    and unstable systems must occur (asserted after the run)."""
    verdicts = []

    @settings(
        max_examples=150,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    @given(_params)
    def check(p):
        system = kj.PlanarParachuteLoad(**p)
        jac = np.asarray(_jac(system))
        hand = np.asarray(_hand(system))
        np.testing.assert_allclose(jac, hand, rtol=1e-10, atol=1e-12 * np.abs(hand).max())
        coeffs = np.asarray(_coeffs(system))
        roots = np.roots(coeffs)
        lateral = np.linalg.eigvals(jac)
        # Drop the speed mode (eq 40; always stable), compare the rest to the roots.
        stable, hurwitz, speed = map(np.asarray, _routh(system))
        lateral = np.delete(lateral, np.argmin(np.abs(lateral - speed)))
        scale = max(1.0, np.abs(roots).max())
        np.testing.assert_allclose(_sorted(lateral), _sorted(roots), atol=1e-7 * scale)
        max_re = roots.real.max()
        # Skip systems on the stability boundary, where the sign is round-off.
        assume(abs(max_re) > 1e-9 * scale)
        assert bool(stable) == (max_re < 0), (p, coeffs, roots)
        np.testing.assert_allclose(
            float(hurwitz),
            coeffs[1] * coeffs[2] - coeffs[0] * coeffs[3],
            rtol=1e-9,
            atol=1e-12,
        )
        verdicts.append(bool(stable))

    check()
    assert any(verdicts) and not all(verdicts), verdicts
    # Both kinds in numbers, and unstable ones of both causes occur in this range.
    assert min(sum(verdicts), len(verdicts) - sum(verdicts)) >= 10


def test_routh_on_seed_and_known_cases(seed):
    routh = kj.routh_criteria(kj.frequency_coefficients(seed))
    assert bool(routh.stable)
    # The report: b c - d = 0.0684 for eq 63a (its rounded coefficients).
    np.testing.assert_allclose(float(routh.margin), 0.0685, atol=1e-4)
    # A statically unstable canopy (dC_N/dalpha > 0) is unstable (b < 0).
    unstable = kj.PlanarParachuteLoad(**dict(EQ62, dCN_dalpha=0.3))
    assert not bool(kj.routh_criteria(kj.frequency_coefficients(unstable)).stable)
    # A canopy pressure centre below the system cm (L1 < 0) is statically unstable.
    low = kj.PlanarParachuteLoad(**dict(EQ62, L1=-0.5))
    assert not bool(kj.routh_criteria(kj.frequency_coefficients(low)).stable)
    # A polynomial with a positive real root.
    assert not bool(kj.routh_criteria(jnp.array([1.0, 2.0, 3.0, -1.0])).stable)
    # Hopf boundary: (l + 1)(l^2 + 1) = l^3 + l^2 + l + 1 has b c - a d = 0.
    r = kj.routh_criteria(jnp.array([1.0, 1.0, 1.0, 1.0]))
    assert float(r.margin) == 0.0 and not bool(r.stable)


def test_modal_response_matches_matrix_exponential(seed):
    """Eqs 47-52 against expm of a state matrix built in the test: central finite
    differences of the nonlinear dimensionless equations (22-24) at the equilibrium
    descent, from initial conditions with alpha0, beta0 and theta'0 all non-zero."""
    alpha0, beta0, rate0 = 0.1, -0.03, 0.02
    modal = kj.modal_response(seed, alpha0, beta0, rate0)
    # Initial conditions (eqs 49-51).
    np.testing.assert_allclose(float(modal.alpha(0.0)), alpha0, atol=1e-14)
    np.testing.assert_allclose(float(modal.beta(0.0)), beta0, atol=1e-14)
    np.testing.assert_allclose(float(modal.theta_rate(0.0)), rate0, atol=1e-14)
    f = jax.jit(lambda s, y: s.dimensionless_vector_field(y))
    y_eq = np.array([1.0, 0.0, 0.0, 0.0])  # (v_x, v_y, omega, theta): straight descent
    np.testing.assert_allclose(np.asarray(f(seed, y_eq)), 0.0, atol=1e-14)
    h = 1e-5
    cols = [(np.asarray(f(seed, y_eq + h * e)) - np.asarray(f(seed, y_eq - h * e)))
            / (2 * h)
            for e in np.eye(4)]  # fmt: skip
    a_fd = np.stack(cols, axis=1)
    # Deviation of the model state (v_x, v_y, omega, theta) from (1, 0, 0, 0).
    dy0 = np.array([0.0, beta0 - (alpha0 + beta0), rate0, alpha0 + beta0])
    tau = np.linspace(0.0, 60.0, 13)
    th_ref, al_ref = [], []
    for t in tau:
        dy = scipy.linalg.expm(a_fd * t) @ dy0
        th_ref.append(dy[3])
        al_ref.append(-dy[1])  # v_y = -alpha
    # Measured: 2.4e-11 (the finite-difference error of the matrix, O(h^2)).
    np.testing.assert_allclose(np.asarray(modal.theta(tau)), th_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(modal.alpha(tau)), al_ref, rtol=0, atol=1e-9)
    assert np.ptp(th_ref) > 0.05  # a real response


# --------------------------------------------------------------- the report's numbers


def test_eq63_and_eq65_coefficients(seed):
    a, b, c, d = np.asarray(kj.frequency_coefficients(seed))
    # b and d reproduce the printed eq 63 to its rounding.
    assert abs(b - 276) < 0.5 and abs(d - 0.537) < 5e-4
    # a = 6.49 * 93.8047 = 608.79 and c = 93.22: the report prints 610 and 93.5
    # (0.2 % and 0.3 % high; not reproducible from the eq 62 inputs).
    np.testing.assert_allclose([a, c], [608.7925, 93.2156], rtol=1e-6)
    assert 1.0 < 610 - a < 1.5 and 0.2 < 93.5 - c < 0.35
    # The simplified eq 64 reproduces the printed eq 65 to all digits.
    s = np.asarray(kj.simplified_frequency_coefficients(seed))
    assert abs(s[0] - 605) < 0.5 and abs(s[1] - 272) < 0.5
    assert abs(s[2] - 92.6) < 0.05 and abs(s[3] - 0.537) < 5e-4


def test_roots_against_eq66(seed):
    roots = np.asarray(kj.frequency_roots(kj.frequency_coefficients(seed)))
    # The oscillatory pair agrees with eq 66 to 0.1 %.
    np.testing.assert_allclose(roots[1], -0.22348 + 0.31741j, rtol=2e-3)
    np.testing.assert_allclose(roots[2], np.conj(roots[1]))
    # The slow real root is -0.005857; eq 66 prints -0.00553, which is not a root of the
    # report's own eq 63a either (its real root is -0.0058465, 0.18 % from kitejax's).
    np.testing.assert_allclose(roots[0].real, -0.0058569, rtol=1e-4)
    own = np.roots([1.0, 0.4525, 0.1533, 0.000881])
    np.testing.assert_allclose(roots[0].real, own[np.isreal(own)].real[0], rtol=2.5e-3)


def test_table1_against_closed_form(seed):
    """Table 1 (alpha + beta in deg) against kitejax's eq 70. Away from tau = 4 and 10,
    where Table 1 contradicts the report's own eq 70 (by 0.95 and 0.12 deg), the
    entries agree to within 0.02 deg: the remaining differences come from the report's
    inaccurate slow root (-0.00553 instead of -0.005857). At tau = 30 the printed value
    has lost its minus sign."""
    tau = np.arange(0.0, 31.0, 2.0)
    table = np.array(
        [10.0, 7.780, 2.914, 0.736, -0.884, -1.384, -1.002, -0.569, -0.237, -0.066]
        + [-0.036, -0.056, -0.102, -0.136, -0.152, -0.148]
    )
    modal = kj.modal_response(seed, np.radians(10.0))
    ours = np.degrees(np.asarray(modal.theta(tau)))
    diff = np.abs(ours - table)
    bad = {4.0, 10.0}
    ok = np.array([t not in bad for t in tau])
    assert np.all(diff[ok] < 0.02), dict(zip(tau[ok], diff[ok], strict=True))
    assert np.all(diff[~ok] > 0.1)


def test_vmap_over_parameter_sets_equals_loop(seed):
    """Batched stability analysis (jax.vmap over named parameter vectors) equals a
    Python loop over the same systems."""
    names = ("dCN_dalpha", "C_T", "m_ay", "I_a")
    rng = np.random.default_rng(3)
    base = np.asarray(seed.get_parameters(names))
    batch = base * rng.uniform(0.7, 1.3, size=(5, 4))

    def analyse(values):
        system = seed.with_parameters(names, values)
        coeffs = kj.frequency_coefficients(system)
        return kj.linearise(system), coeffs, kj.routh_criteria(coeffs).margin

    jac_b, coeffs_b, margin_b = jax.jit(jax.vmap(analyse))(jnp.asarray(batch))
    one = jax.jit(analyse)
    for i, values in enumerate(batch):
        jac, coeffs, margin = one(jnp.asarray(values))
        np.testing.assert_allclose(jac_b[i], jac, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(coeffs_b[i], coeffs, rtol=1e-13)
        np.testing.assert_allclose(margin_b[i], margin, rtol=1e-12)


@pytest.mark.slow
def test_experiment_reproduces_report_table(repo_root, tmp_path):
    """The 1964-report experiment runs end to end; every printed number that differs
    beyond the report's rounding has a stated cause."""
    import csv
    import runpy

    mod = runpy.run_path(str(repo_root / "experiments" / "planar_1964_stability.py"))
    assert mod["main"](["--out", str(tmp_path)]) == 0
    with open(tmp_path / "table.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 90
    for row in rows:
        assert row["within_rounding"] == "true" or row["cause"], row
    assert (tmp_path / "alpha_beta.png").stat().st_size > 20_000
