"""jaxtyping aliases used across kitejax (one place, as in diffrax)."""

from typing import TypeAlias

from jaxtyping import Array, ArrayLike, Bool, Float, Int

Scalar: TypeAlias = Float[Array, ""]
ScalarLike: TypeAlias = float | Float[ArrayLike, ""]
Vec3: TypeAlias = Float[Array, "3"]
Vec6: TypeAlias = Float[Array, "6"]
Mat3: TypeAlias = Float[Array, "3 3"]
Mat6: TypeAlias = Float[Array, "6 6"]
Quat: TypeAlias = Float[Array, "4"]
RealTimes: TypeAlias = Float[Array, " times"]
BoolScalar: TypeAlias = Bool[Array, ""]
IntScalar: TypeAlias = Int[Array, ""]

__all__ = [
    "Array",
    "ArrayLike",
    "BoolScalar",
    "Float",
    "IntScalar",
    "Mat3",
    "Mat6",
    "Quat",
    "RealTimes",
    "Scalar",
    "ScalarLike",
    "Vec3",
    "Vec6",
]
