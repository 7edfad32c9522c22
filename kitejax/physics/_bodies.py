"""Rigid bodies in a fluid: mass properties, apparent mass and Kirchhoff's equations.

"The paper" below is *Mathematical Model of Spatial Motion of the Controlled
Parachute-Tether System of the Wind Kite Type* (docs/references.md).

Conventions (docs/model/frames.md, docs/model/kirchhoff.md):

- Body axes with origin at the koush O; generalised velocity `nu = [v; w]` with `v` the
  velocity of O and `w` the angular velocity, both in body axes.
- Inertia about O: `J_xx, J_yy, J_zz` are the moments of inertia and
  `J_xy, J_xz, J_yz` the *products* of inertia (`J_xy = integral of x y dm`), as in the
  paper's equations, so that the inertia tensor is
  `J_O = [[J_xx, -J_xy, -J_xz], [-J_xy, J_yy, -J_yz], [-J_xz, -J_yz, J_zz]]`.
- Rigid mass matrix about O: `M_RB = [[m I, -m S(r_c)], [m S(r_c), J_O]]`.
- Apparent (added) mass `Lambda` is a symmetric 6x6 matrix about O stored as its 21
  upper-triangle entries `lambda_ij` (1-based, `i <= j`); `Lambda[j, i] = Lambda[i, j]`.
  Its entries enter the matrix with their own sign (the paper's `J_xy - lambda_45`
  combination is `M[3, 4] = -J_xy + lambda_45`).

Kirchhoff's equations in the relative-wind form (docs/model/kirchhoff.md):

`M_RB nu' + C(M_RB nu, nu) + Lambda (nu' - [w_b'; 0]) + C(Lambda nu_r, nu_r) = tau`

with `C(p, [v; w]) = [w x p_l; w x p_a + v x p_l]`, `nu_r = [v - w_b; w]`, `w_b` the
body-axis wind at O and `w_b'` its rate as seen from the body. Spatial gradients of the
flow other than the vertical wind gradient carried by `w_b'` are neglected (the canopy
is treated as immersed in a flow that is uniform over its size). The system
`(M_RB + Lambda) nu' = rhs` is solved by a Cholesky factorisation (the total matrix is
symmetric positive definite for any physical body; a non-SPD matrix from a fit produces
NaNs, which `simulate` reports as a failed solve rather than a silent wrong answer).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._custom_types import Vec3, Vec6
from .._params import ParamRef
from ._frames import skew
from ._vec import cross3

__all__ = [
    "LAMBDA_NAMES",
    "ApparentMass",
    "MassProperties",
    "check_spd",
    "inertia_tensor",
    "kirchhoff_accelerations",
    "kirchhoff_coriolis",
    "kirchhoff_rhs",
    "rigid_mass_matrix",
]

# Upper-triangle index pairs (0-based) in row-major order and their names.
_UPPER: tuple[tuple[int, int], ...] = tuple((i, j) for i in range(6) for j in range(i, 6))
LAMBDA_NAMES: tuple[str, ...] = tuple(f"lambda_{i + 1}{j + 1}" for i, j in _UPPER)
_LAMBDA_INDEX = {n: k for k, n in enumerate(LAMBDA_NAMES)}
INERTIA_NAMES: tuple[str, ...] = ("J_xx", "J_yy", "J_zz", "J_xy", "J_xz", "J_yz")

# Nonzero entries of the presets (docs/model/kirchhoff.md).
_ONE_PLANE = (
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
)
_TWO_PLANE = (
    "lambda_11",
    "lambda_22",
    "lambda_26",
    "lambda_66",
    "lambda_33",
    "lambda_35",
    "lambda_44",
    "lambda_55",
)


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def inertia_tensor(inertia: Vec6) -> Float[Array, "3 3"]:
    """The 3x3 inertia tensor from `[J_xx, J_yy, J_zz, J_xy, J_xz, J_yz]`.

    The last three are products of inertia (`J_xy = integral x y dm`), which enter the
    tensor with a minus sign.
    """
    jxx, jyy, jzz, jxy, jxz, jyz = (inertia[k] for k in range(6))
    return jnp.stack(
        [
            jnp.stack([jxx, -jxy, -jxz]),
            jnp.stack([-jxy, jyy, -jyz]),
            jnp.stack([-jxz, -jyz, jzz]),
        ]
    )


def rigid_mass_matrix(
    mass: Float[ArrayLike, ""], r_c: Float[ArrayLike, " 3"], J_O: Float[ArrayLike, "3 3"]
) -> Float[Array, "6 6"]:
    """Generalised 6x6 rigid-body mass matrix about the reference point O.

    **Arguments:**

    - `mass`: mass (kg).
    - `r_c`: centre of mass in body axes relative to O (m).
    - `J_O`: inertia tensor about O in body axes (kg m^2).

    **Returns:** `[[m I, -m S(r_c)], [m S(r_c), J_O]]`.
    """
    mass = jnp.asarray(mass)
    S = skew(jnp.asarray(r_c))
    top = jnp.concatenate([mass * jnp.eye(3), -mass * S], axis=1)
    bottom = jnp.concatenate([mass * S, jnp.asarray(J_O)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def check_spd(matrix, what: str, labels: tuple[str, ...] | None = None, *, carry=None):
    """Check that a symmetric matrix is positive definite.

    For concrete values raises `ValueError` naming the offending eigenvalues and the
    entries involved; for traced values returns `carry` (default: `matrix`) wrapped in
    `eqx.error_if` (an error at run time when the matrix is not SPD).

    **Arguments:**

    - `matrix`: the square matrix.
    - `what`: its name for the message.
    - `labels`: optional names of its rows/columns (e.g. `("u", "v", ..., "r")`).
    - `carry`: the array that carries the runtime check (use it afterwards).

    **Returns:** `carry` (unchanged, possibly carrying a runtime check).
    """
    carry = matrix if carry is None else carry
    if _is_concrete(matrix):
        M = np.asarray(matrix, dtype=float)
        n = M.shape[0]
        labels = labels or tuple(str(i + 1) for i in range(n))
        if not np.all(np.isfinite(M)):
            bad = [
                (labels[i], labels[j])
                for i, j in zip(*np.nonzero(~np.isfinite(M)), strict=True)
            ]
            raise ValueError(f"{what} has non-finite entries at {bad}")
        asym = np.abs(M - M.T)
        if asym.max() > 1e-9 * max(1.0, np.abs(M).max()):
            i, j = np.unravel_index(np.argmax(asym), M.shape)
            raise ValueError(
                f"{what} is not symmetric: entry ({labels[i]},{labels[j]}) = "
                f"{float(M[i, j])!r} but ({labels[j]},{labels[i]}) = {float(M[j, i])!r}"
            )
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        if w[0] <= 1e-12 * max(1.0, abs(w[-1])):
            k = int(np.argmax(np.abs(V[:, 0])))
            involved = [labels[i] for i in np.argsort(-np.abs(V[:, 0]))[:3]]
            raise ValueError(
                f"{what} is not positive definite: smallest eigenvalue {w[0]:.6g} "
                f"(all eigenvalues {np.array2string(w, precision=4)}); its eigenvector "
                f"is dominated by {involved} (largest: {labels[k]}, diagonal entry "
                f"{M[k, k]:.6g}). Check the diagonal entries and the couplings of "
                f"these rows: {_offending_entries(M, involved, labels)}"
            )
        return carry
    # Traced: Cholesky fails (NaN) exactly when the matrix is not SPD.
    chol = jnp.linalg.cholesky(0.5 * (matrix + matrix.T))
    ok = jnp.all(jnp.isfinite(chol)) & jnp.all(jnp.diag(chol) > 0)
    return eqx.error_if(carry, ~ok, f"{what} is not symmetric positive definite")


def _offending_entries(M, involved, labels) -> str:
    idx = [labels.index(n) for n in involved]
    parts = []
    for a in idx:
        for b in idx:
            if a <= b:
                parts.append(f"M[{labels[a]},{labels[b]}]={M[a, b]:.6g}")
    return ", ".join(parts)


class MassProperties(eqx.Module):
    """Mass, centre of mass and inertia about the koush O (body axes).

    **Arguments:**

    - `mass`: mass (kg), > 0.
    - `r_c`: centre of mass relative to O in body axes (m).
    - `inertia`: `[J_xx, J_yy, J_zz, J_xy, J_xz, J_yz]` about O (kg m^2): moments and
      products of inertia (see the module docstring for the sign convention).
    """

    mass: Float[Array, ""]
    r_c: Vec3
    inertia: Vec6

    def __init__(self, mass, r_c, inertia):
        mass = jnp.asarray(mass, dtype=float)
        r_c = jnp.asarray(r_c, dtype=float)
        inertia = jnp.asarray(inertia, dtype=float)
        if mass.shape != ():
            raise ValueError(f"mass must be a scalar, got shape {mass.shape}")
        if r_c.shape != (3,):
            raise ValueError(f"r_c must have shape (3,), got {r_c.shape}")
        if inertia.shape != (6,):
            raise ValueError(
                f"inertia must be [J_xx, J_yy, J_zz, J_xy, J_xz, J_yz] (6,), got shape "
                f"{inertia.shape}"
            )
        if _is_concrete(mass, inertia):
            if not float(mass) > 0:
                raise ValueError(f"mass must be > 0, got {float(mass)!r}")
            jd = np.asarray(inertia[:3])
            for name, val in zip(INERTIA_NAMES[:3], jd, strict=True):
                if not val > 0:
                    raise ValueError(f"{name} must be > 0, got {float(val)!r}")
            # The inertia about the centre of mass must be positive semi-definite.
            Jc = np.asarray(self._j_cm(mass, r_c, inertia))
            w = np.linalg.eigvalsh(Jc)
            if w[0] < -1e-9 * max(1.0, abs(w[-1])):
                raise ValueError(
                    f"inertia {np.asarray(inertia).tolist()} about O with mass "
                    f"{float(mass)} at r_c {np.asarray(r_c).tolist()} gives an inertia "
                    f"about the centre of mass with a negative principal moment "
                    f"{w[0]:.6g} (principal moments {w.tolist()}): not a physical body"
                )
        self.mass, self.r_c, self.inertia = mass, r_c, inertia

    @staticmethod
    def _j_cm(mass, r_c, inertia):
        # Parallel axis theorem: J_O = J_c + m (|r|^2 I - r r^T).
        return inertia_tensor(inertia) - mass * (
            jnp.dot(r_c, r_c) * jnp.eye(3) - jnp.outer(r_c, r_c)
        )

    @property
    def J_O(self) -> Float[Array, "3 3"]:
        """Inertia tensor about O (body axes)."""
        return inertia_tensor(self.inertia)

    @property
    def J_cm(self) -> Float[Array, "3 3"]:
        """Inertia tensor about the centre of mass (body axes)."""
        return self._j_cm(self.mass, self.r_c, self.inertia)

    def matrix(self) -> Float[Array, "6 6"]:
        """The rigid mass matrix `M_RB` about O."""
        return rigid_mass_matrix(self.mass, self.r_c, self.J_O)

    def parameter_refs(self, get) -> dict[str, ParamRef]:
        """Named parameters `mass`, `r_c[k]`, `J_xx` ... (`get(system) -> self`)."""
        refs = {"mass": ParamRef(lambda s: get(s).mass, positive=True)}
        for k in range(3):
            refs[f"r_c[{k}]"] = ParamRef(lambda s: get(s).r_c, (k,))
        for k, name in enumerate(INERTIA_NAMES):
            refs[name] = ParamRef(lambda s: get(s).inertia, (k,), positive=k < 3)
        return refs


class ApparentMass(eqx.Module):
    """Apparent (added) mass matrix about O, stored as its 21 upper-triangle entries.

    Every entry `lambda_ij` (`1 <= i <= j <= 6`, indices of `u, v, w, p, q, r`) is a
    named, fittable parameter; the presets only choose which entries start nonzero:

    - [`ApparentMass.one_plane`][]: glide plane x-y (z -> -z) symmetry, the paper's
      twelve entries `lambda_11, 12, 16, 22, 26, 66, 33, 34, 35, 44, 45, 55`;
    - [`ApparentMass.two_plane`][]: additionally x-z symmetry:
      `lambda_12 = lambda_16 = lambda_34 = lambda_45 = 0`;
    - [`ApparentMass.axisymmetric`][]: about the x axis: `lambda_22 = lambda_33`,
      `lambda_55 = lambda_66`, `lambda_26 = -lambda_35`; these relations are the
      preset's [`ApparentMass.ties`][], which a fit keeps (freeing `lambda_22` moves
      `lambda_33` too) unless told otherwise.

    **Arguments:**

    - `upper`: the 21 upper-triangle entries in row-major order (`LAMBDA_NAMES`), in
      kg, kg m and kg m^2.
    - `preset`: the symmetry the entries were made with (`"general"`, `"one-plane"`,
      `"two-plane"`, `"axisymmetric"`, `"none"`; static), which fixes the ties.
    """

    upper: Float[Array, " 21"]
    preset: str = eqx.field(static=True)
    names: ClassVar[tuple[str, ...]] = LAMBDA_NAMES

    def __init__(self, upper, preset: str = "general"):
        if preset not in _PRESET_TIES:
            raise ValueError(
                f"ApparentMass: unknown preset {preset!r}; known: {sorted(_PRESET_TIES)}"
            )
        self.preset = preset
        upper = jnp.asarray(upper, dtype=float)
        if upper.shape != (21,):
            raise ValueError(
                f"ApparentMass needs the 21 upper-triangle entries, got shape "
                f"{upper.shape}"
            )
        if _is_concrete(upper):
            vals = np.asarray(upper)
            bad = [f"{n}={v!r}" for n, v in zip(LAMBDA_NAMES, vals, strict=True)]
            bad = [b for b, v in zip(bad, vals, strict=True) if not np.isfinite(v)]
            if bad:
                raise ValueError(f"apparent-mass entries must be finite: {bad}")
        self.upper = upper

    @classmethod
    def from_entries(cls, **entries: float) -> ApparentMass:
        """From named entries (`lambda_11=...`); unnamed entries are zero.

        An entry given with its indices swapped (`lambda_21`) is accepted as its
        symmetric partner; giving both is an error.
        """
        upper = np.zeros(21)
        seen: dict[int, str] = {}
        for name, value in entries.items():
            k = _lambda_index(name)
            if k in seen:
                raise ValueError(f"{name} and {seen[k]} name the same entry")
            seen[k] = name
            upper[k] = value
        return cls(upper)

    @classmethod
    def zeros(cls) -> ApparentMass:
        return cls(np.zeros(21), preset="none")

    @classmethod
    def one_plane(cls, **entries: float) -> ApparentMass:
        """Glide-plane symmetry: only the paper's twelve entries may be given."""
        _check_allowed(entries, _ONE_PLANE, "one-plane")
        return cls.from_entries(**entries)._with_preset("one-plane")

    @classmethod
    def two_plane(cls, **entries: float) -> ApparentMass:
        """Two planes of symmetry (x-y and x-z): eight entries."""
        _check_allowed(entries, _TWO_PLANE, "two-plane")
        return cls.from_entries(**entries)._with_preset("two-plane")

    @classmethod
    def axisymmetric(
        cls,
        *,
        lambda_11: float,
        lambda_22: float,
        lambda_26: float = 0.0,
        lambda_44: float = 0.0,
        lambda_55: float,
    ) -> ApparentMass:
        """Axisymmetric about body x: `lambda_33 = lambda_22`, `lambda_66 = lambda_55`,
        `lambda_35 = -lambda_26` (coupling of lateral force and swing, about O)."""
        return cls.from_entries(
            lambda_11=lambda_11,
            lambda_22=lambda_22,
            lambda_33=lambda_22,
            lambda_26=lambda_26,
            lambda_35=-lambda_26,
            lambda_44=lambda_44,
            lambda_55=lambda_55,
            lambda_66=lambda_55,
        )._with_preset("axisymmetric")

    def _with_preset(self, preset: str) -> ApparentMass:
        return ApparentMass(self.upper, preset=preset)

    def ties(self) -> dict[str, dict[str, float]]:
        """The preset's relations between entries as ties: each driving entry maps to
        every entry it sets, with its coefficient (itself with 1). A fit that frees a
        driving entry moves all of them, so the matrix keeps its symmetry.

        Axisymmetric: `lambda_22 -> lambda_22, lambda_33`, `lambda_55 -> lambda_55,
        lambda_66`, `lambda_26 -> lambda_26, -lambda_35`. The other presets only set
        entries to zero and tie nothing."""
        return {k: dict(v) for k, v in _PRESET_TIES[self.preset].items()}

    def matrix(self) -> Float[Array, "6 6"]:
        """The symmetric 6x6 matrix."""
        rows = np.array([i for i, _ in _UPPER])
        cols = np.array([j for _, j in _UPPER])
        M = jnp.zeros((6, 6), self.upper.dtype).at[rows, cols].set(self.upper)
        return M + jnp.triu(M, 1).T

    def get(self, name: str) -> Array:
        """One entry by name (`"lambda_26"`)."""
        return self.upper[_lambda_index(name)]

    def parameter_refs(self, get) -> dict[str, ParamRef]:
        """Named parameters `lambda_ij` (`get(system) -> self`)."""
        # Diagonal entries are non-negative (kinetic energy of the fluid): fits keep
        # them so by a log transform.
        return {
            n: ParamRef(lambda s: get(s).upper, (k,), positive=n[7] == n[8])
            for k, n in enumerate(LAMBDA_NAMES)
        }


