"""The companion daemon: D-AIF flight over MAVLink (see ``daemon`` for its tasks)."""

from .config import CompanionConfig, ConfigError
from .daemon import Companion, CompanionError, Vehicle, summary_table
from .fleet import FleetSpec
from .flight import PROFILES, FlightLoop, Profile

__all__ = ["Companion", "CompanionConfig", "CompanionError", "ConfigError", "FleetSpec", "FlightLoop",
           "PROFILES", "Profile", "Vehicle", "summary_table"]
