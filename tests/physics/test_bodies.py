"""Mass properties, apparent mass, payload composition and Kirchhoff's equations.

References: kinetic energy of explicit point-mass clouds (independent of the mass
matrix formula), Newton-Euler about the centre of mass (independent of the koush form),
and the exact conservation law d/dt(0.5 nu^T M nu) = 0 of the torque-free equations.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kitejax.physics._bodies import (
    LAMBDA_NAMES,
    ApparentMass,
    MassProperties,
    check_spd,
    kirchhoff_accelerations,
    kirchhoff_coriolis,
)
from kitejax.physics._payload import (
    compose_mass_properties,
    point_mass,
    point_mass_inertia,
    rigid_payload,
)

RNG = np.random.default_rng(1)


def _cloud(n=7):
    ms = RNG.uniform(0.5, 3.0, n)
    rs = RNG.normal(size=(n, 3))
    return ms, rs


def _cloud_props(ms, rs):
    return compose_mass_properties(
        *[point_mass(m, r) for m, r in zip(ms, rs, strict=True)]
    )


def test_mass_matrix_kinetic_energy_of_point_cloud():
    ms, rs = _cloud()
    M = np.asarray(_cloud_props(ms, rs).matrix())
    for _ in range(5):
        nu = RNG.normal(size=6)
        v, w = nu[:3], nu[3:]
        # Independent: sum of 0.5 m |v + w x r|^2 over the points.
        T = sum(
            0.5 * m * np.sum((v + np.cross(w, r)) ** 2)
            for m, r in zip(ms, rs, strict=True)
        )
        np.testing.assert_allclose(0.5 * nu @ M @ nu, T, rtol=1e-12)
    np.testing.assert_allclose(M, M.T, atol=1e-14)


def test_point_mass_inertia_and_parallel_axis():
    m, r = 2.0, np.array([0.3, -1.2, 0.5])
    J = np.asarray(point_mass_inertia(m, r))
    x, y, z = r
    np.testing.assert_allclose(
        J, m * np.array([y**2 + z**2, x**2 + z**2, x**2 + y**2, x * y, x * z, y * z])
    )
    # Rigid payload: a box about its own cm, shifted; compare with explicit integration
    # by a fine point cloud of a uniform box.
    a, b, c = 0.4, 0.6, 0.3
    g = np.linspace(-0.5, 0.5, 21)[:-1] + 0.025
    X, Y, Z = np.meshgrid(a * g, b * g, c * g, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1) + r
    mass = 10.0
    Jbox_cm = mass / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b, 0, 0, 0])
    props = compose_mass_properties(rigid_payload(mass, r, Jbox_cm))
    x, y, z = pts.T * 1.0
    mk = mass / len(pts)  # independent numpy reference: sums over the cloud
    Jcloud = mk * np.array([np.sum(y * y + z * z), np.sum(x * x + z * z),
                            np.sum(x * x + y * y), np.sum(x * y), np.sum(x * z),
                            np.sum(y * z)])  # fmt: skip
    # The midpoint cloud of n = 20 cells per axis has the second moment
    # (a^2 / 12)(1 - 1/n^2) per axis exactly (the means and cross moments are exact):
    # the box inertia about its cm is biased by exactly -Jbox_cm / n^2.
    n = g.size
    np.testing.assert_allclose(
        np.asarray(props.inertia) - Jbox_cm / n**2, Jcloud, rtol=1e-13, atol=1e-15
    )
    np.testing.assert_allclose(np.asarray(props.r_c), r, rtol=1e-12)


def test_composition_mass_and_centre():
    canopy = MassProperties(5.0, [-6.0, 0.0, 0.0], [2.0 + 5 * 0.0, 185.0, 185.0, 0, 0, 0])
    total = compose_mass_properties(canopy, point_mass(100.0, [0.5, 0.0, 0.0]))
    np.testing.assert_allclose(float(total.mass), 105.0)
    np.testing.assert_allclose(np.asarray(total.r_c), [(-30.0 + 50.0) / 105.0, 0, 0])
    np.testing.assert_allclose(np.asarray(total.inertia)[1], 185.0 + 100 * 0.25)


def test_mass_properties_validation():
    with pytest.raises(ValueError, match="mass must be > 0, got -1.0"):
        MassProperties(-1.0, [0, 0, 0], [1, 1, 1, 0, 0, 0])
    with pytest.raises(ValueError, match="J_yy must be > 0, got 0.0"):
        MassProperties(1.0, [0, 0, 0], [1, 0, 1, 0, 0, 0])
    # Inertia about O smaller than the point-mass part: negative moment about the cm.
    with pytest.raises(ValueError, match="negative principal moment"):
        MassProperties(10.0, [2.0, 0, 0], [1.0, 1.0, 1.0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"J_yz\] \(6,\), got shape \(3,\)"):
        MassProperties(1.0, [0, 0, 0], [1, 1, 1])


def test_apparent_mass_presets_and_names():
    assert len(LAMBDA_NAMES) == 21 and LAMBDA_NAMES[0] == "lambda_11"
    assert LAMBDA_NAMES[-1] == "lambda_66" and "lambda_26" in LAMBDA_NAMES
    vals = {
        n: float(k + 1)
        for k, n in enumerate(
            [
                "lambda_11",
                "lambda_12",
                "lambda_16",
                "lambda_22",
                "lambda_26",
                "lambda_66",
                "lambda_33",
                "lambda_34",
                "lambda_35",
                "lambda_44",
                "lambda_45",
                "lambda_55",
            ]
        )
    }
    L = np.asarray(ApparentMass.one_plane(**vals).matrix())
    np.testing.assert_allclose(L, L.T)
    # Glide-plane symmetry: (u, v, r) and (w, p, q) decouple.
    g1, g2 = [0, 1, 5], [2, 3, 4]
    assert np.all(L[np.ix_(g1, g2)] == 0)
    assert L[1, 5] == vals["lambda_26"] and L[5, 1] == vals["lambda_26"]
    assert L[3, 4] == vals["lambda_45"]
    with pytest.raises(ValueError, match="lambda_13 is zero by symmetry"):
        ApparentMass.one_plane(lambda_13=1.0)
    with pytest.raises(
        ValueError, match="lambda_12 is zero by symmetry in the two-plane"
    ):
        ApparentMass.two_plane(lambda_12=1.0)
    A = np.asarray(
        ApparentMass.axisymmetric(
            lambda_11=3.0, lambda_22=2.0, lambda_26=0.7, lambda_55=5.0
        ).matrix()
    )
    assert A[1, 1] == A[2, 2] == 2.0 and A[4, 4] == A[5, 5] == 5.0
    assert A[1, 5] == 0.7 and A[2, 4] == -0.7
    # Axisymmetry: invariant under a rotation about x (6x6 block rotation).
    c, s = np.cos(0.4), np.sin(0.4)
    Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T = np.block([[Rx, np.zeros((3, 3))], [np.zeros((3, 3)), Rx]])
    np.testing.assert_allclose(T.T @ A @ T, A, atol=1e-12)
    # Swapped indices name the symmetric partner; unknown names are rejected.
    am = ApparentMass.from_entries(lambda_62=1.5)
    assert float(am.get("lambda_26")) == 1.5
    with pytest.raises(ValueError, match="unknown apparent-mass entry 'lambda_77'"):
        ApparentMass.from_entries(lambda_77=1.0)
    with pytest.raises(ValueError, match="name the same entry"):
        ApparentMass.from_entries(lambda_26=1.0, lambda_62=2.0)
    with pytest.raises(ValueError, match="must be finite"):
        ApparentMass(np.full(21, np.nan))
    refs = am.parameter_refs(lambda s: s)
    assert tuple(refs) == LAMBDA_NAMES
    assert float(refs["lambda_26"].where(am)[refs["lambda_26"].index]) == 1.5


_ONE = [
    "lambda_11",
    "lambda_12",
    "lambda_16",
    "lambda_22",
    "lambda_26",
    "lambda_66",
    "lambda_33",
    "lambda_34",
    "lambda_35",
    "lambda_44",
    "lambda_45",
    "lambda_55",
]
_TWO = ["lambda_11", "lambda_22", "lambda_26", "lambda_66", "lambda_33", "lambda_35",
        "lambda_44", "lambda_55"]  # fmt: skip


def _mirror(axis):
    """6x6 mirror of (v, w) through the plane normal to body `axis` (w a pseudo-vector:
    det(M) M w)."""
    M = np.eye(3)
    M[axis, axis] = -1.0
    return np.block([[M, np.zeros((3, 3))], [np.zeros((3, 3)), -M]])


@pytest.mark.parametrize("preset, names", [("one_plane", _ONE), ("two_plane", _TWO)])
def test_apparent_mass_preset_contents(preset, names):
    """Each preset puts every given entry at (i, j) and (j, i) and nothing elsewhere;
    the result has the preset's symmetry (mirror z -> -z; two-plane also y -> -y) and
    every entry outside the preset is rejected."""
    vals = {n: 1.0 + k for k, n in enumerate(names)}
    L = np.asarray(getattr(ApparentMass, preset)(**vals).matrix())
    expected = np.zeros((6, 6))
    for n, v in vals.items():
        i, j = int(n[7]) - 1, int(n[8]) - 1
        expected[i, j] = expected[j, i] = v
    np.testing.assert_array_equal(L, expected)
    mirrors = [_mirror(2)] + ([_mirror(1)] if preset == "two_plane" else [])
    for T in mirrors:
        np.testing.assert_array_equal(T @ L @ T, L)
    if preset == "one_plane":  # the paper's matrix is not symmetric about x-z
        assert not np.array_equal(_mirror(1) @ L @ _mirror(1), L)
    for n in set(LAMBDA_NAMES) - set(names):
        with pytest.raises(ValueError, match=f"{n} is zero by symmetry"):
            getattr(ApparentMass, preset)(**{n: 1.0})


def test_axisymmetric_preset_contents():
    A = np.asarray(
        ApparentMass.axisymmetric(
            lambda_11=3.0, lambda_22=2.0, lambda_26=0.7, lambda_44=0.4, lambda_55=5.0
        ).matrix()
    )
    expected = np.zeros((6, 6))
    for (i, j), v in {
        (0, 0): 3.0,
        (1, 1): 2.0,
        (2, 2): 2.0,
        (1, 5): 0.7,
        (2, 4): -0.7,
        (3, 3): 0.4,
        (4, 4): 5.0,
        (5, 5): 5.0,
    }.items():
        expected[i, j] = expected[j, i] = v  # fmt: skip
    np.testing.assert_array_equal(A, expected)
    # Both mirrors leave it unchanged (rotations about x: the test above).
    for T in (_mirror(1), _mirror(2)):
        np.testing.assert_array_equal(T @ A @ T, A)


def test_check_spd_messages_and_traced():
    M = np.diag([1.0, 2.0, -0.5, 1.0, 1.0, 1.0])
    labels = ("u", "v", "w", "p", "q", "r")
    with pytest.raises(
        ValueError, match=r"not positive definite: smallest eigenvalue -0.5"
    ):
        check_spd(M, "total mass matrix", labels)
    with pytest.raises(ValueError, match=r"M\[w,w\]=-0.5"):
        check_spd(M, "total mass matrix", labels)
    Ma = np.eye(6)
    Ma[0, 1] = 0.3
    with pytest.raises(ValueError, match=r"not symmetric: entry \(u,v\) = 0.3"):
        check_spd(Ma, "total mass matrix", labels)
    f = jax.jit(lambda m: check_spd(m, "total mass matrix"))
    np.testing.assert_allclose(f(jnp.eye(6)), np.eye(6))
    with pytest.raises(Exception, match="not symmetric positive definite"):
        jax.block_until_ready(f(jnp.asarray(M)))


def _body(with_lambda=True):
    mp = MassProperties(12.0, [0.2, -0.1, 0.15], [9.0, 11.0, 13.0, 0.3, -0.4, 0.2])
    mp = compose_mass_properties(mp, point_mass(3.0, [0.5, 0.2, -0.3]))
    if with_lambda:
        B = RNG.normal(size=(6, 6))
        Lam = 0.3 * B @ B.T  # full matrix: every lambda_ij nonzero
    else:
        Lam = np.zeros((6, 6))
    return mp, jnp.asarray(Lam)


def test_rigid_kirchhoff_equals_newton_euler_about_cm():
    mp, Lam = _body(with_lambda=False)
    m, rc = float(mp.mass), np.asarray(mp.r_c)
    Jc = np.asarray(mp.J_cm)
    nu = RNG.normal(size=6)
    tau = RNG.normal(size=6) * 5
    nud = np.asarray(
        kirchhoff_accelerations(
            mp.matrix(),
            Lam,
            jnp.asarray(nu),
            jnp.zeros(3),
            jnp.zeros(3),
            jnp.asarray(tau),
        )
    )
    v, w = nu[:3], nu[3:]
    vd, wd = nud[:3], nud[3:]
    # Independent: Newton-Euler at the centre of mass with the force tau[:3] and the
    # moment about the cm M_c = M_O - r_c x F.
    a_c = vd + np.cross(w, v) + np.cross(wd, rc) + np.cross(w, np.cross(w, rc))
    np.testing.assert_allclose(m * a_c, tau[:3], rtol=1e-10, atol=1e-10)
    Mc = tau[3:] - np.cross(rc, tau[:3])
    np.testing.assert_allclose(Jc @ wd + np.cross(w, Jc @ w), Mc, rtol=1e-10, atol=1e-10)


def test_torque_free_energy_rate_is_zero_and_wind_cancels():
    mp, Lam = _body()
    Mt = np.asarray(mp.matrix() + Lam)
    for _ in range(5):
        nu = jnp.asarray(RNG.normal(size=6))
        nud = np.asarray(
            kirchhoff_accelerations(
                mp.matrix(), Lam, nu, jnp.zeros(3), jnp.zeros(3), jnp.zeros(6)
            )
        )
        assert abs(np.asarray(nu) @ Mt @ nud) < 1e-11 * np.linalg.norm(nud) * 10
    # Massless body (M_RB -> tiny) in uniform wind at rest relative to the air: no
    # added-mass force (C(Lambda nu_r, nu_r) = 0 for nu_r = 0).
    nu = jnp.concatenate([jnp.array([1.0, 2.0, -0.5]), jnp.zeros(3)])
    nud = kirchhoff_accelerations(
        mp.matrix(), Lam, nu, nu[:3], jnp.zeros(3), jnp.zeros(6)
    )
    # Only the rigid Coriolis term remains; with w = 0 it is zero too.
    np.testing.assert_allclose(np.asarray(nud), 0.0, atol=1e-13)


def test_coriolis_operator_is_power_free():
    for _ in range(5):
        p = RNG.normal(size=6)
        nu = RNG.normal(size=6)
        c = np.asarray(kirchhoff_coriolis(jnp.asarray(p), jnp.asarray(nu)))
        # nu . C(p, nu) = w.(w x p_l)... = v.(w x p_l) + w.(v x p_l) = 0
        assert abs(nu @ c) < 1e-12


def test_kirchhoff_gradients_vs_finite_differences():
    """Gradient of a non-linear function of nu' w.r.t. every input of Kirchhoff's
    equations (lambda_ij, inertia, mass, r_c, the velocities, the wind and its rate,
    the wrench) against central differences, component by component."""
    mp, Lam = _body()
    sizes = dict(lam=21, inertia=6, mass=1, r_c=3, nu=6, wb=3, wbd=3, tau=6)
    cuts = np.cumsum(list(sizes.values()))[:-1]

    @jax.jit
    def f(x):
        lam, inertia, mass, r_c, nu, wb, wbd, tau = jnp.split(x, cuts)
        M_RB = MassProperties(mass[0], r_c, inertia).matrix()
        nud = kirchhoff_accelerations(M_RB, ApparentMass(lam).matrix(), nu, wb, wbd, tau)
        return jnp.sum(jnp.sin(nud))

    x0 = np.concatenate([
        np.asarray(Lam)[np.triu_indices(6)], np.asarray(mp.inertia), [float(mp.mass)],
        np.asarray(mp.r_c), [5.0, 1.0, -0.5, 0.2, -0.3, 0.1], [0.5, -1.0, 0.2],
        [0.05, 0.1, -0.02], [10.0, -3.0, 2.0, 0.5, -1.0, 0.3],
    ])  # fmt: skip
    g = np.asarray(jax.grad(f)(jnp.asarray(x0)))
    h = 1e-4 * np.maximum(1.0, np.abs(x0))

    def central(step):
        return np.array([(float(f(x0 + e)) - float(f(x0 - e))) / (2 * hk)
                         for e, hk in zip(np.diag(step), step, strict=True)])  # fmt: skip

    fd = (4 * central(h / 2) - central(h)) / 3  # Richardson: O(h^4)
    names = [f"{k}[{i}]" for k, n in sizes.items() for i in range(n)]
    # Measured: 1.1e-11 at worst.
    bad = [(nm, a, b) for nm, a, b in zip(names, g, fd, strict=True)
           if abs(a - b) > 1e-9 * max(1.0, abs(a))]  # fmt: skip
    assert not bad, bad
    # Each group has a real influence here.
    for k in sizes:
        sel = [i for i, nm in enumerate(names) if nm.startswith(k + "[")]
        assert np.max(np.abs(g[sel])) > 1e-4, k


def test_mass_properties_is_a_pytree_of_leaves():
    mp = MassProperties(1.0, [0, 0, 0.1], [1, 1, 1, 0, 0, 0])
    leaves = jax.tree_util.tree_leaves(mp)
    assert len(leaves) == 3 and all(eqx.is_inexact_array(x) for x in leaves)
    refs = mp.parameter_refs(lambda s: s)
    assert list(refs)[:4] == ["mass", "r_c[0]", "r_c[1]", "r_c[2]"]
    assert refs["J_xx"].positive and not refs["J_xy"].positive and refs["mass"].positive
