"""Payload composition against the definitions of centre of mass and inertia.

Written to kill planted bugs the older tests missed: a point mass placed by default at
the koush O adds mass but no moment and no inertia about O.
"""

import numpy as np
import pytest

import kitejax as kj


def test_default_point_mass_sits_at_the_koush():
    canopy = kj.MassProperties(8.0, [-2.0, 0.1, 0.0], [10.0, 40.0, 35.0, 0.5, -0.2, 0.1])
    total = kj.compose_mass_properties(canopy, kj.point_mass(92.0))
    assert float(total.mass) == pytest.approx(100.0)
    # sum(m r) / sum(m): the payload at O contributes no moment
    np.testing.assert_allclose(total.r_c, 8.0 * np.array([-2.0, 0.1, 0.0]) / 100.0)
    # and no inertia about O
    np.testing.assert_allclose(total.inertia, canopy.inertia, rtol=1e-14)


def test_point_mass_inertia_is_m_times_the_squared_distances():
    m, r = 3.0, np.array([1.5, -0.5, 2.0])
    part = kj.point_mass(m, r)
    x, y, z = r
    want = m * np.array(
        [y * y + z * z, x * x + z * z, x * x + y * y, x * y, x * z, y * z]
    )
    total = kj.compose_mass_properties(
        kj.MassProperties(1.0, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 0.0, 0.0, 0.0]), part
    )
    np.testing.assert_allclose(np.asarray(total.inertia) - [1, 1, 1, 0, 0, 0], want)
    # the trace of the inertia tensor about O is 2 m |r|^2
    assert float(np.sum(want[:3])) == pytest.approx(2 * m * r @ r)
