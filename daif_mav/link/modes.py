"""Flight-mode encodings of PX4 and ArduPilot Copter (HEARTBEAT custom_mode, DO_SET_MODE).

PX4: custom_mode = main << 16 | sub << 24, DO_SET_MODE param2 = main, param3 = sub.
ArduPilot Copter: custom_mode is the mode number, DO_SET_MODE param2 = that number.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mav

# PX4 (main, sub)
PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "READY": (4, 1), "TAKEOFF": (4, 2),
    "HOLD": (4, 3), "MISSION": (4, 4), "RTL": (4, 5), "LAND": (4, 6), "ACRO": (5, 0),
    "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}
# ArduPilot Copter mode numbers
ARDUPILOT_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16, "BRAKE": 17,
}

# what the companion asks for, per flavour
SETPOINT_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
HOLD_MODE = {"px4": "HOLD", "ardupilot": "LOITER"}
LAND_MODE = {"px4": "LAND", "ardupilot": "LAND"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def flavour_of(autopilot_type: int) -> str | None:
    """'px4' or 'ardupilot' from HEARTBEAT.autopilot (None for anything else)."""
    if autopilot_type == mav.MAV_AUTOPILOT_PX4:
        return "px4"
    if autopilot_type == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return None


def mode_name(flavour: str, custom_mode: int) -> str:
    """The mode a HEARTBEAT's custom_mode encodes ('UNKNOWN(n)' when not in the table)."""
    if flavour == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        for name, (m, s) in PX4_MODES.items():
            if m == main and (s == sub or (m != 4 and sub == 0)):
                return name
    elif flavour == "ardupilot":
        for name, number in ARDUPILOT_MODES.items():
            if number == custom_mode:
                return name
    return f"UNKNOWN({custom_mode})"


def custom_mode(flavour: str, name: str) -> int:
    """HEARTBEAT custom_mode of a mode name."""
    if flavour == "px4":
        return px4_custom_mode(*PX4_MODES[name])
    return ARDUPILOT_MODES[name]


def set_mode_params(flavour: str, name: str) -> tuple[float, float, float]:
    """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for a mode name."""
    base = float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if flavour == "px4":
        main, sub = PX4_MODES[name]
        return base, float(main), float(sub)
    return base, float(ARDUPILOT_MODES[name]), 0.0
