"""Identification: measurement (sensor) models, virtual drop tests generated through them,
the output-error fit, uncertainty, equation-error start, profile likelihood, report.
"""

from ._adequacy import Adequacy as Adequacy
from ._adequacy import ChannelAdequacy as ChannelAdequacy
from ._adequacy import adequacy as adequacy
from ._adequacy import format_adequacy as format_adequacy
from ._equation_error import canopy_states_from_log as canopy_states_from_log
from ._equation_error import equation_error_start as equation_error_start
from ._equation_error import equation_error_values as equation_error_values
from ._equation_error import linear_parameters as linear_parameters
from ._equation_error import savgol as savgol
from ._fit import FitError as FitError
from ._fit import FitRecord as FitRecord
from ._fit import FitResult as FitResult
from ._fit import FitWarning as FitWarning
from ._fit import ParameterSpec as ParameterSpec
from ._fit import fit as fit
from ._measurement import AbstractMeasurement as AbstractMeasurement
from ._measurement import AccelerationNED as AccelerationNED
from ._measurement import AngularRate as AngularRate
from ._measurement import Attitude as Attitude
from ._measurement import BaroAltitude as BaroAltitude
from ._measurement import ControlMeasurement as ControlMeasurement
from ._measurement import GnssPosition as GnssPosition
from ._measurement import GnssVelocity as GnssVelocity
from ._measurement import OutputMeasurement as OutputMeasurement
from ._measurement import SpecificForce as SpecificForce
from ._measurement import StaticPressure as StaticPressure
from ._measurement import measurement_for as measurement_for
from ._profile import format_interval as format_interval
from ._profile import interval_record as interval_record
from ._profile import profile_interval as profile_interval
from ._profile import profile_likelihood as profile_likelihood
from ._report import channel_metrics as channel_metrics
from ._report import fit_summary as fit_summary
from ._report import format_table as format_table
from ._report import write_report as write_report
from ._uncertainty import Uncertainty as Uncertainty
from ._uncertainty import analyse as analyse
from ._uncertainty import autocorrelation as autocorrelation
from ._uncertainty import coloured_middle as coloured_middle
from ._virtual import SENSOR_PRESETS as SENSOR_PRESETS
from ._virtual import SensorSpec as SensorSpec
from ._virtual import SensorSuite as SensorSuite
from ._virtual import load_sensors as load_sensors
from ._virtual import make_virtual_log as make_virtual_log
from ._virtual import parse_sensors as parse_sensors

# -- validation, predict, recovery (practice) --
# isort: split
# point-mass descent
from ._descent import descent_record as descent_record
from ._descent import descent_report as descent_report
from ._descent import descent_summary as descent_summary
from ._descent import fitted_change_times as fitted_change_times
from ._descent import follow_fitted_changes as follow_fitted_changes
from ._descent import landing_from_fit as landing_from_fit
from ._descent import landing_lines as landing_lines
from ._descent import phase_change_times as phase_change_times
from ._descent import predict_landing as predict_landing
from ._descent import write_descent_summary as write_descent_summary
from ._validate import Validation as Validation
from ._validate import fitted_from_summary as fitted_from_summary
from ._validate import fitted_values as fitted_values
from ._validate import format_recovery as format_recovery
from ._validate import holdout_split as holdout_split
from ._validate import truth_comparison as truth_comparison
from ._validate import validate as validate
from ._validate import write_validation as write_validation

# -- named weak parameter combinations --
# isort: split
from ._uncertainty import weak_combinations as weak_combinations

# -- drop-test design --
# isort: split
from ._design import DesignProblem as DesignProblem
from ._design import DesignResult as DesignResult
from ._design import Envelope as Envelope
from ._design import Prediction as Prediction
from ._design import ScheduleSpace as ScheduleSpace
from ._design import criterion_value as criterion_value
from ._design import design_problem as design_problem
from ._design import information as information
from ._design import optimise_schedule as optimise_schedule
from ._design import predicted_uncertainty as predicted_uncertainty
from ._design import prior_draws as prior_draws
from ._design import sensor_informations as sensor_informations
from ._design_sensors import SensorChoice as SensorChoice
from ._design_sensors import choose_sensors as choose_sensors
from ._design_sensors import sensor_table as sensor_table
