"""Canopy aerodynamics: flow angles, polynomial coefficient models, force and moment.

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

Conventions (docs/model/aerodynamics.md). Body axes: `x` along the symmetry axis from
the canopy towards the koush (down in a steady descent), `y` in the glide plane, `z`
completing the right-handed frame. `v_D` is the velocity of the centre of pressure D
**relative to the air**, in body axes (in a steady descent the canopy moves along `+x`:
`v_D ~ (V, 0, 0)`). With `q = 0.5 rho |v_D|^2`, reference area `S` and length `L`:

    F   = -q S [C_x, C_y, C_z]                     (applied at D)
    M_O = r_D x F + q S L [m_x, m_y, m_z]          (about the koush O)

so a positive `C_x` is a drag along `-x` for the nominal descent. The centre of pressure
of a canopy lies on the canopy side of the koush: `r_D = (-l_D, 0, 0)` with `l_D > 0`
(this is the sign that reproduces the paper's `V_Dy = V_Oy - omega_z l_D`,
`V_Dz = V_Oz + omega_y l_D`).

Angles of the flow:

- total angle of attack `alpha1 = atan2(sqrt(v_y^2 + v_z^2), v_x)` in `[0, pi]`;
- the paper's sideslip `beta1 = atan(v_z / v_y)` as printed: it jumps by `pi` where
  `v_y` changes sign, so the paper's model assumes gliding flight with `v_y` of one sign
  ([`seed_beta_domain_ok`][] flags states that leave that domain);
- a smooth sideslip `asin(v_z / |v_D|)` and a signed glide-plane angle of attack
  `atan2(v_y, v_x)` for general use (both smooth at axial flow).

All are numerically safe: finite values and finite gradients at purely axial flow
`v_D = (V, 0, 0)` (the nominal descent) and at zero airspeed, by the double-`where`
trick. At axial flow `alpha1` is a cone (`|v_perp| / v_x`): its gradient there is the
symmetric subgradient 0, which is also what central finite differences give.

Coefficient models are linear in their weights (so a fit can start from an
equation-error linear least-squares solution): each coefficient is
`features(alpha, beta, delta, deltaDelta) @ weights`.

**Monomial naming.** A monomial `alpha^i beta^j delta^k deltaDelta^l` is named by the
nonzero exponents in the order `a`, `b`, `d`, `dd`: `a1d2` is `alpha delta^2`, `b2` is
`beta^2`, `a1dd1` is `alpha deltaDelta`, `const` is the constant term. A weight is named
after its coefficient: `C_x[a1d2]`, `m_z[const]`; the axisymmetric model's weights are
`C_T[const]`, `C_T[a2]`, `C_N[a1]`, `C_m[a1]`, ... The named parameters of a model
are its weight names plus `S`, `L`, `r_D[0]`, `r_D[1]`, `r_D[2]`, with an optional prefix
that a system with several canopies composes (`"brake.C_T[const]"`).
"""

import abc
import math
import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, ArrayLike, Bool, Float, Scalar, Vec3, Vec6
from .._params import ParamRef
from ._vec import components, cross3

__all__ = [
    "AbstractCanopyAero",
    "AbstractLinearCanopyAero",
    "AxisymmetricAero",
    "COEFFICIENT_NAMES",
    "glide_plane_angle_of_attack",
    "PolynomialAero",
    "PolynomialCoefficient",
    "monomial_name",
    "parse_monomial",
    "seed_angles",
    "seed_beta_domain_ok",
    "seed_main_canopy_aero",
    "smooth_sideslip",
    "total_angle_of_attack",
]

COEFFICIENT_NAMES = ("C_x", "C_y", "C_z", "m_x", "m_y", "m_z")

Exponents = tuple[int, int, int, int]


# ---------------------------------------------------------------------------- angles


def _safe_sqrt(x):
    # sqrt whose derivative stays finite at 0 (double-where): where x == 0 the value is
    # 0 and the gradient 0, the unused branch never sees x = 0.
    ok = x > 0.0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _safe_atan2(y, x):
    # atan2 with value 0 and zero gradient at (0, 0) instead of NaN gradients.
    ok = (x != 0.0) | (y != 0.0)
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def total_angle_of_attack(v_D: Float[ArrayLike, "3"]) -> Scalar:
    """Total angle of attack `alpha1 = atan2(sqrt(v_y^2 + v_z^2), v_x)` (rad, in
    `[0, pi]`): the angle between the canopy axis `x` and the relative flow.

    **Arguments:**

    - `v_D`: velocity of the centre of pressure relative to the air, body axes.

    **Returns:** `alpha1`; 0 with zero gradient at zero airspeed; at axial flow the
    gradient is the symmetric subgradient 0.
    """
    vx, vy, vz = components(v_D)
    r = _safe_sqrt(vy**2 + vz**2)
    return _safe_atan2(r, vx)


def seed_angles(v_D: Float[ArrayLike, "3"]) -> tuple[Scalar, Scalar]:
    """The paper's angles of attack and sideslip of the main canopy.

    `alpha1 = atan2(sqrt(v_y^2 + v_z^2), v_x)`, `beta1 = atan(v_z / v_y)` as printed
    (in `(-pi/2, pi/2)`; `+-pi/2` at `v_y = 0`). `beta1` is discontinuous where `v_y`
    changes sign and undefined at axial flow, where 0 (with zero gradient) is returned;
    see [`seed_beta_domain_ok`][].

    **Arguments:**

    - `v_D`: velocity of the centre of pressure relative to the air, body axes.

    **Returns:** `(alpha1, beta1)` in rad.
    """
    v = jnp.asarray(v_D)
    _, vy, vz = components(v)
    # atan(vz / vy) == atan2(s vz, s vy) with s = sign(vy): defined (+-pi/2) at vy = 0.
    s = jnp.where(vy < 0.0, -1.0, 1.0)
    beta1 = _safe_atan2(s * vz, s * vy)
    return total_angle_of_attack(v), beta1


