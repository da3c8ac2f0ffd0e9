"""What differs between the PX4 and ArduPilot Copter imitations: mode encoding, defaults."""

from __future__ import annotations

from dataclasses import dataclass, field

from daif_mav.link import mavlink as mav

# internal behaviours a mode maps to
HOLD, SETPOINTS, TAKEOFF, LAND, RTL, IDLE = "hold", "setpoints", "takeoff", "land", "rtl", "idle"

# message ids the emulator can stream
HEARTBEAT, SYS_STATUS, SYSTEM_TIME, ATTITUDE = 0, 1, 2, 30
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, HOME_POSITION, EXTENDED_SYS_STATE = 32, 33, 242, 245
POSITION_TARGET_LOCAL_NED = 85


@dataclass(frozen=True)
class Mode:
    name: str
    custom_mode: int
    behaviour: str


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 HEARTBEAT custom_mode = main << 16 | sub << 24."""
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Flavour:
    """Mode table, HEARTBEAT identity and default behaviour of one autopilot family."""

    name: str
    autopilot_type: int
    modes: tuple[Mode, ...]
    boot_mode: str
    hold_mode: str
    setpoint_mode: str
    land_mode: str
    rtl_mode: str
    takeoff_mode: str | None  # PX4 has a TAKEOFF mode; ArduPilot takes off inside GUIDED
    setpoint_frames: tuple[int, ...]
    setpoint_timeout_s: float  # PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT
    arm_delay_s: float
    position_rate_hz: float  # LOCAL_POSITION_NED default (0 = until asked)
    default_streams: dict = field(default_factory=dict)  # msg id -> Hz (LPN from --rate)
    refuse_result: int = mav.MAV_RESULT_DENIED  # COMMAND_ACK result of a refused command
    arm_refusal_text: str = ""
    version: tuple[int, int, int] = (1, 0, 0)

    def mode(self, name: str) -> Mode:
        for m in self.modes:
            if m.name == name:
                return m
        raise KeyError(name)

    def mode_from_custom(self, custom_mode: int) -> Mode | None:
        for m in self.modes:
            if m.custom_mode == custom_mode:
                return m
        return None

    def decode_set_mode(self, param1: float, param2: float, param3: float) -> Mode | None:
        """The mode a MAV_CMD_DO_SET_MODE asks for (None: not one we have)."""
        def as_int(x):
            return int(x) if x == x and abs(x) < 2**31 else 0  # NaN (unused) -> 0

        if not as_int(param1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if self.name == "px4":
            main, sub = as_int(param2), as_int(param3)
            if main != 4:
                sub = 0  # only AUTO has sub modes
            return self.mode_from_custom(px4_custom_mode(main, sub))
        return self.mode_from_custom(as_int(param2))


PX4 = Flavour(
    name="px4",
    autopilot_type=mav.MAV_AUTOPILOT_PX4,
    modes=(
        Mode("POSCTL", px4_custom_mode(3), HOLD),  # no RC: behaves as a position hold
        Mode("ALTCTL", px4_custom_mode(2), HOLD),
        Mode("OFFBOARD", px4_custom_mode(6), SETPOINTS),
        Mode("HOLD", px4_custom_mode(4, 3), HOLD),  # AUTO.LOITER
        Mode("TAKEOFF", px4_custom_mode(4, 2), TAKEOFF),
        Mode("LAND", px4_custom_mode(4, 6), LAND),
        Mode("RTL", px4_custom_mode(4, 5), RTL),
    ),
    boot_mode="HOLD", hold_mode="HOLD", setpoint_mode="OFFBOARD", land_mode="LAND",
    rtl_mode="RTL", takeoff_mode="TAKEOFF",
    setpoint_frames=(mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED),
    setpoint_timeout_s=1.0,
    arm_delay_s=0.0,
    position_rate_hz=30.0,
    default_streams={HEARTBEAT: 1.0, SYS_STATUS: 2.0, ATTITUDE: 100.0, GLOBAL_POSITION_INT: 35.0,
                     HOME_POSITION: 0.5, EXTENDED_SYS_STATE: 2.0, SYSTEM_TIME: 1.0},
    refuse_result=mav.MAV_RESULT_TEMPORARILY_REJECTED,
    arm_refusal_text="Arming denied: Preflight checks failed (no position estimate)",
    version=(1, 15, 0),
)

ARDUPILOT = Flavour(
    name="ardupilot",
    autopilot_type=mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes=(
        Mode("STABILIZE", 0, IDLE),
        Mode("ALT_HOLD", 2, HOLD),
        Mode("GUIDED", 4, SETPOINTS),
        Mode("LOITER", 5, HOLD),
        Mode("RTL", 6, RTL),
        Mode("LAND", 9, LAND),
        Mode("POSHOLD", 16, HOLD),
        Mode("BRAKE", 17, HOLD),
    ),
    boot_mode="STABILIZE", hold_mode="LOITER", setpoint_mode="GUIDED", land_mode="LAND",
    rtl_mode="RTL", takeoff_mode=None,
    setpoint_frames=(mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED,
                     mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED),
    setpoint_timeout_s=3.0,
    arm_delay_s=2.0,
    position_rate_hz=0.0,
    default_streams={HEARTBEAT: 1.0},
    refuse_result=mav.MAV_RESULT_FAILED,
    arm_refusal_text="PreArm: Need Position Estimate",
    version=(4, 5, 7),
)

FLAVOURS = {"px4": PX4, "ardupilot": ARDUPILOT}