_PRESET_TIES: dict[str, dict[str, dict[str, float]]] = {
    "general": {},
    "one-plane": {},
    "two-plane": {},
    "none": {},
    "axisymmetric": {
        "lambda_22": {"lambda_22": 1.0, "lambda_33": 1.0},
        "lambda_55": {"lambda_55": 1.0, "lambda_66": 1.0},
        "lambda_26": {"lambda_26": 1.0, "lambda_35": -1.0},
    },
}


def _lambda_index(name: str) -> int:
    if name in _LAMBDA_INDEX:
        return _LAMBDA_INDEX[name]
    if (
        len(name) == 9
        and name.startswith("lambda_")
        and name[7:].isdigit()
        and 1 <= int(name[7]) <= 6
        and 1 <= int(name[8]) <= 6
    ):
        swapped = f"lambda_{name[8]}{name[7]}"
        return _LAMBDA_INDEX[swapped]
    raise ValueError(
        f"unknown apparent-mass entry {name!r}; names are lambda_ij with 1 <= i <= j <= 6"
    )


def _check_allowed(entries, allowed, preset):
    for name in entries:
        k = _lambda_index(name)
        if LAMBDA_NAMES[k] not in allowed:
            raise ValueError(
                f"{name} is zero by symmetry in the {preset} preset (allowed entries: "
                f"{list(allowed)}); use ApparentMass.from_entries for a general matrix"
            )