def seed_beta_domain_ok(
    v_D: Float[ArrayLike, "3"], sign: float = 1.0, *, min_ratio: float = 0.0
) -> Bool[Array, ""]:
    """Whether `v_D` lies in the domain of the paper's printed sideslip `beta1`.

    The paper's model assumes gliding flight with `v_Dy` of one sign (`sign * v_Dy > 0`;
    `sign = +1` when the `y` axis points in the glide direction). Outside it `beta1`
    jumps by `pi` and the paper polynomial's `C_z` is discontinuous: use
    `beta="smooth"` for general flight.

    **Arguments:**

    - `v_D`: velocity of the centre of pressure relative to the air, body axes.
    - `sign`: the expected sign of `v_Dy`.
    - `min_ratio`: require `sign * v_Dy > min_ratio * |v_D|` (a margin, default 0).

    **Returns:** a boolean scalar.
    """
    v = jnp.asarray(v_D)
    return sign * v[1] > min_ratio * _safe_sqrt(jnp.dot(v, v))


def glide_plane_angle_of_attack(v_D: Float[ArrayLike, "3"]) -> Scalar:
    """Signed angle of attack in the glide plane, `atan2(v_y, v_x)` (rad, in
    `(-pi, pi]`): the angle of the flow's projection on the `x-y` plane from the axis.
    Smooth at axial flow (unlike `alpha1`) and odd in `v_y`; 0 with zero gradient at
    zero in-plane airspeed.

    **Arguments:**

    - `v_D`: velocity of the centre of pressure relative to the air, body axes.

    **Returns:** the angle.
    """
    vx, vy, _ = components(v_D)
    return _safe_atan2(vy, vx)


def smooth_sideslip(v_D: Float[ArrayLike, "3"]) -> Scalar:
    """Smooth sideslip `asin(v_z / |v_D|)` (rad, in `[-pi/2, pi/2]`): the angle of the
    flow out of the glide plane, smooth everywhere except at zero airspeed (0 there, with
    zero gradient) and at flow exactly along `+-z`.

    **Arguments:**

    - `v_D`: velocity of the centre of pressure relative to the air, body axes.

    **Returns:** the sideslip angle.
    """
    vx, vy, vz = components(v_D)
    # atan2(v_z, sqrt(v_x^2 + v_y^2)) == asin(v_z / |v|), with bounded derivatives.
    return _safe_atan2(vz, _safe_sqrt(vx**2 + vy**2))


# ---------------------------------------------------------------- monomial naming

_MONO_RE = re.compile(r"^(?:a(\d+))?(?:b(\d+))?(?:d(\d+))?(?:dd(\d+))?$")


def monomial_name(exponents: Sequence[int]) -> str:
    """Name of the monomial `alpha^i beta^j delta^k deltaDelta^l`.

    **Arguments:**

    - `exponents`: `(i, j, k, l)`, nonnegative integers.

    **Returns:** e.g. `"a1d2"` for `(1, 0, 2, 0)`, `"const"` for `(0, 0, 0, 0)`.
    """
    exps = _check_exponents(exponents)
    name = "".join(
        f"{p}{e}" for p, e in zip(("a", "b", "d", "dd"), exps, strict=True) if e
    )
    return name or "const"


def parse_monomial(name: str) -> Exponents:
    """Exponents `(i, j, k, l)` of a monomial name (the inverse of [`monomial_name`][]).

    **Arguments:**

    - `name`: e.g. `"a1d2"`, `"b2"`, `"a1dd1"`, `"const"`.

    **Returns:** the 4-tuple of exponents.

    **Raises:** `ValueError` for a malformed name.
    """
    if name == "const":
        return (0, 0, 0, 0)
    m = _MONO_RE.match(name)
    if not name or m is None or any(g is not None and int(g) == 0 for g in m.groups()):
        raise ValueError(
            f"bad monomial name {name!r}: expected 'const' or nonzero exponents in the "
            f"order a (alpha), b (beta), d (delta), dd (deltaDelta), e.g. 'a1d2', 'b2', "
            f"'a1dd1'"
        )
    return tuple(int(g) if g is not None else 0 for g in m.groups())  # type: ignore[return-value]


def _check_exponents(exponents) -> Exponents:
    exps = tuple(exponents)
    if len(exps) != 4 or not all(
        isinstance(e, int | np.integer) and not isinstance(e, bool) and e >= 0
        for e in exps
    ):
        raise ValueError(
            f"monomial exponents must be 4 nonnegative integers (alpha, beta, delta, "
            f"deltaDelta), got {exponents!r}"
        )
    return tuple(int(e) for e in exps)  # type: ignore[return-value]


def _positive_scalar(name, value):
    arr = jnp.asarray(value, dtype=float)
    if arr.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
    try:
        v = float(arr)
    except Exception:  # traced
        return arr
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    return arr


def _vec3(name, value):
    arr = jnp.asarray(value, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    try:
        a = np.asarray(arr)
    except Exception:  # traced
        return arr
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()!r}")
    return arr


