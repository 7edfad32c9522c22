"""Config: the system-file loaders, one per `[system] kind` (strict TOML with file:line
errors lives at the bottom, `kitejax._toml`).
"""

# --- Monte Carlo and sensitivity study tables ---
from ._montecarlo import MonteCarloConfig as MonteCarloConfig
from ._montecarlo import RunCase as RunCase
from ._montecarlo import load_montecarlo as load_montecarlo
from ._montecarlo import load_run_case as load_run_case
from ._scenario import scenario_from_doc as scenario_from_doc
from ._sensitivity import SensitivityConfig as SensitivityConfig
from ._sensitivity import load_sensitivity as load_sensitivity
from ._system_file import (
    load_system as load_system,
)
