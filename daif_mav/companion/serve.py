"""``daif-mav companion --serve``: the companion that stays up across flights.

Without ``--serve`` a vehicle's run ends at its first takeover (exit status 3), and a service
manager restarts the process into a fresh cold-boot wait. With it, :class:`ServeLoop` flies one
*segment* after another until the companion is shut down (Ctrl-C, SIGTERM):

* a segment ends as a flight ends without ``--serve``: an operator's takeover (setpoints stop at
  once, nothing is commanded), ``--duration`` (the hold), or an outage that lasts (no telemetry
  for :data:`~daif_mav.companion.sequence.SILENT_AUTOPILOT_S` of the autopilot's time: the
  failsafe's stop, then the hold), or a step that could not go on (not ready, arming refused);
* the vehicle then waits in ``standby`` (:class:`Standby` decides, no I/O) for the autopilot's
  HEARTBEAT and a fresh position, and then for
  - after an outage: the vehicle armed and airborne in the setpoint mode (OFFBOARD / GUIDED):
    still in it, or handed back into it by the operator;
  - after a takeover or a hold: the operator's hand-back, a switch into the setpoint mode (seen
    out of it first), armed and airborne;
  - after an autopilot restart (its telemetry's clock began again): with ``--arm``, disarmed
    on the ground, the start's own sequence (readiness, arm, take off), as a fresh process
    would fly it; without ``--arm``, the operator's hand-back.
  It arms on its own at no other time. PX4 in standby gets the zero-velocity stream it needs
  before it accepts OFFBOARD (outside OFFBOARD it ignores it); ArduPilot gets nothing. If
  positions do not come while the autopilot talks (a rebooted ArduPilot streams nothing
  unasked), the streams are asked for again every :data:`STREAM_REQUEST_S`; after a segment
  that could not go on the next waits :data:`RETRY_S` at least;
* each segment flies the path from its start again (an approach first when the vehicle is away
  from it) with a fresh controller (belief, integral) from the current state, and counts into
  its own metrics: the document is the whole run's pooled figures plus ``segments``, each with
  its start and end (reason, cause, time) and its own RMS and counts.
"""

from __future__ import annotations

import asyncio
import math
from collections import Counter
from typing import NamedTuple

from daif_mav.core.mission_paths import ApproachedPath
from daif_mav.errors import CompanionError, UsageError
from daif_mav.link import modes, timebase

from .flight import TRACKING, FlightMetrics
from .mission import MissionFlight
from .sequence import SILENT_AUTOPILOT_S

#: what standby decides: wait; resume (the operator's vehicle, airborne in the setpoint mode);
#: start (the start's sequence: with --arm, arm and take off)
WAIT, RESUME, START = "wait", "resume", "start"
#: the steps of a segment after the first (its HEARTBEAT is heard; the flight built once)
SEGMENT_STEPS = ("get_ready", "build_flight", "get_airborne", "track")
#: standby's poll period (s) and how often it asks again for the streams while positions lack
POLL_S = 0.05
STREAM_REQUEST_S = 5.0
#: after a segment that could not go on, the next does not begin for this long (s): no tight
#: loop of refused attempts
RETRY_S = 5.0
#: segments kept in the document (the oldest are dropped first, and counted)
MAX_SEGMENTS = 1000


class Observation(NamedTuple):
    """What standby reads of the vehicle, each poll."""

    heartbeat_age_s: float   # autopilot seconds since its last HEARTBEAT (inf: none)
    position_fresh: bool     # a position sample within --telemetry-timeout
    mode: str
    armed: bool
    airborne: bool
    reboots: int             # the autopilot's restarts seen (Telemetry: its clock began again)


