"""The companion daemon: D-AIF flight over MAVLink (``daemon``: the link; ``vehicle``: one
autopilot's flight and its parts)."""

from daif_mav.core.profiles import PROFILES, Profile
from daif_mav.errors import CompanionError

from .config import CompanionConfig, ConfigError
from .daemon import Companion
from .fleet import FleetSpec
from .flight import FlightLoop
from .report import summary_table
from .vehicle import Vehicle

__all__ = ["Companion", "CompanionConfig", "CompanionError", "ConfigError", "FleetSpec", "FlightLoop",
           "PROFILES", "Profile", "Vehicle", "summary_table"]
