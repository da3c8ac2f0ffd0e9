"""What one autopilot says about itself, as state: no I/O, no asyncio.

:class:`Telemetry` owns the autopilot's identity (system id, flavour), its HEARTBEAT (mode,
armed), landed state, GPS and EKF state, its STATUSTEXTs, its home, and its position samples:
each validated, checked against the autopilot's own timeline (out-of-order and repeated
samples refused, a reboot confirmed before it resets anything), the newest kept for the
control step. Frames reordered by the link are found by their MAVLink sequence numbers.

It answers in values (a :class:`HeartbeatChange`, a :class:`PositionResult`); the vehicle
says, counts and reacts.
"""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import numpy as np

from daif_mav.link import mavlink as mav
from daif_mav.link import modes

from .fleet import home_from_global
from .flight import validate_sample

#: after this much silence (ns) any sequence number is taken (an outage, a reboot)
SEQUENCE_MEMORY_NS = 1_000_000_000
#: samples in a row on a new, earlier timeline that confirm an autopilot reboot
REBOOT_CONFIRMATIONS = 3


class HeartbeatChange(NamedTuple):
    """What an accepted HEARTBEAT changed: the mode before (None: unchanged) and after, the
    armed state when it changed (None: unchanged), and whether it is the first one heard."""

    mode_before: str | None
    mode: str
    armed: bool | None
    first: bool


class PositionResult(NamedTuple):
    """A position sample's fate: ``rejected`` (why) or accepted; ``reboot_jump_s`` when it
    confirmed a reboot (the time jump, s, negative)."""

    rejected: str | None
    reboot_jump_s: float | None = None


