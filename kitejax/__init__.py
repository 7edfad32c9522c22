"""kitejax: differentiable, vectorised simulation and identification of parachute systems.

kitejax respects the caller's JAX configuration: it does not switch on float64 by
itself. Call `jax.config.update("jax_enable_x64", True)` before using it (the `kitejax`
CLI, the experiments and the tests all do); float32 is allowed but long simulations and
fits lose accuracy in it.
"""

from ._atomic import atomic_savefig, atomic_write_text
from ._simulate import Trajectory, simulate
from ._system import AbstractSystem, ParamRef
from ._system_file import load_system
from ._toml import ConfigError, load_toml

# --- planar parachute-load system (1964 report) ---
# isort: split
from ._geometry import (
    OZ_PER_SQYD_IN_KG_PER_M2,
    CanopyGeometry,
    apparent_mass,
    apparent_moment_of_inertia,
    canopy_surface,
    canopy_volume,
    cloth_mass,
    enclosed_air_mass,
    ribless_guide_surface,
)
from ._planar import PLANAR_PARAMETER_NAMES, PlanarParachuteLoad
from ._planar_stability import (
    Equilibrium,
    ModalResponse,
    RouthCriteria,
    characteristic_matrix,
    equilibrium,
    frequency_coefficients,
    frequency_roots,
    hand_linearisation,
    linearise,
    modal_response,
    routh_criteria,
    routh_hurwitz_closed_form,
    simplified_frequency_coefficients,
    speed_mode,
    stability_summary,
)

# --- 6-DOF canopies ---
# frames, environment, aerodynamics
# isort: split
from ._aero import (
    AbstractCanopyAero,
    AbstractLinearCanopyAero,
    AxisymmetricAero,
    PolynomialAero,
    PolynomialCoefficient,
    glide_plane_angle_of_attack,
    monomial_name,
    parse_monomial,
    seed_angles,
    seed_beta_domain_ok,
    seed_main_canopy_aero,
    smooth_sideslip,
    total_angle_of_attack,
)
from ._atmosphere import (
    ISA,
    AbstractAtmosphere,
    AbstractThermodynamicAtmosphere,
    ConstantDensity,
)
from ._controls import AbstractControl, ConstantControl, ControlSchedule, NoControl
from ._frames import (
    dcm_to_euler321,
    dcm_to_quat,
    dcm_to_seed_angles,
    euler321_from_quat,
    euler321_to_dcm,
    quat_conjugate,
    quat_from_euler321,
    quat_from_seed_angles,
    quat_kinematics,
    quat_multiply,
    quat_normalise,
    quat_rotate,
    quat_rotate_inverse,
    quat_to_dcm,
    seed_angle_rates,
    seed_angles_from_quat,
    seed_angles_to_dcm,
    skew,
)
from ._wind import (
    AbstractWind,
    ConstantWind,
    LogWind,
    NoWind,
    PowerLawWind,
    TabulatedWind,
    wind_vector,
)

# bodies, systems, trim
# isort: split
from ._bodies import (
    LAMBDA_NAMES,
    ApparentMass,
    MassProperties,
    kirchhoff_accelerations,
    rigid_mass_matrix,
)
from ._canopy import CanopyPayload, canopy_initial_state
from ._ensemble import batch_parameters, simulate_ensemble
from ._linearise import Equilibrium as SystemEquilibrium
from ._linearise import (
    Linearisation,
    Mode,
    StateLayout,
    mode_table,
    modes,
    state_layout,
    trim,
)
from ._linearise import linearise as linearise_system
from ._payload import (
    compose_mass_properties,
    point_mass,
    point_mass_inertia,
    rigid_payload,
)

# --- identification ---
# data and measurement
# isort: split
from ._channel_map import (
    UNITS,
    ChannelMap,
    lla_to_ned,
    load_channel_map,
    load_log,
    read_csv_log,
)
from ._flightlog import KINDS, Channel, FlightLog, SensorPlacement
from ._log_presets import (
    kitepower_log,
    kitepower_map_text,
    telemega_log,
    telemega_map_text,
    write_preset_map,
)
from ._measurement import (
    AbstractMeasurement,
    AccelerationNED,
    AngularRate,
    Attitude,
    BaroAltitude,
    ControlMeasurement,
    GnssPosition,
    GnssVelocity,
    OutputMeasurement,
    SpecificForce,
    StaticPressure,
    measurement_for,
)
from ._virtual import (
    SENSOR_PRESETS,
    SensorSpec,
    SensorSuite,
    load_sensors,
    make_virtual_log,
    parse_sensors,
)

# fitting
# isort: split
from ._equation_error import (
    canopy_states_from_log,
    equation_error_values,
    linear_parameters,
    savgol,
)
from ._identify import (
    FitError,
    FitRecord,
    FitResult,
    ParameterSpec,
    equation_error_start,
    fit,
)
from ._report import channel_metrics, fit_summary, format_table, write_report
from ._uncertainty import (
    Uncertainty,
    analyse,
    autocorrelation,
    coloured_middle,
    profile_likelihood,
)

__version__ = "0.1.0"
