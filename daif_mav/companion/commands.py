"""Commands to one autopilot: COMMAND_LONG with acks and retries, modes, message streams.

:class:`Commands` owns the acknowledgements waited for; it sends nothing once the
:class:`~daif_mav.companion.supervisor.Supervisor` says the operator took over, and registers
every mode it asks for as one the companion expects (not a takeover).
"""

from __future__ import annotations

import asyncio

from daif_mav.link import mavlink as mav
from daif_mav.link import modes, timebase

#: a fleet asks for HEARTBEAT at most this often (Hz): a takeover is seen within 0.1 s, and
#: the link does not carry as many HEARTBEATs as positions
FLEET_HEARTBEAT_HZ = 10.0


class Commands:
    """What one vehicle commands (``ep``: its link, set once it has one).

    Args:
        cfg: the vehicle's options (``target_compid``, ``rate``, ``fleet``).
        telemetry: the vehicle's :class:`~daif_mav.companion.telemetry.Telemetry` (system id,
            flavour).
        supervisor: the vehicle's :class:`~daif_mav.companion.supervisor.Supervisor`.
        clock: the autopilot's :class:`~daif_mav.link.RemoteClock` (round trip: timeouts).
        say: ``say(text, kind, level)``.
    """

    def __init__(self, cfg, telemetry, supervisor, clock, say):
        self.cfg, self.telemetry, self.supervisor, self.clock, self.say = cfg, telemetry, supervisor, clock, say
        self.ep = None
        self._acks: dict[int, asyncio.Future] = {}

    def send(self, msg) -> None:
        self.ep.send(msg)

    def long(self, command: int, confirmation: int, *params: float):
        """A COMMAND_LONG to the autopilot flown (params padded to seven)."""
        p = list(params) + [0.0] * (7 - len(params))
        return mav.MAVLink_command_long_message(self.telemetry.target_sysid or 1, self.cfg.target_compid,
                                                command, confirmation, *p)

    def acked(self, msg) -> None:
        """A COMMAND_ACK: the answer of the command waiting for it."""
        fut = self._acks.get(msg.command)
        if fut is not None and not fut.done():
            fut.set_result(msg.result)

    async def command(self, command: int, *params: float, retries: int = 3) -> int | None:
        """COMMAND_LONG with retries; the COMMAND_ACK result (None: no answer). After a takeover
        nothing is sent (the operator is in command)."""
        if not self.supervisor.may_command:
            return None
        rtt = self.clock.rtt_s or 0.0
        timeout = max(0.5, 3.0 * rtt / max(self.clock.rate, 1e-3))
        for attempt in range(retries + 1):
            fut = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            self.send(self.long(command, attempt, *params))
            try:
                return await asyncio.wait_for(fut, timeout)
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(command, None)
        return None

    async def until_accepted(self, command: int, *params: float, timeout_s: float = 10.0) -> int | None:
        """Repeat a command until it is accepted or ``timeout_s`` passes: a lossy link drops
        commands and acks, and PX4 denies OFFBOARD until it has seen setpoints streaming.
        Returns the last result (None: never answered)."""
        deadline = timebase.monotonic() + timeout_s
        while True:
            result = await self.command(command, *params)
            if result == mav.MAV_RESULT_ACCEPTED or timebase.monotonic() > deadline:
                return result
            await asyncio.sleep(0.2)

    async def set_mode(self, name: str) -> bool:
        """Ask for mode ``name`` (an expected mode from now on) until accepted; True if it was."""
        self.supervisor.expected_modes.add(name)
        result = await self.until_accepted(mav.MAV_CMD_DO_SET_MODE,
                                           *modes.set_mode_params(self.telemetry.flavour, name))
        if result != mav.MAV_RESULT_ACCEPTED:
            self.say(f"mode {name} refused (result {result})", "mode", "WARN")
        return result == mav.MAV_RESULT_ACCEPTED

    async def hold(self) -> None:
        """Best effort: the autopilot's hold mode, so it does not run its own failsafe (2 s)."""
        flavour = self.telemetry.flavour
        hold = modes.HOLD_MODE[flavour]
        try:
            result = await asyncio.wait_for(
                self.command(mav.MAV_CMD_DO_SET_MODE, *modes.set_mode_params(flavour, hold), retries=1), 2.0)
            ok = result == mav.MAV_RESULT_ACCEPTED
            self.say(f"sent hold ({hold}): {'accepted' if ok else f'result {result}'}", "mode", "INFO")
        except asyncio.TimeoutError:
            self.say("sent hold (no answer)", "mode", "WARN")

    def request_streams(self) -> None:
        """Ask for what the companion reads: position at --rate; HEARTBEAT at the same rate (a
        takeover is seen within a telemetry period); landed state; GPS and EKF state to show
        what a booting autopilot waits for. In a fleet HEARTBEAT comes at FLEET_HEARTBEAT_HZ,
        and what it does not read is turned down (ATTITUDE off, GLOBAL_POSITION_INT and
        HOME_POSITION to 1 Hz for the home): PX4 streams ATTITUDE at 100 Hz on its onboard
        link, more messages than position itself, on a link that carries every vehicle. Fire
        and forget: repeated while waiting."""
        rate = self.cfg.rate
        hb_hz = min(rate, FLEET_HEARTBEAT_HZ) if self.cfg.fleet else rate
        streams = [(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate), (mav.MAVLINK_MSG_ID_HEARTBEAT, hb_hz),
                   (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0), (mav.MAVLINK_MSG_ID_GPS_RAW_INT, 1.0),
                   (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 1.0)]
        if self.cfg.fleet:
            streams += [(mav.MAVLINK_MSG_ID_ATTITUDE, None), (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1.0),
                        (mav.MAVLINK_MSG_ID_HOME_POSITION, 1.0)]
        for mid, hz in streams:
            self.send(self.long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), 1e6 / hz if hz else -1.0))
