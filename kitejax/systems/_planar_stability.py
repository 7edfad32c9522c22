"""Dynamic stability of the planar parachute-load system (1964 report, eqs 25-54).

Everything here is in the report's dimensionless form (eq 35): time `tau = v_0 t / r`,
so roots and modal exponents are per unit `tau`; multiply by `v_0 / r` (the inverse of
`system.time_scale()`) for 1/s. Two independent linearisations are offered:

- the report's closed form: the small-angle equations 37-39, the determinant of
  eqs 42-44 and the cubic frequency equation 45 `a l^3 + b l^2 + c l + d = 0`;
- `jax.jacfwd` of the nonlinear right-hand side (eqs 22-24) at the equilibrium descent.

Their agreement is tested. The frequency polynomial is kept in the report's
normalisation (eq 45, not divided by `a`), so that its coefficients compare with the
printed eq 63 directly.

Derivation (checked against the report). With `theta = alpha + beta`, `k = dCN_dalpha`,
`M2 = m_p + m_ay + m_L`, `I = I_cm + I_a`, the lateral equations 33b and 34a are
`M2 beta' - m_ay L2 theta'' + (k/2)(alpha + L2 theta') + (C_T/2) theta = 0` and
`I theta'' - (k L1/2)(alpha + L2 theta') = 0`. With `alpha = A e^{l tau}`,
`beta = B e^{l tau}` their determinant is, up to sign, eq 45:
`a = I M2`, `b = -(k/2) [I + (m_p + m_L) L1 L2]`, `c = -(k/2) M2 L1`,
`d = -(k/4) L1 C_T`. (The OCR of eq 45 is damaged; this was re-derived from eqs 33b and
34a and agrees with every legible fragment and with the printed eq 52 and eq 69.)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Complex, Float

from ._planar import PlanarParachuteLoad

__all__ = [
    "Equilibrium",
    "ModalResponse",
    "RouthCriteria",
    "characteristic_matrix",
    "equilibrium",
    "frequency_coefficients",
    "frequency_roots",
    "hand_linearisation",
    "linearise",
    "modal_response",
    "routh_criteria",
    "routh_hurwitz_closed_form",
    "simplified_frequency_coefficients",
    "stability_summary",
    "speed_mode",
]


class Equilibrium(NamedTuple):
    """The equilibrium (steady vertical) descent.

    - `y`: state `(v_0, 0, 0, 0)` in the system's units;
    - `v0`: descent speed (m/s, or 1 when dimensionless);
    - `time_scale`: `r / v_0` (s, or 1).
    """

    y: Float[Array, " 4"]
    v0: Float[Array, ""]
    time_scale: Float[Array, ""]


def equilibrium(system: PlanarParachuteLoad) -> Equilibrium:
    """The equilibrium descent: drag `C_T q pi r^2` equals the weight (eq 36).

    **Arguments:**

    - `system`: a [`PlanarParachuteLoad`][].

    **Returns:** an [`Equilibrium`][]. At it the nonlinear vector field vanishes
    exactly: no lateral force (zero angle of attack) and `T = W`.
    """
    return Equilibrium(
        y=system.initial_state(0.0), v0=system.v0(), time_scale=system.time_scale()
    )


def frequency_coefficients(system: PlanarParachuteLoad) -> Float[Array, " 4"]:
    """Coefficients `[a, b, c, d]` of the frequency equation 45 (per unit `tau`).

    $a = (I_{cm} + I_a)(m_p + m_{ay} + m_L)$,
    $b = -\\tfrac12 [I_{cm} + I_a + (m_p + m_L) L_1 L_2]\\, C_N'$,
    $c = -\\tfrac12 (m_p + m_{ay} + m_L) L_1 C_N'$,
    $d = -\\tfrac14 L_1 C_T C_N'$, with $C_N' = dC_N/d\\alpha$.

    **Arguments:**

    - `system`: a [`PlanarParachuteLoad`][] (its dimensionless parameters are used).

    **Returns:** the four coefficients in the report's normalisation (not divided
    by `a`).
    """
    s = system
    k = s.dCN_dalpha
    inertia = s.I_cm + s.I_a
    m2 = s.m_p + s.m_ay + s.m_L
    a = inertia * m2
    b = -0.5 * (inertia + (s.m_p + s.m_L) * s.L1 * s.L2) * k
    c = -0.5 * m2 * s.L1 * k
    d = -0.25 * s.L1 * s.C_T * k
    return jnp.stack([a, b, c, d])


def simplified_frequency_coefficients(system: PlanarParachuteLoad) -> Float[Array, " 4"]:
    """The report's simplified frequency equation 64 (heavy load, small canopy).

    Keeps only the load mass in the mass sums and the load's `m_L L1 L2` in the
    inertia sum: `[m_L I, -(k/2) m_L L1 L2, -(k/2) m_L L1, -(k/4) L1 C_T]` with
    `I = I_cm + I_a`, `k = dCN_dalpha`. (The OCR of eq 64 is damaged; this is the form
    that reproduces the printed eq 65 from the eq 62 inputs to all printed digits.)

    **Returns:** `[a, b, c, d]` of eq 64.
    """
    s = system
    k = s.dCN_dalpha
    inertia = s.I_cm + s.I_a
    return jnp.stack(
        [
            s.m_L * inertia,
            -0.5 * s.m_L * s.L1 * s.L2 * k,
            -0.5 * s.m_L * s.L1 * k,
            -0.25 * s.L1 * s.C_T * k,
        ]
    )


def characteristic_matrix(
    system: PlanarParachuteLoad, lam: ArrayLike
) -> Complex[Array, "2 2"]:
    """The matrix of eqs 42-43: `[[a11, a12], [a21, a22]] @ [A, B] = 0`.

    Row 1 is eq 38 (the lateral force equation 33b with `theta = alpha + beta`,
    multiplied by -1 as printed), row 2 eq 39 (moment equation 34a):

    - `a11 = m_ay L2 l^2 - (k/2) L2 l - (k + C_T)/2`
    - `a12 = m_ay L2 l^2 - (M2 + (k/2) L2) l - C_T/2`
    - `a21 = I l^2 - (k/2) L1 L2 l - (k/2) L1`
    - `a22 = I l^2 - (k/2) L1 L2 l`

    Its determinant equals the cubic of eq 45 (tested).

    **Arguments:**

    - `system`: a [`PlanarParachuteLoad`][].
    - `lam`: the exponent `l` (per unit `tau`, complex allowed).

    **Returns:** the 2x2 (complex) matrix.
    """
    s = system
    lam = jnp.asarray(lam, dtype=jnp.result_type(s.C_T.dtype, jnp.complex64))
    k = s.dCN_dalpha
    inertia = s.I_cm + s.I_a
    m2 = s.m_p + s.m_ay + s.m_L
    a11 = s.m_ay * s.L2 * lam**2 - 0.5 * k * s.L2 * lam - 0.5 * (k + s.C_T)
    a12 = s.m_ay * s.L2 * lam**2 - (m2 + 0.5 * k * s.L2) * lam - 0.5 * s.C_T
    a21 = inertia * lam**2 - 0.5 * k * s.L1 * s.L2 * lam - 0.5 * k * s.L1
    a22 = inertia * lam**2 - 0.5 * k * s.L1 * s.L2 * lam
    return jnp.stack([jnp.stack([a11, a12]), jnp.stack([a21, a22])])


def frequency_roots(coefficients: Float[ArrayLike, " 4"]) -> Complex[Array, " 3"]:
    """Roots of `a l^3 + b l^2 + c l + d` (eigenvalues of the companion matrix).

    **Arguments:**

    - `coefficients`: `[a, b, c, d]`, `a != 0`.

    **Returns:** the three roots, ordered by decreasing real part, then decreasing
    imaginary part (the report's order: the slow real root, then `n + i m`, `n - i m`).
    """
    coefficients = jnp.asarray(coefficients)
    a, b, c, d = coefficients[0], coefficients[1], coefficients[2], coefficients[3]
    zero = jnp.zeros_like(a)
    one = jnp.ones_like(a)
    companion = jnp.stack(
        [
            jnp.stack([-b / a, -c / a, -d / a]),
            jnp.stack([one, zero, zero]),
            jnp.stack([zero, one, zero]),
        ]
    )
    roots = jnp.linalg.eigvals(companion)
    # Round before sorting so that a conjugate pair with equal real parts is ordered by
    # its imaginary part, not by the last bit of the eigensolver's real parts.
    key_re = jnp.round(roots.real, 10)
    order = jnp.lexsort((-roots.imag, -key_re))
    return roots[order]


class RouthCriteria(NamedTuple):
    """Routh's criteria (eq 53) for `a l^3 + b l^2 + c l + d = 0`.

    - `stable`: `a > 0, b > 0, c > 0, d > 0` and `b c > a d` (all roots in the left
      half plane);
    - `conditions`: `[a, b, c, d, b c - a d]` as given (report's normalisation);
    - `margin`: `(b c - a d) / a^2`, the Hurwitz determinant of the monic cubic
      (`b c - d` of eq 63a, which the report prints as 0.0684). With positive
      coefficients its sign alone decides stability; it vanishes at the oscillatory
      (Hopf) stability boundary.
    """

    stable: Bool[Array, ""]
    conditions: Float[Array, " 5"]
    margin: Float[Array, ""]


def routh_criteria(coefficients: Float[ArrayLike, " 4"]) -> RouthCriteria:
    """Routh's stability criteria of the report's eq 53.

    **Arguments:**

    - `coefficients`: `[a, b, c, d]` of eq 45.

    **Returns:** a [`RouthCriteria`][].
    """
    coefficients = jnp.asarray(coefficients)
    a, b, c, d = coefficients[0], coefficients[1], coefficients[2], coefficients[3]
    hurwitz = b * c - a * d
    conditions = jnp.stack([a, b, c, d, hurwitz])
    stable = jnp.all(conditions > 0)
    return RouthCriteria(stable=stable, conditions=conditions, margin=hurwitz / a**2)


def routh_hurwitz_closed_form(system: PlanarParachuteLoad) -> Float[Array, ""]:
    """`b c - a d` in closed form (the report's eq 54, re-derived).

    `b c - a d = (k L1 M2 / 4) (k [I + (m_p + m_L) L1 L2] + C_T I)`. For a statically
    stable canopy (`k < 0`) it is positive iff
    `|k| [I + (m_p + m_L) L1 L2] > C_T I`: the mass, inertia, length and aerodynamic
    terms must be balanced (report p. 17). (OCR of eq 54 is damaged; derived from
    eq 45.)
    """
    s = system
    k = s.dCN_dalpha
    inertia = s.I_cm + s.I_a
    m2 = s.m_p + s.m_ay + s.m_L
    return (
        0.25
        * k
        * s.L1
        * m2
        * (k * (inertia + (s.m_p + s.m_L) * s.L1 * s.L2) + s.C_T * inertia)
    )


def speed_mode(system: PlanarParachuteLoad) -> Float[Array, ""]:
    """Exponent of the decoupled speed perturbation (eq 40): `-C_T / (m_p+m_ax+m_L)`
    per unit `tau`."""
    s = system
    return -s.C_T / (s.m_p + s.m_ax + s.m_L)


def _to_report_coordinates() -> Float[Array, "4 4"]:
    # delta(y_bar) = T @ s with s = (v_tilde, beta, theta, theta') and the model's
    # dimensionless state y_bar = (v_x, v_y, omega, theta): to first order
    # v_x = 1 + v_tilde, v_y = -alpha = beta - theta (eq 26a), omega = theta'.
    return jnp.array(
        [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, -1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def hand_linearisation(
    system: PlanarParachuteLoad, *, dimensionless: bool = False
) -> Float[Array, "4 4"]:
    """The report's linear equations 37-39 as a state matrix, by hand.

    In the report's variables `s = (v_tilde, beta, theta, theta')` (per unit `tau`):

    - `v_tilde' = -(C_T / M1) v_tilde` (eq 37),
    - `theta'' = (k L1 / 2I)(theta - beta + L2 theta')` (eq 34a),
    - `beta' = [m_ay L2 theta'' - (k/2)(theta - beta + L2 theta') - (C_T/2) theta] / M2`
      (eq 33b),

    then mapped to the model's state `(v_x, v_y, omega, theta)` and, unless
    `dimensionless`, to the system's units, so that it compares with [`linearise`][].

    **Returns:** the 4x4 matrix `A` with `delta y' = A delta y`.
    """
    s = system
    k = s.dCN_dalpha
    inertia = s.I_cm + s.I_a
    m1 = s.m_p + s.m_ax + s.m_L
    m2 = s.m_p + s.m_ay + s.m_L
    z = jnp.zeros_like(k)
    g = k * s.L1 / (2.0 * inertia)
    row_v = jnp.stack([-s.C_T / m1, z, z, z])
    row_w = jnp.stack([z, -g, g, g * s.L2])
    row_b = (
        s.m_ay * s.L2 * row_w
        + jnp.stack([z, 0.5 * k, -0.5 * k - 0.5 * s.C_T, -0.5 * k * s.L2])
    ) / m2
    row_t = jnp.stack([z, z, z, jnp.ones_like(k)])
    a_report = jnp.stack([row_v, row_b, row_t, row_w])
    t = _to_report_coordinates().astype(a_report.dtype)
    a_bar = t @ a_report @ jnp.linalg.inv(t)
    if dimensionless or not s.is_dimensional:
        return a_bar
    scale = s._state_scale()
    return a_bar * scale[:, None] / scale[None, :] / s.time_scale()


def linearise(
    system: PlanarParachuteLoad, *, dimensionless: bool = False
) -> Float[Array, "4 4"]:
    """Jacobian of the nonlinear vector field (eqs 22-24) at the equilibrium descent,
    by `jax.jacfwd`.

    **Arguments:**

    - `system`: a [`PlanarParachuteLoad`][].
    - `dimensionless`: return it for the dimensionless state and `tau` (else in the
      system's units).

    **Returns:** the 4x4 Jacobian. Its eigenvalues are the three roots of eq 45 and
    the speed mode of eq 40 (`-C_T/M1` per `tau`).
    """
    if dimensionless:
        y_bar = system.to_dimensionless_state(equilibrium(system).y)
        return jax.jacfwd(system.dimensionless_vector_field)(y_bar)
    y_eq = equilibrium(system).y
    return jax.jacfwd(lambda y: system.vector_field(0.0, y, None))(y_eq)


class ModalResponse(NamedTuple):
    """Closed-form linear response (eqs 47-52) in dimensionless time `tau`.

    `alpha(tau) = sum_i A_i exp(l_i tau)`, `beta(tau) = sum_i B_i exp(l_i tau)`.

    - `roots`: `l_i` of eq 45 (per `tau`), as ordered by [`frequency_roots`][];
    - `ratios`: `A_i / B_i` of eq 52;
    - `A`, `B`: the constants fitted to the initial conditions (eqs 49-51).
    """

    roots: Complex[Array, " 3"]
    ratios: Complex[Array, " 3"]
    A: Complex[Array, " 3"]
    B: Complex[Array, " 3"]

    def _modes(self, tau: ArrayLike) -> Complex[Array, "*batch 3"]:
        tau = jnp.asarray(tau)
        # Explicit broadcasting (callers may run with jax_numpy_rank_promotion="raise").
        roots = self.roots.reshape((1,) * tau.ndim + (3,))
        return jnp.exp(tau[..., None] * roots)

    def alpha(self, tau: ArrayLike) -> Float[Array, " *batch"]:
        """`alpha(tau)` (rad)."""
        return jnp.real(self._modes(tau) @ self.A)

    def beta(self, tau: ArrayLike) -> Float[Array, " *batch"]:
        """`beta(tau)` (rad)."""
        return jnp.real(self._modes(tau) @ self.B)

    def theta(self, tau: ArrayLike) -> Float[Array, " *batch"]:
        """`alpha + beta` (rad): the parachute axis from the vertical (Table 1)."""
        return jnp.real(self._modes(tau) @ (self.A + self.B))

    def theta_rate(self, tau: ArrayLike) -> Float[Array, " *batch"]:
        """`alpha' + beta'` (rad per `tau`)."""
        return jnp.real(self._modes(tau) @ (self.roots * (self.A + self.B)))


def modal_response(
    system: PlanarParachuteLoad,
    alpha0: ArrayLike,
    beta0: ArrayLike = 0.0,
    theta_rate0: ArrayLike = 0.0,
) -> ModalResponse:
    """The report's closed-form small-amplitude solution from initial conditions.

    Roots from eq 45, amplitude ratios `A_i/B_i = -a22(l_i)/a21(l_i)` (eq 52, from
    the moment equation), and `B_i` from eqs 49-51:
    `sum A_i = alpha0`, `sum B_i = beta0`, `sum (A_i + B_i) l_i = theta_rate0`.

    **Arguments:**

    - `system`: a [`PlanarParachuteLoad`][].
    - `alpha0`, `beta0`: initial angles (rad).
    - `theta_rate0`: initial `alpha' + beta'` per unit `tau` (rad).

    **Returns:** a [`ModalResponse`][]. (If `a21(l_i) = 0` for a root, that mode has
    no `beta` part and the ratio is infinite: not handled, it needs a zero `k` or
    `L1`.)
    """
    roots = frequency_roots(frequency_coefficients(system))
    mats = jax.vmap(lambda l: characteristic_matrix(system, l))(roots)
    ratios = -mats[:, 1, 1] / mats[:, 1, 0]
    lhs = jnp.stack([ratios, jnp.ones_like(ratios), (ratios + 1.0) * roots])
    rhs = jnp.stack(
        [jnp.asarray(alpha0), jnp.asarray(beta0), jnp.asarray(theta_rate0)]
    ).astype(lhs.dtype)
    b = jnp.linalg.solve(lhs, rhs)
    return ModalResponse(roots=roots, ratios=ratios, A=ratios * b, B=b)


def stability_summary(system: PlanarParachuteLoad) -> dict:
    """Everything the `kitejax stability` command prints, as plain Python values.

    **Returns:** a JSON-serialisable dict with `coefficients` ([a, b, c, d], eq 45),
    `roots` ([re, im] per `tau`), `routh_stable`, `routh_margin`, `routh_conditions`,
    `eigenvalues` (of the jacfwd linearisation, per `tau`, [re, im]),
    `eigenvalues_per_second` (when SI scales are given), `speed_mode`, `v0`,
    `time_scale`, `units`, and per oscillatory root its period and the time to half
    amplitude (in `tau`).
    """
    import numpy as np

    coeffs = frequency_coefficients(system)
    roots = np.asarray(frequency_roots(coeffs))
    routh = routh_criteria(coeffs)
    jac = np.asarray(linearise(system, dimensionless=True))
    eig = np.linalg.eigvals(jac)
    eig = eig[np.lexsort((-eig.imag, -np.round(eig.real, 10)))]
    modes = []
    for lam in roots:
        mode = {"root": [float(lam.real), float(lam.imag)]}
        mode["time_to_half_or_double"] = (
            float(np.log(2.0) / abs(lam.real)) if lam.real != 0 else None
        )
        mode["period"] = float(2 * np.pi / abs(lam.imag)) if lam.imag != 0 else None
        modes.append(mode)
    out = {
        "coefficients": [float(x) for x in np.asarray(coeffs)],
        "roots": [[float(z.real), float(z.imag)] for z in roots],
        "routh_stable": bool(routh.stable),
        "routh_margin": float(routh.margin),
        "routh_conditions": dict(
            zip(
                ["a", "b", "c", "d", "bc_minus_ad"],
                map(float, np.asarray(routh.conditions)),
                strict=True,
            )
        ),
        "eigenvalues": [[float(z.real), float(z.imag)] for z in eig],
        "speed_mode": float(speed_mode(system)),
        "modes": modes,
        "units": "SI" if system.is_dimensional else "dimensionless",
        "v0": float(system.v0()),
        "time_scale": float(system.time_scale()),
    }
    if system.is_dimensional:
        rate = 1.0 / float(system.time_scale())
        out["eigenvalues_per_second"] = [
            [float(z.real) * rate, float(z.imag) * rate] for z in eig
        ]
    return out
