"""Config: the system-file loaders, one per `[system] kind` (strict TOML with file:line
errors lives at the bottom, `kitejax._toml`).
"""

from ._system_file import (
    load_system as load_system,
)