class Standby:
    """What the vehicle waits for between two segments, and when the next one starts.

    Args:
        want: the setpoint mode (OFFBOARD / GUIDED).
        arm: ``--arm``: a restarted autopilot is armed and taken off as at the start.
        cause: what ended the last segment (``takeover``, ``duration``, ``link``, ``error``...).
        reboots: the restarts seen when the last segment began.
        start_again: the last attempt was a start (``--arm``) that could not go on: try it again.
    """

    def __init__(self, want: str, arm: bool, cause: str, reboots: int, start_again: bool = False):
        self.want, self.arm, self.cause, self.reboots0 = want, arm, cause, reboots
        self.start_again = start_again
        self.restarted = False
        self.moved = False   # the mode was seen out of the setpoint mode (an operator's hand-back follows)
        # after an outage (or a step that failed) being in the setpoint mode is enough; after a
        # takeover or a hold the operator hands back by switching into it: seen out of it first
        self.left_mode = cause in ("link", "error")

    def update(self, o: Observation) -> tuple[str, str]:
        """(decision, what is waited for) on this observation."""
        if o.reboots > self.reboots0:
            self.restarted = True
        if o.mode != self.want:
            self.left_mode = self.moved = True
        if o.heartbeat_age_s > SILENT_AUTOPILOT_S:
            return WAIT, "the link and the autopilot (no HEARTBEAT)"
        if not o.position_fresh:
            return WAIT, "a position estimate"
        if self.arm and (self.restarted or self.start_again) and not o.armed and not o.airborne:
            return START, "arming and taking off (--arm)"
        if self.left_mode and o.armed and o.airborne and o.mode == self.want:
            return RESUME, f"nothing ({self.want}, armed and airborne)"
        if o.armed and o.airborne:
            return WAIT, f"the operator to hand back ({self.want})"
        return WAIT, f"the operator: arm, take off, switch to {self.want}"

    def start_reason(self, decision: str) -> str:
        """Why the next segment begins (its ``start.reason``)."""
        if decision == START:
            return "the start again (--arm)" + (": the autopilot restarted" if self.restarted else "")
        return "operator's hand-back" if self.moved else f"link back, still in {self.want}"