def _weights(name, values, k):
    arr = jnp.asarray(values, dtype=float)
    if arr.shape != (k,):
        raise ValueError(f"{name}: expected {k} weights, got shape {arr.shape}")
    try:
        a = np.asarray(arr)
    except Exception:  # traced
        return arr
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"{name}: weight {bad[0]} is {float(a[bad[0]])!r}")
    return arr


# ------------------------------------------------------------ polynomial coefficient


def _power_tables(xs, max_exps):
    """`[x^0, x^1, ..., x^n]` for each variable (integer powers, exact; x^0 = 1 with
    zero gradient, so x = 0 is safe)."""
    tables = []
    for x, n in zip(xs, max_exps, strict=True):
        x = jnp.asarray(x, dtype=jnp.result_type(x, float))
        pows = [jnp.ones_like(x)]
        for _ in range(n):
            pows.append(pows[-1] * x)
        tables.append(jnp.stack(pows))
    return tables


class PolynomialCoefficient(eqx.Module):
    """One aerodynamic coefficient as a linear combination of monomials,
    `sum_m w_m alpha^i_m beta^j_m delta^k_m deltaDelta^l_m`.

    **Arguments:**

    - `name`: the coefficient's name (`"C_x"`, ..., `"m_z"`, or any identifier).
    - `exponents`: one `(i, j, k, l)` per term (static; no duplicates).
    - `weights`: one weight per term (default zeros): an array leaf.

    See also [`PolynomialCoefficient.from_terms`][] to build it from `{"a1d2": w}`.
    """

    name: str = eqx.field(static=True)
    exponents: tuple[Exponents, ...] = eqx.field(static=True)
    weights: Float[Array, " terms"]

    def __init__(
        self,
        name: str,
        exponents: Sequence[Sequence[int]],
        weights: ArrayLike | None = None,
    ):
        exps = tuple(_check_exponents(e) for e in exponents)
        seen = set()
        for e in exps:
            if e in seen:
                raise ValueError(f"{name}: monomial {monomial_name(e)!r} appears twice")
            seen.add(e)
        self.name = str(name)
        self.exponents = exps
        if weights is None:
            weights = np.zeros(len(exps))
        self.weights = _weights(self.name, weights, len(exps))

    @classmethod
    def from_terms(cls, name: str, terms: Mapping[str, float]) -> "PolynomialCoefficient":
        """Build from a mapping monomial name -> weight (`{"const": 0.8, "a2": -0.4}`).

        **Arguments:**

        - `name`: the coefficient's name.
        - `terms`: monomial names (see [`parse_monomial`][]) and their weights
          (numbers, or scalar arrays, traced ones included).

        **Returns:** the [`PolynomialCoefficient`][] (terms in the given order).
        """
        exps = [parse_monomial(k) for k in terms]
        values = list(terms.values())
        if any(isinstance(v, jax.core.Tracer) for v in values):
            # traced weights (a constructor under jit / vmap): kept as arrays, checked
            # for shape by the constructor
            weights = jnp.stack([jnp.asarray(v, dtype=float) for v in values])
        else:
            weights = np.asarray([float(v) for v in values], dtype=float)
        return cls(name, exps, weights)

    def features(
        self, alpha: ArrayLike, beta: ArrayLike, delta: ArrayLike, delta_delta: ArrayLike
    ) -> Float[Array, " terms"]:
        """Values of the monomials, so that the coefficient is `features @ weights`.

        **Arguments:**

        - `alpha`, `beta`: flow angles (rad); `delta`, `delta_delta`: controls.

        **Returns:** one value per term (shape `(terms,)`).
        """
        tables = _power_tables((alpha, beta, delta, delta_delta), self.max_exponents())
        return self.features_from_tables(tables)

    def max_exponents(self) -> Exponents:
        """Highest power of each of `(alpha, beta, delta, deltaDelta)` used."""
        if not self.exponents:
            return (0, 0, 0, 0)
        return tuple(int(m) for m in np.max(np.asarray(self.exponents), axis=0))  # type: ignore[return-value]

    def features_from_tables(self, tables) -> Float[Array, " terms"]:
        """Monomial values from precomputed power tables `[x^0, x^1, ...]` of each
        variable (shared between coefficients by [`PolynomialAero`][])."""
        dtype = jnp.result_type(tables[0], self.weights)
        if not self.exponents:
            return jnp.zeros((0,), dtype=dtype)
        e = np.asarray(self.exponents)
        # Static gathers from the power tables: a small graph whatever the number of
        # terms (measured faster at run time on XLA:CPU than one-hot products).
        out = tables[0][e[:, 0]]
        for v in range(1, 4):
            if np.any(e[:, v]):
                out = out * tables[v][e[:, v]]
        return out.astype(dtype)

    def __call__(
        self, alpha: ArrayLike, beta: ArrayLike, delta: ArrayLike, delta_delta: ArrayLike
    ) -> Scalar:
        """The coefficient `features(...) @ weights`."""
        return self.features(alpha, beta, delta, delta_delta) @ self.weights

    def weight_names(self) -> tuple[str, ...]:
        """`"<name>[<monomial>]"` for each term, e.g. `"C_x[a1d2]"`."""
        return tuple(f"{self.name}[{monomial_name(e)}]" for e in self.exponents)


# ---------------------------------------------------------------- model interfaces


