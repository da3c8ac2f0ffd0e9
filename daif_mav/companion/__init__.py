"""The companion daemon: D-AIF flight over MAVLink (see ``daemon`` for its tasks)."""

from .config import CompanionConfig, ConfigError
from .daemon import Companion, CompanionError, summary_table
from .flight import PROFILES, FlightLoop, Profile

__all__ = ["Companion", "CompanionConfig", "CompanionError", "ConfigError", "FlightLoop",
           "PROFILES", "Profile", "summary_table"]
