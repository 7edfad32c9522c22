"""Named scalar parameters: where one lives inside a model (bottom layer, no physics)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from jaxtyping import Array

__all__ = ["ParamRef"]


class ParamRef(NamedTuple):
    """Where a named scalar parameter lives inside a system.

    - `where`: function `system -> array leaf` (as for `equinox.tree_at`);
    - `index`: the element of that leaf (`()` for a scalar leaf).
    - `positive`: whether the parameter is physically positive (masses, inertias,
      areas); fits then use a log transform for it by default.
    """

    where: Callable[[Any], Array]
    index: tuple[int, ...] = ()
    positive: bool = False
