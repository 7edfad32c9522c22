"""Aerodynamics of a tethered kite (leading-edge-inflatable wing with its suspended
kite control unit): lift and drag in the wing's symmetry plane, a side force and
moments, rate damping, and the drag of the control unit at the bridle point.

Body axes are those of every kitejax canopy (docs/model/frames.md, aerodynamics.md):
origin O at the bridle point (the koush, where the kite control unit hangs and the
tether is attached), `x` from the wing towards O (along the bridle, towards the ground
in flight), `y` along the wing's chord towards the leading edge (the flight direction),
`z = x cross y` along the span. `v_D` is the velocity of the centre of pressure D
relative to the air; in crosswind flight `v_D ~ V (sin alpha_w, cos alpha_w, 0)`, the
air meeting the wing from the front and from the bridle side.

- Angle of attack **relative to the bridle normal** `alpha_w = atan2(v_x, v_y)`
  (rad; the wing's angle of attack minus its rigging angle, which the depower
  setting `delta` changes) and the smooth sideslip `beta = asin(v_z / |v_D|)`.
- With `u = v_D / |v_D|` and the lift direction `l = (e_z x u) / |e_z x u|` (normal
  to the flow in the symmetry plane, towards the wing's suction side, i.e. `-x`):
  `F = q S (C_L l - C_D u) - q S C_z e_z` at D, and the moment about O
  `r_D x F + q S L [m_x, m_y, m_z] + q S L [m_p p^, m_q q^, m_r r^]` with the
  dimensionless rates `w^ = w L / (2 |v_D|)` (rate damping: a point force at D on the
  bridle axis cannot damp a yaw about that axis, so a kite model needs it).
- `C_L, C_D, C_z, m_x, m_y, m_z` are polynomials in `(alpha_w, beta, delta,
  deltaDelta)` (the `PolynomialCoefficient` of `kitejax.physics._aero`, names
  `C_L[a1]`, `C_D[d1]`, `C_z[dd1]`, ...): `delta` = depower, `deltaDelta` = steering.
- The kite control unit's drag `-0.5 rho CdA_kcu |v_O| v_O` acts at O (no moment about
  O) with the velocity of O relative to the air.

The body-axis coefficients are linear in the weights (`feature_matrix`). The rate
damping and the control unit's drag are the model's [`KiteAero.extra_wrench`][] (added
to the coefficients' wrench by `wrench`), not columns of the feature matrix: they are
linear in `m_p, m_q, m_r` and `CdA_kcu` but not of the form `q S C(v_D)` at D. The
equation-error start (`kitejax.equation_error_start`) works on the vector field, so it
subtracts them as known contributions, or fits `m_p, m_q, m_r`, `kcu.CdA` with the
weights when they are named.
"""

from collections.abc import Mapping

import jax
import jax.numpy as jnp

from .._custom_types import Array, ArrayLike, Float, Scalar, Vec3, Vec6
from .._params import ParamRef
from ._aero import (
    AbstractLinearCanopyAero,
    PolynomialCoefficient,
    _nominal_diameter,
    _positive_scalar,
    _power_tables,
    _safe_atan2,
    _vec3,
    coefficient_weight_refs,
    smooth_sideslip,
)

__all__ = ["KITE_COEFFICIENTS", "KiteAero"]

KITE_COEFFICIENTS = ("C_L", "C_D", "C_z", "m_x", "m_y", "m_z")


def _safe_norm(x):
    sq = jnp.dot(x, x)
    pos = sq > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


