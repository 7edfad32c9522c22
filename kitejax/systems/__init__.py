"""Systems: `AbstractSystem` and the assembled systems.

The planar parachute-load system of the 1964 report with its stability analysis, the
6-DOF canopy with payload. Imports physics.
"""

from ._base import AbstractSystem as AbstractSystem
from ._base import ParamRef as ParamRef
from ._canopy import CanopyPayload as CanopyPayload
from ._canopy import PreparedCanopyPayload as PreparedCanopyPayload
from ._canopy import canopy_initial_state as canopy_initial_state

# point-mass descent
from ._descent import DescentPhase as DescentPhase
from ._descent import PointMassDescent as PointMassDescent

# tethered multi-body systems
from ._multibody import Body as Body
from ._multibody import BodyPoint as BodyPoint
from ._multibody import FreeEnd as FreeEnd
from ._multibody import GroundPoint as GroundPoint
from ._multibody import Link as Link
from ._multibody import StepEstimate as StepEstimate
from ._multibody import TetheredBodies as TetheredBodies
from ._multibody import euler321_along as euler321_along
from ._multibody import explicit_steps_needed as explicit_steps_needed
from ._planar import PLANAR_PARAMETER_NAMES as PLANAR_PARAMETER_NAMES
from ._planar import PlanarParachuteLoad as PlanarParachuteLoad
from ._planar_stability import Equilibrium as Equilibrium
from ._planar_stability import ModalResponse as ModalResponse
from ._planar_stability import RouthCriteria as RouthCriteria
from ._planar_stability import characteristic_matrix as characteristic_matrix
from ._planar_stability import equilibrium as equilibrium
from ._planar_stability import frequency_coefficients as frequency_coefficients
from ._planar_stability import frequency_roots as frequency_roots
from ._planar_stability import hand_linearisation as hand_linearisation
from ._planar_stability import linearise as linearise
from ._planar_stability import modal_response as modal_response
from ._planar_stability import routh_criteria as routh_criteria
from ._planar_stability import routh_hurwitz_closed_form as routh_hurwitz_closed_form
from ._planar_stability import (
    simplified_frequency_coefficients as simplified_frequency_coefficients,
)
from ._planar_stability import speed_mode as speed_mode
from ._planar_stability import stability_summary as stability_summary
