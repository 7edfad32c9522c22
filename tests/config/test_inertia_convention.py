"""Which point each inertia table of a tethered system file is about.

`[main.canopy] inertia` is about the koush; `[main.payload] inertia_cm` and
`[brake] J_x_cm`, `J_3_cm` (or `J_x`, `J_3`) are about the body's centre of mass. The
same mass distribution given either way, moved with the parallel-axis theorem written
out here, must give the same dynamics.
"""

import re
from pathlib import Path

import equinox as eqx
import numpy as np
import pytest

import kitejax as kj
from kitejax._toml import ConfigError, loads_toml
from kitejax.config._tethered_io import load_case

ROOT = Path(__file__).resolve().parents[2]
BASE = (ROOT / "data" / "virtual" / "wind_kite" / "system.toml").read_text()


def _replace_table(text, name, body):
    """`text` with the table `[name]` (up to the next table header) replaced."""
    pat = re.compile(r"^\[" + re.escape(name) + r"\]\n(?:(?!\[).*\n)*", re.M)
    assert pat.search(text), name
    return pat.sub(body, text, count=1)


def _case(text):
    return load_case(loads_toml(text, "<test>"))


@eqx.filter_jit
def _rate(system, y):
    return system.vector_field(0.0, y, None)


def _spun(y0):
    """The file's initial state with both bodies rotating (so that every inertia
    entry acts)."""
    return y0.at[10:13].set([0.3, -0.2, 0.4]).at[23:26].set([0.5, 0.7, -0.6])


def _parallel_axis(m, r, J_cm):
    x, y, z = r
    shift = m * np.array(
        [y * y + z * z, x * x + z * z, x * x + y * y, x * y, x * z, y * z]
    )
    return np.asarray(J_cm) + shift


def test_main_payload_about_its_cm_equals_the_merged_canopy_about_the_koush():
    mc, rc, Jc = 6.0, np.array([-4.5, 0.0, 0.0]), [43.5, 161.5, 129.5, 0.0, 0.0, 0.0]
    mp, rp, Jp = 100.0, np.array([0.4, 0.1, -0.2]), [4.17, 7.4, 7.9, 0.1, -0.2, 0.05]
    split = _replace_table(
        BASE, "main.payload",
        f'[main.payload]\nkind = "rigid"\nmass = {mp}\nposition = {rp.tolist()}\n'
        f"inertia_cm = {Jp}\n\n",
    )  # fmt: skip
    J_O = np.asarray(Jc) + _parallel_axis(mp, rp, Jp)
    r_merged = (mc * rc + mp * rp) / (mc + mp)
    merged = _replace_table(
        _replace_table(BASE, "main.payload", ""), "main.canopy",
        f"[main.canopy]\nmass = {mc + mp!r}\nr_c = {r_merged.tolist()}\n"
        f"inertia = {J_O.tolist()}\n\n",
    )  # fmt: skip
    a, b = _case(split), _case(merged)
    np.testing.assert_allclose(a.system.bodies[0].body.inertia, J_O, rtol=1e-14)
    y = _spun(a.y0)
    np.testing.assert_allclose(_rate(a.system, y), _rate(b.system, y), rtol=1e-12,
                               atol=1e-12)  # fmt: skip
    sa = kj.simulate(a.system, a.y0, 0.0, 2.0, controls=a.controls, rtol=1e-9, atol=1e-9)
    sb = kj.simulate(b.system, b.y0, 0.0, 2.0, controls=b.controls, rtol=1e-9, atol=1e-9)
    assert bool(sa.success) and bool(sb.success)
    np.testing.assert_allclose(sa.ys, sb.ys, atol=1e-6)


def test_brake_inertia_is_about_its_centre_of_mass():
    case = _case(BASE)  # [brake] mass 2, l_3 1.5, J_x 0.3, J_3 0.5
    m, l3, jx, j3 = 2.0, 1.5, 0.3, 0.5
    J_O = _parallel_axis(m, [-l3, 0.0, 0.0], [jx, j3, j3, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(J_O, [0.3, 5.0, 5.0, 0.0, 0.0, 0.0])
    brake = case.system.bodies[1]
    np.testing.assert_allclose(brake.body.inertia, J_O, rtol=1e-14)
    # the same brake built by hand about its koush: the same dynamics
    by_hand = kj.MassProperties(m, [-l3, 0.0, 0.0], J_O)
    system = eqx.tree_at(lambda s: s.bodies[1].body, case.system, by_hand)
    y = _spun(case.y0)
    np.testing.assert_allclose(_rate(case.system, y), _rate(system, y), rtol=1e-13,
                               atol=1e-13)  # fmt: skip
    # read about the koush instead, these moments are no physical body with its cm
    # 1.5 m behind the koush
    with pytest.raises(ValueError, match="not a physical body"):
        kj.MassProperties(m, [-l3, 0.0, 0.0], [jx, j3, j3, 0.0, 0.0, 0.0])


def test_brake_cm_keys_are_the_same_quantity_and_not_both():
    named = BASE.replace("J_x = 0.3\nJ_3 = 0.5\n", "J_x_cm = 0.3\nJ_3_cm = 0.5\n")
    assert named != BASE
    a, b = _case(BASE), _case(named)
    np.testing.assert_array_equal(a.system.bodies[1].body.inertia,
                                  b.system.bodies[1].body.inertia)  # fmt: skip
    both = BASE.replace("J_x = 0.3\n", "J_x = 0.3\nJ_x_cm = 0.3\n")
    with pytest.raises(ConfigError, match=r"J_x_cm.*J_x|J_x.*J_x_cm"):
        _case(both)
    with pytest.raises(ConfigError, match="J_3_cm"):
        _case(BASE.replace("J_3 = 0.5\n", "J_3_cm = -0.5\n"))
