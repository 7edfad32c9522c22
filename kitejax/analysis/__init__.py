"""Analysis: simulate (events, saving), ensembles, trim, linearisation and modes. Works on
any `AbstractSystem`; imports systems and physics.
"""

from ._ensemble import batch_parameters as batch_parameters
from ._ensemble import simulate_ensemble as simulate_ensemble
from ._linearise import (
    Equilibrium as Equilibrium,
)
from ._linearise import Linearisation as Linearisation
from ._linearise import Mode as Mode
from ._linearise import StateLayout as StateLayout
from ._linearise import (
    linearise as linearise,
)
from ._linearise import mode_table as mode_table
from ._linearise import modes as modes
from ._linearise import state_layout as state_layout
from ._linearise import trim as trim
from ._simulate import Trajectory as Trajectory
from ._simulate import simulate as simulate
