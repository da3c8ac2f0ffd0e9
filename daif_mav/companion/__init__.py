"""The companion daemon: D-AIF flight over MAVLink (``daemon``: the link; ``vehicle``: one
autopilot's flight and its parts)."""

from .config import CompanionConfig, ConfigError
from daif_mav.errors import CompanionError

from .daemon import Companion
from .report import summary_table
from .vehicle import Vehicle
from .fleet import FleetSpec
from .flight import PROFILES, FlightLoop, Profile

__all__ = ["Companion", "CompanionConfig", "CompanionError", "ConfigError", "FleetSpec", "FlightLoop",
           "PROFILES", "Profile", "Vehicle", "summary_table"]
