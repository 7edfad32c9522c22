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

# --- Monte Carlo and sensitivities ---
from ._montecarlo import MonteCarloResult as MonteCarloResult
from ._montecarlo import footprint_ellipses as footprint_ellipses
from ._montecarlo import run_montecarlo as run_montecarlo
from ._montecarlo import summarise_montecarlo as summarise_montecarlo
from ._quantities import quantities as quantities
from ._quantities import quantity_names as quantity_names
from ._release import apply_release as apply_release
from ._release import release_names as release_names
from ._release import release_values as release_values
from ._sampling import Design as Design
from ._sampling import LogNormal as LogNormal
from ._sampling import Normal as Normal
from ._sampling import TruncatedNormal as TruncatedNormal
from ._sampling import Uniform as Uniform
from ._sampling import Variable as Variable
from ._sampling import correlation_matrix as correlation_matrix
from ._sampling import process_slice as process_slice
from ._sampling import sample_design as sample_design
from ._sensitivity import LocalSensitivity as LocalSensitivity
from ._sensitivity import local_sensitivities as local_sensitivities
from ._sensitivity import nominal_values as nominal_values
from ._sensitivity import tornado as tornado
from ._simulate import SimulationError as SimulationError
from ._simulate import Trajectory as Trajectory
from ._simulate import simulate as simulate
from ._sobol import SobolIndices as SobolIndices
from ._sobol import saltelli_design as saltelli_design
from ._sobol import sobol as sobol
from ._sobol import sobol_indices as sobol_indices
from ._sobol import sobol_montecarlo as sobol_montecarlo

# --- wind-kite identification and ensembles ---
from ._tethered_trim import tethered_initial_table as tethered_initial_table
from ._tethered_trim import trim_tethered as trim_tethered
from ._thread_static import ThreadEquilibrium as ThreadEquilibrium
from ._thread_static import thread_equilibrium as thread_equilibrium

# --- IMEX integration of stiff tethers ---
# isort: split
from ._imex import DenseChord as DenseChord
from ._imex import imex_solver as imex_solver

# --- linearly implicit W-method for stiff tethers ---
# isort: split
from ._imex import RosenbrockW as RosenbrockW

# --- continuous adjoint on the stored forward ---
# isort: split
from ._interp_adjoint import InterpolatedAdjoint as InterpolatedAdjoint
