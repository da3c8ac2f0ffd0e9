"""One autopilot's flight, assembled from its named parts.

:class:`Vehicle` is the unit a :class:`~daif_mav.companion.daemon.Companion` runs per system id
(one for the single-vehicle companion, one per autopilot with ``--fleet``: the same parts
either way). It owns the dispatch of that autopilot's messages to its parts and the run that
ties them together; the parts own the rest:

* :class:`~daif_mav.companion.telemetry.Telemetry` - what the autopilot reports, as state;
* :class:`~daif_mav.companion.supervisor.Supervisor` - phase, takeover and failsafe;
* :class:`~daif_mav.companion.commands.Commands` - COMMAND_LONG, modes, streams;
* :class:`~daif_mav.companion.offboard.OffboardSender` - every setpoint, bounded;
* :class:`~daif_mav.companion.sequence.FlightSequence` - the phases, the final hold;
* :class:`~daif_mav.companion.control.ControlStep` - the step per fresh sample;
* :class:`~daif_mav.companion.mission.MissionFlight` - plans, fences, approach, end action;
* :class:`~daif_mav.companion.serve.ServeLoop` - with ``--serve``: one flight segment after
  another (takeover and hand-back, outages, autopilot restarts), until shut down.

The operator is in command: once the companion flies a vehicle, a mode it did not ask for, a
disarm or a landing is a takeover (:meth:`Vehicle.take_over`): setpoints stop at once, the
metrics end there, and no mode, arm or hold command is sent afterwards.
"""

from __future__ import annotations

import asyncio
import sys
from collections import Counter

import numpy as np

from daif_mav.errors import CompanionError
from daif_mav.link import RemoteClock, timesync_reply
from daif_mav.link import mavlink as mav
from daif_mav.link import timebase

from .commands import Commands
from .config import CompanionConfig
from .control import ControlStep
from .flight import FlightLoop, FlightMetrics
from .mission import MissionFlight
from .offboard import OffboardSender
from .parameters import ParameterReader
from .report import say, status_line
from .sequence import FlightSequence
from .serve import ServeLoop
from .supervisor import Health, Supervisor
from .telemetry import Telemetry


class Forward:
    """An attribute read through to a part's attribute of the same name (``default`` while
    the part is None)."""

    def __init__(self, part: str, default=None):
        self.part, self.default = part, default

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        p = getattr(obj, self.part)
        return self.default if p is None else getattr(p, self.name)


class ForwardWritable(Forward):
    """A :class:`Forward` that is also written through."""

    def __set__(self, obj, value):
        setattr(getattr(obj, self.part), self.name, value)


class VehicleLink:
    """What one vehicle's unit sends through: the shared endpoint, addressed to its autopilot
    (on a shared port each system's frames go back to the address its own come from)."""

    __slots__ = ("ep", "sysid")

    def __init__(self, ep, sysid: int):
        self.ep, self.sysid = ep, sysid

    def send(self, msg) -> bool:
        return self.ep.send(msg, system=self.sysid)

    def send_packed(self, packer, *fields) -> bool:
        return self.ep.send_packed(packer, *fields, system=self.sysid)

    @property
    def counters(self):
        return self.ep.counters


