"""kitejax: differentiable, vectorised simulation and identification of parachute systems.

kitejax respects the caller's JAX configuration: it does not switch on float64 by
itself. Call `jax.config.update("jax_enable_x64", True)` before using it (the `kitejax`
CLI, the experiments and the tests all do); float32 is allowed but long simulations and
fits lose accuracy in it.

The names below are loaded on first use (`kitejax.simulate`, `from kitejax import
fit`): a bare `import kitejax`, and the `kitejax --version` command, do not load JAX.
Each name is imported by the block under `TYPE_CHECKING` (which type checkers, editors
and the API reference read); `__getattr__` imports the same names from the same
modules when one is first used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ._version import __version__ as __version__

if TYPE_CHECKING:
    from ._atomic import atomic_savefig, atomic_write_text
    from ._toml import ConfigError, load_toml
    from .analysis._simulate import SimulationError, Trajectory, simulate
    from .config._system_file import load_system
    from .systems._base import AbstractSystem, ParamRef

    # --- planar parachute-load system (1964 report) ---
    # isort: split
    from .physics._geometry import (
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
    from .systems._planar import PLANAR_PARAMETER_NAMES, PlanarParachuteLoad
    from .systems._planar_stability import (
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
    from .physics._aero import (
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
    from .physics._atmosphere import (
        ISA,
        AbstractAtmosphere,
        AbstractThermodynamicAtmosphere,
        ConstantDensity,
    )
    from .physics._controls import (
        AbstractControl,
        ConstantControl,
        ControlSchedule,
        NoControl,
    )
    from .physics._frames import (
        dcm_to_euler321,
        dcm_to_quat,
        dcm_to_seed_angles,
        euler321_from_quat,
        euler321_to_dcm,
        quat_conjugate,
        quat_from_euler321,
        quat_from_rotation_vector,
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
    from .physics._wind import (
        AbstractWind,
        ConstantWind,
        LogWind,
        NoWind,
        PowerLawWind,
        TabulatedWind,
        wind_vector,
    )
    from .physics._wind_ned import CartesianWind

    # bodies, systems, trim
    # isort: split
    from .analysis._ensemble import batch_parameters, simulate_ensemble
    from .analysis._linearise import Equilibrium as SystemEquilibrium
    from .analysis._linearise import (
        Linearisation,
        Mode,
        StateLayout,
        mode_table,
        modes,
        state_layout,
        trim,
    )
    from .analysis._linearise import linearise as linearise_system
    from .physics._bodies import (
        LAMBDA_NAMES,
        ApparentMass,
        MassProperties,
        kirchhoff_accelerations,
        rigid_mass_matrix,
    )
    from .physics._payload import (
        compose_mass_properties,
        point_mass,
        point_mass_inertia,
        rigid_payload,
    )
    from .systems._canopy import (
        CanopyPayload,
        PreparedCanopyPayload,  # CanopyPayload.prepare()
        canopy_initial_state,
    )

    # --- identification ---
    # data and measurement
    # isort: split
    from .identify._measurement import (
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
    from .identify._virtual import (
        SENSOR_PRESETS,
        SensorSpec,
        SensorSuite,
        load_sensors,
        make_virtual_log,
        parse_sensors,
    )
    from .logs._channel_map import (
        UNITS,
        ChannelMap,
        lla_to_ned,
        load_channel_map,
        load_log,
        read_csv_log,
    )
    from .logs._flightlog import KINDS, Channel, FlightLog, SensorPlacement
    from .logs._log_presets import (
        kitepower_log,
        kitepower_map_text,
        telemega_log,
        telemega_map_text,
        write_preset_map,
    )

    # fitting
    # isort: split
    from .identify._adequacy import Adequacy, ChannelAdequacy, adequacy, format_adequacy
    from .identify._equation_error import (
        canopy_states_from_log,
        equation_error_start,
        equation_error_values,
        linear_parameters,
        savgol,
    )
    from .identify._fit import (
        FitError,
        FitRecord,
        FitResult,
        FitWarning,
        ParameterSpec,
        fit,
    )
    from .identify._profile import (
        format_interval,
        interval_record,
        profile_interval,
        profile_likelihood,
    )
    from .identify._report import channel_metrics, fit_summary, format_table, write_report
    from .identify._uncertainty import (
        Uncertainty,
        analyse,
        autocorrelation,
        coloured_middle,
    )

    # validation, predict, recovery, channel-map starter (practice)
    # isort: split
    from .identify._validate import (
        Validation,
        fitted_from_summary,
        fitted_values,
        format_recovery,
        holdout_split,
        truth_comparison,
        validate,
        write_validation,
    )
    from .logs._map_template import MapTemplate, map_template, write_map_template
    from .logs._sanity import LogWarning, check_log

    # the scenario (initial state, controls, end time) a system file describes
    # isort: split
    from .config._scenario import scenario_from_doc

    # --- Monte Carlo and sensitivities ---
    # isort: split
    from .analysis._montecarlo import (
        MonteCarloResult,
        footprint_ellipses,
        run_montecarlo,
        summarise_montecarlo,
    )
    from .analysis._quantities import quantities, quantity_names
    from .analysis._release import apply_release, release_names, release_values
    from .analysis._sampling import (
        Design,
        LogNormal,
        Normal,
        TruncatedNormal,
        Uniform,
        Variable,
        correlation_matrix,
        process_slice,
        sample_design,
    )
    from .analysis._sensitivity import (
        LocalSensitivity,
        local_sensitivities,
        nominal_values,
        tornado,
    )
    from .analysis._sobol import (
        SobolIndices,
        saltelli_design,
        sobol,
        sobol_indices,
        sobol_montecarlo,
    )
    from .config._montecarlo import (
        MonteCarloConfig,
        RunCase,
        load_montecarlo,
        load_run_case,
    )
    from .config._sensitivity import SensitivityConfig, load_sensitivity

    # --- tethers and tethered multi-body systems ---
    # isort: split
    from .config._tethered_io import TetheredCase
    from .config._tethered_io import load_case as load_tethered_case
    from .physics._tether import (
        AbstractReel,
        AbstractTether,
        ElasticLink,
        FixedLength,
        LumpedThread,
        ReelSchedule,
        RigidLink,
        TetherEnds,
        TetherForces,
        TetherLength,
        cable_tension,
        smooth_tension,
        taut_gate,
    )
    from .systems._multibody import (
        Body,
        BodyPoint,
        FreeEnd,
        GroundPoint,
        Link,
        StepEstimate,
        TetheredBodies,
        euler321_along,
        explicit_steps_needed,
    )

    # --- point-mass descent under recovery phases ---
    # isort: split
    from .config._descent_io import DescentCase
    from .config._descent_io import load_case as load_descent_case
    from .identify._descent import (
        descent_record,
        descent_report,
        descent_summary,
        fitted_change_times,
        follow_fitted_changes,
        landing_from_fit,
        landing_lines,
        phase_change_times,
        predict_landing,
        write_descent_summary,
    )
    from .logs._log_presets import altimeter_map_text
    from .physics._descent import (
        drag_acceleration,
        opening_fraction,
        smooth_step_rate,
        terminal_velocity,
    )
    from .systems._descent import DescentPhase, PointMassDescent

    # -- named weak parameter combinations --
    # isort: split
    from .identify._uncertainty import weak_combinations

    # --- ground-tethered kite ---
    # isort: split
    from .config._groundkite_io import load_case as load_ground_kite_case
    from .physics._kite_aero import KiteAero
    from .physics._tether import LoggedReel

    # --- wind-kite identification and ensembles ---
    # isort: split
    from .analysis._tethered_trim import tethered_initial_table, trim_tethered
    from .analysis._thread_static import ThreadEquilibrium, thread_equilibrium

    # --- IMEX integration of stiff tethers ---
    # isort: split
    from .analysis._imex import DenseChord, imex_solver

    # --- linearly implicit W-method for stiff tethers ---
    # isort: split
    from .analysis._imex import RosenbrockW

    # --- continuous adjoint on the stored forward ---
    # isort: split
    from .analysis._interp_adjoint import InterpolatedAdjoint

    # --- drop-test design (Fisher information of a schedule and a sensor set) ---
    # isort: split
    from .identify._design import (
        DesignProblem,
        DesignResult,
        Envelope,
        Prediction,
        ScheduleSpace,
        criterion_value,
        design_problem,
        information,
        optimise_schedule,
        predicted_uncertainty,
        prior_draws,
        sensor_informations,
    )
    from .identify._design_sensors import SensorChoice, choose_sensors, sensor_table


def _lazy_names() -> dict[str, tuple[str, str]]:
    """Public name -> (module, attribute) of every import of the `TYPE_CHECKING`
    block above, read from this file's source."""
    import ast
    import pathlib

    tree = ast.parse(pathlib.Path(__file__).read_text(encoding="utf-8"))
    block = next(
        node
        for node in tree.body
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING"
    )
    names = {}
    for node in block.body:
        if isinstance(node, ast.ImportFrom):
            module = "kitejax" + ("." + node.module if node.module else "")
            for alias in node.names:
                names[alias.asname or alias.name] = (module, alias.name)
    return names


_NAMES: dict[str, tuple[str, str]] = {}
_SUBPACKAGES = ("physics", "systems", "analysis", "config", "logs", "identify", "cli")


def __getattr__(name: str) -> Any:
    if not _NAMES:
        _NAMES.update(_lazy_names())
    if name == "__all__":
        value: Any = list(_NAMES)
    elif name in _NAMES:
        module, attr = _NAMES[name]
        value = getattr(importlib.import_module(module), attr)
    elif name in _SUBPACKAGES:  # `kitejax.physics` without importing it first
        value = importlib.import_module(f"kitejax.{name}")
    else:
        raise AttributeError(f"module 'kitejax' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    if not _NAMES:
        _NAMES.update(_lazy_names())
    return sorted(set(globals()) | set(_NAMES))
