"""The companion daemon: a :class:`Companion` owns the link, a :class:`Vehicle` per autopilot
flies behind it (one without ``--fleet``: the single-vehicle companion is a fleet of one).

Companion (the link):

* reader     - every message from the link(s), as the endpoint receives it (its datagram
               callback: no queue between the socket and the controller), handed to the vehicle
               of its source system (an autopilot's first HEARTBEAT adds it); once the datagram
               is read (the endpoint's ``on_batch_end``), each vehicle it carried steps on its
               fresh sample at once;
* ticker     - 20 Hz: every vehicle's health check; our HEARTBEAT at 1 Hz and TIMESYNC requests at
               10 Hz once per peer address; the separation watch; the live status line.

Vehicle (one autopilot):

* its messages - HEARTBEAT (autopilot, mode, armed), position telemetry (validated, handed to
               the controller), TIMESYNC, COMMAND_ACK, STATUSTEXT;
* controller - one control step per fresh telemetry sample, setpoint sent at once, bookkeeping
               after; its ``controller`` task only carries a failed step's exception to
               :meth:`Vehicle.run`;
* health     - telemetry freshness (stop commanding motion when it stops, resume when it comes
               back), setpoint streaming while not tracking (PX4 wants it before OFFBOARD);
* sequence   - its own task: wait until the autopilot is ready (position estimate, TIMESYNC;
               arming with ``--arm``) while it keeps talking, arm / take off / switch mode
               (``--arm``) or wait for the operator to have it airborne in OFFBOARD/GUIDED, track
               for ``--duration``, then hold.

The operator is in command: once the companion flies a vehicle, a mode it did not ask for, a
disarm or a landing is a takeover (:meth:`Vehicle._take_over`): setpoints stop at once, the
metrics end there, and no mode, arm or hold command is sent afterwards. Every setpoint is
bounded where it leaves (:func:`bound_setpoint`), whatever the controller computed.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import json
import math
import sys
import time
from collections import Counter

import numpy as np

from daif_mav.core.autopilot import MODEL_PARAMS
from daif_mav.link import RemoteClock, TlogWriter, mavlink as mav, open_endpoint, timesync_reply
from daif_mav.link import modes, timebase
from daif_mav.link.endpoint import UDP_DRAIN_MAX
from daif_mav.link.fastpack import SET_POSITION_TARGET_LOCAL_NED
from daif_mav.link.signing import key_id, load_signing_key
from daif_mav.records import Event

from .config import CompanionConfig
from .mission import MissionFlight
from .fleet import (FleetSpec, SeparationWatch, expand_connection, fleet_document, fleet_status_line,
                    home_from_global, homes_ne, vehicle_documents)
from .parameters import ParameterReader, model_from_parameters
from .flight import flies_autopilot_model
from .flight import (DONE, HOLDING, MASK_ACCELERATION, MASK_POS_VEL, MASK_VELOCITY, PREPARING, PROFILES,
                     TAKEN_OVER, TAKING_OFF, TRACKING, WAITING, FlightLoop, FlightMetrics, bound_values,
                     validate_sample)

#: exit status of `daif-mav companion` when the operator took the vehicle over
EXIT_TAKEOVER = 3
#: an autopilot silent for this long (s) while the companion waits for it to be ready is gone
SILENT_AUTOPILOT_S = 5.0
#: a change of the predictor horizon by more than this (s, and 25 %) is a dashboard event
HORIZON_JUMP_S = 0.05
#: a fleet's UDP receive buffer (the kernel caps it at net.core.rmem_max): 50 vehicles' bursts
FLEET_RCVBUF_BYTES = 4 << 20
#: a fleet asks for HEARTBEAT at most this often (Hz): a takeover is seen within 0.1 s, and
#: the link does not carry as many HEARTBEATs as positions
FLEET_HEARTBEAT_HZ = 10.0


class CompanionError(Exception):
    """The flight cannot go on (no autopilot, arming refused for too long...): one-line reason."""


class PathRefused(CompanionError):
    """The path or mission cannot be flown from here (its start too far, a bad downloaded
    mission): a usage error, exit status 2."""


def say(out, cfg: CompanionConfig, sink, tag: str, text: str, kind: str, level: str, t_s: float) -> None:
    """An event line ``[tag] text`` (clearing a live status line first), and on the dashboard."""
    if sys.stderr.isatty() and not cfg.quiet:
        out.write("\r\033[K")
    out.write(f"[{tag}] {text}\n")
    out.flush()
    if sink is not None:
        sink.log_event(Event(t_s, kind, text, level))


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
    """One autopilot's flight: sequence, clock, controller, failsafe, takeover watch and metrics.

    The unit a :class:`Companion` runs per system id (one for the single-vehicle companion, one
    per autopilot with ``--fleet``). It never touches a socket: what it sends goes through
    ``ep`` (a :class:`VehicleLink`), what it receives is handed to :meth:`_on_message` /
    :meth:`_on_batch_end` by the companion's reader, and :meth:`health` is called by the
    companion's ticker. ``await run()`` flies until ``stop()`` (or ``--duration``), then holds.

    Args:
        config: validated options of this vehicle (a fleet file may change them per vehicle).
        sysid: the autopilot's system id.
        sink: optional dashboard sink (``log_step``, ``log_event``, ``log_path``, ``close``).
        truth: optional callable returning the emulator's ground truth (``.position``,
            ``.velocity``) for the dashboard; never used for control.
        configured_delay_s: the emulator's configured up + down latency, for the dashboard.
        tag: prefix of the event lines (``"companion"``; ``"vehicle 3"`` in a fleet).
    """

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
        self.phase = WAITING
        self.flavour: str | None = None if config.autopilot == "auto" else config.autopilot
        self.target_sysid = sysid
        self.mode = "?"
        self.armed = False
        self.landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state, once heard
        self._gps: tuple[int, int] | None = None  # GPS_RAW_INT (fix type, satellites)
        self._ekf_flags: int | None = None        # EKF_STATUS_REPORT.flags (ArduPilot)
        self._last_heartbeat_ns = 0
        self._last_seq: int | None = None  # newest MAVLink sequence number from our autopilot
        self._last_seq_ns = 0
        self._expected_modes: set[str] = set()  # modes the companion itself put the vehicle in
        self._in_command = False  # the companion commands the vehicle: a takeover is watched for
        self._horizon_ref_s: float | None = None  # slow average of the horizon (jump events)
        self.flight: FlightLoop | None = None
        self.ep = None
        self._stop = asyncio.Event()
        self._heartbeat_seen = asyncio.Event()
        self._sample = None            # (t_s, y = [pos, vel], rx_ns) of the last accepted sample
        self._sample_fresh = False     # not yet seen by the controller
        self._controlling = True       # control steps run (off once shutting down or after a fault)
        self._fault: asyncio.Future | None = None  # a control step's exception, for run()
        self._last_t_s: float | None = None
        self._last_rx_ns = 0
        self._position = None          # last accepted (pos, vel)
        self._acks: dict[int, asyncio.Future] = {}
        self.parameters = ParameterReader(sysid or 1, config.target_compid)
        self._statustext: list[str] = []
        self._t_track0: float | None = None
        self._reboot_candidates: list[float] = []  # samples on a new, earlier timeline
        self._home_amsl_m: float | None = None
        self.home_lat_lon: tuple[float, float] | None = None  # HOME_POSITION (or GLOBAL_POSITION_INT - local)
        self._home_from_position = True  # until a HOME_POSITION comes
        #: where the vehicle comes to rest if told to stop now (the separation watch's position):
        #: the controller's delay-horizon prediction plus its braking (:meth:`predicted_stop`)
        self.stop_point_ned: np.ndarray | None = None
        self.velocity_ned: np.ndarray | None = None  # its velocity then (predicted, else measured)
        self.held = False              # the separation watch holds this vehicle (zero velocity)
        self._was_held = False
        self.on_map = False            # placed at its home on a fleet's dashboard map
        self._failsafe = False
        self.exit_reason = ""
        self.error: str | None = None  # why the flight could not go on (a fleet carries on)
        self._virtual_clock = False    # a lockstep loop's clock (host figures: CPU time)
        #: the mission side of the flight (--path plan / autopilot, --fence, approach, end action)
        self.mission = MissionFlight(self)

    # -- public ----------------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            self.exit_reason = reason
            self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    async def run(self) -> dict:
        """Fly this vehicle until stopped (``--duration``, takeover, ``stop()``), then hold;
        returns its metrics document. A :class:`CompanionError` (not ready, refused) is raised
        after the hold."""
        self._fault = asyncio.get_running_loop().create_future()
        self._virtual_clock = timebase.is_virtual()
        tasks = [asyncio.create_task(self._sequence(), name=f"{self.tag} sequence"),
                 asyncio.create_task(self._controller(), name=f"{self.tag} controller"),
                 asyncio.create_task(self._stop.wait())]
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
            await self._finish()
        return self.document()

    def document(self) -> dict:
        """The metrics document of this vehicle (``--metrics``; one entry of a fleet's)."""
        doc = self.metrics.document(self.flight.name if self.flight is not None else self.cfg.controller)
        doc.update(self.mission.document())
        return doc

    # -- logging ---------------------------------------------------------------------------
    def say(self, text: str, kind: str = "info", level: str = "INFO") -> None:
        say(self.out, self.cfg, self.sink, self.tag, text, kind, level,
            self._last_t_s if self._last_t_s is not None else 0.0)

    # -- MAVLink helpers -------------------------------------------------------------------
    def _send(self, msg) -> None:
        self.ep.send(msg)

    def _remote_ms(self) -> int:
        return max(0, int(self.clock.to_remote_s(timebase.monotonic_ns()) * 1000)) & 0xFFFFFFFF

    def _send_setpoint(self, mask: int, values: np.ndarray) -> None:
        """Bound (finite, --max-speed / --max-accel) and send one setpoint; never after a takeover."""
        if self.phase in (TAKEN_OVER, DONE):
            return
        values = values.tolist() if isinstance(values, np.ndarray) else [float(v) for v in values]
        mask, values, why = bound_values(mask, values, self.cfg.max_speed, self.cfg.max_accel)
        if why == "clamped":
            self.metrics.setpoints_clamped += 1
        elif why == "non-finite":
            self.metrics.setpoints_nonfinite += 1
            if self.metrics.setpoints_nonfinite in (1, 10, 100, 1000):
                self.say(f"non-finite command replaced by zero velocity "
                         f"({self.metrics.setpoints_nonfinite} so far)", "reject", "WARN")
        x = y = z = vx = vy = vz = ax = ay = az = 0.0
        if mask == MASK_VELOCITY:
            vx, vy, vz = values
        elif mask == MASK_ACCELERATION:
            ax, ay, az = values
        else:  # position + velocity
            x, y, z, vx, vy, vz = values
        # SET_POSITION_TARGET_LOCAL_NED, pre-compiled (fields in wire order)
        self.ep.send_packed(SET_POSITION_TARGET_LOCAL_NED, self._remote_ms(), x, y, z, vx, vy, vz,
                            ax, ay, az, 0.0, 0.0, mask, self.target_sysid or 1, self.cfg.target_compid,
                            mav.MAV_FRAME_LOCAL_NED)
        self.metrics.setpoints += 1

    def _send_stop(self) -> None:
        self._send_setpoint(MASK_VELOCITY, np.zeros(3))

    async def command(self, command: int, *params: float, retries: int = 3) -> int | None:
        """COMMAND_LONG with retries; the COMMAND_ACK result (None: no answer). After a takeover
        nothing is sent (the operator is in command)."""
        if self.phase == TAKEN_OVER:
            return None
        p = list(params) + [0.0] * (7 - len(params))
        rtt = self.clock.rtt_s or 0.0
        timeout = max(0.5, 3.0 * rtt / max(self.clock.rate, 1e-3))
        for attempt in range(retries + 1):
            fut = asyncio.get_running_loop().create_future()
            self._acks[command] = fut
            self._send(mav.MAVLink_command_long_message(
                self.target_sysid or 1, self.cfg.target_compid, command, attempt, *p))
            try:
                return await asyncio.wait_for(fut, timeout)
            except asyncio.TimeoutError:
                continue
            finally:
                self._acks.pop(command, None)
        return None

    async def command_until_accepted(self, command: int, *params: float, timeout_s: float = 10.0) -> int | None:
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
        self._expected_modes.add(name)
        result = await self.command_until_accepted(mav.MAV_CMD_DO_SET_MODE, *modes.set_mode_params(self.flavour, name))
        if result != mav.MAV_RESULT_ACCEPTED:
            self.say(f"mode {name} refused (result {result})", "mode", "WARN")
        return result == mav.MAV_RESULT_ACCEPTED

    # -- tasks -----------------------------------------------------------------------------
    def _on_message(self, rx) -> None:
        """The reader, for this vehicle's messages: the companion hands it every message whose
        source system is this vehicle's (from the address that system is known at)."""
        msg = rx.msg
        mid = msg.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            if not self._reordered(msg):
                self._on_heartbeat(msg)
            return
        self._reordered(msg)  # keeps the newest sequence number
        if mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if msg.get_srcComponent() != self.cfg.target_compid:
                self.counters["ignored_other_component"] += 1
                return
            self._on_position(msg, rx.rx_ns)
        elif mid == mav.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:  # the autopilot's own request: answer it
                self._send(timesync_reply(msg, timebase.monotonic_ns()))
            elif self.clock.add(msg.ts1, msg.tc1, rx.rx_ns):
                self.counters["clock_resets"] = self.clock.resets
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self._home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
            if self._home_from_position and self._position is not None:  # until a HOME_POSITION
                self.home_lat_lon = home_from_global(msg.lat / 1e7, msg.lon / 1e7, self._position[0])
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self.home_lat_lon = (msg.latitude / 1e7, msg.longitude / 1e7)
            self._home_from_position = False
            self.mission.on_message(msg)
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._on_landed_state(msg.landed_state)
        elif mid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            self._gps = (msg.fix_type, msg.satellites_visible)
        elif mid == mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            self._ekf_flags = msg.flags
        elif mid == mav.MAVLINK_MSG_ID_PARAM_VALUE:
            self.parameters.heard(msg)
        elif mid == mav.MAVLINK_MSG_ID_COMMAND_ACK:
            fut = self._acks.get(msg.command)
            if fut is not None and not fut.done():
                fut.set_result(msg.result)
        elif self.mission.on_message(msg):
            pass
        elif mid == mav.MAVLINK_MSG_ID_STATUSTEXT:
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            text = text.rstrip("\x00")
            self._statustext.append(text)
            self.say(f"autopilot: {text}", "info", "WARN" if msg.severity <= 4 else "INFO")

    def _reordered(self, msg) -> bool:
        """True for a frame of our autopilot's older than the newest one seen (MAVLink sequence
        numbers, modulo 256): a jittery link delivers late HEARTBEATs, and a stale mode in one
        would look like a takeover. Other frames only move the newest sequence number. After a
        second of silence (an outage, a reboot: the counter restarts) any number is taken."""
        if (self.target_sysid is None or msg.get_srcSystem() != self.target_sysid
                or msg.get_srcComponent() != self.cfg.target_compid):
            return False
        seq, last, now = msg.get_seq(), self._last_seq, timebase.monotonic_ns()
        if last is not None and now - self._last_seq_ns < 1_000_000_000 and 0 < (last - seq) % 256 < 128:
            self.counters["reordered_heartbeats"] += msg.get_msgId() == mav.MAVLINK_MSG_ID_HEARTBEAT
            return True
        if last is not None and now - self._last_seq_ns < 1_000_000_000:
            self.metrics.frames_lost += (seq - last - 1) % 256  # gaps: link loss, full socket buffers
        self._last_seq, self._last_seq_ns = seq, now
        return False

    def _on_heartbeat(self, msg) -> None:
        if msg.autopilot == mav.MAV_AUTOPILOT_INVALID or msg.type == mav.MAV_TYPE_GCS:
            return
        src = msg.get_srcSystem()
        if src != self.target_sysid:
            self.counters["ignored_other_system"] += 1
            return
        if msg.get_srcComponent() != self.cfg.target_compid:
            self.counters["ignored_other_component"] += 1
            return
        if self.flavour is None:
            self.flavour = modes.flavour_of(msg.autopilot) or "px4"
        mode = modes.mode_name(self.flavour, msg.custom_mode) if msg.base_mode & 1 else "?"
        armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        self._last_heartbeat_ns = timebase.monotonic_ns()
        if mode != self.mode:
            if self._heartbeat_seen.is_set():
                self.say(f"mode {self.mode} -> {mode}", "mode")
            self.mode = mode
            if self._in_command and mode not in self._expected_modes:
                self._take_over(f"mode changed to {mode}")
        if armed != self.armed:
            self.say("armed" if armed else "disarmed", "arm")
            self.armed = armed
            if self._in_command and not armed:
                self._take_over("disarmed")
        self._heartbeat_seen.set()

    def _on_landed_state(self, state: int) -> None:
        if state != self.landed_state and self._in_command and self.phase == TRACKING and state in (
                mav.MAV_LANDED_STATE_LANDING, mav.MAV_LANDED_STATE_ON_GROUND):
            self._take_over("landing" if state == mav.MAV_LANDED_STATE_LANDING else "landed")
        self.landed_state = state

    def _take_over(self, why: str) -> None:
        """The operator (or the autopilot's own failsafe) has the vehicle: stop streaming now,
        end the metrics here, send nothing more, and end the run with :data:`EXIT_TAKEOVER`."""
        if self.phase in (TAKEN_OVER, DONE):
            return
        self.phase = TAKEN_OVER
        self._in_command = False
        t = (self._last_t_s - self._t_track0) if self._t_track0 is not None and self._last_t_s is not None else None
        self.metrics.operator_takeover = {"reason": why, "mode": self.mode, "flight_time_s": t}
        self.say(f"operator takeover ({why}): setpoints stopped, no further commands", "takeover", "WARN")
        self.stop(f"operator takeover: {why}")

    def _on_position(self, msg, rx_ns: int) -> None:
        self.metrics.received += 1
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        t_s = msg.time_boot_ms / 1000.0
        why = validate_sample(pos, vel)
        if why is None and self._last_t_s is not None and t_s <= self._last_t_s:
            if t_s < self._last_t_s - 1.0 and self._confirms_reboot(t_s):
                self._rebooted(t_s)
            else:
                why = "out of order or repeated timestamp"
        elif why is None:
            self._reboot_candidates.clear()  # the old timeline goes on: it was a stray frame
        if why is not None:
            self.metrics.rejected += 1
            self.counters[f"rejected: {why}"] += 1
            if self.counters[f"rejected: {why}"] in (1, 10, 100, 1000):
                self.say(f"telemetry rejected ({why}), {self.metrics.rejected} so far", "reject", "WARN")
            return
        self._last_t_s = t_s
        self._last_rx_ns = rx_ns
        y = np.array((*pos, *vel))
        self._position = (y[:3], y[3:])
        self._sample = (t_s, y, rx_ns)
        self._sample_fresh = True  # controlled by _on_batch_end, once the datagram is read

    def _confirms_reboot(self, t_s: float, needed: int = 3) -> bool:
        """A jump back of over 1 s counts as a reboot once ``needed`` samples in a row move
        forward on the new timeline: one stale or replayed frame does not reset the flight."""
        c = self._reboot_candidates
        if c and t_s <= c[-1]:
            c.clear()
        c.append(t_s)
        return len(c) >= needed

    def _rebooted(self, t_s: float) -> None:
        """The autopilot's clock restarted: forget the clock fit and the controller's state,
        and move the flight's time origin so that flight time (and --duration) carries on."""
        jump = t_s - self._last_t_s
        self._reboot_candidates.clear()
        self.counters["reboots"] += 1
        self.say(f"telemetry time jumped back {-jump:.1f} s (autopilot reboot?): resetting", "reject", "WARN")
        self.clock.reset()
        if self._t_track0 is not None:
            self._t_track0 += jump
        if self.flight is not None:
            self.flight.target.t0_s += jump
            self.flight.reset()

    async def _controller(self) -> None:
        """Ends, with its exception, only when a control step failed (the steps themselves run
        in the reader, :meth:`_on_batch_end`): ``run()`` then raises it, as for any task."""
        await self._fault

    def _on_batch_end(self) -> None:
        """After each datagram (stream chunk) is read: one control step for a fresh sample, at
        once. Several samples in one chunk are one step, on the newest (as they were when the
        step ran in its own task)."""
        if not self._sample_fresh:
            return
        self._sample_fresh = False
        if not self._controlling or self.phase != TRACKING or self._failsafe:
            return
        self.metrics.tracking_samples += 1
        try:
            self._control_step()
        except Exception as exc:  # the run ends with it (the endpoint would only count it)
            self._controlling = False
            if self._fault is not None and not self._fault.done():
                self._fault.set_exception(exc)
            else:
                raise

    def _control_step(self) -> None:
        cpu0_ns = time.thread_time_ns() if self._virtual_clock else None
        cfg = self.cfg
        t_s, y, rx_ns = self._sample
        fl = self.flight
        if cfg.fixed_delay_s is not None:
            horizon = cfg.fixed_delay_s
            age = None
        else:
            age, horizon = self._horizon(t_s)
        t_act = t_s + horizon + fl.dead_time_s
        holding = self.held or self.mission.fence_holding
        if self._was_held and not holding:  # released: the commands in flight were stops, not
            fl.reset()                      # the controller's; restart it from the measurement
        self._was_held = holding
        try:
            cmd = fl.command_state(t_s, y, t_act)
        except ValueError as exc:  # a sample the controller cannot use: drop, restart it
            self.metrics.rejected += 1
            self.counters[f"controller: {exc}"] += 1
            fl.reset()
            return
        fenced = self.mission.fence_blocks(t_s, y, cmd, t_act - t_s)
        if self.held or fenced:  # the separation watch / the fence: stay put until clear again
            self._send_stop()
        else:
            self._send_setpoint(self._mask, cmd)
        self.metrics.control_setpoints += 1
        if cpu0_ns is None:
            latency_ms = (timebase.monotonic_ns() - rx_ns) / 1e6
        else:  # lockstep: the clock stands still during a step; its host figure is its CPU time
            latency_ms = (time.thread_time_ns() - cpu0_ns) / 1e6
        rec = fl.record()  # bookkeeping after the setpoint is out
        if cfg.min_separation:  # only the separation watch reads the stopping point
            self._update_stop_point(rec.predicted, y, t_act - t_s, fl.lag_s)
        if self.mission.approaching(t_s):  # approaching the path (or rejoining it): not its metrics
            self.mission.approach_step(rec)
            if self.sink is not None:
                self.sink.log_step(rec)
            return
        rec.loop_latency_ms = latency_ms
        rec.telemetry_age_s = age
        rec.configured_delay_s = self.configured_delay_s
        t_track = t_s - self._t_track0
        m = self.metrics
        if latency_ms > m.window_latency_max_ms:
            m.window_latency_max_ms = latency_ms
        if t_track >= cfg.settle:
            m.latency_ms.append(latency_ms)
        if self.truth is not None:
            tr = self.truth()
            rec.truth = np.concatenate((tr.position, tr.velocity))
        self.metrics.add(rec, t_track)
        if self.sink is not None:
            self.sink.log_step(rec)
        self.mission.step(t_track, y)
        if cfg.duration is not None and t_track >= cfg.duration:
            self.mission.duration_ended()
            self.stop(f"flew {cfg.duration:g} s")

    def _update_stop_point(self, predicted, y: np.ndarray, horizon_s: float, lag_s: float) -> None:
        """``stop_point_ned`` and ``velocity_ned`` from the controller's delay-horizon prediction,
        or, while held (that prediction assumes the controller's own commands went out) or with
        no prediction (onboard), from the measurement carried over the horizon."""
        self.stop_point_ned, self.velocity_ned = self.predicted_stop(predicted, y, horizon_s, lag_s)

    def predicted_stop(self, predicted, y: np.ndarray, horizon_s: float, lag_s: float,
                       velocity=None) -> tuple[np.ndarray, np.ndarray]:
        """(stopping point, velocity then): where the vehicle comes to rest if a stop acts at
        the delay horizon, the one prediction the separation watch and the fence share. The
        position and velocity at the horizon come from the controller's prediction, or, while
        held (that prediction assumes the controller's own commands went out) or with no
        prediction (onboard), from the measurement carried over the horizon; ``velocity``
        (default: that one) is the velocity braked from, :func:`daif_mav.core.fence.stopping_point`
        at --max-accel (an autopilot brakes at a bounded deceleration: ArduCopter's WPNAV_ACCEL
        defaults to 2.5 m/s^2, PX4's MPC_ACC_HOR to 3; PX4's OFFBOARD velocity control may brake
        harder, so the default 2.5 errs long)."""
        from daif_mav.core.fence import stopping_point
        if predicted is not None and not (self.held or self.mission.fence_holding):
            pos, vel = predicted[:3], predicted[3:6]
        else:
            pos, vel = y[:3] + y[3:6] * horizon_s, y[3:6]
        v = vel if velocity is None else velocity
        return stopping_point(pos, v, lag_s, self.cfg.max_accel), vel

    def _horizon(self, t_s: float) -> tuple[float, float]:
        """(telemetry age, horizon) of a sample, autopilot seconds: age + uplink delay, never
        less than the measured round trip (a sample cannot be younger than the downlink, nor a
        command faster than the uplink). A jump of the horizon is an event."""
        clock = self.clock
        age = max(0.0, clock.to_remote_s(timebase.monotonic_ns()) - t_s)
        rtt = clock.rate * (clock.rtt_s or 0.0)
        horizon = age + (clock.one_way_s or 0.0)
        if horizon < rtt:
            self.counters["horizon_floored"] += 1
            horizon = rtt
        ref = self._horizon_ref_s
        if ref is None:
            self._horizon_ref_s = horizon
        elif abs(horizon - ref) > max(HORIZON_JUMP_S, 0.25 * ref):
            self.say(f"delay estimate jumped: horizon {ref * 1000:.0f} -> {horizon * 1000:.0f} ms "
                     f"(round trip {rtt * 1000:.0f} ms)", "delay", "WARN")
            self._horizon_ref_s = horizon
        else:
            self._horizon_ref_s = ref + 0.02 * (horizon - ref)
        return age, horizon

    def health(self, now_ns: int) -> None:
        """The companion's ticker, 20 Hz of the autopilot's clock: telemetry freshness (stop
        motion when it stops, resume when it comes back) and hold streaming."""
        cfg = self.cfg
        # --telemetry-timeout is autopilot time (an emulator may run faster than wall time)
        stale = self._last_rx_ns == 0 or (now_ns - self._last_rx_ns) / 1e9 * self.clock.rate > cfg.telemetry_timeout
        if self.phase == TRACKING:
            if stale and not self._failsafe:
                self._failsafe = True
                self.say(f"no telemetry for {cfg.telemetry_timeout:g} s: stopping motion (zero velocity)",
                         "failsafe", "WARN")
            if self._failsafe:
                if not stale:
                    self._failsafe = False
                    self.flight.reset()
                    self.say("telemetry back: resuming tracking", "failsafe")
                else:
                    self._send_stop()
        elif self.phase in (PREPARING, HOLDING) and self.flavour == "px4":
            self._send_stop()  # PX4 enters (and stays in) OFFBOARD only while setpoints stream

    @property
    def failsafe(self) -> bool:
        """Tracking, but telemetry stopped: motion stopped until it comes back."""
        return self._failsafe

    def status_line(self) -> str:
        """The live status line of a single-vehicle companion (fits 80 columns)."""
        m = self.metrics
        pos = self._position[0] if self._position is not None else None
        where = f"N {pos[0]:6.1f} E {pos[1]:6.1f} alt {-pos[2]:5.1f}" if pos is not None else "no telemetry"
        err = f"xtrack {m.cross[-1]:+6.2f} m" if m.cross else "xtrack   -   "
        delay = m.last_delay_s
        d = f"delay {delay * 1000:5.0f} ms" if delay is not None else "delay   -   "
        return f"{self.phase:<10} {self.mode:<9} {where}  {err}  {d}  {m.received} rx"

    # -- the flight ------------------------------------------------------------------------
    async def _wait(self, predicate, timeout_s: float, what: str) -> None:
        deadline = timebase.monotonic() + timeout_s
        while not predicate():
            if timebase.monotonic() > deadline:
                raise CompanionError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(0.02)

    def _profile(self):
        prof = PROFILES[(self.flavour, self.cfg.setpoint)]
        changes = {}
        identified = getattr(self.cfg, "profile_values", None)
        if identified is not None:  # --profile FILE (validated with the options)
            changes["lag_s"], changes["dead_time_s"] = identified["lag_s"], identified["dead_time_s"]
        if self.cfg.model_lag is not None:
            changes["lag_s"] = self.cfg.model_lag
        if self.cfg.model_dead_time is not None:
            changes["dead_time_s"] = self.cfg.model_dead_time
        for name in ("k1", "k2", "disturbance_rw"):
            if getattr(self.cfg, name) is not None:   # on either model
                changes[name] = changes[f"autopilot_{name}"] = getattr(self.cfg, name)
        if changes:
            from dataclasses import replace
            prof = replace(prof, **changes)
        return prof

    async def _autopilot_model(self, profile):
        """The profile with the autopilot's own model (:mod:`daif_mav.core.autopilot`) built from
        the parameters read from it (the built-in values for any it does not answer, with one
        warning), or as it is (``--model lag``, acceleration setpoints). Recorded in the
        metrics (``autopilot_model``); the PARAM_VALUEs are in the tlog."""
        cfg = self.cfg
        model = cfg.model
        if model == "auto" and (getattr(cfg, "profile_values", None) is not None or cfg.model_lag is not None
                                or cfg.model_dead_time is not None):
            model = "lag"   # an identified or given lag and dead time: the user's model
        if not flies_autopilot_model(model, self.flavour, cfg.setpoint):
            self.metrics.autopilot_model = {"model": "lag", "lag_s": profile.lag_s,
                                            "dead_time_s": profile.dead_time_s}
            return profile
        names = MODEL_PARAMS[self.flavour]
        self.parameters.sysid = self.target_sysid or 1
        timeout = max(3.0, 10.0 * (self.clock.rtt_s or 0.0) / max(self.clock.rate, 1e-3))
        read = await self.parameters.read(self._send, names, timeout_s=timeout)
        params, missing = model_from_parameters(self.flavour, read)
        if missing:
            self.say(f"could not read {', '.join(missing)} from the autopilot: built-in values for "
                     f"{'them' if len(missing) > 1 else 'it'}", "info", "WARN")
        if read:
            self.say("autopilot model from its parameters: " + ", ".join(f"{n} {v:g}" for n, v in read.items()))
        self.metrics.autopilot_model = {
            "model": "autopilot", "autopilot": self.flavour, "parameters": read, "missing": missing,
            "dead_time_s": params.dead_time_s, "loop_rate_hz": params.loop_rate_hz,
            "horizontal": dataclasses.asdict(params.horizontal), "vertical": dataclasses.asdict(params.vertical)}
        return dataclasses.replace(profile, autopilot=params)

    async def _sequence(self) -> None:
        cfg = self.cfg
        await self._heartbeat_seen.wait()  # the companion creates a vehicle on its first HEARTBEAT
        self.say(f"autopilot: system {self.target_sysid}, {self.flavour}, mode {self.mode}")
        self.phase = PREPARING
        ready_by = timebase.monotonic() + cfg.ready_timeout
        await self._wait_ready(lambda: self._position is not None, ready_by, "a position estimate (LOCAL_POSITION_NED)",
                               request=self._request_streams)
        if cfg.fixed_delay_s is None:
            await self._wait_ready(lambda: self.clock.synced, ready_by, "TIMESYNC replies")
            self.say(f"link delay ~{self.clock.one_way_s * 1000:.0f} ms each way (clock rate x{self.clock.rate:.2f})", "delay")
        await self.mission.prepare(ready_by)
        profile = await self._autopilot_model(self._profile())
        if getattr(cfg, "profile_values", None) is not None:
            self.say(f"model from --profile {cfg.profile}: dead time {profile.dead_time_s * 1000:.0f} ms, "
                     f"lag {profile.lag_s * 1000:.0f} ms")
        self.flight = self._make_flight(profile)
        self.mission.check_start()
        self._mask = {"velocity": MASK_VELOCITY, "acceleration": MASK_ACCELERATION}.get(
            self.flight.kind, MASK_POS_VEL)
        if self.sink is not None:
            self.sink.log_path(self._path_points())
        want = modes.SETPOINT_MODE[self.flavour]
        if cfg.arm:
            await self._arm_and_take_off(want, ready_by)
        else:
            self.say(f"waiting for the operator: arm, take off, switch to {want}")
            await self._wait(lambda: self.armed and self.mode == want and self._airborne(), 24 * 3600.0,
                             f"{want}, armed and airborne")
            self._in_command = True  # from here on, a disarm or a mode we did not ask for is a takeover
        self._expected_modes = {want}
        self._t_track0 = self._last_t_s
        self.flight.begin(self._t_track0)
        self._t_track0 += self.mission.begin()  # an approach first: flight time starts after it
        self.phase = TRACKING
        self.say(f"tracking with {self.flight.name} ({profile.setpoint} setpoints)", "mode")
        await self._stop.wait()

    def _make_flight(self, profile) -> FlightLoop:
        """What flies once tracking starts (a subclass may fly something else, e.g. an excitation)."""
        cfg = self.cfg
        path = self.mission.path if self.mission.path is not None else cfg.make_path()
        return FlightLoop(cfg.controller, profile, path, cfg.altitude, cfg.max_speed, cfg.max_accel)

    def _airborne(self) -> bool:
        """In the air, by EXTENDED_SYS_STATE where the autopilot sends it, else by altitude."""
        if self.landed_state is not None and self.landed_state != mav.MAV_LANDED_STATE_UNDEFINED:
            return self.landed_state == mav.MAV_LANDED_STATE_IN_AIR
        return self._position is not None and -self._position[0][2] > 1.0

    def _request_streams(self) -> None:
        """Ask for what the companion reads: position at --rate; HEARTBEAT at the same rate (a
        takeover is seen within a telemetry period); landed state; GPS and EKF state to show
        what a booting autopilot waits for. In a fleet HEARTBEAT comes at FLEET_HEARTBEAT_HZ,
        and what it does not read is turned down (ATTITUDE off, GLOBAL_POSITION_INT and
        HOME_POSITION to 1 Hz for the home): PX4
        streams ATTITUDE at 100 Hz on its onboard link, more messages than position itself, on a
        link that carries every vehicle. Fire and forget: repeated while waiting."""
        rate = self.cfg.rate
        hb_hz = min(rate, FLEET_HEARTBEAT_HZ) if self.cfg.fleet else rate
        streams = [(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate), (mav.MAVLINK_MSG_ID_HEARTBEAT, hb_hz),
                   (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0), (mav.MAVLINK_MSG_ID_GPS_RAW_INT, 1.0),
                   (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 1.0)]
        if self.cfg.fleet:
            streams += [(mav.MAVLINK_MSG_ID_ATTITUDE, None), (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1.0),
                        (mav.MAVLINK_MSG_ID_HOME_POSITION, 1.0)]
        for mid, hz in streams:
            self._send(mav.MAVLink_command_long_message(
                self.target_sysid or 1, self.cfg.target_compid, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                float(mid), 1e6 / hz if hz else -1.0, 0, 0, 0, 0, 0))

    def _readiness(self) -> str:
        """What the autopilot says it is waiting for (last STATUSTEXT, GPS, EKF)."""
        parts = []
        if self._gps is not None:
            parts.append(f"GPS fix {self._gps[0]}, {self._gps[1]} satellites")
        if self._ekf_flags is not None:
            parts.append(f"EKF flags 0x{self._ekf_flags:04x}")
        if self._statustext:
            parts.append(f"last: {self._statustext[-1]!r}")
        return "; ".join(parts) or "nothing said"

    def _check_alive(self, doing: str) -> None:
        if (timebase.monotonic_ns() - self._last_heartbeat_ns) / 1e9 > SILENT_AUTOPILOT_S:
            raise CompanionError(f"the autopilot went silent (no HEARTBEAT for {SILENT_AUTOPILOT_S:g} s) while {doing}")

    async def _wait_ready(self, predicate, deadline: float, what: str, request=None) -> None:
        """Wait for ``predicate`` until ``deadline`` (monotonic s) while the autopilot keeps
        talking: silent for SILENT_AUTOPILOT_S is an error at once. Every 10 s says what the
        autopilot reports it waits for; ``request()`` is sent at once, whether or not
        ``predicate`` already holds (PX4 streams position unasked, at its own rate), and repeated
        every 5 s while waiting."""
        if request is not None:
            request()
        next_request = timebase.monotonic() + 5.0
        next_say = timebase.monotonic() + 10.0
        while not predicate():
            now = timebase.monotonic()
            self._check_alive(f"waiting for {what}")
            if now > deadline:
                raise CompanionError(f"autopilot not ready after --ready-timeout {self.cfg.ready_timeout:g} s: "
                                     f"still waiting for {what} ({self._readiness()})")
            if request is not None and now >= next_request:
                request()
                next_request = now + 5.0
            if now >= next_say:
                self.say(f"waiting for {what} ({self._readiness()})", "info")
                next_say = now + 10.0
            await asyncio.sleep(0.02)

    async def _arm_and_take_off(self, want: str, ready_by: float) -> None:
        cfg = self.cfg
        # PX4 takes off in its TAKEOFF mode and holds (HOLD) before OFFBOARD; Copter stays in GUIDED
        self._expected_modes = {want, "TAKEOFF", "HOLD"} if self.flavour == "px4" else {want}
        # from its first mode or arm command on, the companion commands the vehicle: a mode it
        # did not ask for (the operator's, even before arming) or a disarm is a takeover
        self._in_command = True
        if self.flavour == "ardupilot":
            await self.set_mode("GUIDED")
        shown = 0
        while True:
            result = await self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if result == mav.MAV_RESULT_ACCEPTED:
                await self._wait(lambda: self.armed, 5.0 + 5 * (self.clock.rtt_s or 0), "the armed HEARTBEAT")
                break
            reason = self._statustext[-1] if len(self._statustext) > shown else f"result {result}"
            shown = len(self._statustext)
            if timebase.monotonic() > ready_by:
                raise CompanionError(f"arming refused until --ready-timeout {cfg.ready_timeout:g} s (last: {reason})")
            self._check_alive("arming")
            self.say(f"arming refused ({reason}); retrying", "arm", "WARN")
            await asyncio.sleep(1.0)
        self.phase = TAKING_OFF
        # ArduPilot takes a relative altitude; PX4 an AMSL one (NaN: its MIS_TAKEOFF_ALT)
        alt = cfg.altitude
        if self.flavour == "px4":
            alt = self._home_amsl_m + cfg.altitude if self._home_amsl_m is not None else math.nan
        result = await self.command_until_accepted(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        if result != mav.MAV_RESULT_ACCEPTED:
            raise CompanionError(f"takeoff refused (result {result})")
        self.say(f"taking off to {cfg.altitude:g} m")
        await self._wait(lambda: self.mode == "TAKEOFF" or -self._position[0][2] > 0.3, 10.0, "the takeoff")
        # done when at altitude, or when PX4 leaves its TAKEOFF mode (at its own default altitude;
        # the controller then climbs the rest)
        await self._wait(lambda: -self._position[0][2] >= 0.9 * cfg.altitude
                         or (self.flavour == "px4" and self.mode != "TAKEOFF" and -self._position[0][2] > 1.0),
                         120.0, "the takeoff altitude")
        if self.flavour == "px4":
            self.phase = PREPARING  # stream setpoints first: PX4 refuses OFFBOARD otherwise
            await asyncio.sleep(0.3)
            if not await self.set_mode(want):
                raise CompanionError(f"the autopilot refused {want}")
        await self._wait(lambda: self.mode == want, 10.0, f"mode {want} in HEARTBEAT")

    def _path_points(self) -> np.ndarray:
        path = self.flight.path
        if path.extend:
            s = path.state(0.0)[: path.n_axes]
            e = path.state(self.cfg.duration or 60.0)[: path.n_axes]
            return np.array([s, e])[:, :2]
        return path.points[:, :2]

    async def _finish(self) -> None:
        """Hold: runs on every exit path of :meth:`run` (end, Ctrl-C, SIGTERM, error)."""
        self._controlling = False  # no control step from here on
        was_flying = self.phase in (TRACKING, TAKING_OFF, HOLDING)  # not after a takeover
        self._in_command = False
        if self.ep is not None and self.flavour is not None and was_flying and await self.mission.end_action():
            pass  # the mission's end action (land, RTL) was sent instead of a hold
        elif self.ep is not None and self.flavour is not None and was_flying:
            self.phase = HOLDING
            self._send_stop()
            try:  # best effort: a hold mode so the autopilot does not run its own failsafe
                result = await asyncio.wait_for(
                    self.command(mav.MAV_CMD_DO_SET_MODE,
                                 *modes.set_mode_params(self.flavour, modes.HOLD_MODE[self.flavour]),
                                 retries=1), 2.0)
                ok = result == mav.MAV_RESULT_ACCEPTED
                self.say(f"sent hold ({modes.HOLD_MODE[self.flavour]}): {'accepted' if ok else f'result {result}'}", "mode")
            except asyncio.TimeoutError:
                self.say("sent hold (no answer)", "mode", "WARN")
        self.phase = DONE


class _OfVehicle:
    """A read-through to the single vehicle's attribute of the same name (``default`` before
    its first HEARTBEAT)."""

    def __init__(self, default=None):
        self.default = default

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        v = obj.vehicle
        return getattr(v, self.name) if v is not None else self.default


class Companion:
    """The link, and a :class:`Vehicle` per autopilot flown behind it. ``await run()`` returns
    when every vehicle is done (its ``--duration``, a takeover; in a fleet also an error) or
    ``stop()`` is called; it returns the metrics document (also written to ``--metrics``).

    Without ``--fleet`` the companion is a fleet of one: the first autopilot heard (or
    ``--target-sysid``), and the document is that vehicle's. With ``--fleet``: every autopilot
    heard (or those of ``--target-sysid 1,2,5``), each with its own clock, sequence, controller,
    failsafe and metrics (options per vehicle from ``--fleet-file``); the document is
    ``{"vehicles": [...], "fleet": {...}}`` (:func:`fleet_document`).

    One reader serves every vehicle: each message goes to the vehicle of its source system
    (from the endpoint and address that system is known at), and each vehicle's fresh sample is
    stepped once its datagram is read. One ticker (20 Hz) runs every vehicle's health check and
    sends our HEARTBEAT (1 Hz) and TIMESYNC requests (10 Hz) once per peer address, each request
    registered with the clock of every vehicle behind that address (a router answers with one
    reply per vehicle). Nothing a vehicle does waits on another: its sequence is its own task,
    and nothing on the socket path blocks.

    Args:
        config: validated options (``connect`` may name a port range: one endpoint per port).
        sink: dashboard sink; in a fleet, each vehicle logs through ``sink.vehicle(sysid)``.
        truth: optional ``truth(sysid)`` returning the emulator's ground truth (dashboard only).
        configured_delay_s: the emulator's configured up + down latency, for the dashboard.
        fleet: a :class:`FleetSpec` (default: from ``config.fleet_file`` when ``--fleet``).
        endpoint_factory: ``await factory(connection, **open_endpoint options)`` instead of
            :func:`open_endpoint` (a ``--workers`` shard's endpoints, fed by its parent).
        vehicle_class: builds each vehicle (a :class:`Vehicle` subclass, or a callable with its
            arguments: a vehicle that flies something else than the path).
    """

    def __init__(self, config: CompanionConfig, sink=None, truth=None,
                 configured_delay_s: float | None = None, out=None, fleet: FleetSpec | None = None,
                 endpoint_factory=None, vehicle_class=None):
        self.cfg = config
        self.vehicle_class = vehicle_class or Vehicle
        self._open_endpoint = endpoint_factory or open_endpoint
        self.sink = sink
        self.truth = truth
        self.configured_delay_s = configured_delay_s
        self.out = out or sys.stderr
        self.is_fleet = bool(config.fleet)
        self.fleet = fleet or (FleetSpec.load(config) if self.is_fleet else None)
        self.counters: Counter = Counter()
        self.vehicles: dict[int, Vehicle] = {}
        self._runs: dict[int, asyncio.Task] = {}
        self.endpoints: list = []
        self.tlog: TlogWriter | None = None
        self.separation = (SeparationWatch(config.min_separation, config.separation_hold, self.say)
                           if config.min_separation else None)
        self._touched: list[Vehicle] = []  # vehicles with messages in the datagram being read
        self._stop = asyncio.Event()
        self._changed = asyncio.Event()   # a vehicle was added
        self._status_ns = 0
        self._cpu0 = self._wall0 = None
        self._exit_reason = ""

    # -- the single vehicle (a fleet of one) -------------------------------------------------
    @property
    def vehicle(self) -> Vehicle | None:
        """The first vehicle flown (the only one without ``--fleet``); None before its HEARTBEAT."""
        return next(iter(self.vehicles.values()), None)

    @property
    def ep(self):
        """The (first) endpoint, once open."""
        return self.endpoints[0] if self.endpoints else None

    phase = _OfVehicle(WAITING)   # the single vehicle's, read through
    flight = _OfVehicle()
    metrics = _OfVehicle()
    clock = _OfVehicle()
    flavour = _OfVehicle()

    @property
    def exit_reason(self) -> str:
        v = self.vehicle
        if self._exit_reason or self.is_fleet or v is None:
            return self._exit_reason
        return v.exit_reason

    # -- public ----------------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            self._exit_reason = reason
            self._stop.set()

    async def run(self) -> dict:
        cfg = self.cfg
        self._cpu0, self._wall0 = time.process_time(), timebase.monotonic()
        if cfg.tlog:
            self.tlog = TlogWriter(cfg.tlog)
        try:
            for i, spec in enumerate(expand_connection(cfg.connect)):
                self.endpoints.append(None)  # a datagram may come before open_endpoint returns
                # a fleet drains what waits at each wake-up (each datagram still handed over, and
                # its vehicle stepped, as it is read): its bursts would overflow the socket
                drain = {"udp_drain": UDP_DRAIN_MAX} if self.is_fleet else {}
                ep = await self._open_endpoint(spec, source_system=cfg.sysid,
                                               source_component=mav.MAV_COMP_ID_ONBOARD_COMPUTER, tlog=self.tlog,
                                               on_message=functools.partial(self._on_message, i),
                                               on_batch_end=self._on_batch_end, **drain)
                self.endpoints[i] = ep
                if self.is_fleet:
                    ep.set_receive_buffer(FLEET_RCVBUF_BYTES)
                if cfg.signing_key:  # sign everything sent; unsigned / replayed input is dropped, counted
                    key = load_signing_key(cfg.signing_key)
                    ep.setup_signing(key, sign_outgoing=True)
                    if i == 0:
                        self.say(f"MAVLink 2 signing on (key id {key_id(key)})")
            ticker = asyncio.create_task(self._ticker(), name="ticker")
            try:
                await self._fly()
            finally:
                ticker.cancel()
                await asyncio.gather(ticker, return_exceptions=True)
        finally:
            await self._shutdown()
        return self.document()

    def document(self) -> dict:
        """Without ``--fleet`` the vehicle's metrics document, else :func:`fleet_document`."""
        if not self.is_fleet:
            v = self.vehicle
            return v.document() if v is not None else FlightMetrics(self.cfg.settle).document(self.cfg.controller)
        cpu_s = time.process_time() - self._cpu0 if self._cpu0 is not None else 0.0
        wall_s = timebase.monotonic() - self._wall0 if self._wall0 is not None else 0.0
        return fleet_document(vehicle_documents(self.vehicles), cpu_s, wall_s, self.separation)

    # -- logging ---------------------------------------------------------------------------
    def say(self, text: str, kind: str = "info", level: str = "INFO") -> None:
        say(self.out, self.cfg, self.sink, "companion", text, kind, level, 0.0)

    # -- the reader --------------------------------------------------------------------------
    def _on_message(self, i: int, rx) -> None:
        """Every message of endpoint ``i``: to the vehicle of its source system; an autopilot's
        first HEARTBEAT adds its vehicle (all of them with ``--fleet``, else the first)."""
        ep = self.endpoints[i]
        msg = rx.msg
        src = msg.get_srcSystem()
        v = self.vehicles.get(src)
        if v is None:
            if ep is None or msg.get_msgId() != mav.MAVLINK_MSG_ID_HEARTBEAT or not self._accepts(msg):
                self.counters["ignored_other_system"] += 1
                return
            v = self._add_vehicle(src, ep)
        elif v.ep.ep is not ep or (rx.source is not None and ep.address_of(src) not in (None, rx.source)):
            self.counters["ignored_other_address"] += 1  # a vehicle's id from elsewhere: spoofed
            return
        v._on_message(rx)
        if v not in self._touched:
            self._touched.append(v)

    def _on_batch_end(self) -> None:
        """A datagram read: each vehicle it carried steps on its fresh sample, at once."""
        touched = self._touched
        for v in touched:
            try:
                v._on_batch_end()
            except Exception:  # that vehicle's fault is its own (its run ends with it)
                self.counters["control_errors"] += 1
        touched.clear()

    def _accepts(self, msg) -> bool:
        """An autopilot's HEARTBEAT that adds a vehicle: the component flown, one of
        ``--target-sysid`` if given, and (without ``--fleet``) only while none is flown."""
        if msg.autopilot == mav.MAV_AUTOPILOT_INVALID or msg.type == mav.MAV_TYPE_GCS:
            return False
        if msg.get_srcComponent() != self.cfg.target_compid:
            return False
        wanted = self.cfg.target_sysids
        if wanted is not None and msg.get_srcSystem() not in wanted:
            return False
        return self.is_fleet or not self.vehicles

    def _add_vehicle(self, sysid: int, ep) -> Vehicle:
        cfg = self.fleet.config_for(sysid) if self.fleet is not None else self.cfg
        sink = self.sink
        if self.is_fleet and sink is not None:
            sink = sink.vehicle(sysid) if hasattr(sink, "vehicle") else None
        truth = (lambda: self.truth(sysid)) if self.truth is not None else None
        v = self.vehicle_class(cfg, sysid, sink=sink, truth=truth, configured_delay_s=self.configured_delay_s,
                               out=self.out, tag=f"vehicle {sysid}" if self.is_fleet else "companion")
        v.ep = VehicleLink(ep, sysid)
        if not self.is_fleet:
            ep.peer_system = sysid  # what is sent without a system goes to this one's address
        self.vehicles[sysid] = v
        self._runs[sysid] = asyncio.get_running_loop().create_task(v.run(), name=v.tag)
        self._changed.set()
        return v

    # -- the ticker --------------------------------------------------------------------------
    def _peers(self) -> list[tuple]:
        """``(endpoint, system to address it by, [vehicles])`` per peer address: one HEARTBEAT
        and one TIMESYNC request each, whatever the number of vehicles behind it (a router)."""
        groups: dict = {}
        for sysid, v in self.vehicles.items():
            if v.phase == DONE:
                continue
            ep = v.ep.ep
            key = (id(ep), ep.address_of(sysid))
            if key not in groups:
                groups[key] = (ep, sysid, [])
            groups[key][2].append(v)
        return list(groups.values())

    async def _ticker(self) -> None:
        """20 Hz of the autopilots' clock: every vehicle's health; TIMESYNC requests at 10 Hz
        and our HEARTBEAT at 1 Hz per peer address; the separation watch; the status line."""
        cfg = self.cfg
        next_hb, tick = 0.0, 0
        while True:
            now_ns = timebase.monotonic_ns()
            rate = 1.0
            for v in list(self.vehicles.values()):
                rate = max(rate, v.clock.rate)
                if v.phase != DONE:
                    try:
                        v.health(now_ns)
                    except Exception:  # one vehicle's failing check must not stop the others'
                        self.counters["health_errors"] += 1
            peers = self._peers()
            if timebase.monotonic() >= next_hb:
                next_hb = timebase.monotonic() + 1.0
                hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                   0, 0, mav.MAV_STATE_ACTIVE, 3)
                with_peers = {id(ep) for ep, _, _ in peers}
                for ep in self.endpoints:
                    if ep is not None and id(ep) not in with_peers:
                        ep.send(hb)  # nobody flown there yet: to whoever talks on it
                for ep, sysid, _ in peers:
                    ep.send(hb, system=sysid)
                if self.is_fleet and self.sink is not None:
                    self._place_on_map()
            if tick % 2 == 0:
                for ep, sysid, group in peers:
                    ts1 = now_ns
                    for v in group:
                        v.clock.request(ts1)
                    ep.send(mav.MAVLink_timesync_message(0, ts1), system=sysid)
            tick += 1
            if self.separation is not None:
                self.separation.check(self.vehicles, self.fleet)
            if sys.stderr.isatty() and not cfg.quiet and now_ns - self._status_ns > 250_000_000:
                self._status_ns = now_ns
                line = fleet_status_line(self.vehicles) if self.is_fleet else (
                    self.vehicle.status_line() if self.vehicle is not None else "waiting")
                self.out.write(f"\r\033[K{line}")
                self.out.flush()
            await asyncio.sleep(0.05 / min(rate, 20.0))

    def _place_on_map(self) -> None:
        """Each vehicle's local frame on the fleet map, at its home, once known."""
        homes = None
        for sysid, v in self.vehicles.items():
            known = v.home_lat_lon is not None or (self.fleet is not None and sysid in self.fleet.homes_ne)
            if known and not v.on_map and hasattr(v.sink, "set_home"):
                homes = homes or homes_ne(self.vehicles, self.fleet)
                v.sink.set_home(homes[sysid])
                v.on_map = True

    # -- the flight ------------------------------------------------------------------------
    async def _until(self, event: asyncio.Event, timeout_s: float | None) -> bool:
        """Wait for ``event`` or ``stop()``; True if ``event`` came (False on stop or timeout)."""
        waits = [asyncio.ensure_future(event.wait()), asyncio.ensure_future(self._stop.wait())]
        try:
            await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        return event.is_set() and not self._stop.is_set()

    async def _fly(self) -> None:
        cfg = self.cfg
        wanted = cfg.target_sysids
        who = "autopilots" if self.is_fleet else "an autopilot"
        self.say(f"waiting for {who} on {cfg.connect}"
                 + (f" (systems {', '.join(map(str, wanted))})" if wanted and self.is_fleet else ""))
        deadline = timebase.monotonic() + cfg.connect_timeout
        self._changed.clear()
        if not self.vehicles and not await self._until(self._changed, cfg.connect_timeout):
            if self._stop.is_set():
                return
            refused = sum(ep.counters[k] for ep in self.endpoints if ep is not None
                          for k in ("signing.unsigned", "signing.bad_mac", "signing.replayed"))
            hint = (f" ({refused} frames refused by signing: unsigned or another key?)" if refused else "")
            raise CompanionError(f"no autopilot HEARTBEAT on {cfg.connect} within {cfg.connect_timeout:g} s{hint}")
        missing_said = False
        while True:
            missing = [s for s in (wanted or ()) if s not in self.vehicles] if self.is_fleet else []
            if missing and not missing_said and timebase.monotonic() > deadline:
                missing_said = True
                self.say(f"no HEARTBEAT from system{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(map(str, missing))} within --connect-timeout {cfg.connect_timeout:g} s: "
                         f"flying the others", "info", "WARN")
            running = [t for t in self._runs.values() if not t.done()]
            if not running and (not missing or missing_said):
                break
            self._changed.clear()
            waits = running + [asyncio.ensure_future(self._changed.wait()),
                               asyncio.ensure_future(self._stop.wait())]
            timeout = max(0.0, deadline - timebase.monotonic()) if missing and not missing_said else None
            done, _ = await asyncio.wait(waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            for w in waits[-2:]:
                w.cancel()
            for task in done:
                if task in running:
                    self._vehicle_ended(task)
            if self._stop.is_set():
                break
        for v in self.vehicles.values():
            v.stop(self._exit_reason or "companion stopping")
        results = await asyncio.gather(*self._runs.values(), return_exceptions=True)
        if not self.is_fleet:
            for r in results:
                if isinstance(r, BaseException) and not isinstance(r, asyncio.CancelledError):
                    raise r

    def _vehicle_ended(self, task: asyncio.Task) -> None:
        """A vehicle's run ended. Without ``--fleet`` its error is the companion's (raised by
        :meth:`_fly`); in a fleet it is that vehicle's alone: said, kept in its document."""
        exc = task.exception()
        if exc is None or not self.is_fleet:
            return
        sysid = next(s for s, t in self._runs.items() if t is task)
        v = self.vehicles[sysid]
        if v.error is None:
            v.error = f"{type(exc).__name__}: {exc}"
        self.say(f"vehicle {sysid} stopped: {v.error}", "info", "WARN")

    async def _shutdown(self) -> None:
        """Write the metrics, close the sink and the link: on every exit path."""
        for task in self._runs.values():
            task.cancel()
        await asyncio.gather(*self._runs.values(), return_exceptions=True)
        if sys.stderr.isatty() and not self.cfg.quiet:
            self.out.write("\n")
        doc = self.document()
        if self.cfg.metrics:
            with open(self.cfg.metrics, "w") as fh:
                json.dump(doc, fh, indent=2)
        if self.sink is not None:
            self.sink.close()
        for ep in self.endpoints:
            if ep is not None:
                await ep.close()
        if self.tlog is not None:
            self.tlog.close()


def summary_table(docs: list[dict]) -> str:
    """A plain table of metrics documents, one column per run."""
    keys = ["controller", "duration_s", "delay_estimate_s", "rms_cross_track_m", "max_cross_track_m",
            "rms_along_track_m", "rms_spe", "mean_free_energy", "telemetry_received",
            "telemetry_rejected", "setpoints_sent", "loop_latency_ms_p50", "loop_latency_ms_p99"]

    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
        return str(v)

    width = max(12, *(len(fmt(d.get("controller"))) for d in docs)) + 2
    lines = []
    for k in keys:
        lines.append(f"{k:<22}" + "".join(f"{fmt(d.get(k)):>{width}}" for d in docs))
    return "\n".join(lines)


def fleet_table(doc: dict) -> str:
    """A fleet's metrics document as a table: one row per vehicle, then the fleet's figures."""
    def f(v, spec):
        return "-" if v is None else format(v, spec)

    lines = [f"{'sysid':>5} {'phase':<10} {'rms xtrk m':>10} {'max xtrk m':>10} {'p99 ms':>7} "
             f"{'sp/sample':>9} {'rx':>7}  note"]
    for d in doc["vehicles"]:
        note = d["error"] or (f"takeover: {d['operator_takeover']['reason']}" if d["operator_takeover"] else "")
        lines.append(f"{d['sysid']:>5} {d['phase']:<10} {f(d['rms_cross_track_m'], '10.4f')} "
                     f"{f(d['max_cross_track_m'], '10.3f')} {f(d['loop_latency_ms_p99'], '7.2f')} "
                     f"{f(d['setpoints_per_sample'], '9.3f')} {d['telemetry_received']:>7}  {note}")
    fl = doc["fleet"]
    lines.append(f"fleet: {fl['vehicles']} vehicles, {fl['tracked']} tracked, rms xtrk "
                 f"{f(fl['rms_cross_track_m'], '.4f')} m, max {f(fl['max_cross_track_m'], '.3f')} m, worst p99 "
                 f"{f(fl['worst_loop_latency_ms_p99'], '.2f')} ms, setpoints/sample min "
                 f"{f(fl['setpoints_per_sample_min'], '.3f')}, CPU {fl['companion_cpu_s']:.1f} s "
                 f"({f(fl['cpu_us_per_vehicle_sample'], '.0f')} us/vehicle-sample)")
    return "\n".join(lines)