class AbstractCanopyAero(eqx.Module):
    """Base of canopy aerodynamic models.

    Subclasses provide the fields `S` (reference area, m^2), `L` (reference length for
    the moments, m; by default the nominal diameter `sqrt(4 S / pi)`) and `r_D` (centre
    of pressure in body axes, m), and the dimensionless body-axis coefficients.
    """

    S: eqx.AbstractVar[Scalar]
    L: eqx.AbstractVar[Scalar]
    r_D: eqx.AbstractVar[Vec3]

    @abc.abstractmethod
    def coefficients(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Vec6:
        """`[C_x, C_y, C_z, m_x, m_y, m_z]` (body axes) for the relative velocity `v_D`
        of the centre of pressure and the controls."""

    @abc.abstractmethod
    def parameter_refs(
        self, get: Callable[[Any], "AbstractCanopyAero"], prefix: str = ""
    ) -> dict[str, ParamRef]:
        """Named scalar parameters (weights, `S`, `L`, `r_D[k]`), each name prefixed.

        **Arguments:**

        - `get`: function `system -> this aero model`.
        - `prefix`: prepended to every name (default none; a system with several
          canopies composes e.g. `"brake."`).
        """

    @abc.abstractmethod
    def extra_wrench(
        self,
        v_rel_O: Float[ArrayLike, "3"],
        omega: Float[ArrayLike, "3"],
        rho: ArrayLike,
        delta: ArrayLike,
        delta_delta: ArrayLike,
    ) -> tuple[Vec3, Vec3]:
        """The part of the wrench outside the coefficient model (rate damping, the drag
        of a body at O, ...): `(F, M_O)` added to [`coefficient_wrench`][]; zeros for a
        pure coefficient model. Not part of a linear model's `feature_matrix`: an
        equation-error start on the vector field (`equation_error_start`) subtracts it
        as a known contribution, or fits its parameters where they enter linearly.

        **Arguments:** as for [`wrench`][].

        **Returns:** `(F, M_O)`, each of shape `(3,)` (N, N m).
        """

    def coefficient_wrench(
        self,
        v_rel_O: Float[ArrayLike, "3"],
        omega: Float[ArrayLike, "3"],
        rho: ArrayLike,
        delta: ArrayLike,
        delta_delta: ArrayLike,
    ) -> tuple[Vec3, Vec3]:
        """The wrench of the coefficients alone, about the koush O, in body axes.

        `v_D = v_rel_O + omega x r_D`, `q = 0.5 rho |v_D|^2`,
        `F = -q S [C_x, C_y, C_z]`, `M_O = r_D x F + q S L [m_x, m_y, m_z]`.

        **Arguments:** as for [`wrench`][].

        **Returns:** `(F, M_O)`, each of shape `(3,)` (N, N m).
        """
        v_D = jnp.asarray(v_rel_O) + cross3(omega, self.r_D)
        q = 0.5 * rho * jnp.dot(v_D, v_D)
        C = self.coefficients(v_D, delta, delta_delta)
        C_F, C_M = jnp.split(C, 2)
        F = -q * self.S * C_F
        M = cross3(self.r_D, F) + q * self.S * self.L * C_M
        return F, M

    def wrench(
        self,
        v_rel_O: Float[ArrayLike, "3"],
        omega: Float[ArrayLike, "3"],
        rho: ArrayLike,
        delta: ArrayLike,
        delta_delta: ArrayLike,
    ) -> tuple[Vec3, Vec3]:
        """Aerodynamic force and moment about the koush O, in body axes:
        [`coefficient_wrench`][] plus [`extra_wrench`][].

        **Arguments:**

        - `v_rel_O`: velocity of O relative to the air, body axes (m/s).
        - `omega`: angular velocity, body axes (rad/s).
        - `rho`: air density (kg/m^3).
        - `delta`, `delta_delta`: controls.

        **Returns:** `(F, M_O)`, each of shape `(3,)` (N, N m).
        """
        F, M = self.coefficient_wrench(v_rel_O, omega, rho, delta, delta_delta)
        F_x, M_x = self.extra_wrench(v_rel_O, omega, rho, delta, delta_delta)
        return F + F_x, M + M_x

    def _geometry_refs(self, get, prefix) -> dict[str, ParamRef]:
        refs = {
            prefix + "S": ParamRef(lambda s: get(s).S, positive=True),
            prefix + "L": ParamRef(lambda s: get(s).L, positive=True),
        }
        for k in range(3):
            refs[f"{prefix}r_D[{k}]"] = ParamRef(lambda s: get(s).r_D, (k,))
        return refs


class AbstractLinearCanopyAero(AbstractCanopyAero):
    """An aerodynamic model whose six coefficients are linear in its weights:
    `coefficients = feature_matrix(v_D, delta, deltaDelta) @ weight_vector()`. This is
    what an equation-error (linear least-squares) start of a fit needs. The wrench
    outside the coefficients ([`AbstractCanopyAero.extra_wrench`][]) is not part of
    it."""

    @abc.abstractmethod
    def feature_matrix(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Float[Array, "6 weights"]:
        """Matrix `Phi` (6 x number of weights) with coefficients `= Phi @ weights`."""

    @abc.abstractmethod
    def weight_vector(self) -> Float[Array, " weights"]:
        """All weights, concatenated in the order of [`weight_names`][]."""

    @abc.abstractmethod
    def weight_names(self) -> tuple[str, ...]:
        """Names of the weights (without prefix), e.g. `"C_x[a1d2]"`."""


def _no_extra_wrench(v_rel_O, omega) -> tuple[Vec3, Vec3]:
    """`extra_wrench` of a pure coefficient model: zeros (of the inputs' dtype)."""
    z = jnp.zeros(
        (3,), dtype=jnp.result_type(jnp.asarray(v_rel_O), jnp.asarray(omega), float)
    )
    return z, z


def _nominal_diameter(S):
    return jnp.sqrt(4.0 * jnp.asarray(S) / jnp.pi)


# ------------------------------------------------------------------ PolynomialAero


class PolynomialAero(AbstractLinearCanopyAero):
    """General monomial model: each of `C_x, C_y, C_z, m_x, m_y, m_z` is a
    [`PolynomialCoefficient`][] in `(alpha, beta, delta, deltaDelta)`.

    **Arguments:**

    - `S`: reference area (m^2), > 0.
    - `C_x`, `C_y`, `C_z`, `m_x`, `m_y`, `m_z`: each a [`PolynomialCoefficient`][]
      (its `name` must match), a mapping of monomial names to weights
      (`{"const": 0.8, "a2": -0.3}`), or `None` (no terms: the coefficient is 0).
    - `L`: reference length of the moments (m); default the nominal diameter
      `sqrt(4 S / pi)`.
    - `r_D`: centre of pressure in body axes (m), default the origin.
    - `beta`: `"smooth"` (default; `asin(v_z / |v_D|)`) or `"seed"` (the printed
      `atan(v_z / v_y)`, valid for `v_y` of one sign, see [`seed_beta_domain_ok`][]).
    - `alpha`: `"total"` (default; the paper's `alpha1`, in `[0, pi]`, a cone at axial
      flow) or `"plane"` (the signed angle of attack in the glide plane,
      [`glide_plane_angle_of_attack`][] `= atan2(v_y, v_x)`). With `alpha="plane"` and
      `beta="smooth"` every coefficient is a smooth function of `v_D` at axial flow too
      (the choice for models that are trimmed or linearised about a vertical descent).

    With `beta` odd under the mirror `v_z -> -v_z` and `alpha` even, a model is
    symmetric about the glide plane when `C_x, C_y, m_z` contain only even total powers
    of `(beta, deltaDelta)` and `C_z, m_x, m_y` only odd ones.
    """

    S: Scalar
    L: Scalar
    r_D: Vec3
    C_x: PolynomialCoefficient
    C_y: PolynomialCoefficient
    C_z: PolynomialCoefficient
    m_x: PolynomialCoefficient
    m_y: PolynomialCoefficient
    m_z: PolynomialCoefficient
    beta: Literal["seed", "smooth"] = eqx.field(static=True)
    alpha: Literal["total", "plane"] = eqx.field(static=True)

    def __init__(
        self,
        S: ArrayLike,
        C_x: PolynomialCoefficient | Mapping[str, float] | None = None,
        C_y: PolynomialCoefficient | Mapping[str, float] | None = None,
        C_z: PolynomialCoefficient | Mapping[str, float] | None = None,
        m_x: PolynomialCoefficient | Mapping[str, float] | None = None,
        m_y: PolynomialCoefficient | Mapping[str, float] | None = None,
        m_z: PolynomialCoefficient | Mapping[str, float] | None = None,
        *,
        L: ArrayLike | None = None,
        r_D: ArrayLike = (0.0, 0.0, 0.0),
        beta: Literal["seed", "smooth"] = "smooth",
        alpha: Literal["total", "plane"] = "total",
    ):
        if beta not in ("seed", "smooth"):
            raise ValueError(
                f"PolynomialAero.beta must be 'seed' or 'smooth', got {beta!r}"
            )
        if alpha not in ("total", "plane"):
            raise ValueError(
                f"PolynomialAero.alpha must be 'total' or 'plane', got {alpha!r}"
            )
        self.S = _positive_scalar("PolynomialAero.S", S)
        self.L = _positive_scalar(
            "PolynomialAero.L", _nominal_diameter(self.S) if L is None else L
        )
        self.r_D = _vec3("PolynomialAero.r_D", r_D)
        coeffs = {}
        for name, c in zip(
            COEFFICIENT_NAMES, (C_x, C_y, C_z, m_x, m_y, m_z), strict=True
        ):
            if c is None:
                c = PolynomialCoefficient(name, ())
            elif isinstance(c, Mapping):
                c = PolynomialCoefficient.from_terms(name, c)
            elif not isinstance(c, PolynomialCoefficient):
                raise ValueError(
                    f"PolynomialAero.{name} must be a PolynomialCoefficient, a mapping "
                    f"of monomial names to weights or None, got {type(c).__name__}"
                )
            if c.name != name:
                raise ValueError(
                    f"PolynomialAero.{name} was given a coefficient named {c.name!r}"
                )
            coeffs[name] = c
        self.C_x = coeffs["C_x"]
        self.C_y = coeffs["C_y"]
        self.C_z = coeffs["C_z"]
        self.m_x = coeffs["m_x"]
        self.m_y = coeffs["m_y"]
        self.m_z = coeffs["m_z"]
        self.beta = beta
        self.alpha = alpha

    def _coeffs(self) -> tuple[PolynomialCoefficient, ...]:
        return (self.C_x, self.C_y, self.C_z, self.m_x, self.m_y, self.m_z)

    def angles(self, v_D: Float[ArrayLike, "3"]) -> tuple[Scalar, Scalar]:
        """`(alpha, beta)` used by this model (per its `alpha` and `beta` options)."""
        if self.alpha == "plane":
            alpha = glide_plane_angle_of_attack(v_D)
        else:
            alpha = total_angle_of_attack(v_D)
        beta = seed_angles(v_D)[1] if self.beta == "seed" else smooth_sideslip(v_D)
        return alpha, beta

    def features(
        self, alpha: ArrayLike, beta: ArrayLike, delta: ArrayLike, delta_delta: ArrayLike
    ) -> tuple[Float[Array, " terms"], ...]:
        """Monomial values of each of the six coefficients (a 6-tuple of vectors),
        such that coefficient `c` is `features[c] @ weights[c]`."""
        coeffs = self._coeffs()
        max_exps = tuple(
            int(m) for m in np.max([c.max_exponents() for c in coeffs], axis=0)
        )
        tables = _power_tables((alpha, beta, delta, delta_delta), max_exps)
        return tuple(c.features_from_tables(tables) for c in coeffs)

    def _blocks(self) -> list[tuple[int, int]]:
        # Static (offset, size) of each coefficient's weights in weight_vector().
        out, offset = [], 0
        for c in self._coeffs():
            out.append((offset, len(c.exponents)))
            offset += len(c.exponents)
        return out

    def feature_matrix(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Float[Array, "6 weights"]:
        alpha, beta = self.angles(v_D)
        feats = self.features(alpha, beta, delta, delta_delta)
        total = sum(f.shape[0] for f in feats)
        rows = []
        for f, (offset, n) in zip(feats, self._blocks(), strict=True):
            rows.append(
                jnp.concatenate(
                    [
                        jnp.zeros((offset,), dtype=f.dtype),
                        f,
                        jnp.zeros((total - offset - n,), dtype=f.dtype),
                    ]
                )
            )
        return jnp.stack(rows)

    def coefficients(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Vec6:
        alpha, beta = self.angles(v_D)
        feats = self.features(alpha, beta, delta, delta_delta)
        # One short dot product per coefficient (no scatter: faster on XLA:CPU).
        return jnp.stack(
            [f @ c.weights for f, c in zip(feats, self._coeffs(), strict=True)]
        )

    def extra_wrench(self, v_rel_O, omega, rho, delta, delta_delta):
        return _no_extra_wrench(v_rel_O, omega)

    def weight_vector(self) -> Float[Array, " weights"]:
        return jnp.concatenate([c.weights for c in self._coeffs()])

    def weight_names(self) -> tuple[str, ...]:
        return tuple(n for c in self._coeffs() for n in c.weight_names())

    def parameter_refs(self, get, prefix: str = "") -> dict[str, ParamRef]:
        refs = coefficient_weight_refs(self, COEFFICIENT_NAMES, get, prefix)
        refs.update(self._geometry_refs(get, prefix))
        return refs


def coefficient_weight_refs(
    model, cnames: tuple[str, ...], get, prefix: str
) -> dict[str, ParamRef]:
    """One [`ParamRef`][] per weight of the `PolynomialCoefficient` fields `cnames` of
    `model` (reached from a system by `get`), named `prefix + weight name`."""
    refs = {}
    for cname in cnames:
        for i, wname in enumerate(getattr(model, cname).weight_names()):
            refs[prefix + wname] = ParamRef(
                lambda s, cname=cname: getattr(get(s), cname).weights, (i,)
            )
    return refs


def seed_main_canopy_aero(
    S: ArrayLike,
    *,
    L: ArrayLike | None = None,
    l_D: ArrayLike = 0.0,
    C_x: ArrayLike | None = None,
    C_x4: ArrayLike = 0.0,
    C_y: ArrayLike | None = None,
    C_z0: ArrayLike = 0.0,
    C_z1: ArrayLike = 0.0,
    m_x: Mapping[str, float] | None = None,
    m_y: Mapping[str, float] | None = None,
    m_z: Mapping[str, float] | None = None,
    beta: Literal["seed", "smooth"] = "seed",
) -> PolynomialAero:
    """The paper's polynomial structure for the main (steerable) canopy
    (docs/model/aerodynamics.md).

    - `C_x = sum_{i,k=0..3} C_x[i, k] alpha1^i delta^k + C_x4 beta1^2`; the paper's
      `C_x0, C_x1, ..., C_x01, C_x11, ..., C_x33` are `C_x[i, k]` with the paper's
      index pair `ik` (first alpha power, then delta power; `C_x1` is `[1, 0]`).
      Weight names `C_x[const]`, `C_x[a1]`, ..., `C_x[a3d3]`, `C_x[b2]`.
    - `C_y = sum_{i,k=0..4} C_y[i, k] alpha1^i delta^k` (the same index convention).
    - `C_z = (C_z0 + C_z1 alpha1)(beta1 + deltaDelta)`, expanded to the monomials
      `b1, dd1, a1b1, a1dd1` with weights `C_z0, C_z0, C_z1, C_z1`. The expansion makes
      the four weights independent parameters (a strict generalisation: the paper's model
      is the case of equal pairs); fix them or free them as the data allow.
    - moments: user-chosen terms as mappings monomial name -> weight. Default
      structures (zero weights, ready to be fitted): `m_x`, `m_y`: `{b1, dd1}` (odd in
      the out-of-plane quantities, as the glide-plane symmetry requires), `m_z`:
      `{a1, d1}`.

    The centre of pressure is on the axis at `l_D` from the koush, on the canopy side:
    `r_D = (-l_D, 0, 0)`.

    Domain: the paper's structure describes gliding flight (`alpha1 > 0`, `v_Dy > 0`).
    At purely axial flow the odd powers of `alpha1 = |v_perp| / v_x` make the
    coefficients non-differentiable (a cone; the returned gradient is the symmetric
    subgradient 0) and the printed `beta1` is undefined, so a linearisation of this
    preset about a purely axial state is not meaningful: trim it in gliding flight, or
    use [`AxisymmetricAero`][], which is smooth at axial flow.

    **Arguments:**

    - `S`: reference area (m^2).
    - `L`: moment reference length (m), default nominal diameter `sqrt(4 S / pi)`.
    - `l_D`: distance koush -> centre of pressure (m), >= 0.
    - `C_x`: (4, 4) array `[alpha power, delta power]` (default zeros).
    - `C_x4`: weight of `beta1^2` in `C_x`.
    - `C_y`: (5, 5) array `[alpha power, delta power]` (default zeros).
    - `C_z0`, `C_z1`: the paper's side-force weights.
    - `m_x`, `m_y`, `m_z`: moment terms (see above).
    - `beta`: `"seed"` (default: the printed `atan(v_z / v_y)`, for gliding flight with
      `v_y > 0`) or `"smooth"`.

    **Returns:** a [`PolynomialAero`][].
    """
    C_x_np = np.zeros((4, 4)) if C_x is None else np.asarray(C_x, dtype=float)
    C_y_np = np.zeros((5, 5)) if C_y is None else np.asarray(C_y, dtype=float)
    if C_x_np.shape != (4, 4):
        raise ValueError(f"seed_main_canopy_aero: C_x must be (4, 4), got {C_x_np.shape}")
    if C_y_np.shape != (5, 5):
        raise ValueError(f"seed_main_canopy_aero: C_y must be (5, 5), got {C_y_np.shape}")
    try:
        l_D_val = float(l_D)
    except Exception:
        l_D_val = 0.0
    if not (math.isfinite(l_D_val) and l_D_val >= 0.0):
        raise ValueError(f"seed_main_canopy_aero: l_D must be >= 0, got {l_D_val!r}")
    cx_exps = [(i, 0, k, 0) for k in range(4) for i in range(4)] + [(0, 2, 0, 0)]
    cx_w = [C_x_np[i, k] for k in range(4) for i in range(4)] + [float(C_x4)]
    cy_exps = [(i, 0, k, 0) for k in range(5) for i in range(5)]
    cy_w = [C_y_np[i, k] for k in range(5) for i in range(5)]
    cz = PolynomialCoefficient(
        "C_z",
        [(0, 1, 0, 0), (0, 0, 0, 1), (1, 1, 0, 0), (1, 0, 0, 1)],
        np.asarray([C_z0, C_z0, C_z1, C_z1], dtype=float),
    )
    r_D = jnp.stack([-jnp.asarray(l_D, dtype=float), jnp.array(0.0), jnp.array(0.0)])
    return PolynomialAero(
        S,
        PolynomialCoefficient("C_x", cx_exps, np.asarray(cx_w)),
        PolynomialCoefficient("C_y", cy_exps, np.asarray(cy_w)),
        cz,
        {"b1": 0.0, "dd1": 0.0} if m_x is None else m_x,
        {"b1": 0.0, "dd1": 0.0} if m_y is None else m_y,
        {"a1": 0.0, "d1": 0.0} if m_z is None else m_z,
        L=L,
        r_D=r_D,
        beta=beta,
    )


# --------------------------------------------------------------- AxisymmetricAero


def _alpha_over_r(vx, u):
    """`alpha1 / r` with `r = sqrt(u)`, `u = v_y^2 + v_z^2`, smooth at `r = 0`.

    For `v_x > 0` and `u << v_x^2` the series `atan(r / v_x) / r = (1 - w/3 + w^2/5 -
    w^3/7) / v_x`, `w = u / v_x^2` (truncation error below `w^4 / 9 = 1e-32` where it is
    used) gives exact values and gradients at axial flow. For rearward axial flow
    (`v_x <= 0`, `r -> 0`) the normal direction is undefined: the value stays finite.
    """
    small = (u <= 1e-8 * vx**2) & (vx > 0.0)
    vx_s = jnp.where(small, vx, 1.0)
    w = jnp.where(small, u / vx_s**2, 0.0)
    series = (1.0 - w / 3.0 + w**2 / 5.0 - w**3 / 7.0) / vx_s
    tiny = jnp.sqrt(jnp.finfo(jnp.result_type(u)).tiny)
    r = jnp.maximum(_safe_sqrt(jnp.where(small, 1.0, u)), tiny)
    direct = jnp.arctan2(r, jnp.where(small, 1.0, vx)) / r
    return jnp.where(small, series, direct)


class AxisymmetricAero(AbstractLinearCanopyAero):
    """Axisymmetric canopy (round canopies, the paper's braking parachute).

    With `alpha = alpha1` the total angle of attack and `e = (0, v_y, v_z) / r` the unit
    cross-flow direction (`r = sqrt(v_y^2 + v_z^2)`):

    - tangential force coefficient `C_T(alpha) = sum_k C_T[k] alpha^k` (k = 0..), along
      the axis: `C_x = C_T` (positive = drag along `-x` in a descent, `F = -q S C`);
    - normal force coefficient `C_N(alpha) = sum_k C_N[k] alpha^k` (k = 1..), in the
      plane of the axis and the flow: `(C_y, C_z) = C_N (e_y, e_z)`; positive `C_N`
      pushes against the cross-flow component of the canopy's air-relative velocity;
    - pitching moment `C_m(alpha) = sum_k C_m[k] alpha^k` (k = 1..) about the normal
      `n = x x e = (0, -e_z, e_y)` of that plane: `(m_x, m_y, m_z) = C_m n`; positive
      `C_m` turns the axis towards the relative flow (reduces alpha).

    These are the paper's `C_x3, C_y3, C_z3` (and `m_y3, m_z3`). `C_N` and `C_m` have no
    constant term (the normal direction is undefined at zero incidence); each term is
    evaluated as `alpha^(k-1) (alpha / r) (v_y, v_z)`, smooth at axial flow, so values
    and gradients are exact there. The model is invariant under rotations about the
    axis.

    **Arguments:**

    - `S`: reference area (m^2), > 0.
    - `C_T`: weights of `alpha^0, alpha^1, ...` (at least one).
    - `C_N`: weights of `alpha^1, alpha^2, ...` (may be empty).
    - `C_m`: weights of `alpha^1, alpha^2, ...` (may be empty).
    - `L`: moment reference length (m), default nominal diameter `sqrt(4 S / pi)`.
    - `r_D`: centre of pressure in body axes (m), default origin; on the axis,
      `(-l_D, 0, 0)`, keeps the model axisymmetric.
    """

    S: Scalar
    L: Scalar
    r_D: Vec3
    C_T: Float[Array, " nT"]
    C_N: Float[Array, " nN"]
    C_m: Float[Array, " nm"]

    def __init__(
        self,
        S: ArrayLike,
        C_T: ArrayLike,
        C_N: ArrayLike = (),
        C_m: ArrayLike = (),
        *,
        L: ArrayLike | None = None,
        r_D: ArrayLike = (0.0, 0.0, 0.0),
    ):
        self.S = _positive_scalar("AxisymmetricAero.S", S)
        self.L = _positive_scalar(
            "AxisymmetricAero.L", _nominal_diameter(self.S) if L is None else L
        )
        self.r_D = _vec3("AxisymmetricAero.r_D", r_D)
        arrays = {}
        for name, v in (("C_T", C_T), ("C_N", C_N), ("C_m", C_m)):
            arr = jnp.atleast_1d(jnp.asarray(v, dtype=float))
            if arr.ndim != 1:
                raise ValueError(f"AxisymmetricAero.{name} must be 1-D, got {arr.shape}")
            arrays[name] = _weights(f"AxisymmetricAero.{name}", arr, arr.shape[0])
        if arrays["C_T"].shape[0] < 1:
            raise ValueError("AxisymmetricAero.C_T needs at least the constant term")
        self.C_T = arrays["C_T"]
        self.C_N = arrays["C_N"]
        self.C_m = arrays["C_m"]

    @classmethod
    def plain_drag(
        cls,
        S: ArrayLike,
        C_D: ArrayLike,
        *,
        L: ArrayLike | None = None,
        r_D: ArrayLike = (0.0, 0.0, 0.0),
    ) -> "AxisymmetricAero":
        """A drag-only canopy: `C_T = C_D` constant, no normal force or moment, so
        `F = -q S C_D e_x` (along the axis, not the flow: for a body that stays aligned
        with the flow this is plain drag).

        **Arguments:**

        - `S`: reference area (m^2); `C_D`: drag coefficient.
        - `L`, `r_D`: as for the constructor.
        """
        return cls(S, jnp.atleast_1d(jnp.asarray(C_D, dtype=float)), (), (), L=L, r_D=r_D)

    def feature_matrix(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Float[Array, "6 weights"]:
        v = jnp.asarray(v_D)
        vx, vy, vz = v[0], v[1], v[2]
        u = vy**2 + vz**2
        alpha = total_angle_of_attack(v)
        g = _alpha_over_r(vx, u)
        nT, nN, nm = self.C_T.shape[0], self.C_N.shape[0], self.C_m.shape[0]
        zero = jnp.zeros_like(alpha)
        cols = []
        for k in range(nT):
            cols.append(jnp.stack([alpha**k, zero, zero, zero, zero, zero]))
        for k in range(1, nN + 1):
            a = alpha ** (k - 1) * g
            cols.append(jnp.stack([zero, a * vy, a * vz, zero, zero, zero]))
        for k in range(1, nm + 1):
            a = alpha ** (k - 1) * g
            cols.append(jnp.stack([zero, zero, zero, zero, -a * vz, a * vy]))
        return jnp.stack(cols, axis=1)

    def coefficients(
        self, v_D: Float[ArrayLike, "3"], delta: ArrayLike, delta_delta: ArrayLike
    ) -> Vec6:
        return self.feature_matrix(v_D, delta, delta_delta) @ self.weight_vector()

    def extra_wrench(self, v_rel_O, omega, rho, delta, delta_delta):
        return _no_extra_wrench(v_rel_O, omega)

    def weight_vector(self) -> Float[Array, " weights"]:
        return jnp.concatenate([self.C_T, self.C_N, self.C_m])

    def weight_names(self) -> tuple[str, ...]:
        def mono(k):
            return "const" if k == 0 else f"a{k}"

        return (
            tuple(f"C_T[{mono(k)}]" for k in range(self.C_T.shape[0]))
            + tuple(f"C_N[{mono(k)}]" for k in range(1, self.C_N.shape[0] + 1))
            + tuple(f"C_m[{mono(k)}]" for k in range(1, self.C_m.shape[0] + 1))
        )

    def parameter_refs(self, get, prefix: str = "") -> dict[str, ParamRef]:
        refs = {}
        names = self.weight_names()
        i = 0
        for field, n in (
            ("C_T", self.C_T.shape[0]),
            ("C_N", self.C_N.shape[0]),
            ("C_m", self.C_m.shape[0]),
        ):
            for k in range(n):
                refs[prefix + names[i]] = ParamRef(
                    lambda s, field=field: getattr(get(s), field), (k,)
                )
                i += 1
        refs.update(self._geometry_refs(get, prefix))
        return refs