STATE_LABELS: tuple[str, ...] = ("u", "v", "w", "p", "q", "r")


def kirchhoff_coriolis(p: Vec6, nu: Vec6) -> Vec6:
    """`C(p, [v; w]) = [w x p_l; w x p_a + v x p_l]` (docs/model/kirchhoff.md)."""
    v, w = jnp.split(nu, 2)
    pl, pa = jnp.split(p, 2)
    return jnp.concatenate([cross3(w, pl), cross3(w, pa) + cross3(v, pl)])


def kirchhoff_rhs(
    M_RB: Float[Array, "6 6"],
    Lam: Float[Array, "6 6"],
    nu: Vec6,
    w_b: Vec3,
    w_b_dot: Vec3,
    tau: Vec6,
) -> Vec6:
    """Right-hand side of Kirchhoff's equations, `(M_RB + Lambda) nu' = rhs`.

    `rhs = tau - C(M_RB nu, nu) - C(Lambda nu_r, nu_r) + Lambda [w_b'; 0]` (arguments
    as for [`kirchhoff_accelerations`][]); a multibody assembly adds the attachment
    forces to it before solving.
    """
    v, w = jnp.split(nu, 2)
    nu_r = jnp.concatenate([v - w_b, w])
    return (
        tau
        - kirchhoff_coriolis(M_RB @ nu, nu)
        - kirchhoff_coriolis(Lam @ nu_r, nu_r)
        + Lam[:, :3] @ w_b_dot
    )


def kirchhoff_accelerations(
    M_RB: Float[Array, "6 6"],
    Lam: Float[Array, "6 6"],
    nu: Vec6,
    w_b: Vec3,
    w_b_dot: Vec3,
    tau: Vec6,
) -> Vec6:
    """Solve Kirchhoff's equations in the relative-wind form for `nu'`.

    **Arguments:**

    - `M_RB`: rigid mass matrix about O.
    - `Lam`: apparent-mass matrix about O.
    - `nu`: `[v; w]`, velocity of O relative to the ground and angular velocity (body).
    - `w_b`: wind at O in body axes.
    - `w_b_dot`: its rate seen from the body, `-w x w_b + R^T (dW/dh) h'`.
    - `tau`: external wrench about O `[F; M_O]` in body axes (gravity, aerodynamics,
      attachment forces).

    **Returns:** `nu'` (body-axis derivatives of `v` and `w`).
    """
    rhs = kirchhoff_rhs(M_RB, Lam, nu, w_b, w_b_dot, tau)
    # Cholesky: the total matrix is SPD for a physical body (checked at construction).
    factor = jax.scipy.linalg.cho_factor(M_RB + Lam, lower=True)
    return jax.scipy.linalg.cho_solve(factor, rhs)
