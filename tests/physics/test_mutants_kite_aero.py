"""The kite's rate damping and control-unit drag against their closed forms.

Written to kill planted bugs the older tests missed: the rate damping
`q S L m_damp w L / (2 |v_D|)` is `0.25 rho |v_D| S L^2 m_damp w`, which tends to zero
with the airspeed, so the model must stay finite at zero airspeed.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import kitejax as kj


def _kite():
    return kj.KiteAero(
        20.0, C_L={"const": 1.0}, C_D={"const": 0.1}, r_D=(-3.0, 0.0, 0.0),
        rate_damping=(-0.2, -0.5, -0.1), CdA_kcu=0.3,
    )  # fmt: skip


def test_rate_damping_and_kcu_drag_closed_forms():
    aero = _kite()
    rho, w = 1.2, np.array([0.3, -0.2, 0.5])
    v = np.array([20.0, 1.0, 3.0])
    F, M = aero.extra_wrench(jnp.asarray(v), jnp.asarray(w), rho, 0.0, 0.0)
    v_D = v + np.cross(w, [-3.0, 0.0, 0.0])
    L = float(aero.L)
    assert L == pytest.approx(np.sqrt(4 * 20.0 / np.pi))
    M_want = (
        0.25 * rho * np.linalg.norm(v_D) * 20.0 * L**2 * np.array([-0.2, -0.5, -0.1]) * w
    )
    np.testing.assert_allclose(M, M_want, rtol=1e-12)
    np.testing.assert_allclose(F, -0.5 * rho * 0.3 * np.linalg.norm(v) * v, rtol=1e-12)


def test_rate_damping_is_finite_and_zero_at_zero_airspeed():
    aero = _kite()
    w = jnp.array([0.3, -0.2, 0.5])
    v0 = jnp.cross(w, jnp.array([-3.0, 0.0, 0.0]))  # v_D = v_O + w x r_D = 0
    F, M = aero.extra_wrench(-v0, w, 1.2, 0.0, 0.0)
    assert np.all(np.isfinite(np.asarray(M))) and np.all(np.isfinite(np.asarray(F)))
    np.testing.assert_allclose(M, 0.0, atol=1e-12)