class Vehicle:
    """One autopilot's flight (see the module docstring). It never touches a socket: what it
    sends goes through ``ep`` (a :class:`VehicleLink`), what it receives is handed to
    :meth:`on_message` / :meth:`on_batch_end` by the companion's reader, and :meth:`health`
    is called by the companion's ticker. ``await run()`` flies until ``stop()`` (or
    ``--duration``), then holds.

    Args:
        config: validated options of this vehicle (a fleet file may change them per vehicle).
        sysid: the autopilot's system id.
        sink: optional dashboard sink (``log_step``, ``log_event``, ``log_path``, ``close``).
        truth: optional callable returning the emulator's ground truth (``.position``,
            ``.velocity``) for the dashboard; never used for control.
        configured_delay_s: the emulator's configured up + down latency, for the dashboard.
        tag: prefix of the event lines (``"companion"``; ``"vehicle 3"`` in a fleet).
    """

    phase = ForwardWritable("supervisor")
    target_sysid = ForwardWritable("telemetry")
    flavour = ForwardWritable("telemetry")
    mode = ForwardWritable("telemetry")
    armed = ForwardWritable("telemetry")
    landed_state = ForwardWritable("telemetry")
    home_lat_lon = ForwardWritable("telemetry")

    def __init__(self, config: CompanionConfig, sysid: int | None = None, sink=None, truth=None,
                 configured_delay_s: float | None = None, out=None, tag: str = "companion"):
        self.cfg = config
        self.sink = sink
        self.truth = truth
        self.configured_delay_s = configured_delay_s
        self.out = out or sys.stderr
        self.tag = tag
        self.counters: Counter = Counter()
        self.metrics = FlightMetrics(config.settle)
        self.clock = RemoteClock()
        flavour = None if config.autopilot == "auto" else config.autopilot
        self.telemetry = Telemetry(config.target_compid, sysid, flavour, self.counters, self.metrics)
        self.supervisor = Supervisor()
        self.commands = Commands(config, self.telemetry, self.supervisor, self.clock, self.say)
        self.offboard = OffboardSender(config, self.telemetry, self.supervisor, self.clock, self.metrics, self.say)
        self.parameters = ParameterReader(sysid or 1, config.target_compid)
        self.flight: FlightLoop | None = None
        self._ep = None
        self.stopped = asyncio.Event()
        self.heartbeat_seen = asyncio.Event()
        self.t_track0: float | None = None  # autopilot time at which flight time is 0
        #: where the vehicle comes to rest if told to stop now (the separation watch's position):
        #: the controller's delay-horizon prediction plus its braking (:meth:`predicted_stop`)
        self.stop_point_ned: np.ndarray | None = None
        self.velocity_ned: np.ndarray | None = None  # its velocity then (predicted, else measured)
        self.held = False              # the separation watch holds this vehicle (zero velocity)
        self.on_map = False            # placed at its home on a fleet's dashboard map
        self.exit_reason = ""
        self.shutting_down = False     # the companion stops (not just this flight / segment)
        self.error: str | None = None  # why the flight could not go on (a fleet carries on)
        #: the mission side of the flight (--path plan / autopilot, --fence, approach, end action)
        self.mission = MissionFlight(self)
        self.sequence = FlightSequence(self)
        self.control = ControlStep(self)
        self.serve = ServeLoop(self) if config.serve else None

    # -- public ----------------------------------------------------------------------------
    @property
    def ep(self):
        """The link this vehicle sends through (a :class:`VehicleLink`), once it has one."""
        return self._ep

    @ep.setter
    def ep(self, ep) -> None:
        self._ep = self.commands.ep = self.offboard.ep = ep

    def stop(self, reason: str = "stop requested") -> None:
        if not self.stopped.is_set():
            self.exit_reason = reason
            self.stopped.set()

    def shut_down(self, reason: str = "stop requested") -> None:
        """The companion stops: this flight ends (with ``--serve``, the last segment)."""
        self.shutting_down = True
        self.stop(reason)

    @property
    def stopping(self) -> bool:
        return self.stopped.is_set()

    @property
    def failsafe(self) -> bool:
        """Tracking, but telemetry stopped: motion stopped until it comes back."""
        return self.supervisor.failsafe

    async def run(self) -> dict:
        """Fly this vehicle until stopped (``--duration``, takeover, ``stop()``), then hold;
        returns its metrics document. A :class:`CompanionError` (not ready, refused) is raised
        after the hold. With ``--serve``: segment after segment until :meth:`shut_down`."""
        self.control.start()
        if self.serve is not None:
            return await self.serve.run()
        await self.fly()
        return self.document()

    async def fly(self, steps: tuple[str, ...] | None = None) -> None:
        """One flight (``--serve``: one segment): the sequence's ``steps`` (default all) until
        stopped, then the hold (:meth:`FlightSequence.finish`)."""
        tasks = [asyncio.create_task(self.sequence.run(steps), name=f"{self.tag} sequence"),
                 asyncio.create_task(self.control.failed(), name=f"{self.tag} controller"),
                 asyncio.create_task(self.stopped.wait())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task is not tasks[2] and task.exception() is not None:
                    raise task.exception()
        except CompanionError as exc:
            self.error = str(exc)
            raise
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self.sequence.finish()

    def document(self) -> dict:
        """The metrics document of this vehicle (``--metrics``; one entry of a fleet's; with
        ``--serve`` the whole run's and its segments, :meth:`ServeLoop.document`)."""
        return self.serve.document() if self.serve is not None else self.flight_document()

    def flight_document(self) -> dict:
        """The metrics of this flight (with ``--serve``: of the current segment)."""
        doc = self.metrics.document(self.flight.name if self.flight is not None else self.cfg.controller)
        doc.update(self.mission.document())
        return doc

    def use_metrics(self, metrics: FlightMetrics) -> None:
        """Count into ``metrics`` from now on (``--serve``: a new segment's)."""
        self.metrics = self.telemetry.metrics = self.offboard.metrics = metrics

    def make_flight(self, profile) -> FlightLoop:
        """What flies once tracking starts (a subclass may fly something else, e.g. an excitation)."""
        cfg = self.cfg
        path = self.mission.path if self.mission.path is not None else cfg.make_path()
        return FlightLoop(cfg.controller, profile, path, cfg.altitude, cfg.max_speed, cfg.max_accel)

    def say(self, text: str, kind: str = "info", level: str = "INFO") -> None:
        t = self.telemetry.last_t_s
        say(self.out, self.cfg, self.sink, self.tag, text, kind, level, t if t is not None else 0.0)

    def send(self, msg) -> None:
        self._ep.send(msg)

    def status_line(self) -> str:
        return status_line(self)

    def predicted_stop(self, predicted, y: np.ndarray, horizon_s: float, lag_s: float, velocity=None):
        """:meth:`ControlStep.predicted_stop <daif_mav.companion.control.ControlStep.predicted_stop>`."""
        return self.control.predicted_stop(predicted, y, horizon_s, lag_s, velocity)

    # -- the reader --------------------------------------------------------------------------
    def on_message(self, rx) -> None:
        """The reader, for this vehicle's messages: the companion hands it every message whose
        source system is this vehicle's (from the address that system is known at)."""
        msg, tel = rx.msg, self.telemetry
        mid = msg.get_msgId()
        reordered = tel.reordered(msg, timebase.monotonic_ns())  # keeps the newest sequence number
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            if not reordered:
                self.on_heartbeat(msg)
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if msg.get_srcComponent() != self.cfg.target_compid:
                self.counters["ignored_other_component"] += 1
                return
            self.on_position(msg, rx.rx_ns)
        elif mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:  # the autopilot's own request: answer it
                self.send(timesync_reply(msg, timebase.monotonic_ns()))
            elif self.clock.add(msg.ts1, msg.tc1, rx.rx_ns):
                self.counters["clock_resets"] = self.clock.resets
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            tel.global_position(msg)
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            tel.home_position(msg)
            self.mission.on_message(msg)
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self.on_landed_state(msg.landed_state)
        elif mid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            tel.gps = (msg.fix_type, msg.satellites_visible)
        elif mid == mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            tel.ekf_flags = msg.flags
        elif mid == mav.MAVLINK_MSG_ID_PARAM_VALUE:
            self.parameters.heard(msg)
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_ACK:
            self.commands.acked(msg)
        elif self.mission.on_message(msg):
            pass
        elif mid == mav.MAVLINK_MSG_ID_STATUSTEXT:
            self.say(f"autopilot: {tel.text(msg)}", "info", "WARN" if msg.severity <= 4 else "INFO")

    def on_heartbeat(self, msg) -> None:
        change = self.telemetry.heartbeat(msg, timebase.monotonic_ns())
        if change is None:
            return
        sup = self.supervisor
        if change.mode_before is not None:
            if not change.first:
                self.say(f"mode {change.mode_before} -> {change.mode}", "mode")
            why = sup.on_mode(change.mode)
            if why:
                self.take_over(why)
        if change.armed is not None:
            self.say("armed" if change.armed else "disarmed", "arm")
            why = sup.on_armed(change.armed)
            if why:
                self.take_over(why)
        self.heartbeat_seen.set()

    def on_landed_state(self, state: int) -> None:
        why = self.supervisor.on_landed(self.telemetry.landed_state, state)
        if why:
            self.take_over(why)
        self.telemetry.landed_state = state

    def on_position(self, msg, rx_ns: int) -> None:
        """A position sample: kept for the next control step, or refused (said now and then)."""
        result = self.telemetry.position_sample(msg, rx_ns)
        if result.reboot_jump_s is not None:
            self.rebooted(result.reboot_jump_s)
        elif result.rejected is not None:
            n = self.counters[f"rejected: {result.rejected}"]
            if n in (1, 10, 100, 1000):
                self.say(f"telemetry rejected ({result.rejected}), {self.metrics.rejected} so far", "reject", "WARN")

    def rebooted(self, jump: float) -> None:
        """The autopilot's clock restarted: forget the clock fit and the controller's state,
        and move the flight's time origin so that flight time (and --duration) carries on."""
        self.say(f"telemetry time jumped back {-jump:.1f} s (autopilot reboot?): resetting", "reject", "WARN")
        self.clock.reset()
        if self.t_track0 is not None:
            self.t_track0 += jump
        if self.flight is not None:
            self.flight.shift_time(jump)
            self.flight.reset()

    def on_batch_end(self) -> None:
        """A datagram was read: :meth:`ControlStep.on_batch_end
        <daif_mav.companion.control.ControlStep.on_batch_end>`."""
        self.control.on_batch_end()

    def take_over(self, why: str) -> None:
        """The operator (or the autopilot's own failsafe) has the vehicle: stop streaming now,
        end the metrics here, send nothing more, and end the run (exit status 3)."""
        if not self.supervisor.take_over():
            return
        tel = self.telemetry
        t = (tel.last_t_s - self.t_track0) if self.t_track0 is not None and tel.last_t_s is not None else None
        self.metrics.operator_takeover = {"reason": why, "mode": tel.mode, "flight_time_s": t}
        self.say(f"operator takeover ({why}): setpoints stopped, no further commands", "takeover", "WARN")
        self.stop(f"operator takeover: {why}")

    # -- the ticker --------------------------------------------------------------------------
    def health(self, now_ns: int) -> None:
        """The companion's ticker, 20 Hz of the autopilot's clock: telemetry freshness (stop
        motion when it stops, resume when it comes back) and hold streaming."""
        cfg, last = self.cfg, self.telemetry.last_rx_ns
        # --telemetry-timeout is autopilot time (an emulator may run faster than wall time)
        stale_s = (now_ns - last) / 1e9 * self.clock.rate if last else float("inf")
        action = self.supervisor.health(stale_s > cfg.telemetry_timeout, self.flavour == "px4")
        if action is Health.FAILSAFE:
            self.say(f"no telemetry for {cfg.telemetry_timeout:g} s: stopping motion (zero velocity)",
                     "failsafe", "WARN")
        elif action is Health.RESUME:
            self.flight.reset()
            self.say("telemetry back: resuming tracking", "failsafe")
        if action in (Health.FAILSAFE, Health.STOP, Health.STREAM):
            self.offboard.stop()  # PX4 enters (and stays in) OFFBOARD only while setpoints stream
        if self.serve is not None:
            self.serve.health(stale_s)  # an outage that lasts ends the segment
