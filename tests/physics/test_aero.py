"""Aerodynamics: safe flow angles, monomial models, the paper's preset, the axisymmetric
model, the wrench, symmetry and invariance, and gradients vs finite differences
(including at purely axial flow)."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj
from kitejax.physics._aero import (
    AbstractLinearCanopyAero,
    AxisymmetricAero,
    PolynomialAero,
    PolynomialCoefficient,
    glide_plane_angle_of_attack,
    monomial_name,
    parse_monomial,
    seed_angles,
    seed_beta_domain_ok,
    seed_main_canopy_aero,
    smooth_sideslip,
    total_angle_of_attack,
)

RNG = np.random.default_rng(7)
AXIAL = np.array([12.0, 0.0, 0.0])
GLIDE = np.array([9.0, 4.0, -0.7])  # gliding with v_y > 0 (seed beta domain)
OMEGA = np.array([0.15, -0.3, 0.25])
RHO = 1.2


def _compiled_method(method):
    # One compile per model structure; numbers are passed as arrays (filter_jit treats
    # Python floats as static and would recompile for each value).
    f = eqx.filter_jit(lambda m, *args: getattr(m, method)(*args))
    return lambda m, *args: f(m, *(jnp.asarray(a, dtype=float) for a in args))


j_coeffs = _compiled_method("coefficients")
j_wrench = _compiled_method("wrench")
j_features = _compiled_method("feature_matrix")


def angles_vec(v):
    a, b = seed_angles(v)
    return jnp.stack(
        [
            a,
            b,
            smooth_sideslip(v),
            total_angle_of_attack(v),
            glide_plane_angle_of_attack(v),
        ]
    )


j_angles = jax.jit(angles_vec)
j_angles_jac = jax.jit(jax.jacfwd(angles_vec))
j_angles_jacrev = jax.jit(jax.jacrev(angles_vec))


def fd_jac(f, x, h):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)


# ------------------------------------------------------------------------- angles


@pytest.mark.parametrize(
    "v", [GLIDE, [5.0, -3.0, 2.0], [-4.0, 1.0, 1.0], [2.0, 0.0, 3.0], [7.0, -1e-3, 0.0]]
)
def test_angle_values(v):
    v = np.asarray(v)
    a, b, bs, alpha, ap = np.asarray(j_angles(v))
    np.testing.assert_allclose(ap, np.arctan2(v[1], v[0]), atol=1e-15)
    np.testing.assert_allclose(a, np.arctan2(np.hypot(v[1], v[2]), v[0]), atol=1e-15)
    np.testing.assert_allclose(alpha, a, atol=0)
    expected_b = np.arctan(v[2] / v[1]) if v[1] != 0 else np.sign(v[2]) * np.pi / 2
    np.testing.assert_allclose(b, expected_b, atol=1e-15)
    np.testing.assert_allclose(bs, np.arcsin(v[2] / np.linalg.norm(v)), atol=1e-15)


@pytest.mark.parametrize("v", [GLIDE, [5.0, -3.0, 2.0], [-4.0, 1.0, 1.0]])
def test_angle_gradients_vs_finite_differences(v):
    num = fd_jac(j_angles, v, 1e-6)
    np.testing.assert_allclose(j_angles_jac(jnp.asarray(v)), num, atol=1e-8)
    np.testing.assert_allclose(j_angles_jacrev(jnp.asarray(v)), num, atol=1e-8)


@pytest.mark.parametrize("v", [AXIAL, [-3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
def test_angles_safe_at_axial_flow_and_rest(v):
    v = jnp.asarray(v, dtype=float)
    vals = np.asarray(j_angles(v))
    jacs = [np.asarray(j(v)) for j in (j_angles_jac, j_angles_jacrev)]
    for jac in jacs:
        assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(jacs[0], jacs[1], atol=1e-15)
    speed = float(np.linalg.norm(v))
    if v[0] > 0:
        # (alpha1, beta1, sideslip, total, glide-plane) all zero in axial flow.
        np.testing.assert_allclose(vals, 0.0, atol=0)
        # alpha1 (a cone), the smooth sideslip and the glide-plane angle: central
        # differences agree there.
        num = fd_jac(j_angles, np.asarray(v), 1e-6)
        np.testing.assert_allclose(jacs[0][[0, 2, 3, 4]], num[[0, 2, 3, 4]], atol=1e-8)
    elif v[0] < 0:
        # Reverse axial flow: alpha1 = total angle = glide-plane angle = pi, no
        # sideslip; beta1 (undefined: v_y = v_z = 0) takes the safe value 0.
        np.testing.assert_allclose(vals, [np.pi, 0.0, 0.0, np.pi, np.pi], atol=1e-15)
        # The cone apex of alpha1 gives the symmetric subgradient 0.
        np.testing.assert_allclose(jacs[0][[0, 1, 3]], 0.0, atol=0)
    else:
        # At rest every angle and every derivative is the safe value 0.
        np.testing.assert_allclose(vals, 0.0, atol=0)
        np.testing.assert_allclose(jacs[0], 0.0, atol=0)
        return
    # d asin(v_z/|v|)/dv = (0, 0, 1/|v|) and d atan2(v_y, v_x)/dv = (0, v_x/|v|^2, 0)
    # on the axis, both directions.
    np.testing.assert_allclose(jacs[0][2], [0.0, 0.0, 1.0 / speed], atol=1e-15)
    np.testing.assert_allclose(jacs[0][4], [0.0, float(v[0]) / speed**2, 0.0], atol=1e-15)


def test_seed_beta_domain_flag():
    assert bool(seed_beta_domain_ok(GLIDE))
    assert not bool(seed_beta_domain_ok(np.array([9.0, -4.0, 0.3])))
    assert bool(seed_beta_domain_ok(np.array([9.0, -4.0, 0.3]), sign=-1.0))
    assert not bool(seed_beta_domain_ok(AXIAL))
    assert not bool(seed_beta_domain_ok(GLIDE, min_ratio=0.5))
    # beta1 jumps by pi across v_y = 0 (the reason for the flag).
    b_plus = float(seed_angles(np.array([9.0, 1e-9, 1.0]))[1])
    b_minus = float(seed_angles(np.array([9.0, -1e-9, 1.0]))[1])
    np.testing.assert_allclose(b_plus - b_minus, np.pi, rtol=1e-8)


# ---------------------------------------------------------------- monomial names


def test_monomial_naming_round_trip():
    for exps in itertools.product(range(4), repeat=4):
        name = monomial_name(exps)
        assert parse_monomial(name) == exps
    assert monomial_name((1, 0, 2, 0)) == "a1d2"
    assert monomial_name((0, 0, 0, 0)) == "const"
    assert monomial_name((1, 0, 0, 1)) == "a1dd1"
    assert monomial_name((0, 12, 0, 3)) == "b12dd3"
    assert parse_monomial("d2dd1") == (0, 0, 2, 1)


@pytest.mark.parametrize(
    "name", ["", "a0", "x1", "d1a1", "a1b", "1", "dd", "a1 d1", "D1"]
)
def test_bad_monomial_names(name):
    with pytest.raises(ValueError, match="bad monomial name"):
        parse_monomial(name)


def test_polynomial_coefficient_features_and_terms():
    c = PolynomialCoefficient.from_terms(
        "C_x", {"const": 0.8, "a2": -0.4, "a1d1": 0.3, "b2": 0.1}
    )
    assert c.weight_names() == ("C_x[const]", "C_x[a2]", "C_x[a1d1]", "C_x[b2]")
    a, b, d, dd = 0.3, -0.2, 0.5, 0.1
    f = np.asarray(c.features(a, b, d, dd))
    np.testing.assert_allclose(f, [1.0, a**2, a * d, b**2], rtol=1e-15)
    np.testing.assert_allclose(
        c(a, b, d, dd), 0.8 - 0.4 * a**2 + 0.3 * a * d + 0.1 * b**2
    )
    empty = PolynomialCoefficient("m_x", ())
    assert empty.features(a, b, d, dd).shape == (0,)
    assert float(empty(a, b, d, dd)) == 0.0


# ------------------------------------------------------------------ seed preset

CX = RNG.normal(scale=0.1, size=(4, 4))
CY = RNG.normal(scale=0.1, size=(5, 5))
SEED_KW = dict(
    S=22.0,
    l_D=3.1,
    C_x=CX,
    C_x4=0.35,
    C_y=CY,
    C_z0=0.4,
    C_z1=-0.25,
    m_x={"b1": -0.05, "dd1": 0.02},
    m_y={"b1": 0.03, "dd1": -0.04},
    m_z={"const": 0.01, "a1": -0.1, "d1": 0.05},
)


def seed_reference(v, delta, dd):
    """The paper's printed polynomials, written out independently
    (docs/model/aerodynamics.md)."""
    a = np.arctan2(np.hypot(v[1], v[2]), v[0])
    b = np.arctan(v[2] / v[1])
    Cx = sum(CX[i, k] * a**i * delta**k for i in range(4) for k in range(4)) + 0.35 * b**2
    Cy = sum(CY[i, k] * a**i * delta**k for i in range(5) for k in range(5))
    Cz = (0.4 - 0.25 * a) * (b + dd)
    mx = -0.05 * b + 0.02 * dd
    my = 0.03 * b - 0.04 * dd
    mz = 0.01 - 0.1 * a + 0.05 * delta
    return np.array([Cx, Cy, Cz, mx, my, mz])


@pytest.fixture(scope="module")
def seed_aero():
    return seed_main_canopy_aero(**SEED_KW)


@pytest.fixture(scope="module")
def seed_aero_smooth():
    return seed_main_canopy_aero(**SEED_KW, beta="smooth")


def test_seed_preset_structure_and_values(seed_aero):
    names = seed_aero.weight_names()
    assert len(names) == 17 + 25 + 4 + 2 + 2 + 3
    assert names[:5] == ("C_x[const]", "C_x[a1]", "C_x[a2]", "C_x[a3]", "C_x[d1]")
    assert "C_x[a3d3]" in names and "C_x[b2]" in names and "C_y[a4d4]" in names
    assert names[42:46] == ("C_z[b1]", "C_z[dd1]", "C_z[a1b1]", "C_z[a1dd1]")
    np.testing.assert_allclose(seed_aero.r_D, [-3.1, 0, 0])
    np.testing.assert_allclose(seed_aero.L, np.sqrt(4 * 22.0 / np.pi))
    for v, d, dd in [(GLIDE, 0.3, 0.1), (np.array([6.0, 2.0, 1.5]), 0.8, -0.4)]:
        np.testing.assert_allclose(
            j_coeffs(seed_aero, v, d, dd),
            seed_reference(v, d, dd),
            rtol=1e-12,
            atol=1e-14,
        )


def test_features_at_weights_equal_coefficients(seed_aero, seed_aero_smooth):
    # Phi @ weights against the independent formulas (not against coefficients(),
    # which shares code with feature_matrix()).
    v2 = np.array([6.0, 2.0, 1.5])
    for model, v in ((seed_aero, GLIDE), (seed_aero, v2)):
        assert isinstance(model, AbstractLinearCanopyAero)
        Phi = j_features(model, v, 0.4, -0.2)
        assert Phi.shape == (6, len(model.weight_names()))
        np.testing.assert_allclose(
            Phi @ model.weight_vector(), seed_reference(v, 0.4, -0.2), atol=1e-13
        )
    ax = AxisymmetricAero(3.0, AX_T, AX_N, AX_M)
    a, phi = 0.6, -0.8
    v = 7.0 * np.array([np.cos(a), np.sin(a) * np.cos(phi), np.sin(a) * np.sin(phi)])
    Phi = j_features(ax, v, 0.0, 0.0)
    assert Phi.shape == (6, 8)
    np.testing.assert_allclose(
        Phi @ ax.weight_vector(), axisym_reference(a, phi, AX_T, AX_N, AX_M), atol=1e-13
    )
    # At axial flow both angles are exactly 0, so only the delta^k monomials remain.
    assert [float(a) for a in seed_aero_smooth.angles(AXIAL)] == [0.0, 0.0]
    assert [float(a) for a in seed_aero.angles(AXIAL)] == [0.0, 0.0]
    # The per-coefficient features of the polynomial model.
    alpha, beta = seed_aero.angles(GLIDE)
    feats = seed_aero.features(alpha, beta, 0.4, -0.2)
    coeffs = [
        seed_aero.C_x,
        seed_aero.C_y,
        seed_aero.C_z,
        seed_aero.m_x,
        seed_aero.m_y,
        seed_aero.m_z,
    ]
    for f, c, val in zip(
        feats, coeffs, seed_aero.coefficients(GLIDE, 0.4, -0.2), strict=True
    ):
        np.testing.assert_allclose(f @ c.weights, val, atol=1e-14)


def test_parameter_refs_cover_all_weights(seed_aero):
    refs = seed_aero.parameter_refs(lambda s: s["aero"], prefix="aero.")
    holder = {"aero": seed_aero}
    w = np.asarray(seed_aero.weight_vector())
    for i, n in enumerate(seed_aero.weight_names()):
        r = refs["aero." + n]
        np.testing.assert_allclose(np.asarray(r.where(holder))[r.index], w[i])
    assert refs["aero.S"].positive and refs["aero.L"].positive
    np.testing.assert_allclose(np.asarray(refs["aero.r_D[0]"].where(holder))[0], -3.1)
    assert len(refs) == len(w) + 5
    ax = AxisymmetricAero(2.0, [0.8, 0.1], [0.5], [])
    assert list(ax.parameter_refs(lambda s: s)) == [
        "C_T[const]",
        "C_T[a1]",
        "C_N[a1]",
        "S",
        "L",
        "r_D[0]",
        "r_D[1]",
        "r_D[2]",
    ]


# --------------------------------------------------------------------- the wrench


def wrench_ref(model, v_rel, omega, rho, d, dd, coeffs_fn):
    v_D = v_rel + np.cross(omega, np.asarray(model.r_D))
    q = 0.5 * rho * v_D @ v_D
    C = coeffs_fn(v_D, d, dd)
    F = -q * float(model.S) * C[:3]
    M = np.cross(np.asarray(model.r_D), F) + q * float(model.S) * float(model.L) * C[3:]
    return F, M


def test_wrench_matches_definition(seed_aero):
    F, M = j_wrench(seed_aero, GLIDE, OMEGA, RHO, 0.3, 0.1)
    v_D = GLIDE + np.cross(OMEGA, [-3.1, 0, 0])
    F_ref, M_ref = wrench_ref(seed_aero, GLIDE, OMEGA, RHO, 0.3, 0.1, seed_reference)
    assert bool(seed_beta_domain_ok(v_D))
    np.testing.assert_allclose(F, F_ref, rtol=1e-12)
    np.testing.assert_allclose(M, M_ref, rtol=1e-12, atol=1e-12)


def test_axial_flow_force_is_drag_along_minus_x():
    ax = AxisymmetricAero(4.0, [0.8, 0.3, -0.2], [0.5, 0.1], [0.3], r_D=[-2.0, 0, 0])
    V = 9.0
    F, M = j_wrench(ax, np.array([V, 0, 0]), np.zeros(3), RHO, 0.0, 0.0)
    q = 0.5 * RHO * V**2
    np.testing.assert_allclose(F, [-q * 4.0 * 0.8, 0, 0], atol=1e-12)
    np.testing.assert_allclose(M, 0.0, atol=1e-12)
    assert float(F[0]) < 0.0  # drag opposes the motion along +x (steady descent)


def axisym_reference(a, phi, C_T, C_N, C_m):
    """Coefficients at incidence a, cross-flow roll angle phi (independent formula)."""
    cT = sum(c * a**k for k, c in enumerate(C_T))
    cN = sum(c * a ** (k + 1) for k, c in enumerate(C_N))
    cm = sum(c * a ** (k + 1) for k, c in enumerate(C_m))
    return np.array(
        [cT, cN * np.cos(phi), cN * np.sin(phi), 0.0, -cm * np.sin(phi), cm * np.cos(phi)]
    )


AX_T, AX_N, AX_M = [0.85, 0.05, -0.4], [0.7, -0.1, 0.2], [0.25, 0.05]


@pytest.fixture(scope="module")
def ax_aero():
    return AxisymmetricAero(3.0, AX_T, AX_N, AX_M, r_D=[-1.5, 0.0, 0.0])


@pytest.mark.parametrize("a, phi", [(0.2, 0.0), (0.5, 1.3), (1.2, -2.5), (2.8, 0.7)])
def test_axisymmetric_coefficients_vs_angle_formula(ax_aero, a, phi):
    V = 11.0
    v = V * np.array([np.cos(a), np.sin(a) * np.cos(phi), np.sin(a) * np.sin(phi)])
    np.testing.assert_allclose(
        j_coeffs(ax_aero, v, 0.0, 0.0),
        axisym_reference(a, phi, AX_T, AX_N, AX_M),
        atol=1e-12,
    )


def rot_x(phi):
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


@pytest.mark.parametrize("phi", [0.4, 2.0, -1.1])
def test_axisymmetric_invariance_about_axis(ax_aero, phi):
    Rx = rot_x(phi)
    v = np.array([8.0, 2.0, -1.0])
    F, M = j_wrench(ax_aero, v, OMEGA, RHO, 0.0, 0.0)
    F2, M2 = j_wrench(ax_aero, Rx @ v, Rx @ OMEGA, RHO, 0.0, 0.0)
    np.testing.assert_allclose(F2, Rx @ np.asarray(F), atol=1e-11)
    np.testing.assert_allclose(M2, Rx @ np.asarray(M), atol=1e-11)


def test_axisymmetric_sign_conventions(ax_aero):
    # Cross-flow along +y: positive C_N pushes along -y; positive C_m about n = +z
    # turns x towards +y, i.e. towards the relative flow direction.
    a = 0.3
    v = 10.0 * np.array([np.cos(a), np.sin(a), 0.0])
    C = np.asarray(j_coeffs(ax_aero, v, 0.0, 0.0))
    F, _ = j_wrench(ax_aero, v, np.zeros(3), RHO, 0.0, 0.0)
    assert C[1] > 0 and float(F[1]) < 0
    assert C[5] > 0 and abs(C[4]) < 1e-15


def test_plain_drag():
    pd = AxisymmetricAero.plain_drag(2.5, 1.3)
    assert pd.weight_names() == ("C_T[const]",)
    for v in (AXIAL, GLIDE):
        F, M = j_wrench(pd, v, np.zeros(3), RHO, 0.0, 0.0)
        q = 0.5 * RHO * v @ v
        np.testing.assert_allclose(F, [-q * 2.5 * 1.3, 0, 0], rtol=1e-14)
        np.testing.assert_allclose(M, 0.0, atol=1e-12)


def mirror(v):
    return np.array([v[0], v[1], -v[2]])


def mirror_axial(w):
    return np.array([-w[0], -w[1], w[2]])


@pytest.mark.parametrize("beta", ["seed", "smooth"])
def test_mirror_symmetry_about_glide_plane(seed_aero, seed_aero_smooth, beta):
    # Reflection z -> -z: polar vectors (v, F) flip z; axial vectors (omega, M) flip x, y.
    model = seed_aero if beta == "seed" else seed_aero_smooth
    d, dd = 0.3, 0.15
    F, M = j_wrench(model, GLIDE, OMEGA, RHO, d, dd)
    Fm, Mm = j_wrench(model, mirror(GLIDE), mirror_axial(OMEGA), RHO, d, -dd)
    np.testing.assert_allclose(Fm, mirror(np.asarray(F)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Mm, mirror_axial(np.asarray(M)), rtol=1e-12, atol=1e-12)
    # In-plane flow with deltaDelta = 0 gives no out-of-plane force or in-plane moment.
    F0, M0 = j_wrench(
        model, np.array([9.0, 4.0, 0.0]), np.array([0.0, 0.0, 0.2]), RHO, d, 0.0
    )
    assert abs(float(F0[2])) < 1e-12 and np.all(np.abs(np.asarray(M0[:2])) < 1e-12)


# ---------------------------------------------------------------- gradients vs FD


def make_flat_wrench(model):
    """x = [v_rel (3), omega (3), rho, delta, delta_delta, S, L, r_D (3), weights] ->
    [F, M]: the wrench as one differentiable function of one vector."""
    nw = len(model.weight_names())

    if isinstance(model, PolynomialAero):
        coeffs = ("C_x", "C_y", "C_z", "m_x", "m_y", "m_z")
        sizes = [getattr(model, c).weights.shape[0] for c in coeffs]

        def set_weights(m, w):
            out, i = m, 0
            for c, n in zip(coeffs, sizes, strict=True):
                out = eqx.tree_at(
                    lambda mm, c=c: getattr(mm, c).weights, out, w[i : i + n]
                )
                i += n
            return out
    else:
        sizes = [model.C_T.shape[0], model.C_N.shape[0], model.C_m.shape[0]]

        def set_weights(m, w):
            a, b = sizes[0], sizes[0] + sizes[1]
            return eqx.tree_at(
                lambda mm: (mm.C_T, mm.C_N, mm.C_m), m, (w[:a], w[a:b], w[b:])
            )

    def f(x):
        m = set_weights(model, x[14:])
        m = eqx.tree_at(lambda mm: (mm.S, mm.L, mm.r_D), m, (x[9], x[10], x[11:14]))
        F, M = m.wrench(x[:3], x[3:6], x[6], x[7], x[8])
        return jnp.concatenate([F, M])

    geometry = [float(model.S), float(model.L), *np.asarray(model.r_D)]
    x0 = np.concatenate(
        [np.zeros(6), [RHO, 0.35, -0.12], geometry, model.weight_vector()]
    )
    assert x0.size == 14 + nw
    return f, x0


_COMPILED = {}


def compiled_wrench(key, model):
    """Jitted (f, jacfwd f, jacrev f) per model, reused across test cases."""
    if key not in _COMPILED:
        f, x0 = make_flat_wrench(model)
        _COMPILED[key] = (
            jax.jit(f),
            jax.jit(jax.jacfwd(f)),
            jax.jit(jax.jacrev(f)),
            x0,
        )
    return _COMPILED[key]


def check_wrench_gradients(key, model, v, omega, *, reverse=True):
    jf, jfwd, jrev, x0 = compiled_wrench(key, model)
    x0 = x0.copy()
    x0[:3], x0[3:6] = v, omega
    J_fwd = np.asarray(jfwd(x0))
    assert np.all(np.isfinite(J_fwd))
    num = fd_jac(jf, x0, 1e-6)
    scale = np.max(np.abs(num))
    np.testing.assert_allclose(J_fwd, num, rtol=1e-6, atol=1e-8 * scale)
    if reverse:
        J_rev = np.asarray(jrev(x0))
        np.testing.assert_allclose(J_rev, J_fwd, rtol=1e-12, atol=1e-12 * scale)


@pytest.mark.slow
def test_wrench_gradients_seed_preset_gliding(seed_aero):
    # The printed beta1 model: the same code path as the smooth-beta model below
    # (default run) but for the definition of beta, whose derivatives are checked
    # against finite differences by test_angle_gradients_vs_finite_differences.
    check_wrench_gradients("seed", seed_aero, GLIDE, OMEGA)
    _, jfwd, jrev, x0 = compiled_wrench("seed", seed_aero)
    x0 = x0.copy()
    x0[:3] = AXIAL
    # beta1 is discontinuous at axial flow: only finiteness can be asked there.
    assert np.all(np.isfinite(np.asarray(jfwd(x0))))
    assert np.all(np.isfinite(np.asarray(jrev(x0))))


@pytest.mark.parametrize("v, omega", [(AXIAL, np.zeros(3)), (GLIDE, OMEGA)])
def test_wrench_gradients_polynomial_smooth_beta(seed_aero_smooth, v, omega):
    # omega = 0 with AXIAL: v_D exactly axial at the centre of pressure.
    check_wrench_gradients("smooth", seed_aero_smooth, v, omega)


@pytest.mark.slow
@pytest.mark.parametrize("v, omega", [(AXIAL, np.zeros(3)), (AXIAL, OMEGA)])
def test_wrench_gradients_glide_plane_alpha_at_axial_flow(v, omega):
    # alpha = atan2(v_y, v_x), smooth beta: all monomials smooth at axial flow.
    model = PolynomialAero(
        4.0,
        {"const": 0.9, "a2": -0.5, "b2": 0.2, "d1": 0.1},
        {"a1": 1.2, "a3": -0.4, "a1d1": 0.3},
        {"b1": -0.6, "dd1": 0.2, "a1b1": 0.1},
        {"b1": 0.05, "dd1": -0.02},
        {"b1": -0.3, "a2b1": 0.1},
        {"a1": -0.4, "const": 0.01},
        r_D=[-2.0, 0.0, 0.0],
        alpha="plane",
    )
    check_wrench_gradients("plane", model, v, omega)


@pytest.mark.parametrize(
    "v, omega", [(AXIAL, np.zeros(3)), (AXIAL, OMEGA), (GLIDE, OMEGA)]
)
def test_wrench_gradients_axisymmetric(ax_aero, v, omega):
    check_wrench_gradients("axisym", ax_aero, v, omega)


def test_vmap_over_weights_equals_loop(ax_aero):
    Ts = jnp.asarray(np.array([[0.8, 0.0, 0.1], [1.0, 0.2, -0.1], [0.6, 0.1, 0.0]]))

    def F_of(T):
        return eqx.tree_at(lambda m: m.C_T, ax_aero, T).wrench(
            GLIDE, OMEGA, RHO, 0.0, 0.0
        )[0]

    batched = jax.jit(jax.vmap(F_of))(Ts)
    np.testing.assert_allclose(batched, np.stack([F_of(T) for T in Ts]), rtol=1e-14)


def _kite(C_L=None, damping=(-0.3, -0.2, -0.5), cda=0.25):
    return kj.KiteAero(19.75, C_L=C_L or {"const": 1.6, "a1": 2.5, "d1": -5.0},
                       C_D={"const": 0.3, "a2": 0.5}, C_z={"b1": 0.8, "dd1": 0.5},
                       m_x={"b1": 0.1}, m_z={"dd1": -0.05}, r_D=(-11.0, 0.0, 0.0),
                       rate_damping=damping, CdA_kcu=cda)  # fmt: skip


def test_models_built_from_traced_weights_under_vmap_and_jit_equal_a_loop():
    # from_terms with traced weights: the constructors themselves under jit(vmap),
    # against a loop over models built from concrete weights
    ws = np.array([[0.8, -0.3, 0.1], [1.0, 0.2, -0.1], [0.6, 0.1, 0.0]])
    v, w = np.array([4.0, 19.0, 1.5]), np.array([0.1, -0.05, 0.2])

    def poly(c):
        return PolynomialAero(20.0, C_x={"const": c[0], "a2": c[1]}, m_z={"b1": c[2]},
                              r_D=(-3.0, 0.0, 0.0))  # fmt: skip

    def kite(c):
        return _kite(C_L={"const": c[0], "a1": c[1], "d1": c[2]})

    wrench = eqx.filter_jit(lambda m: jnp.concatenate(m.wrench(v, w, RHO, 0.2, 0.1)))
    for make in (poly, kite):
        loop = np.stack([wrench(make([float(x) for x in c])) for c in ws])
        batched = jax.jit(jax.vmap(lambda c, make=make: wrench(make(c))))(ws)
        np.testing.assert_allclose(batched, loop, rtol=1e-14)
    c = jax.jit(lambda x: PolynomialCoefficient.from_terms("C_x", {"a1": x}))(2.0)
    assert c.weight_names() == ("C_x[a1]",) and float(c.weights[0]) == 2.0
    with pytest.raises(ValueError, match="C_x: expected 1 weights"):
        jax.jit(lambda x: PolynomialCoefficient.from_terms("C_x", {"a1": x}))(jnp.ones(2))


def test_aero_models_override_only_abstract_methods():
    # equinox's pattern: a concrete method of a base is never overridden (the extra
    # wrench of a kite is the abstract hook extra_wrench, not an override of wrench)
    for cls in (PolynomialAero, AxisymmetricAero, kj.KiteAero):
        for name, attr in vars(cls).items():
            if not callable(attr) or name.startswith("__"):
                continue
            for base in cls.__mro__[1:]:
                if name in vars(base):
                    assert getattr(vars(base)[name], "__isabstractmethod__", False), (
                        f"{cls.__name__}.{name} overrides concrete {base.__name__}.{name}"
                    )


def test_kite_wrench_is_the_coefficient_part_plus_the_known_extra():
    # wrench = coefficient_wrench (-q S C at D; linear in the weights, see below) +
    # extra_wrench (rate damping, KCU drag at O: closed forms here)
    v_O, omega, rho, d, dd = np.array([4.0, 19.0, 1.5]), OMEGA, 1.1, 0.2, -0.1

    @eqx.filter_jit
    def parts(m):
        args = (v_O, omega, rho, d, dd)
        return m.wrench(*args), m.coefficient_wrench(*args), m.extra_wrench(*args)

    m = _kite()
    (F, M), (Fc, Mc), (Fx, Mx) = parts(m)
    np.testing.assert_allclose(F, Fc + Fx, rtol=1e-15)
    np.testing.assert_allclose(M, Mc + Mx, rtol=1e-15)
    v_D = v_O + np.cross(omega, np.asarray(m.r_D))
    q = 0.5 * rho * v_D @ v_D
    np.testing.assert_allclose(Fx, -0.5 * rho * 0.25 * np.linalg.norm(v_O) * v_O,
                               rtol=1e-14)  # fmt: skip
    np.testing.assert_allclose(
        Mx, q * 19.75 * m.L**2 * np.array([-0.3, -0.2, -0.5]) * omega
        / (2 * np.linalg.norm(v_D)), rtol=1e-13
    )  # fmt: skip
    bare = _kite(damping=(0.0, 0.0, 0.0), cda=0.0)
    for model in (bare, PolynomialAero(1.0, C_x={"const": 1.0})):
        (F, M), (Fc, Mc), (Fx, Mx) = parts(model)
        for z in (Fx, Mx):
            np.testing.assert_array_equal(z, 0.0)
        np.testing.assert_array_equal(F, Fc)
        np.testing.assert_array_equal(M, Mc)


def test_kite_weights_from_measured_wrenches_less_the_extra_wrench():
    # Equation error at the model level: the "measured" wrenches of a kite at
    # scattered flows, less its known extra wrench (rate damping, KCU drag), are
    # linear in the weights through feature_matrix; least squares recovers them
    # (noise-free), and misses them if the extra wrench is not subtracted.
    m = _kite()
    rng = np.random.default_rng(5)
    n = 30
    v_O = np.array([4.0, 19.0, 1.5]) + rng.normal(scale=2.0, size=(n, 3))
    om = rng.normal(scale=0.3, size=(n, 3))
    d, dd = 0.2 + 0.1 * rng.random(n), rng.normal(scale=0.2, size=n)
    r_D, S, L, rho = np.asarray(m.r_D), 19.75, float(m.L), 1.1

    @jax.jit
    def rows(v, w, d_, dd_):
        F, M = m.wrench(v, w, rho, d_, dd_)
        Fx, Mx = m.extra_wrench(v, w, rho, d_, dd_)
        v_D = v + jnp.cross(w, r_D)
        q = 0.5 * rho * v_D @ v_D
        Phi = m.feature_matrix(v_D, d_, dd_)
        A_F = -q * S * Phi[:3]  # F = A_F w, M = r_D x F + q S L Phi[3:] w
        A_M = jnp.cross(r_D, A_F.T).T + q * S * L * Phi[3:]
        return (
            jnp.concatenate([A_F, A_M]),
            jnp.concatenate([F, M]),
            jnp.concatenate([Fx, Mx]),
        )

    A, y, extra = (np.asarray(x) for x in jax.vmap(rows)(v_O, om, d, dd))
    A = A.reshape(-1, A.shape[-1])
    est = np.linalg.lstsq(A, (y - extra).reshape(-1), rcond=None)[0]
    np.testing.assert_allclose(est, m.weight_vector(), rtol=1e-10, atol=1e-12)
    wrong = np.linalg.lstsq(A, y.reshape(-1), rcond=None)[0]
    assert np.max(np.abs(wrong - np.asarray(m.weight_vector()))) > 1e-3


# ------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: PolynomialAero(0.0), r"PolynomialAero.S must be finite and > 0"),
        (lambda: PolynomialAero(1.0, L=-1.0), r"PolynomialAero.L must be finite and > 0"),
        (lambda: PolynomialAero(1.0, r_D=[0.0, 1.0]), r"r_D must have shape \(3,\)"),
        (lambda: PolynomialAero(1.0, beta="atan"), r"'seed' or 'smooth', got 'atan'"),
        (lambda: PolynomialAero(1.0, alpha="x"), r"'total' or 'plane', got 'x'"),
        (
            lambda: PolynomialAero(1.0, C_x=PolynomialCoefficient("C_y", [(0, 0, 0, 0)])),
            r"PolynomialAero.C_x was given a coefficient named 'C_y'",
        ),
        (
            lambda: PolynomialAero(1.0, C_x={"a1": 1.0, "q2": 0.0}),
            r"bad monomial name 'q2'",
        ),
        (lambda: PolynomialAero(1.0, C_x=[1.0]), r"must be a PolynomialCoefficient"),
        (
            lambda: PolynomialCoefficient("C_x", [(1, 0, 0, 0), (1, 0, 0, 0)]),
            r"monomial 'a1' appears twice",
        ),
        (lambda: PolynomialCoefficient("C_x", [(1, 0, 0)]), r"4 nonnegative integers"),
        (
            lambda: PolynomialCoefficient("C_x", [(1, -1, 0, 0)]),
            r"4 nonnegative integers",
        ),
        (lambda: PolynomialCoefficient("C_x", [(1, 0, 0, 0)], [1.0, 2.0]), r"expected 1"),
        (
            lambda: PolynomialCoefficient("C_x", [(1, 0, 0, 0)], [np.nan]),
            r"weight 0 is nan",
        ),
        (
            lambda: seed_main_canopy_aero(1.0, C_x=np.zeros((3, 4))),
            r"C_x must be \(4, 4\)",
        ),
        (lambda: seed_main_canopy_aero(1.0, l_D=-1.0), r"l_D must be >= 0"),
        (lambda: AxisymmetricAero(1.0, []), r"at least the constant term"),
        (lambda: AxisymmetricAero(-2.0, [1.0]), r"AxisymmetricAero.S must be"),
        (lambda: AxisymmetricAero(2.0, [[1.0]]), r"C_T must be 1-D"),
    ],
)
def test_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()
