"""Every body's initial state by name for the tethered kinds: `y0.bp.attitude[i]` is a
rotation of the second body's start attitude about its own body axes (checked against
scipy's rotation composition), `y0.bp.u`, `y0.bp.omega[i]`, ... address the second
body's entries, `--free-initial` frees every body's state by these names, and bad
names are errors listing the valid ones."""

import pathlib

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import kitejax as kj
from kitejax.identify._parameters import initial_state_names, resolve_parameters
from kitejax.identify._problem import make_root

ROOT = pathlib.Path(__file__).resolve().parents[2]
SYSTEMS = ROOT / "data" / "systems"
KITE = kj.load_system(str(SYSTEMS / "wind_kite.toml"))  # bodies "" and "bp."
CRP = kj.load_system(str(SYSTEMS / "canopy_riser_payload.toml"))  # "" and "payload."
GROUND = kj.load_system(str(SYSTEMS / "ground_kite_kitepower.toml"))  # one body + thread
REC = [None]


def _resolve(system, names):
    return [(kind, ref) for _, kind, _, ref, _ in resolve_parameters(system, REC, names)]


def _index(system, label):
    """The state index of a state name, found in `state_names()` (independent of the
    aliases)."""
    return [s.split(" ")[0] for s in system.state_names()].index(label)


def test_second_body_states_by_name():
    got = _resolve(
        KITE,
        ["y0.bp.u", "y0.bp.omega[2]", "y0.bp.position[2]", "y0.bp.v_body[1]",
         "y0.omega[0]", "y0.v", "y0.bp.x_N"],
    )  # fmt: skip
    want = [
        ("y0", _index(KITE, "bp.u")),
        ("y0", _index(KITE, "bp.r")),
        ("y0", _index(KITE, "bp.z_D")),
        ("y0", _index(KITE, "bp.v")),
        ("y0", _index(KITE, "p")),
        ("y0", _index(KITE, "v")),
        ("y0", _index(KITE, "bp.x_N")),
    ]
    assert got == want
    assert _resolve(CRP, ["y0.payload.w"]) == [("y0", _index(CRP, "payload.w"))]


def test_attitude_names_of_every_body():
    got = _resolve(KITE, ["y0.attitude[2]", "y0.bp.attitude[0]", "y0.bp.attitude[2]"])
    assert got == [("attitude", 2), ("attitude", 3), ("attitude", 5)]
    assert _resolve(CRP, ["y0.payload.attitude[1]"]) == [("attitude", 4)]


def test_raw_quaternion_entries_of_the_second_body_are_refused():
    for name in ("y0.bp.q0", "y0.bp.q3", f"y0[{_index(KITE, 'bp.q1')}]"):
        with pytest.raises(ValueError, match=r"free the initial attitude as 'y0\.bp\."):
            resolve_parameters(KITE, REC, [name])
    with pytest.raises(ValueError, match=r"'y0\.attitude\[0\]'"):
        resolve_parameters(KITE, REC, ["y0.q2"])


def test_unknown_names_list_the_valid_ones():
    # a bare body prefix was once read as its first state
    with pytest.raises(ValueError, match=r"unknown initial-state name 'y0\.bp'") as e:
        resolve_parameters(KITE, REC, ["y0.bp"])
    text = str(e.value)
    for valid in ("y0.bp.attitude[0]", "y0.bp.u", "y0.bp.omega[2]", "y0.attitude[1]"):
        assert f"'{valid}'" in text
    assert "'y0.bp.q0'" not in text
    with pytest.raises(ValueError, match=r"no body with prefix 'brake\.'.*y0\.bp\.att"):
        resolve_parameters(KITE, REC, ["y0.brake.attitude[0]"])
    with pytest.raises(ValueError, match=r"the axes are y0\.bp\.attitude\[0\.\.2\]"):
        resolve_parameters(KITE, REC, ["y0.bp.attitude[3]"])
    with pytest.raises(ValueError, match="unknown free parameter 'bp.nothing'"):
        resolve_parameters(KITE, REC, ["bp.nothing"])


