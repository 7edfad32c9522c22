"""kitejax: differentiable, vectorised simulation and identification of parachute systems.

kitejax respects the caller's JAX configuration: it does not switch on float64 by
itself. Call `jax.config.update("jax_enable_x64", True)` before using it (the `kitejax`
CLI, the experiments and the tests all do); float32 is allowed but long simulations and
fits lose accuracy in it.

The names are loaded on first use (`kitejax.simulate`, `from kitejax import fit`): a
bare `import kitejax`, and the `kitejax --version` command, do not load JAX.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # type checkers and editors see every public name
    from ._api import *  # noqa: F403

__version__ = "0.1.0"


def _load():
    return importlib.import_module("kitejax._api")


def _public() -> list[str]:
    return [n for n in vars(_load()) if not n.startswith("_")]


def __getattr__(name: str) -> Any:
    if name == "__all__":
        value: Any = _public()
    elif name.startswith("_"):
        raise AttributeError(f"module 'kitejax' has no attribute {name!r}")
    else:
        api = _load()  # also sets the subpackages (`kitejax.physics`, ...)
        try:
            value = globals()[name] if name in globals() else getattr(api, name)
        except AttributeError:
            raise AttributeError(f"module 'kitejax' has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_public()))
