"""The emulated autopilot: modes, commands, setpoints, parameters, TIMESYNC and telemetry.

It sees the uplink's messages at their delivery time (``handle(msg, t)``), runs its main loop
on ``tick(t)`` and hands every message it emits to ``send(msg, t)`` (the downlink). All times are
simulated seconds since boot; every MAVLink timestamp it writes comes from that clock.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from daif_mav.core.autopilot import ARDUCOPTER_PARAMS, PX4_PARAMS, autopilot_params
from daif_mav.core.geodesy import flat_offset
from daif_mav.link import mavlink as mav
from daif_mav.link.fastpack import FramePacker
from daif_mav.link.mission import plan_items
from daif_mav.link.timesync import is_timesync_request, timesync_reply, timesync_request
from daif_mav.sim.wind import wind_from

from . import flavours as fl
from .vehicle import Target, Vehicle

FORCE_ARM_MAGIC = 21196
TIMESYNC_PERIOD_S = 10.0
DUPLICATE_WINDOW_S = 1.5
SETPOINT_STREAM_MAX_AGE_S = 0.5  # PX4 wants > 2 Hz before OFFBOARD

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED
_POS_BITS, _VEL_BITS, _ACC_BITS = (1, 2, 4), (8, 16, 32), (64, 128, 256)
_FORCE_BIT, _YAW_BIT, _YAW_RATE_BIT = 512, 1024, 2048

_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS)


class Packed(NamedTuple):
    """A message to send as fields in wire order for a :class:`FramePacker` (the hot streams:
    the same bytes as the message object, without building one)."""

    packer: FramePacker
    fields: tuple


_ATTITUDE = FramePacker(mav.MAVLink_attitude_message)
_LOCAL_POSITION_NED = FramePacker(mav.MAVLink_local_position_ned_message)
_GLOBAL_POSITION_INT = FramePacker(mav.MAVLink_global_position_int_message)


def _int(x, default: int = 0) -> int:
    """int(x) for a finite command parameter; MAVSDK sends NaN for unused ones."""
    try:
        return int(x) if math.isfinite(x) else default
    except (TypeError, ValueError, OverflowError):
        return default


@dataclass
class Home:
    """Home / local origin: WGS84 degrees, altitude AMSL (m). PX4 SITL's default."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def to_global(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        """Flat-earth NED offset -> (lat, lon, alt AMSL)."""
        lat, lon = flat_offset(self.lat_deg, self.lon_deg, n, e)
        return lat, lon, self.alt_m - d