class Telemetry:
    """One autopilot's reported state (see the module docstring).

    Args:
        compid: the component flown (``--target-compid``).
        sysid: the autopilot's system id (None until known).
        flavour: ``px4`` / ``ardupilot``, or None to take it from the first HEARTBEAT.
        counters: where refusals are counted (the vehicle's).
        metrics: the flight metrics (``received``, ``rejected``, ``frames_lost``).
    """

    def __init__(self, compid: int, sysid: int | None, flavour: str | None, counters: Counter, metrics):
        self.compid = compid
        self.target_sysid = sysid
        self.flavour = flavour
        self.counters = counters
        self.metrics = metrics
        self.mode = "?"
        self.armed = False
        self.heard = False               # a HEARTBEAT of our autopilot was accepted
        self.landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state, once heard
        self.gps: tuple[int, int] | None = None  # GPS_RAW_INT (fix type, satellites)
        self.ekf_flags: int | None = None        # EKF_STATUS_REPORT.flags (ArduPilot)
        self.statustext: list[str] = []
        self.last_heartbeat_ns = 0
        self._last_seq: int | None = None  # newest MAVLink sequence number from our autopilot
        self._last_seq_ns = 0
        self.last_t_s: float | None = None   # autopilot time of the last accepted sample
        self.last_rx_ns = 0
        self.position: tuple[np.ndarray, np.ndarray] | None = None  # last accepted (pos, vel)
        self.sample = None             # (t_s, y = [pos, vel], rx_ns) of the last accepted sample
        self.sample_fresh = False      # not yet seen by the control step
        self._reboot_candidates: list[float] = []  # samples on a new, earlier timeline
        self.home_amsl_m: float | None = None
        self.home_lat_lon: tuple[float, float] | None = None  # HOME_POSITION (or GLOBAL_POSITION_INT - local)
        self._home_from_position = True  # until a HOME_POSITION comes

    def ours(self, msg) -> bool:
        """From the autopilot flown (its system and component)?"""
        return (self.target_sysid is not None and msg.get_srcSystem() == self.target_sysid
                and msg.get_srcComponent() == self.compid)

    def reordered(self, msg, now_ns: int) -> bool:
        """True for a frame of our autopilot's older than the newest one seen (MAVLink sequence
        numbers, modulo 256): a jittery link delivers late HEARTBEATs, and a stale mode in one
        would look like a takeover. Other frames only move the newest sequence number. After a
        second of silence (an outage, a reboot: the counter restarts) any number is taken."""
        if not self.ours(msg):
            return False
        seq, last = msg.get_seq(), self._last_seq
        recent = last is not None and now_ns - self._last_seq_ns < SEQUENCE_MEMORY_NS
        if recent and 0 < (last - seq) % 256 < 128:
            self.counters["reordered_heartbeats"] += msg.get_msgId() == mav.MAVLINK_MSG_ID_HEARTBEAT
            return True
        if recent:
            self.metrics.frames_lost += (seq - last - 1) % 256  # gaps: link loss, full socket buffers
        self._last_seq, self._last_seq_ns = seq, now_ns
        return False

    def heartbeat(self, msg, now_ns: int) -> HeartbeatChange | None:
        """An autopilot HEARTBEAT: None if it is not our autopilot's (counted), else what changed."""
        if msg.autopilot == mav.MAV_AUTOPILOT_INVALID or msg.type == mav.MAV_TYPE_GCS:
            return None
        if msg.get_srcSystem() != self.target_sysid:
            self.counters["ignored_other_system"] += 1
            return None
        if msg.get_srcComponent() != self.compid:
            self.counters["ignored_other_component"] += 1
            return None
        if self.flavour is None:
            self.flavour = modes.flavour_of(msg.autopilot) or "px4"
        mode = modes.mode_name(self.flavour, msg.custom_mode) if msg.base_mode & 1 else "?"
        armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        self.last_heartbeat_ns = now_ns
        before = self.mode if mode != self.mode else None
        self.mode = mode
        armed_change = armed if armed != self.armed else None
        self.armed = armed
        first, self.heard = not self.heard, True
        return HeartbeatChange(before, mode, armed_change, first)

    def position_sample(self, msg, rx_ns: int) -> PositionResult:
        """A LOCAL_POSITION_NED: validated and on the autopilot's timeline, else refused (counted)."""
        self.metrics.received += 1
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        t_s = msg.time_boot_ms / 1000.0
        why = validate_sample(pos, vel)
        jump = None
        if why is None and self.last_t_s is not None and t_s <= self.last_t_s:
            if t_s < self.last_t_s - 1.0 and self._confirms_reboot(t_s):
                jump = t_s - self.last_t_s
                self._reboot_candidates.clear()
                self.counters["reboots"] += 1
            else:
                why = "out of order or repeated timestamp"
        elif why is None:
            self._reboot_candidates.clear()  # the old timeline goes on: it was a stray frame
        if why is not None:
            self.metrics.rejected += 1
            self.counters[f"rejected: {why}"] += 1
            return PositionResult(why)
        self.last_t_s = t_s
        self.last_rx_ns = rx_ns
        y = np.array((*pos, *vel))
        self.position = (y[:3], y[3:])
        self.sample = (t_s, y, rx_ns)
        self.sample_fresh = True  # controlled once the datagram is read
        return PositionResult(None, jump)

    def _confirms_reboot(self, t_s: float) -> bool:
        """A jump back of over 1 s counts as a reboot once :data:`REBOOT_CONFIRMATIONS` samples
        in a row move forward on the new timeline: one stale or replayed frame does not reset
        the flight."""
        c = self._reboot_candidates
        if c and t_s <= c[-1]:
            c.clear()
        c.append(t_s)
        return len(c) >= REBOOT_CONFIRMATIONS

    def global_position(self, msg) -> None:
        """GLOBAL_POSITION_INT: the home's altitude AMSL; the home itself until a HOME_POSITION."""
        self.home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
        if self._home_from_position and self.position is not None:
            self.home_lat_lon = home_from_global(msg.lat / 1e7, msg.lon / 1e7, self.position[0])

    def home_position(self, msg) -> None:
        self.home_lat_lon = (msg.latitude / 1e7, msg.longitude / 1e7)
        self._home_from_position = False

    def text(self, msg) -> str:
        """A STATUSTEXT's text, kept (the last one explains a refusal)."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = text.rstrip("\x00")
        self.statustext.append(text)
        return text

    def airborne(self) -> bool:
        """In the air, by EXTENDED_SYS_STATE where the autopilot sends it, else by altitude."""
        if self.landed_state is not None and self.landed_state != mav.MAV_LANDED_STATE_UNDEFINED:
            return self.landed_state == mav.MAV_LANDED_STATE_IN_AIR
        return self.position is not None and -self.position[0][2] > 1.0

    @property
    def altitude_m(self) -> float:
        """Height above home of the last sample (m; the position must be known)."""
        return -self.position[0][2]

    def readiness(self) -> str:
        """What the autopilot says it is waiting for (last STATUSTEXT, GPS, EKF)."""
        parts = []
        if self.gps is not None:
            parts.append(f"GPS fix {self.gps[0]}, {self.gps[1]} satellites")
        if self.ekf_flags is not None:
            parts.append(f"EKF flags 0x{self.ekf_flags:04x}")
        if self.statustext:
            parts.append(f"last: {self.statustext[-1]!r}")
        return "; ".join(parts) or "nothing said"
