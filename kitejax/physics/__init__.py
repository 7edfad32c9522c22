"""Physics: frames and attitude, atmosphere, wind, aerodynamic models, rigid bodies and
apparent mass (Kirchhoff), payload composition, controls, canopy geometry (1964 report
eqs 55-61). No I/O; imports only the bottom helpers.
"""

from ._aero import AbstractCanopyAero as AbstractCanopyAero
from ._aero import AbstractLinearCanopyAero as AbstractLinearCanopyAero
from ._aero import AxisymmetricAero as AxisymmetricAero
from ._aero import PolynomialAero as PolynomialAero
from ._aero import PolynomialCoefficient as PolynomialCoefficient
from ._aero import glide_plane_angle_of_attack as glide_plane_angle_of_attack
from ._aero import monomial_name as monomial_name
from ._aero import parse_monomial as parse_monomial
from ._aero import seed_angles as seed_angles
from ._aero import seed_beta_domain_ok as seed_beta_domain_ok
from ._aero import seed_main_canopy_aero as seed_main_canopy_aero
from ._aero import smooth_sideslip as smooth_sideslip
from ._aero import total_angle_of_attack as total_angle_of_attack
from ._atmosphere import ISA as ISA
from ._atmosphere import AbstractAtmosphere as AbstractAtmosphere
from ._atmosphere import (
    AbstractThermodynamicAtmosphere as AbstractThermodynamicAtmosphere,
)
from ._atmosphere import ConstantDensity as ConstantDensity
from ._bodies import LAMBDA_NAMES as LAMBDA_NAMES
from ._bodies import ApparentMass as ApparentMass
from ._bodies import MassProperties as MassProperties
from ._bodies import kirchhoff_accelerations as kirchhoff_accelerations
from ._bodies import rigid_mass_matrix as rigid_mass_matrix
from ._controls import AbstractControl as AbstractControl
from ._controls import ConstantControl as ConstantControl
from ._controls import ControlSchedule as ControlSchedule
from ._controls import NoControl as NoControl

# point-mass descent
from ._descent import drag_acceleration as drag_acceleration
from ._descent import opening_fraction as opening_fraction
from ._descent import smooth_step_rate as smooth_step_rate
from ._descent import terminal_velocity as terminal_velocity
from ._frames import dcm_to_euler321 as dcm_to_euler321
from ._frames import dcm_to_quat as dcm_to_quat
from ._frames import dcm_to_seed_angles as dcm_to_seed_angles
from ._frames import euler321_from_quat as euler321_from_quat
from ._frames import euler321_to_dcm as euler321_to_dcm
from ._frames import quat_conjugate as quat_conjugate
from ._frames import quat_from_euler321 as quat_from_euler321
from ._frames import quat_from_rotation_vector as quat_from_rotation_vector
from ._frames import quat_from_seed_angles as quat_from_seed_angles
from ._frames import quat_kinematics as quat_kinematics
from ._frames import quat_multiply as quat_multiply
from ._frames import quat_normalise as quat_normalise
from ._frames import quat_rotate as quat_rotate
from ._frames import quat_rotate_inverse as quat_rotate_inverse
from ._frames import quat_to_dcm as quat_to_dcm
from ._frames import seed_angle_rates as seed_angle_rates
from ._frames import seed_angles_from_quat as seed_angles_from_quat
from ._frames import seed_angles_to_dcm as seed_angles_to_dcm
from ._frames import skew as skew
from ._geometry import OZ_PER_SQYD_IN_KG_PER_M2 as OZ_PER_SQYD_IN_KG_PER_M2
from ._geometry import CanopyGeometry as CanopyGeometry
from ._geometry import apparent_mass as apparent_mass
from ._geometry import apparent_moment_of_inertia as apparent_moment_of_inertia
from ._geometry import canopy_surface as canopy_surface
from ._geometry import canopy_volume as canopy_volume
from ._geometry import cloth_mass as cloth_mass
from ._geometry import enclosed_air_mass as enclosed_air_mass
from ._geometry import ribless_guide_surface as ribless_guide_surface
from ._kite_aero import KiteAero as KiteAero  # ground-kite
from ._payload import compose_mass_properties as compose_mass_properties
from ._payload import point_mass as point_mass
from ._payload import point_mass_inertia as point_mass_inertia
from ._payload import rigid_payload as rigid_payload

# tethers
from ._tether import AbstractReel as AbstractReel
from ._tether import AbstractTether as AbstractTether
from ._tether import ElasticLink as ElasticLink
from ._tether import FixedLength as FixedLength
from ._tether import LoggedReel as LoggedReel  # ground-kite
from ._tether import LumpedThread as LumpedThread
from ._tether import ReelSchedule as ReelSchedule
from ._tether import RigidLink as RigidLink
from ._tether import TetherEnds as TetherEnds
from ._tether import TetherForces as TetherForces
from ._tether import TetherLength as TetherLength
from ._tether import cable_tension as cable_tension
from ._tether import smooth_tension as smooth_tension
from ._tether import taut_gate as taut_gate
from ._wind import AbstractWind as AbstractWind
from ._wind import ConstantWind as ConstantWind
from ._wind import LogWind as LogWind
from ._wind import NoWind as NoWind
from ._wind import PowerLawWind as PowerLawWind
from ._wind import TabulatedWind as TabulatedWind
from ._wind import wind_vector as wind_vector
from ._wind_ned import CartesianWind as CartesianWind
