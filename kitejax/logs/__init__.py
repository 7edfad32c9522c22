"""Logs: `FlightLog` and `Channel`, CSV channel maps, logger presets."""

from ._channel_map import UNITS as UNITS
from ._channel_map import ChannelMap as ChannelMap
from ._channel_map import lla_to_ned as lla_to_ned
from ._channel_map import load_channel_map as load_channel_map
from ._channel_map import load_log as load_log
from ._channel_map import read_csv_log as read_csv_log
from ._flightlog import KINDS as KINDS
from ._flightlog import Channel as Channel
from ._flightlog import FlightLog as FlightLog
from ._flightlog import SensorPlacement as SensorPlacement
from ._log_controls import controls_from_log as controls_from_log

# point-mass descent
from ._log_presets import altimeter_map_text as altimeter_map_text
from ._log_presets import kitepower_log as kitepower_log
from ._log_presets import kitepower_map_text as kitepower_map_text
from ._log_presets import telemega_log as telemega_log
from ._log_presets import telemega_map_text as telemega_map_text
from ._log_presets import write_preset_map as write_preset_map

# -- channel-map starter (practice) --
from ._map_template import MapTemplate as MapTemplate
from ._map_template import map_template as map_template
from ._map_template import write_map_template as write_map_template

# -- plausibility of units and timing --
from ._sanity import LogWarning as LogWarning
from ._sanity import check_log as check_log
