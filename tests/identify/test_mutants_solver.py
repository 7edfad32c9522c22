"""The solver's verdict after a run of rejected steps.

Written to kill planted bugs the older tests missed: after too many consecutive
rejected steps a fit is "converged" only at the numerical floor of the cost (the
gradient orthogonal to the residual, or a Gauss-Newton step that would lower the cost
by less than the decrement tolerance); with a large predicted decrease left it has
stalled, and must say so rather than report convergence.
"""

from types import SimpleNamespace

import pytest

from kitejax.identify._solver import _Outcome, _stall, _Tolerances

TOL = _Tolerances(cost_rtol=1e-8, step_tol=1e-6, grad_tol=1e-4, decrement_tol=1e-3)


def _loop(grad_cos, dec):
    """The part of a solver stage's state that the verdict reads."""
    loop = SimpleNamespace(tol=TOL, best_theta=[1.0, 2.0], rejections=12, n_eval=0)
    loop.gradient_tests = lambda th: (grad_cos, dec)
    loop.outcome = lambda th, status, message, step: _Outcome(
        th, status, message, step, loop.n_eval, grad_cos
    )
    return loop


@pytest.mark.parametrize(
    "grad_cos, dec, status",
    [
        (0.3, 50.0, "stalled"),  # far from a minimum: a real decrease is left
        (0.3, 1e-3, "converged"),  # the decrease left is within 10 x the tolerance
        (1e-6, 50.0, "converged"),  # gradient orthogonal to the residual
        (0.3, 0.02, "stalled"),
    ],
)
def test_rejections_end_in_convergence_only_at_the_floor(grad_cos, dec, status):
    out = _stall(_loop(grad_cos, dec), 40)
    assert out.status == status
    assert out.theta == [1.0, 2.0]  # the best iterate is kept either way
    if status == "stalled":
        assert "12 consecutive rejected steps at iteration 40" in out.message