class Autopilot:
    """PX4- or ArduPilot-flavoured autopilot logic around a :class:`Vehicle`.

    Args:
        flavour: :data:`flavours.PX4` or :data:`flavours.ARDUPILOT`.
        vehicle: the true aircraft.
        send: ``send(msg, t)`` puts a message on the downlink at simulated time t (a pymavlink
            message, or a :class:`Packed` one for the hot streams).
        sysid, compid: our MAVLink ids.
        position_rate_hz: LOCAL_POSITION_NED rate from boot (None: the flavour's default).
        arm_delay_s: arming is refused until this simulated time (None: flavour default).
        setpoint_timeout_s: PX4 COM_OF_LOSS_T / ArduPilot GUID_TIMEOUT (None: default).
        home: the local origin. unix_boot_s: simulated unix time at boot (SYSTEM_TIME).
        sensor_noise: (position m, velocity m/s) std of the telemetry noise; rng its source.
        counters: a Counter to count into.
        ekf_origin_s: no position estimate (LOCAL_POSITION_NED, GLOBAL_POSITION_INT) before this
            simulated time, then the STATUSTEXT ArduCopter sends ("EKF3 IMU0 origin set"): a cold
            boot (real Copter SITL: 30-40 s).

    ``tick(t)`` = ``tick_before(t)``, the vehicle's step, ``tick_after(t)``: a fleet steps all
    its vehicles' physics together between the two halves. ``arm_delay_s``, ``ekf_origin_s``
    and every MAVLink time stamp count from the last boot (``boot_t``, moved by
    :meth:`reboot`).
    """

    def __init__(self, flavour: fl.Flavour, vehicle: Vehicle, send: Callable, *, sysid: int = 1,
                 compid: int = 1, position_rate_hz: float | None = None,
                 arm_delay_s: float | None = None, setpoint_timeout_s: float | None = None,
                 home: Home | None = None, unix_boot_s: float = 1.7e9,
                 sensor_noise: tuple[float, float] = (0.0, 0.0),
                 rng: np.random.Generator | None = None,
                 counters: collections.Counter | None = None, loop_rate_hz: float = 250.0,
                 ekf_origin_s: float = 0.0):
        self.flavour = flavour
        self.vehicle = vehicle
        self._send = send
        self.sysid, self.compid = sysid, compid
        self.arm_delay_s = flavour.arm_delay_s if arm_delay_s is None else float(arm_delay_s)
        self.setpoint_timeout_s = (flavour.setpoint_timeout_s if setpoint_timeout_s is None
                                   else float(setpoint_timeout_s))
        self.home = home or Home()
        self.unix_boot_s = unix_boot_s
        self.sensor_noise = sensor_noise
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.counters = counters if counters is not None else collections.Counter()
        self.loop_rate_hz = loop_rate_hz
        self.ekf_origin_s = float(ekf_origin_s)
        self.t = 0.0
        rate = flavour.position_rate_hz if position_rate_hz is None else float(position_rate_hz)
        self.default_rates = dict(flavour.default_streams)
        self.default_rates[fl.LOCAL_POSITION_NED] = rate
        self.down_until_t: float | None = None  # rebooting: silent until then
        self._boot(0.0)
        self._generators = {
            fl.HEARTBEAT: self.heartbeat, fl.SYS_STATUS: self.sys_status,
            fl.SYSTEM_TIME: self.system_time, fl.ATTITUDE: self.attitude,
            fl.LOCAL_POSITION_NED: self.local_position, fl.GLOBAL_POSITION_INT: self.global_position,
            fl.HOME_POSITION: self.home_position, fl.EXTENDED_SYS_STATE: self.extended_sys_state,
            fl.POSITION_TARGET_LOCAL_NED: self.position_target,
        }
        self._params = self._param_table()
        self._generators[mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = self.gps_global_origin
        self.missions = MissionStore(self)  # the mission, fence and rally lists (persist over reboots)

    def _boot(self, t: float) -> None:
        """The state of a fresh boot at simulated time t (parameters persist)."""
        self.boot_t = t
        self.t = t
        self._origin_said = self.ekf_origin_s <= 0
        self.armed = False
        self.mode = self.flavour.mode(self.flavour.boot_mode)
        self.last_setpoint_t = -math.inf  # delivery time of the last valid setpoint
        self.setpoint_active_kind = None  # "position" / "velocity" / "accel" of the target
        self._pending: collections.deque = collections.deque()  # (t_active, Target)
        self._stored_setpoint = None  # PX4: (t, Target) of the latest setpoint, for OFFBOARD entry
        self._takeoff_alt_m: float | None = None
        self._rtl_phase = None
        self._ack_cache: dict = {}
        self._timesync_sent: dict = {}
        self.last_timesync_rtt_s: float | None = None
        self._next_timesync_t = t + 1.0
        self.streams: dict[int, list] = {}  # msg id -> [interval_s, next_due_t]
        self._next_stream_t = math.inf  # the earliest next_due_t of the streams
        for mid, hz in self.default_rates.items():
            self.set_rate(mid, hz)

    def reboot(self, t: float, down_s: float) -> None:
        """Power-cycle at simulated time t: the motors stop (in the air the vehicle falls), the
        autopilot is silent and deaf for ``down_s``, then boots afresh: disarmed, in its boot
        mode, default streams (SET_MESSAGE_INTERVAL forgotten), boot clock from zero."""
        self.t = max(self.t, t)
        self.armed = False
        self._pending.clear()
        self.down_until_t = t + max(0.0, float(down_s))
        self.counters["reboots"] += 1

    def take_over(self) -> None:
        """The operator switches to the hold mode (as a GCS's DO_SET_MODE would)."""
        self.counters["takeovers"] += 1
        self._set_mode(self.flavour.mode(self.flavour.hold_mode))

    # -- helpers -------------------------------------------------------------------------------
    def send(self, msg) -> None:
        self._send(msg, self.t)

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_WARNING) -> None:
        self.send(mav.MAVLink_statustext_message(severity, text.encode()[:50]))

    @property
    def boot_ms(self) -> int:
        return int(round((self.t - self.boot_t) * 1000.0)) & 0xFFFFFFFF

    @property
    def in_air(self) -> bool:
        return not self.vehicle.on_ground

    def set_rate(self, mid: int, hz: float) -> None:
        """Stream ``mid`` at ``hz`` (<= 0 stops it); capped at the main-loop rate."""
        if hz <= 0:
            self.streams.pop(mid, None)
            return
        interval = 1.0 / min(hz, self.loop_rate_hz)
        self.streams[mid] = [interval, self.t]
        self._next_stream_t = min(self._next_stream_t, self.t)

    def _set_mode(self, mode: fl.Mode, reason: str | None = None) -> None:
        if mode.name == self.mode.name and mode.behaviour != fl.TAKEOFF:
            return
        self.mode = mode
        self.counters[f"mode.{mode.name}"] += 1
        v = self.vehicle
        if mode.behaviour in (fl.HOLD, fl.IDLE):
            v.hold_here()
        elif mode.behaviour == fl.LAND:
            self._descend()
        elif mode.behaviour == fl.RTL:
            self._rtl_phase = "return"
        elif mode.behaviour == fl.SETPOINTS:
            self._pending.clear()
            v.hold_here()
            if self._stored_setpoint is not None and self.flavour.name == "px4":
                t_rx, target = self._stored_setpoint  # the streamed setpoint, after dead time
                self._pending.append((t_rx + v.params.dead_time_s, target))
        if reason:
            self.statustext(reason)

    def _descend(self) -> None:
        """Land where we are (LAND, and the last phase of RTL)."""
        v = self.vehicle
        p = v.position
        v.target = Target(pos=np.array([p[0], p[1], np.nan]), vel=np.array([np.nan, np.nan,
                          v.params.land_speed_m_s]), yaw=v.yaw, climb_limit_m_s=v.params.land_speed_m_s)

    # -- main loop -----------------------------------------------------------------------------
    def tick(self, t: float) -> None:
        """Run the autopilot's loop at simulated time t: physics, failsafes, telemetry."""
        self.tick_before(t)
        self.vehicle.step(t, self.armed)
        self.tick_after(t)

    def tick_before(self, t: float) -> None:
        """The loop's first half, before the physics step: due setpoints take effect."""
        self.t = t
        pending = self._pending
        if pending and pending[0][0] <= t:
            v = self.vehicle
            while pending and pending[0][0] <= t:
                _, target = pending.popleft()
                if self.mode.behaviour == fl.SETPOINTS:
                    v.target = target
                    self.counters["setpoints_applied"] += 1

    def tick_after(self, t: float) -> None:
        """The loop's second half, after the physics step: failsafes and telemetry."""
        if self.down_until_t is not None:
            if t < self.down_until_t:
                return
            self.down_until_t = None
            self._boot(t)
        self._supervise(t)
        estimating = t - self.boot_t >= self.ekf_origin_s
        if estimating and not self._origin_said:
            self._origin_said = True
            self.statustext("EKF3 IMU0 origin set", mav.MAV_SEVERITY_INFO)
        if self._next_stream_t <= t + 1e-9:
            nxt = math.inf
            for mid, st in self.streams.items():
                if st[1] <= t + 1e-9:
                    st[1] += st[0]
                    if st[1] <= t:  # fell behind (rate change): no burst
                        st[1] = t + st[0]
                    if estimating or mid not in (fl.LOCAL_POSITION_NED, fl.GLOBAL_POSITION_INT):
                        gen = self._generators.get(mid)
                        if gen is not None:
                            self.send(gen())
                if st[1] < nxt:
                    nxt = st[1]
            self._next_stream_t = nxt
        if t >= self._next_timesync_t:
            self._next_timesync_t = t + TIMESYNC_PERIOD_S
            ns = int((t - self.boot_t) * 1e9)
            self._timesync_sent[ns] = t
            if len(self._timesync_sent) > 8:  # forget requests whose replies were lost
                del self._timesync_sent[min(self._timesync_sent)]
            self.send(timesync_request(ns))

    def _supervise(self, t: float) -> None:
        v, f, b = self.vehicle, self.flavour, self.mode.behaviour
        age = t - self.last_setpoint_t
        if b == fl.SETPOINTS and self.armed and v.target is not None:
            if f.name == "px4" and age > self.setpoint_timeout_s:
                self.counters["failsafe.offboard_loss"] += 1
                self._set_mode(f.mode(f.hold_mode), "Failsafe: offboard signal lost, Hold")
            elif (f.name == "ardupilot" and age > self.setpoint_timeout_s
                  and self.setpoint_active_kind in ("velocity", "accel")):
                self.counters["setpoint_timeouts"] += 1  # GUID_TIMEOUT: stop
                self.setpoint_active_kind = None
                v.hold_here()
        if b == fl.TAKEOFF or (self._takeoff_alt_m is not None and b == fl.SETPOINTS):
            if self._takeoff_alt_m is not None and v.position[2] <= -self._takeoff_alt_m + 0.1:
                alt, self._takeoff_alt_m = self._takeoff_alt_m, None
                if f.takeoff_mode is not None and b == fl.TAKEOFF:
                    self._set_mode(f.mode(f.hold_mode))  # PX4: Hold at the takeoff altitude
                    tg = v.target
                    tg.pos[2] = -alt
                    v.target = tg
        if b == fl.RTL and self._rtl_phase == "return":
            p = v.position
            v.target = Target(pos=np.array([0.0, 0.0, min(p[2], -2.0) if self.in_air else 0.0]),
                              yaw=v.yaw)
            self._rtl_phase = "returning"
        if b == fl.RTL and self._rtl_phase == "returning" and math.hypot(*v.position[:2]) < 0.3:
            self._rtl_phase = "landing"  # PX4 and Copter land inside RTL: the mode stays RTL
            self._descend()
        if v.on_ground and self.armed and b in (fl.LAND, fl.RTL) and v.touchdown_t is not None:
            if t - v.touchdown_t >= v.params.disarm_after_land_s:
                self._disarm("Disarmed after landing")

    def _disarm(self, reason: str | None = None) -> None:
        self.armed = False
        self.counters["disarms"] += 1
        self.vehicle.hold_here()
        if reason:
            self.statustext(reason, mav.MAV_SEVERITY_INFO)

    # -- incoming ------------------------------------------------------------------------------
    def handle(self, msg, t: float) -> None:
        """A message delivered by the uplink at simulated time t."""
        self.t = max(self.t, t)
        c = self.counters
        if self.down_until_t is not None:
            c["ignored.rebooting"] += 1
            return
        mtype = msg.get_type()
        c["handled"] += 1
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, t)
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, t)
        elif mtype == "TIMESYNC":
            self._timesync(msg, t)
        elif mtype == "PARAM_REQUEST_LIST":
            if self._for_us(msg):
                for i in range(len(self._params)):
                    self.send(self._param_value(i))
        elif mtype == "PARAM_REQUEST_READ":
            if self._for_us(msg):
                self._param_read(msg)
        elif mtype == "PARAM_SET":
            if self._for_us(msg):
                self._param_set(msg)
        elif mtype == "PING":
            if msg.target_system == 0:
                self.send(mav.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                   msg.get_srcComponent()))
        elif mtype == "HEARTBEAT":
            c["gcs_heartbeats"] += 1
        elif mtype == "REQUEST_DATA_STREAM":
            self._request_data_stream(msg)
        elif mtype in MissionStore.HANDLED:
            if self._for_us(msg):
                self.missions.handle(msg)
        elif mtype == "FILE_TRANSFER_PROTOCOL":
            self._ftp_refuse(msg)
        else:
            c[f"ignored.{mtype}"] += 1

    # ArduPilot's stream groups (GCS_MAVLink_Parameters.cpp), the messages we have of each
    _DATA_STREAMS = {mav.MAV_DATA_STREAM_EXTENDED_STATUS: (fl.SYS_STATUS,),
                     mav.MAV_DATA_STREAM_POSITION: (fl.GLOBAL_POSITION_INT, fl.LOCAL_POSITION_NED),
                     mav.MAV_DATA_STREAM_EXTRA1: (fl.ATTITUDE,),
                     mav.MAV_DATA_STREAM_EXTRA3: (fl.SYSTEM_TIME,)}

    def _request_data_stream(self, msg) -> None:
        """REQUEST_DATA_STREAM: ArduPilot sets a group's rate (start_stop 0 stops it); PX4 has
        no handler for it and ignores it."""
        if self.flavour.name != "ardupilot" or not self._for_us(msg) or msg.start_stop not in (0, 1):
            self.counters["ignored.REQUEST_DATA_STREAM"] += 1
            return
        hz = float(msg.req_message_rate) if msg.start_stop == 1 else 0.0
        groups = (self._DATA_STREAMS.values() if msg.req_stream_id == mav.MAV_DATA_STREAM_ALL
                  else [self._DATA_STREAMS.get(msg.req_stream_id, ())])
        for mids in groups:
            for mid in mids:
                self.set_rate(mid, hz)
        self.counters["data_stream_requests"] += 1

    def _ftp_refuse(self, msg) -> None:
        """MAVFTP is not served: every request gets a NAK (UnknownCommand), so a GCS falls back
        at once (MAVProxy to PARAM_REQUEST_LIST) instead of waiting out its timeout."""
        if msg.target_system not in (0, self.sysid):
            return
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little")
        nak = bytearray(251)
        nak[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        nak[2] = req[2]             # session
        nak[3] = 129                # NAK
        nak[4] = 1                  # size of the data: the error code
        nak[5] = req[3]             # the refused opcode
        nak[12] = 7                 # MAV_FTP_ERR_UNKNOWNCOMMAND
        self.counters["ftp_refused"] += 1
        self.send(mav.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(),
                                                             msg.get_srcComponent(), list(nak)))

    def _for_us(self, msg) -> bool:
        ok = (msg.target_system in (0, self.sysid)
              and getattr(msg, "target_component", 0) in (0, self.compid))
        if not ok:
            self.counters["ignored.not_for_us"] += 1
        return ok

    def _timesync(self, msg, t: float) -> None:
        if is_timesync_request(msg):
            self.counters["timesync_answered"] += 1
            self.send(timesync_reply(msg, int((t - self.boot_t) * 1e9)))
        elif msg.ts1 in self._timesync_sent:
            sent = self._timesync_sent.pop(msg.ts1)
            self.last_timesync_rtt_s = t - sent
            self.counters["timesync_replies"] += 1
        else:
            self.counters["ignored.timesync_reply_unknown"] += 1

    # -- setpoints -----------------------------------------------------------------------------
    def _setpoint(self, msg, t: float) -> None:
        c = self.counters
        c["setpoints_received"] += 1
        if not self._for_us(msg):
            return
        f, v = self.flavour, self.vehicle
        mask, frame = int(msg.type_mask), int(msg.coordinate_frame)
        if f.name == "ardupilot" and self.mode.name != f.setpoint_mode:
            c["ignored.setpoint_wrong_mode"] += 1  # silently ignored outside GUIDED
            return
        if frame not in f.setpoint_frames:
            c["ignored.setpoint_bad_frame"] += 1
            if f.name == "ardupilot":
                v.hold_here()  # ArduPilot stops and holds
            return
        if mask & _FORCE_BIT and not mask & _ACC_BITS[0]:
            # force setpoints are unsupported; the bit only matters with accelerations in use
            # (Copter then holds; PX4 drops the acceleration): MAVProxy's `velocity` sets it
            c["ignored.setpoint_force"] += 1
            if f.name == "ardupilot":
                v.hold_here()
            return
        if f.name == "ardupilot" and v.on_ground:
            c["ignored.setpoint_landed"] += 1  # Copter's GUIDED leaves the ground on NAV_TAKEOFF only
            return
        raw = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        bits = _POS_BITS + _VEL_BITS + _ACC_BITS
        vals = [float(val) if not mask & bit else math.nan for val, bit in zip(raw, bits)]
        used = [not mask & bit for bit in bits]
        if any(u and not math.isfinite(val) for u, val in zip(used, vals)):
            c["ignored.setpoint_nonfinite"] += 1
            return
        if not any(used):
            c["ignored.setpoint_empty"] += 1
            return
        pos, vel, acc = np.array(vals[0:3]), np.array(vals[3:6]), np.array(vals[6:9])
        p = v.position
        if frame in (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED):
            for arr in (pos, vel, acc):
                if np.isfinite(arr[:2]).all():
                    arr[0], arr[1] = v.body_to_ned(arr[0], arr[1])
                elif np.isfinite(arr[:2]).any():
                    arr[:2] = np.nan  # a body-frame half vector cannot be rotated
        if frame != mav.MAV_FRAME_LOCAL_NED:  # offset frames: relative to where we are
            pos = pos + p
        yaw = float(msg.yaw) if not mask & _YAW_BIT else None
        yaw_rate = float(msg.yaw_rate) if not mask & _YAW_RATE_BIT else None
        if (yaw is not None and not math.isfinite(yaw)) or (
                yaw_rate is not None and not math.isfinite(yaw_rate)):
            c["ignored.setpoint_nonfinite_yaw"] += 1
            yaw = yaw if yaw is not None and math.isfinite(yaw) else None
            yaw_rate = yaw_rate if yaw_rate is not None and math.isfinite(yaw_rate) else None
        target = Target(pos=pos, vel=vel, acc=acc, yaw=yaw, yaw_rate=yaw_rate)
        self.last_setpoint_t = t
        self.setpoint_active_kind = ("position" if np.isfinite(pos).any() else
                                     "velocity" if np.isfinite(vel).any() else "accel")
        c["setpoints_valid"] += 1
        self._stored_setpoint = (t, target)
        if self.mode.behaviour == fl.SETPOINTS:
            self._takeoff_alt_m = None
            self._pending.append((t + v.params.dead_time_s, target))
        else:
            c["ignored.setpoint_wrong_mode"] += 1

    def setpoint_stream_ok(self, t: float) -> bool:
        return t - self.last_setpoint_t <= SETPOINT_STREAM_MAX_AGE_S

    # -- commands ------------------------------------------------------------------------------
    def _command(self, msg, t: float) -> None:
        c = self.counters
        if not self._for_us(msg):
            return
        c["commands"] += 1
        if msg.get_type() == "COMMAND_INT":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        else:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                      msg.param7)
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.command,
               tuple(repr(p) for p in params))
        cached = self._ack_cache.get(key)
        if cached is not None and t - cached[1] <= DUPLICATE_WINDOW_S:
            c["commands_duplicate"] += 1  # a retry: answer again, do not act twice
            self._ack(msg, cached[0])
            return
        after: list = []
        try:
            result = self._execute(msg.command, params, t, after)
        except (ValueError, OverflowError):
            c["commands_bad_params"] += 1
            result = mav.MAV_RESULT_DENIED
        self._ack_cache = {k: v for k, v in self._ack_cache.items()
                           if t - v[1] <= DUPLICATE_WINDOW_S}
        self._ack_cache[key] = (result, t)
        self._ack(msg, result)
        for m in after:  # e.g. the message a REQUEST_MESSAGE asked for, after its ACK
            self.send(m)

    def _ack(self, msg, result: int) -> None:
        self.send(mav.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                  msg.get_srcComponent()))

    def _execute(self, cmd: int, p: tuple, t: float, after: list) -> int:
        f, v, c = self.flavour, self.vehicle, self.counters
        R = mav
        if cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _int(p[1]) == FORCE_ARM_MAGIC
            if _int(p[0]) == 1:
                if self.armed:
                    return R.MAV_RESULT_ACCEPTED
                if t - self.boot_t < self.arm_delay_s and not force:
                    c["arm_refused"] += 1
                    self.statustext(f.arm_refusal_text, R.MAV_SEVERITY_CRITICAL)
                    return f.refuse_result
                if (f.name == "px4" and self.mode.behaviour == fl.SETPOINTS
                        and not self.setpoint_stream_ok(t) and not force):
                    c["arm_refused"] += 1
                    self.statustext("Arming denied: offboard signal lost")
                    return f.refuse_result
                self.armed = True
                c["arms"] += 1
                v.hold_here()
                v.touchdown_t = None
                return R.MAV_RESULT_ACCEPTED
            if not self.armed:
                return R.MAV_RESULT_ACCEPTED
            if self.in_air and not force:
                self.statustext("Disarming denied: not landed")
                return f.refuse_result
            self._disarm()
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_DO_SET_MODE:
            mode = f.decode_set_mode(p[0], p[1], p[2])
            if mode is None:
                c["mode_unknown"] += 1
                return R.MAV_RESULT_DENIED if f.name == "px4" else R.MAV_RESULT_UNSUPPORTED
            if mode.behaviour == fl.SETPOINTS and f.name == "px4" and not self.setpoint_stream_ok(t):
                c["offboard_refused"] += 1
                self.statustext("Switching to Offboard is currently not available")
                return f.refuse_result
            if mode.behaviour == fl.TAKEOFF:
                return self._takeoff(math.nan, after)
            self._set_mode(mode)
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], after)
        if cmd == R.MAV_CMD_NAV_LAND:
            self._set_mode(f.mode(f.land_mode))
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            if not self.armed:
                return f.refuse_result
            self._set_mode(f.mode(f.rtl_mode))
            return R.MAV_RESULT_ACCEPTED
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = _int(p[0], -1), float(p[1])
            if mid not in self._generators or not math.isfinite(interval_us):
                return R.MAV_RESULT_DENIED
            if interval_us == 0:
                self.set_rate(mid, self.default_rates.get(mid, 0.0))
            elif interval_us < 0:
                self.set_rate(mid, 0.0)
            else:
                self.set_rate(mid, 1e6 / interval_us)
            return R.MAV_RESULT_ACCEPTED
        if cmd in (R.MAV_CMD_REQUEST_MESSAGE, R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                   R.MAV_CMD_GET_HOME_POSITION):
            mid = {R.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: 148,
                   R.MAV_CMD_GET_HOME_POSITION: fl.HOME_POSITION}.get(cmd, None)
            mid = _int(p[0], -1) if mid is None else mid
            if mid == 148:
                after.append(self.autopilot_version())
            elif mid in self._generators:
                after.append(self._generators[mid]())
            else:
                return R.MAV_RESULT_DENIED
            return R.MAV_RESULT_ACCEPTED
        c[f"commands_unsupported.{cmd}"] += 1
        return R.MAV_RESULT_UNSUPPORTED

    def _takeoff(self, alt_param: float, after: list) -> int:
        f, v, R = self.flavour, self.vehicle, mav
        if not self.armed:
            self.statustext("Takeoff denied: disarmed")
            return f.refuse_result
        if f.name == "ardupilot":
            if self.mode.name != f.setpoint_mode:
                return R.MAV_RESULT_FAILED  # Copter takes off only in GUIDED
            if self.in_air:
                return R.MAV_RESULT_FAILED
            alt = alt_param if math.isfinite(alt_param) and alt_param > 0 else v.params.takeoff_alt_m
        else:
            rel = alt_param - self.home.alt_m if math.isfinite(alt_param) else math.nan
            alt = rel if math.isfinite(rel) and rel > 0 else v.params.takeoff_alt_m
            self._set_mode(f.mode(f.takeoff_mode))
        p = v.position
        self._takeoff_alt_m = alt
        v.target = Target(pos=np.array([p[0], p[1], -alt]), yaw=v.yaw,
                          climb_limit_m_s=v.params.takeoff_speed_m_s)
        return R.MAV_RESULT_ACCEPTED

    # -- parameters ----------------------------------------------------------------------------
    def _param_table(self) -> list:
        """(name, getter, setter or None, MAV_PARAM_TYPE) of the small parameter set."""
        v, R = self.vehicle.params, mav
        real, i32 = R.MAV_PARAM_TYPE_REAL32, R.MAV_PARAM_TYPE_INT32

        def attr(obj, name, scale=1.0):
            def set_(x):
                setattr(obj, name, float(x) / scale)
                if obj is v:
                    self.vehicle.params_changed()  # the loops read their limits as arrays
            return (lambda: getattr(obj, name) * scale, set_)

        wind = []
        if self.vehicle.airframe is not None:   # the SITLs' wind parameters, acting at once
            w = self._sim_wind = [0.0, 0.0]

            def wind_param(i, to_air):
                def set_(x):
                    w[i] = float(x)
                    self.vehicle.set_steady_wind(to_air(*w))
                return (lambda: w[i]), set_

            if self.flavour.name == "px4":   # SIH_WIND_N/E: the components it blows from
                air = lambda n, e: (-n, -e, 0.0)  # noqa: E731
                wind = [("SIH_WIND_N", *wind_param(0, air), real), ("SIH_WIND_E", *wind_param(1, air), real)]
            else:                            # SIM_WIND_SPD, SIM_WIND_DIR (where it blows from)
                w[1] = 180.0
                air = lambda spd, frm: wind_from(spd, frm)  # noqa: E731
                wind = [("SIM_WIND_SPD", *wind_param(0, air), real), ("SIM_WIND_DIR", *wind_param(1, air), real)]
        model = [(name, (lambda x=value: x), None, real) for name, value in self._model_param_values().items()]
        if self.flavour.name == "px4":
            return [
                ("COM_OF_LOSS_T", *attr(self, "setpoint_timeout_s"), real),
                ("MIS_TAKEOFF_ALT", *attr(v, "takeoff_alt_m"), real),
                ("MPC_XY_VEL_MAX", *attr(v, "max_speed_xy_m_s"), real),
                ("MPC_LAND_SPEED", *attr(v, "land_speed_m_s"), real),
                ("MAV_SYS_ID", lambda: self.sysid, None, i32),
            ] + model + wind
        return [
            ("GUID_TIMEOUT", *attr(self, "setpoint_timeout_s"), real),
            ("WPNAV_SPEED", *attr(v, "max_speed_xy_m_s", 100.0), real),
            ("LAND_SPEED", *attr(v, "land_speed_m_s", 100.0), real),
            ("PILOT_SPEED_UP", *attr(v, "max_speed_up_m_s", 100.0), real),
            ("SYSID_THISMAV", lambda: self.sysid, None, i32),
        ] + model + wind

    def _model_param_values(self) -> dict[str, float]:
        """The parameters that define the response of the autopilot this flavour stands in for
        (what the companion's autopilot model reads; read-only): its airframe preset's
        (:meth:`Airframe.parameters`), else the autopilot's defaults."""
        af = self.vehicle.airframe
        if af is not None and af.autopilot == self.flavour.name:
            return af.parameters()
        if self.flavour.name == "px4":
            return dict(PX4_PARAMS)
        # no ArduCopter behind it: the attitude lag of the model the companion flew before it read one
        return {**ARDUCOPTER_PARAMS, "ATC_INPUT_TC": autopilot_params("ardupilot").horizontal.tau_att_s}

    def _param_value(self, i: int):
        name, get, _, ptype = self._params[i]
        value = get()
        if ptype == mav.MAV_PARAM_TYPE_INT32 and self.flavour.name == "px4":
            # PX4 sends integers bytewise in the float field
            value = float(np.array([int(value)], dtype=np.int32).view(np.float32)[0])
        return mav.MAVLink_param_value_message(name.encode(), float(value), ptype,
                                               len(self._params), i)

    def _param_read(self, msg) -> None:
        idx = int(msg.param_index)
        if idx < 0:
            name = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) \
                else str(msg.param_id)
            idx = next((i for i, p in enumerate(self._params) if p[0] == name), -1)
        if 0 <= idx < len(self._params):
            self.send(self._param_value(idx))
        else:
            self.counters["ignored.param_unknown"] += 1

    def _param_set(self, msg) -> None:
        name = msg.param_id.decode(errors="replace") if isinstance(msg.param_id, bytes) \
            else str(msg.param_id)
        for i, (pname, _, setter, _) in enumerate(self._params):
            if pname == name:
                signed = pname.startswith("SIH_WIND_")
                if setter is not None and math.isfinite(msg.param_value) and (msg.param_value >= 0 or signed):
                    setter(msg.param_value)
                self.send(self._param_value(i))
                return
        self.counters["ignored.param_unknown"] += 1

    # -- telemetry -----------------------------------------------------------------------------
    def heartbeat(self):
        f, R = self.flavour, mav
        base = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | R.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode.behaviour != fl.IDLE:
            base |= R.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= R.MAV_MODE_FLAG_SAFETY_ARMED
        state = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
        return R.MAVLink_heartbeat_message(R.MAV_TYPE_QUADROTOR, f.autopilot_type, base,
                                           self.mode.custom_mode, state, 3)

    def sys_status(self):
        """Sensor bits: PX4 sets the pre-arm bit in health only (AUTOPILOTS.md; the SIH build
        checked here sent none); Copter, as read off its SITL with tools/check_emulator.py,
        reports the pre-arm check present and enabled (healthy once armable) and its fence
        present and healthy but not enabled (FENCE_ENABLE 0)."""
        present = enabled = health = _SENSORS
        prearm, fence = mav.MAV_SYS_STATUS_PREARM_CHECK, mav.MAV_SYS_STATUS_GEOFENCE
        if self.flavour.name == "ardupilot":
            present |= prearm | fence
            enabled |= prearm
            health |= fence
        if self.t - self.boot_t >= self.arm_delay_s:
            health |= prearm
        return mav.MAVLink_sys_status_message(present, enabled, health, 200, 16200, 500, 90,
                                              0, 0, 0, 0, 0, 0)

    def system_time(self):
        return mav.MAVLink_system_time_message(int((self.unix_boot_s + self.t) * 1e6),
                                               self.boot_ms)

    def attitude(self):
        v = self.vehicle
        roll, pitch = v.attitude()
        return Packed(_ATTITUDE, (self.boot_ms, roll, pitch, v.yaw, 0.0, 0.0, v.yaw_rate))

    def _measured(self):
        p, vel = self.vehicle.position, self.vehicle.velocity
        sp, sv = self.sensor_noise
        if sp > 0:
            p = p + self.rng.normal(0.0, sp, 3)
        if sv > 0:
            vel = vel + self.rng.normal(0.0, sv, 3)
        return p, vel

    def local_position(self):
        p, v = self._measured()
        return Packed(_LOCAL_POSITION_NED, (self.boot_ms, *p.tolist(), *v.tolist()))

    def position_target(self):
        """POSITION_TARGET_LOCAL_NED (only when asked, as on both real autopilots): the newest
        accepted setpoint in the setpoint mode, from its arrival on (the dead time delays its
        effect, not the report), else the target of the mode. Unused fields: bit set, 0."""
        target = (self._pending[-1][1] if self._pending and self.mode.behaviour == fl.SETPOINTS
                  else self.vehicle.target)
        vals = ([math.nan] * 9 if target is None
                else [*target.pos, *target.vel, *target.acc])
        mask = sum(bit for bit, x in zip(_POS_BITS + _VEL_BITS + _ACC_BITS, vals)
                   if not math.isfinite(x))
        yaw = target.yaw if target is not None and target.yaw is not None else None
        rate = target.yaw_rate if target is not None and target.yaw_rate is not None else None
        mask |= (_YAW_BIT if yaw is None else 0) | (_YAW_RATE_BIT if rate is None else 0)
        f = [float(x) if math.isfinite(x) else 0.0 for x in vals]
        return mav.MAVLink_position_target_local_ned_message(
            self.boot_ms, mav.MAV_FRAME_LOCAL_NED, mask, *f, yaw or 0.0, rate or 0.0)

    def global_position(self):
        p, v = self._measured()
        lat, lon, alt = self.home.to_global(p[0], p[1], p[2])
        hdg = int(round(math.degrees(self.vehicle.yaw) * 100)) % 36000

        def cm(x):
            return int(max(-32767, min(32767, round(x * 100))))

        return Packed(_GLOBAL_POSITION_INT, (
            self.boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(-p[2] * 1000)), cm(v[0]), cm(v[1]), cm(v[2]), hdg))

    def home_position(self):
        h = self.home
        return mav.MAVLink_home_position_message(
            int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), int(round(h.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int((self.t - self.boot_t) * 1e6))

    def gps_global_origin(self):
        """GPS_GLOBAL_ORIGIN: the EKF origin, here the home (the local frame's origin)."""
        h = self.home
        return mav.MAVLink_gps_global_origin_message(int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)),
                                                     int(round(h.alt_m * 1000)), int((self.t - self.boot_t) * 1e6))

    def landed_state(self) -> int:
        R, b = mav, self.mode.behaviour
        if self.vehicle.on_ground:
            return R.MAV_LANDED_STATE_ON_GROUND
        if b == fl.TAKEOFF or self._takeoff_alt_m is not None:
            return R.MAV_LANDED_STATE_TAKEOFF
        if b == fl.LAND or (b == fl.RTL and self._rtl_phase == "landing"):
            return R.MAV_LANDED_STATE_LANDING
        return R.MAV_LANDED_STATE_IN_AIR

    def extended_sys_state(self):
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_MC, self.landed_state())

    def autopilot_version(self):
        R = mav
        caps = (R.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | R.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | R.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | R.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | R.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        major, minor, patch = self.flavour.version
        sw = (major << 24) | (minor << 16) | (patch << 8) | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
        return R.MAVLink_autopilot_version_message(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                   0, 0, 0xDA1F0000 + self.sysid, [0] * 18)


class MissionStore:
    """The autopilot's side of the MAVLink mission protocol, for the mission (type 0), the fence
    (type 1) and the rally points (type 2): download (MISSION_REQUEST_LIST -> MISSION_COUNT,
    MISSION_REQUEST_INT / MISSION_REQUEST -> MISSION_ITEM_INT / MISSION_ITEM), upload
    (MISSION_COUNT -> a request per item -> MISSION_ACK) and MISSION_CLEAR_ALL.

    Flavours: ArduPilot's mission has home as item 0 (an upload's item 0 is taken as home and
    answered with the home; a download starts with it) and it asks for items with MISSION_REQUEST;
    PX4 has no home item and asks with MISSION_REQUEST_INT. An upload re-asks for the item it
    waits for when another comes (or a repeat after the last ACK is answered with the ACK again),
    so a lossy link only slows it down. Items are kept as MISSION_ITEM_INT fields
    (:meth:`items`)."""

    HANDLED = ("MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT",
               "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_ACK", "MISSION_SET_CURRENT")

    def __init__(self, autopilot: "Autopilot"):
        self.ap = autopilot
        self.lists: dict[int, list] = {0: [], 1: [], 2: []}  # type -> [item tuples]
        self._upload: dict | None = None   # {"type", "count", "items", "peer"}
        self._done: tuple | None = None     # (type, count) of the last completed upload

    @property
    def _ardupilot(self) -> bool:
        return self.ap.flavour.name == "ardupilot"

    def items(self, mission_type: int = 0) -> list:
        """The stored items of a list as (frame, command, p1, p2, p3, p4, x, y, z) tuples
        (x, y: degrees x 1e7), without ArduPilot's home item."""
        return list(self.lists[mission_type])

    def set_items(self, mission_type: int, items: list) -> None:
        """Preload a list (the emulator's --fence, tests)."""
        self.lists[mission_type] = [tuple(it) for it in items]

    def _home_item(self) -> tuple:
        h = self.ap.home
        return (mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0,
                int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), float(h.alt_m))

    def _served(self, mtype: int) -> list:
        items = self.lists.get(mtype, [])
        return [self._home_item()] + items if self._ardupilot and mtype == 0 else items

    def _ack(self, msg, result: int, mtype: int) -> None:
        self.ap.send(mav.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result, mtype))

    def _request(self, msg, seq: int, mtype: int) -> None:
        cls = mav.MAVLink_mission_request_message if self._ardupilot else mav.MAVLink_mission_request_int_message
        self.ap.send(cls(msg.get_srcSystem(), msg.get_srcComponent(), seq, mtype))

    def handle(self, msg) -> None:
        c = self.ap.counters
        t = msg.get_type()
        mtype = getattr(msg, "mission_type", 0)
        if mtype not in self.lists and t not in ("MISSION_ACK", "MISSION_SET_CURRENT"):
            c["mission.bad_type"] += 1
            self._ack(msg, mav.MAV_MISSION_UNSUPPORTED, mtype)
            return
        c[f"mission.{t}"] += 1
        if t == "MISSION_REQUEST_LIST":
            self.ap.send(mav.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                           len(self._served(mtype)), mtype))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            served = self._served(mtype)
            if not 0 <= msg.seq < len(served):
                self._ack(msg, mav.MAV_MISSION_INVALID_SEQUENCE, mtype)
                return
            frame, cmd, p1, p2, p3, p4, x, y, z = served[msg.seq]
            if t == "MISSION_REQUEST_INT":
                self.ap.send(mav.MAVLink_mission_item_int_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, frame, cmd, 0, 1, p1, p2, p3, p4,
                    x, y, z, mtype))
            else:
                self.ap.send(mav.MAVLink_mission_item_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), msg.seq, frame, cmd, 0, 1, p1, p2, p3, p4,
                    x / 1e7, y / 1e7, z, mtype))
        elif t == "MISSION_COUNT":
            if msg.count == 0:
                self.lists[mtype] = []
                self._upload = None
                self._done = (mtype, 0)
                self._ack(msg, mav.MAV_MISSION_ACCEPTED, mtype)
                return
            self._upload = {"type": mtype, "count": msg.count, "items": [], "peer": msg.get_srcSystem()}
            self._request(msg, 0, mtype)
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            up = self._upload
            if up is None or up["type"] != mtype:
                if self._done is not None and self._done[0] == mtype and msg.seq == self._done[1] - 1:
                    self._ack(msg, mav.MAV_MISSION_ACCEPTED, mtype)  # our ACK was lost: again
                else:
                    c["mission.item_unexpected"] += 1
                return
            want = len(up["items"])
            if msg.seq != want:
                self._request(msg, want, mtype)  # a repeat or a gap: ask for the one we wait for
                return
            x, y = (msg.x, msg.y) if t == "MISSION_ITEM_INT" else (int(round(msg.x * 1e7)), int(round(msg.y * 1e7)))
            up["items"].append((msg.frame, msg.command, msg.param1, msg.param2, msg.param3, msg.param4,
                                x, y, msg.z))
            if len(up["items"]) < up["count"]:
                self._request(msg, len(up["items"]), mtype)
                return
            items = up["items"][1:] if self._ardupilot and mtype == 0 else up["items"]
            self.lists[mtype] = items
            self._upload = None
            self._done = (mtype, up["count"])
            c[f"mission.uploaded.{mtype}"] += 1
            self._ack(msg, mav.MAV_MISSION_ACCEPTED, mtype)
        elif t == "MISSION_CLEAR_ALL":
            types = list(self.lists) if mtype == mav.MAV_MISSION_TYPE_ALL else [mtype]
            for k in types:
                self.lists[k] = []
            self._ack(msg, mav.MAV_MISSION_ACCEPTED, mtype)


def preload_mission(autopilot: Autopilot, mission) -> None:
    """Put a parsed mission (:class:`daif_mav.core.mission.Mission`) and its fence on the
    autopilot, as if a GCS had uploaded them."""
    items, fence = plan_items(mission)
    for mtype, lst in ((0, items), (1, fence)):
        autopilot.missions.set_items(mtype, [
            (it.frame, it.command, *it.params, int(round(it.lat * 1e7)), int(round(it.lon * 1e7)), it.alt)
            for it in lst])
