"""The interface every kitejax system implements, and named parameters.

A system is an `equinox.Module` whose physical parameters are array leaves. It gives a
first-order vector field `y' = f(t, y, controls)` on one flat state vector (flat arrays
are measurably faster on XLA's CPU runtime than many scalar leaves), derived outputs at
one instant, an optional termination height (ground impact), and a table of *named*
scalar parameters so that identification, sensitivity studies and the CLI can free,
fix, read and replace any of them by name (`"lambda_26"`, `"aero.C_x[3]"`, `"mass"`).
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._params import ParamRef

__all__ = ["AbstractSystem", "ParamRef"]


class AbstractSystem(eqx.Module):
    """Base of all systems. Subclasses are final and implement the abstract methods."""

    @abc.abstractmethod
    def state_names(self) -> tuple[str, ...]:
        """Names of the entries of the flat state vector, in order (with units)."""

    @abc.abstractmethod
    def vector_field(self, t, y: Float[Array, " n"], controls) -> Float[Array, " n"]:
        """`dy/dt` at time `t` (s) for state `y`; `controls` is an
        `AbstractControl` or `None`."""

    @abc.abstractmethod
    def outputs(self, t, y: Float[Array, " n"], controls) -> dict[str, Array]:
        """Derived outputs at one instant (one example: vmapping is the caller's job)."""

    @abc.abstractmethod
    def termination_height(self, t, y: Float[Array, " n"]) -> Array | None:
        """Height above ground whose zero ends a simulation (ground impact), or None."""

    @abc.abstractmethod
    def parameter_refs(self) -> dict[str, ParamRef]:
        """All named, fittable scalar parameters of this system."""

    # -- concrete helpers built on parameter_refs (not to be overridden) --

    def parameter_names(self) -> tuple[str, ...]:
        return tuple(self.parameter_refs())

    def _refs(self, names: Sequence[str]) -> list[ParamRef]:
        refs = self.parameter_refs()
        unknown = [n for n in names if n not in refs]
        if unknown:
            raise ValueError(
                f"unknown parameter name(s) {unknown} for {type(self).__name__}; "
                f"known names: {sorted(refs)}"
            )
        return [refs[n] for n in names]

    def get_parameters(self, names: Sequence[str]) -> Float[Array, " k"]:
        """The named parameters as one vector (in the order of `names`)."""
        refs = self._refs(names)
        if not refs:
            return jnp.zeros((0,))
        return jnp.stack([jnp.asarray(r.where(self))[r.index] for r in refs])

    def with_parameters(self, names: Sequence[str], values) -> AbstractSystem:
        """A copy with the named parameters replaced (differentiable in `values`)."""
        refs = self._refs(names)
        values = jnp.asarray(values)
        if values.shape != (len(refs),):
            raise ValueError(
                f"expected {len(refs)} values for {list(names)}, got shape {values.shape}"
            )
        system = self
        for i, r in enumerate(refs):
            leaf = jnp.asarray(r.where(system))
            new = (
                leaf.at[r.index].set(values[i].astype(leaf.dtype))
                if r.index
                else (jnp.broadcast_to(values[i], leaf.shape).astype(leaf.dtype))
            )
            system = eqx.tree_at(r.where, system, new)
        return system

    def positive_parameters(self) -> frozenset[str]:
        return frozenset(n for n, r in self.parameter_refs().items() if r.positive)

    # -- optional hooks for identification (defaults: none of these apply) --

    def parameter_ties(self) -> dict[str, dict[str, float]]:
        """Preset relations between named parameters: driving name -> {name: coefficient}
        of every parameter it sets (itself with 1). A fit that frees the driving name
        sets all of them (a linear map onto the leaves). Default: none."""
        return {}

    def admissible(self) -> Array | None:
        """Whether the parameters describe a physical system (a scalar bool array,
        traceable), or None when every parameter value is admissible. A fit never
        simulates an inadmissible system. Default: None."""
        return None

    def prepare(self):
        """This system with its parameter-only work done once: an object whose
        `vector_field(t, y, controls)` and `termination_height(t, y)` are this
        system's (the same values), with quantities that depend on the parameters
        alone (mass matrices, their factors) computed ahead. `simulate` calls it once
        per solve, inside its jit, so that every step's derivatives are taken with
        respect to those few arrays and the chain to the named parameters is applied
        once per solve, not once per stage. Default: the system itself."""
        return self

    def attitude_slice(self) -> slice | None:
        """Where the attitude quaternion `[q0, q1, q2, q3]` (body to NED, scalar first)
        sits in the state vector, or None. Fits free the initial attitude as a
        rotation from it (`"y0.attitude[i]"`). Default: None."""
        return None

    def attitude_slices(self) -> dict[str, slice]:
        """Every rigid body's attitude quaternion in the state vector, by the body's
        name prefix (`""` for the main body, `"bp."` for a braking parachute), in
        state order. Fits free each as a rotation (`"y0.<prefix>attitude[i]"`).
        Default: the one of [`attitude_slice`][], if any."""
        qs = self.attitude_slice()
        return {} if qs is None else {"": qs}