def test_free_initial_names_every_body_and_no_quaternion_entry():
    body = ["x_N", "y_E", "z_D", "attitude[0]", "attitude[1]", "attitude[2]",
            "u", "v", "w", "p", "q", "r"]  # fmt: skip
    assert initial_state_names(KITE) == [f"y0.{n}" for n in body] + [
        f"y0.bp.{n}" for n in body
    ]
    assert initial_state_names(CRP)[12:] == [f"y0.payload.{n}" for n in body]
    # the ground kite: its one body; the thread's nodes only by name
    assert initial_state_names(GROUND) == [f"y0.{n}" for n in body]
    node = [s.split(" ")[0] for s in GROUND.state_names()][20]
    assert node.startswith("tether.node")
    assert _resolve(GROUND, [f"y0.{node}"]) == [("y0", 20)]
    for names in (initial_state_names(KITE), initial_state_names(GROUND)):
        resolve_parameters(KITE if len(names) == 24 else GROUND, REC, names)


@pytest.mark.parametrize("body", [0, 1])
def test_attitude_rotation_applies_to_its_own_body(body):
    """`y0.<p>attitude` rotates body `p`'s start attitude about its body axes:
    `R = R_0 Rot(phi)` (scipy), and leaves the other body and every other entry."""
    case = kj.load_tethered_case(str(SYSTEMS / "wind_kite.toml"))
    y0 = np.asarray(case.y0)
    root = make_root(KITE, [{}], [jnp.asarray(y0)], [jnp.zeros((0, y0.size))], [True])
    phi = np.array([0.2, -0.35, 0.1])
    att = np.zeros(6)
    att[3 * body : 3 * body + 3] = phi
    root = root.__class__(
        system=root.system, measurements=root.measurements, y0s=root.y0s,
        seg_states=root.seg_states, attitudes=(jnp.asarray(att),),
    )  # fmt: skip
    y = np.asarray(root.initial_state(0))
    qs = [slice(3, 7), slice(16, 20)]
    w, x, yq, z = y0[qs[body]]
    R0 = Rotation.from_quat([x, yq, z, w])
    w, x, yq, z = y[qs[body]]
    np.testing.assert_allclose(
        Rotation.from_quat([x, yq, z, w]).as_matrix(),
        (R0 * Rotation.from_rotvec(phi)).as_matrix(),
        atol=1e-14,
    )
    keep = np.ones(y0.size, dtype=bool)
    keep[qs[body]] = False
    np.testing.assert_array_equal(y[keep], y0[keep])


def test_canopy_kind_unchanged():
    canopy = kj.load_system(str(SYSTEMS / "canopy_payload.toml"))
    assert _resolve(canopy, ["y0.attitude[1]", "y0.omega[1]", "y0.position[2]"]) == [
        ("attitude", 1), ("y0", 11), ("y0", 2),
    ]  # fmt: skip
    with pytest.raises(ValueError, match="no body with prefix 'bp.'"):
        resolve_parameters(canopy, REC, ["y0.bp.attitude[0]"])
    planar = kj.load_system(str(SYSTEMS / "planar_1964.toml"))
    with pytest.raises(ValueError, match="has no attitude quaternion"):
        resolve_parameters(planar, REC, ["y0.attitude[0]"])


def test_attitude_rotation_derivative_against_finite_differences():
    """The fit's Jacobian column of `y0.bp.attitude[i]` starts at the derivative of
    the start state: exact (forward mode) against central differences, at zero (the
    exponential map's special point) and away from it, and zero outside the brake's
    quaternion."""
    import jax

    case = kj.load_tethered_case(str(SYSTEMS / "wind_kite.toml"))
    y0 = jnp.asarray(case.y0)
    root = make_root(KITE, [{}], [y0], [jnp.zeros((0, y0.size))], [True])

    @jax.jit
    def start(att):
        r = root.__class__(
            system=root.system, measurements=root.measurements, y0s=root.y0s,
            seg_states=root.seg_states, attitudes=(att,),
        )  # fmt: skip
        return r.initial_state(0)

    for a0 in (np.zeros(6), np.array([0.1, -0.2, 0.05, 0.3, 0.2, -0.1])):
        J = np.asarray(jax.jit(jax.jacfwd(start))(jnp.asarray(a0)))
        h = 1e-6
        fd = np.stack(
            [
                (np.asarray(start(jnp.asarray(a0 + h * e)))
                 - np.asarray(start(jnp.asarray(a0 - h * e)))) / (2 * h)
                for e in np.eye(6)
            ],
            axis=1,
        )  # fmt: skip
        np.testing.assert_allclose(J, fd, atol=1e-8)
        assert np.linalg.matrix_rank(J[16:20, 3:]) == 3
        keep = np.ones(y0.size, dtype=bool)
        keep[16:20] = False
        np.testing.assert_array_equal(J[keep, 3:], 0.0)