class ServeLoop:
    """``--serve``'s run of ``vehicle`` (a :class:`~daif_mav.companion.vehicle.Vehicle`)."""

    def __init__(self, vehicle):
        self.v = vehicle
        self.total = FlightMetrics(vehicle.cfg.settle)   # the closed segments, pooled
        self.segments: list[dict] = []
        self.dropped = 0
        self.cause: str | None = None    # what ends the open segment, when it is known first (an outage)
        self.waiting = ""                # what standby waits for
        self._start: dict | None = None  # the open segment's start
        self._reboots0 = 0
        self._t0 = timebase.monotonic()

    @property
    def number(self) -> int:
        """The open (or last) segment's number, from 1."""
        return self.dropped + len(self.segments) + (self._start is not None)

    @property
    def status(self) -> str:
        """One line for the service manager (STATUS=)."""
        if self._start is None and self.segments:
            return f"standby after segment {self.number}: waiting for {self.waiting}"
        return f"{self.v.phase} (segment {self.number})"

    def _now(self) -> float:
        return round(timebase.monotonic() - self._t0, 3)

    # -- the run ---------------------------------------------------------------------------
    async def run(self) -> dict:
        """Segment after segment until the companion shuts the vehicle down; its document."""
        v = self.v
        steps, reason = None, "start"
        while True:
            self._open(reason)
            starting = v.sequence.may_arm   # this attempt arms and takes off itself
            error = None
            try:
                await v.fly(steps)
            except CompanionError as exc:
                if isinstance(exc, UsageError):   # a path that cannot be flown from here: exit 2
                    raise
                error = str(exc)
                v.say(f"segment {self.number} could not go on: {exc}", "info", "WARN")
            cause = self._close(error)
            if v.shutting_down:
                break
            next_one = await self.standby(cause, start_again=error is not None and starting)
            if next_one is None:
                break
            decision, reason = next_one
            v.sequence.may_arm = decision == START
            steps = SEGMENT_STEPS if v.flight is None else tuple(s for s in SEGMENT_STEPS if s != "build_flight")
        return self.document()

    def _open(self, reason: str) -> None:
        """A segment begins: the path from its start, a fresh controller, its own metrics."""
        v = self.v
        self.cause = None
        v.stopped.clear()
        v.exit_reason = ""
        v.t_track0 = None
        v.control.new_segment()
        v.mission = MissionFlight(v)   # a plain path's (no approach yet, no end action wanted)
        if v.flight is not None:   # (an approach or a rejoin wrapped it)
            path = v.flight.path
            while isinstance(path, ApproachedPath):
                path = path.path
            v.flight.path = v.flight.target.path = path
        self._reboots0 = v.counters["reboots"]
        self._start = {"reason": reason, "run_time_s": self._now(), "mode": v.mode}
        if self.segments or self.dropped:
            v.say(f"segment {self.number} begins ({reason})", "mode")

    def _close(self, error: str | None) -> str:
        """The open segment ends: its document kept, its figures pooled; the cause returned."""
        v = self.v
        m = v.metrics
        cause = ("error" if error else self.cause or ("takeover" if m.operator_takeover else None)
                 or ("stopped" if v.shutting_down else "duration"))
        reason = error or v.exit_reason
        doc = self._segment_doc({"cause": cause, "reason": reason, "run_time_s": self._now()})
        rms = doc["rms_cross_track_m"]
        v.say(f"segment {doc['segment']} ended ({reason}): {doc['duration_s']:.1f} s tracked, RMS cross-track "
              f"{'-' if rms is None else f'{rms:.3f} m'}", "mode")
        self.segments.append(doc)
        if len(self.segments) > MAX_SEGMENTS:
            del self.segments[0]
            self.dropped += 1
        self.total.absorb(m)
        v.use_metrics(FlightMetrics(v.cfg.settle))
        self._start = None
        return cause

    def _segment_doc(self, end: dict | None) -> dict:
        doc = {"segment": self.number, "start": self._start, "end": end}
        flight = self.v.flight_document()
        flight.pop("autopilot_model", None)   # the run's, at the top
        doc.update(flight)
        return doc

    # -- between segments ------------------------------------------------------------------
    def observe(self) -> Observation:
        v, tel = self.v, self.v.telemetry
        now_ns = timebase.monotonic_ns()
        rate = v.clock.rate   # autopilot seconds, as the failsafe counts them
        hb_age = (now_ns - tel.last_heartbeat_ns) / 1e9 * rate if tel.last_heartbeat_ns else math.inf
        fresh = bool(tel.last_rx_ns) and (now_ns - tel.last_rx_ns) / 1e9 * rate <= v.cfg.telemetry_timeout
        return Observation(hb_age, fresh, v.mode, v.armed, tel.airborne(), v.counters["reboots"])

    async def standby(self, cause: str, start_again: bool = False) -> tuple[str, str] | None:
        """Wait for the next segment (:class:`Standby`): (its decision, why), or None once shut down."""
        v = self.v
        v.supervisor.new_segment()   # phase standby: nothing watched, PX4's zero-velocity stream
        state = Standby(modes.SETPOINT_MODE[v.flavour], v.cfg.arm, cause, self._reboots0, start_again)
        said, restarted, next_request = None, False, -math.inf
        not_before = timebase.monotonic() + (RETRY_S if cause == "error" else 0.0)
        while not v.shutting_down:
            o = self.observe()
            decision, self.waiting = state.update(o)
            if state.restarted and not restarted:
                restarted = True
                self.segments[-1]["end"]["cause"] = "reboot"
                v.say("the autopilot restarted (its clock began again)", "mode", "WARN")
            now = timebase.monotonic()
            if decision != WAIT and now >= not_before:
                return decision, state.start_reason(decision)
            if self.waiting != said:
                said = self.waiting
                v.say(f"standby: waiting for {said}", "mode")
            if o.heartbeat_age_s <= SILENT_AUTOPILOT_S and not o.position_fresh and now >= next_request:
                v.commands.request_streams()   # a rebooted autopilot forgot them (ArduPilot: streams nothing)
                next_request = now + STREAM_REQUEST_S
            await asyncio.sleep(POLL_S)
        return None

    def health(self, stale_s: float) -> None:
        """The ticker's check (``stale_s``: autopilot seconds without telemetry): an outage
        that lasts ends the tracking segment (the failsafe stopped the motion already)."""
        v = self.v
        if v.phase == TRACKING and v.failsafe and stale_s > SILENT_AUTOPILOT_S and not v.stopping:
            self.cause = "link"
            v.say(f"link lost: no telemetry for {stale_s:.1f} s: this segment ends", "failsafe", "WARN")
            v.stop(f"link lost: no telemetry for {stale_s:.1f} s")

    # -- the document ----------------------------------------------------------------------
    def document(self) -> dict:
        """The whole run's figures (every segment pooled, and what came between), and
        ``segments``; the open one last, with ``end`` None."""
        v = self.v
        run = FlightMetrics(v.cfg.settle)
        run.absorb(self.total)
        run.absorb(v.metrics)
        doc = run.document(v.flight.name if v.flight is not None else v.cfg.controller)
        doc.update(v.mission.document())
        segments = list(self.segments)
        if self._start is not None:
            segments.append(self._segment_doc(None))
        doc["serve"] = {"segments": self.dropped + len(segments), "segments_dropped": self.dropped,
                        "ended_by": dict(Counter(s["end"]["cause"] for s in segments if s["end"]))}
        doc["segments"] = segments
        return doc