class KiteAero(AbstractLinearCanopyAero):
    """Lift/drag model of a tethered kite (see the module docstring).

    **Arguments:**

    - `S`: reference (projected) area (m^2).
    - `C_L`, `C_D`, `C_z`, `m_x`, `m_y`, `m_z`: each a mapping monomial name -> weight
      (`{"const": 0.9, "a1": 2.0, "d1": -1.5}`), a `PolynomialCoefficient` of that
      name, or `None` (zero). The monomial variables are `(alpha_w, beta, delta,
      deltaDelta)`.
    - `L`: reference length of the moments (m); default `sqrt(4 S / pi)`.
    - `r_D`: centre of pressure (body axes, m), e.g. `(-h, 0, 0)` for a wing at height
      `h` above the bridle point.
    - `rate_damping`: `[m_p, m_q, m_r]`, moment coefficients per dimensionless rate
      (negative damps).
    - `CdA_kcu`: drag area of the kite control unit at O (m^2, >= 0).
    """

    S: Scalar
    L: Scalar
    r_D: Vec3
    C_L: PolynomialCoefficient
    C_D: PolynomialCoefficient
    C_z: PolynomialCoefficient
    m_x: PolynomialCoefficient
    m_y: PolynomialCoefficient
    m_z: PolynomialCoefficient
    rate_damping: Float[Array, " 3"]
    CdA_kcu: Scalar

    def __init__(self, S: ArrayLike, C_L=None, C_D=None, C_z=None, m_x=None, m_y=None,
                 m_z=None, *, L: ArrayLike | None = None,
                 r_D: ArrayLike = (0.0, 0.0, 0.0),
                 rate_damping: ArrayLike = (0.0, 0.0, 0.0),
                 CdA_kcu: ArrayLike = 0.0):  # fmt: skip
        self.S = _positive_scalar("KiteAero.S", S)
        self.L = _positive_scalar(
            "KiteAero.L", _nominal_diameter(self.S) if L is None else L
        )
        self.r_D = _vec3("KiteAero.r_D", r_D)
        self.rate_damping = _vec3("KiteAero.rate_damping", rate_damping)
        cda = jnp.asarray(CdA_kcu, dtype=float)
        if cda.shape != ():
            raise ValueError(f"KiteAero.CdA_kcu must be a scalar, got {cda.shape}")
        if not isinstance(cda, jax.core.Tracer) and not float(cda) >= 0.0:
            raise ValueError(f"KiteAero.CdA_kcu must be >= 0, got {float(cda)!r}")
        self.CdA_kcu = cda
        given = dict(C_L=C_L, C_D=C_D, C_z=C_z, m_x=m_x, m_y=m_y, m_z=m_z)
        for name in KITE_COEFFICIENTS:
            c = given[name]
            if c is None:
                c = PolynomialCoefficient(name, ())
            elif isinstance(c, Mapping):
                c = PolynomialCoefficient.from_terms(name, c)
            elif not isinstance(c, PolynomialCoefficient) or c.name != name:
                raise ValueError(
                    f"KiteAero.{name} must be a mapping of monomial names to weights, "
                    f"a PolynomialCoefficient named {name!r} or None"
                )
            setattr(self, name, c)

    def _coeffs(self) -> tuple[PolynomialCoefficient, ...]:
        return (self.C_L, self.C_D, self.C_z, self.m_x, self.m_y, self.m_z)

    def angles(self, v_D: Float[ArrayLike, "3"]) -> tuple[Scalar, Scalar]:
        """`(alpha_w, beta)`: angle of attack from the bridle normal, smooth sideslip."""
        v = jnp.asarray(v_D)
        return _safe_atan2(v[0], v[1]), smooth_sideslip(v)

    def _directions(self, v_D):
        v = jnp.asarray(v_D)
        speed = _safe_norm(v)
        u = v / jnp.where(speed > 0, speed, 1.0)
        n_xy = _safe_norm(u[:2])
        n_xy = jnp.where(n_xy > 0, n_xy, 1.0)
        lift = jnp.stack([-u[1], u[0], jnp.zeros_like(u[0])]) / n_xy
        return u, lift

    def _features(self, v_D, delta, delta_delta):
        alpha, beta = self.angles(v_D)
        coeffs = self._coeffs()
        max_exps = tuple(max(int(c.max_exponents()[j]) for c in coeffs) for j in range(4))
        tables = _power_tables((alpha, beta, delta, delta_delta), max_exps)
        return [c.features_from_tables(tables) for c in coeffs]

    def feature_matrix(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Float[Array, "6 weights"]:
        f = self._features(v_D, delta, delta_delta)
        u, lift = self._directions(v_D)
        sizes = [x.shape[0] for x in f]
        total = sum(sizes)
        offs = [sum(sizes[:k]) for k in range(6)]

        def row(parts):  # parts: {coefficient index: multiplier}
            r = jnp.zeros(total, dtype=jnp.result_type(u.dtype, float))
            for k, mult in parts.items():
                r = r.at[offs[k] : offs[k] + sizes[k]].set(mult * f[k])
            return r

        # F = -q S [C_x, C_y, C_z] = q S (C_L l - C_D u) - q S C_z e_z
        return jnp.stack([
            row({0: -lift[0], 1: u[0]}), row({0: -lift[1], 1: u[1]}),
            row({1: u[2], 2: 1.0}), row({3: 1.0}), row({4: 1.0}), row({5: 1.0}),
        ])  # fmt: skip

    def coefficients(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Vec6:
        f = self._features(v_D, delta, delta_delta)
        CL, CD, Cz, mx, my, mz = (x @ c.weights for x, c in zip(f, self._coeffs(),
                                                              strict=True))  # fmt: skip
        u, lift = self._directions(v_D)
        return jnp.stack([-CL * lift[0] + CD * u[0], -CL * lift[1] + CD * u[1],
                          Cz + CD * u[2], mx, my, mz])  # fmt: skip

    def extra_wrench(self, v_rel_O, omega, rho, delta, delta_delta) -> tuple[Vec3, Vec3]:
        """The wrench outside the coefficients: the rate damping
        `q S L m_damp w L / (2 |v_D|)` (a moment) and the control unit's drag
        `-0.5 rho CdA_kcu |v_O| v_O` at O (no moment about O).

        **Returns:** `(F, M_O)` in body axes (N, N m).
        """
        v_D = jnp.asarray(v_rel_O) + jnp.cross(jnp.asarray(omega), self.r_D)
        speed = _safe_norm(v_D)
        q = 0.5 * rho * speed**2
        w_hat = jnp.asarray(omega) * self.L / (2.0 * jnp.maximum(speed, 1e-3))
        M = q * self.S * self.L * self.rate_damping * w_hat
        v_O = jnp.asarray(v_rel_O)
        F = -0.5 * rho * self.CdA_kcu * _safe_norm(v_O) * v_O
        return F, M

    def weight_vector(self) -> Float[Array, " weights"]:
        return jnp.concatenate([c.weights for c in self._coeffs()])

    def weight_names(self) -> tuple[str, ...]:
        return tuple(n for c in self._coeffs() for n in c.weight_names())

    def parameter_refs(self, get, prefix: str = "") -> dict[str, ParamRef]:
        refs = coefficient_weight_refs(self, KITE_COEFFICIENTS, get, prefix)
        refs.update(self._geometry_refs(get, prefix))
        for k, n in enumerate(("m_p", "m_q", "m_r")):
            refs[prefix + n] = ParamRef(lambda s: get(s).rate_damping, (k,))
        refs[prefix + "kcu.CdA"] = ParamRef(lambda s: get(s).CdA_kcu)
        return refs
