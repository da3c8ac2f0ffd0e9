"""Who is in command of one vehicle, as a state machine: no I/O, no asyncio.

:class:`Supervisor` owns the vehicle's phase (:data:`~daif_mav.companion.flight.WAITING` ...
:data:`~daif_mav.companion.flight.DONE`), whether the companion commands the vehicle (from its
first mode or arm command, or once the operator handed it over in the setpoint mode), the modes
the companion itself asked for, and the telemetry failsafe. It decides; the vehicle acts:

* a mode the companion did not ask for, a disarm, or (while tracking) a landing is a takeover
  (:meth:`Supervisor.on_mode`, :meth:`~Supervisor.on_armed`, :meth:`~Supervisor.on_landed`
  return its reason); after :meth:`~Supervisor.take_over` nothing more is sent;
* :meth:`Supervisor.health` maps telemetry freshness to one :class:`Health` action (in
  ``--serve``'s standby, PX4 gets the zero-velocity stream it needs before an operator can
  switch it to OFFBOARD again; outside OFFBOARD it ignores it).
"""

from __future__ import annotations

from enum import Enum

from daif_mav.link import mavlink as mav

from .flight import DONE, HOLDING, PREPARING, STANDBY, TAKEN_OVER, TRACKING, WAITING


class Health(Enum):
    """What the ticker's health check does this tick."""

    FAILSAFE = "failsafe"   # telemetry stopped while tracking: say so, stop motion
    STOP = "stop"           # still in failsafe: zero velocity again
    RESUME = "resume"       # telemetry back: restart the controller, say so
    STREAM = "stream"       # PX4 preparing / holding / standby: stream zero velocity (OFFBOARD needs it)


class Supervisor:
    """The phase, the command authority and the failsafe of one vehicle."""

    def __init__(self):
        self.phase = WAITING
        self.in_command = False  # the companion commands the vehicle: a takeover is watched for
        self.expected_modes: set[str] = set()  # modes the companion itself put the vehicle in
        self.failsafe = False

    @property
    def may_command(self) -> bool:
        """Commands may be sent (not after a takeover: the operator is in command)."""
        return self.phase != TAKEN_OVER

    @property
    def may_stream(self) -> bool:
        """Setpoints may be sent (never after a takeover, nor once done)."""
        return self.phase not in (TAKEN_OVER, DONE)

    @property
    def steps(self) -> bool:
        """Control steps run: tracking, telemetry fresh."""
        return self.phase == TRACKING and not self.failsafe

    def on_mode(self, mode: str) -> str | None:
        """A new mode in a HEARTBEAT: the takeover's reason, if it is one."""
        if self.in_command and mode not in self.expected_modes:
            return f"mode changed to {mode}"
        return None

    def on_armed(self, armed: bool) -> str | None:
        if self.in_command and not armed:
            return "disarmed"
        return None

    def on_landed(self, before: int | None, state: int) -> str | None:
        """A landed state (EXTENDED_SYS_STATE): landing or landed while tracking is a takeover."""
        if state != before and self.in_command and self.phase == TRACKING and state in (
                mav.MAV_LANDED_STATE_LANDING, mav.MAV_LANDED_STATE_ON_GROUND):
            return "landing" if state == mav.MAV_LANDED_STATE_LANDING else "landed"
        return None

    def take_over(self) -> bool:
        """The operator has the vehicle: True if this is news (the vehicle then stops)."""
        if self.phase in (TAKEN_OVER, DONE):
            return False
        self.phase = TAKEN_OVER
        self.in_command = False
        return True

    def new_segment(self) -> None:
        """``--serve``: between two segments, nobody's command is watched for and the failsafe
        is over (the next segment takes command again, as the first did)."""
        self.phase = STANDBY
        self.in_command = False
        self.expected_modes = set()
        self.failsafe = False

    def health(self, stale: bool, streams_to_prepare: bool) -> Health | None:
        """This tick's action for telemetry freshness ``stale``; ``streams_to_prepare``: the
        autopilot needs setpoints streaming before (and while) holding OFFBOARD (PX4)."""
        if self.phase == TRACKING:
            if stale and not self.failsafe:
                self.failsafe = True
                return Health.FAILSAFE
            if self.failsafe and not stale:
                self.failsafe = False
                return Health.RESUME
            return Health.STOP if self.failsafe else None
        if self.phase in (PREPARING, HOLDING, STANDBY) and streams_to_prepare:
            return Health.STREAM
        return None
