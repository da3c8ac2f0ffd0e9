"""Velocity setpoints and measured velocities out of flight logs, for identification.

Three formats, each giving :class:`VelocityData` (horizontal N, E; autopilot seconds):

* ``.tlog`` (the companion's ``--tlog``, a GCS's): SET_POSITION_TARGET_LOCAL_NED with a velocity
  mask sent to the autopilot, LOCAL_POSITION_NED received, while the autopilot was armed in
  OFFBOARD / GUIDED. The setpoints' times at the autopilot are their send times mapped to its
  clock with the log's own TIMESYNC round trips, plus half the median round trip (the uplink, as
  the companion estimates it): the fitted dead time is then the autopilot's, the link's delay
  apart. Without TIMESYNC in the log the mapping comes from the telemetry (received time vs
  its stamp), and the dead time includes the link's round trip (said in ``notes``).
* ArduPilot ``.bin`` (DFReader): GUIP (the GUIDED velocity target, logged when the setpoint
  arrives) against PSCN.VN / PSCE.VE (the EKF velocity the position controller uses), in GUIDED.
* PX4 ``.ulg`` (``pyulog``): trajectory_setpoint velocity (what the velocity controller is
  asked, in any mode: OFFBOARD or the autopilot's own flight tasks) against
  vehicle_local_position vx, vy.

The longest stretch of streamed velocity setpoints (no gap over ``MAX_GAP_S``) is used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from daif_mav.link import modes

#: setpoints further apart than this (autopilot s) split the log into stretches (an autopilot
#: holds the last one meanwhile: PX4 for COM_OF_LOSS_T, ArduPilot for GUID_TIMEOUT)
MAX_GAP_S = 1.0
#: a longer stretch is cut to its most active part this long (the fit's cost grows with it)
MAX_FIT_S = 120.0
#: SET_POSITION_TARGET_LOCAL_NED type_mask: position and acceleration ignored, velocity used
_POS_IGNORED, _VEL_IGNORED, _ACC_IGNORED = 0x7, 0x38, 0x1C0


class LogError(ValueError):
    """A log that cannot be read or holds nothing to identify from: one line."""


@dataclass
class VelocityData:
    """What the fit needs (:func:`daif_mav.core.identify.fit_velocity_loop`), and where it came from."""

    t_s: np.ndarray        # measurement times, autopilot s
    v_meas: np.ndarray     # (n, 2) measured velocity N, E
    t_cmd_s: np.ndarray    # when each setpoint took effect at the autopilot (its arrival), s
    v_cmd: np.ndarray      # (m, 2) the setpoints N, E
    source: str
    autopilot: str | None = None
    link_one_way_s: float | None = None   # the link's delay kept out of the dead time
    dead_time_includes: str = "the autopilot only (from the setpoint's arrival)"
    notes: list = field(default_factory=list)
    #: how late a recorded setpoint time may be after the change (a log sampling the
    #: setpoints at intervals); 0 when every setpoint is recorded as it arrives
    t_cmd_uncertainty_s: float = 0.0

    def window(self, unusable: np.ndarray | None = None, max_gap_s: float = MAX_GAP_S) -> "VelocityData":
        """The longest stretch of streamed setpoints, with the measurements inside it.

        ``unusable``: a mask over all the log's setpoints (of which ``t_cmd_s`` holds the usable
        ones, in order) marking those of another kind or outside the mode: they end a stretch."""
        t = self.t_cmd_s
        if len(t) == 0:
            raise LogError(f"{self.source}: no velocity setpoints")
        split = np.diff(t) > max_gap_s
        if unusable is not None:
            split |= np.diff(np.cumsum(unusable)[~unusable]) != 0
        cuts = np.flatnonzero(split) + 1
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [len(t)]))
        i = int(np.argmax(t[ends - 1] - t[starts]))
        a, b = starts[i], ends[i]
        if t[b - 1] - t[a] > MAX_FIT_S:  # the most active MAX_FIT_S of it (setpoint variation)
            var = np.concatenate(([0.0], np.cumsum(np.abs(np.diff(self.v_cmd[a:b], axis=0)).sum(axis=1))))
            cand = np.arange(t[a], t[b - 1] - MAX_FIT_S + 1e-9, 5.0)
            lo = np.searchsorted(t[a:b], cand)
            hi = np.searchsorted(t[a:b], cand + MAX_FIT_S) - 1
            j = int(np.argmax(var[hi] - var[lo]))
            a, b = a + lo[j], a + hi[j] + 1
            self.notes.append(f"used the most active {MAX_FIT_S:g} s of a {t[ends[i] - 1] - t[starts[i]]:.0f} s stretch")
        t0, t1 = t[a], t[b - 1] + min(max_gap_s, 0.5)
        keep = (self.t_s >= t0) & (self.t_s <= t1)
        if len(starts) > 1:
            self.notes.append(f"used the longest of {len(starts)} stretches of setpoints "
                              f"({t1 - t0:.1f} s from t = {t0:.1f} s)")
        return VelocityData(self.t_s[keep], self.v_meas[keep], t[a:b], self.v_cmd[a:b], self.source,
                            self.autopilot, self.link_one_way_s, self.dead_time_includes, self.notes,
                            self.t_cmd_uncertainty_s)


def read_log(path: str) -> VelocityData:
    """By extension: .tlog, .bin (ArduPilot dataflash), .ulg (PX4)."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"--log {path}: no such file")
    ext = p.suffix.lower()
    if ext == ".tlog":
        return read_tlog(path)
    if ext in (".bin", ".log"):
        return read_dataflash(path)
    if ext == ".ulg":
        return read_ulog(path)
    raise LogError(f"--log {path}: unknown log type {ext!r} (expected .tlog, .bin or .ulg)")


# -- tlog ------------------------------------------------------------------------------------------

@dataclass
class TlogFrames:
    """What a tlog holds for identification and calibration, each frame with the log's own
    (this machine's, wall) time of sending or receipt. ``autopilot``: the system id of the
    first autopilot HEARTBEAT (None without one); the frames listed are those after it (all of
    them without one)."""

    autopilot: int | None
    flavour: str | None
    heartbeats: list      # (wall s, mode name, armed), the autopilot's
    positions: np.ndarray  # (n, 7) LOCAL_POSITION_NED: time_boot s, wall s received, x, y, vx, vy, source
    setpoints: np.ndarray  # (m, 6) SET_POSITION_TARGET_LOCAL_NED: wall s sent, vx, vy, type_mask, target, source
    timesync: list        # (wall s sent, wall s answered, the autopilot's s): the commander's round trips


def read_tlog_frames(path: str) -> TlogFrames:
    """The tlog reader: HEARTBEAT, LOCAL_POSITION_NED, SET_POSITION_TARGET_LOCAL_NED and the
    TIMESYNC round trips a commander started. A truncated or corrupt record ends the log."""
    from pymavlink import mavutil

    try:
        log = mavutil.mavlogfile(path, notimestamps=False)
    except OSError as exc:
        raise LogError(f"--log {path}: {exc.strerror or exc}") from None
    ap_sys = flavour = None
    hb = []        # (unix s, mode name, armed)
    pos = []       # (stamp s, unix s received, x, y, vx, vy, source)
    sp = []        # (unix s sent, vx, vy, type_mask, target, source)
    requests = {}  # ts1 of the commander's TIMESYNC requests -> unix s sent
    pairs = []     # (unix sent, unix received, remote s)
    while True:
        try:
            m = log.recv_msg()
        except Exception:  # a truncated or corrupt record ends the log
            break
        if m is None:
            break
        kind = m.get_type()
        ts = m._timestamp
        src = m.get_srcSystem()
        if kind == "HEARTBEAT":
            if ap_sys is None and m.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID and m.type != mavutil.mavlink.MAV_TYPE_GCS:
                ap_sys = src
                flavour = modes.flavour_of(m.autopilot)
                pos.clear(), sp.clear(), requests.clear(), pairs.clear()   # the frames after it
            if src == ap_sys and m.get_srcComponent() == 1 and flavour is not None:
                hb.append((ts, modes.mode_name(flavour, m.custom_mode),
                           bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)))
        elif kind == "LOCAL_POSITION_NED":
            pos.append((m.time_boot_ms / 1000.0, ts, m.x, m.y, m.vx, m.vy, src))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            sp.append((ts, m.vx, m.vy, m.type_mask, m.target_system, src))
        elif kind == "TIMESYNC":
            if m.tc1 == 0 and src != ap_sys:
                requests[m.ts1] = ts
            elif m.tc1 != 0 and src == ap_sys and m.ts1 in requests:
                pairs.append((requests.pop(m.ts1), ts, m.tc1 / 1e9))
    return TlogFrames(ap_sys, flavour, hb, np.array(pos, dtype=float).reshape(-1, 7),
                      np.array(sp, dtype=float).reshape(-1, 6), pairs)


@dataclass
class AutopilotClock:
    """The autopilot's clock as a map from this machine's (wall) time: ``t_ap = rate * t +
    offset``, or, from telemetry with a ``window_s``, per instant by the least delayed sample
    within that window of it (a SITL under load whose clock rate wanders). The one mapping of the
    autopilot's clock onto commands: identification (``read_tlog``), the step responses and the
    flight replays of :mod:`daif_mav.calibration` use it.

    ``one_way_s``: the uplink's delay when the map knows it (TIMESYNC's half round trip, or the
    link's known latency): a command's arrival at the autopilot is :meth:`arrival`."""

    rate: float = 1.0
    offset: float = 0.0
    one_way_s: float | None = None
    includes: str = "the autopilot only (the link's delay, from the log's TIMESYNC, kept apart)"
    _recv: np.ndarray | None = None
    _lag: np.ndarray | None = None
    _window_s: float | None = None

    @classmethod
    def from_timesync(cls, pairs) -> "AutopilotClock":
        """From TIMESYNC round trips (sent, answered, the autopilot's time): the remote time at
        the round trip's midpoint; the uplink half the median round trip."""
        A = np.array(pairs, dtype=float)
        mid, rtt, remote = (A[:, 0] + A[:, 1]) / 2, A[:, 1] - A[:, 0], A[:, 2]
        rate = _slope(mid, remote)
        return cls(rate, float(np.median(remote - rate * mid)), rate * float(np.median(rtt)) / 2.0)

    @classmethod
    def from_telemetry(cls, recv_s, stamp_s, downlink_s: float | None = None,
                       window_s: float | None = None) -> "AutopilotClock":
        """From the autopilot's samples (received at ``recv_s``, stamped ``stamp_s``): the lower
        envelope of their lag (the least delayed sample stands for no delay), plus the link's
        ``downlink_s`` when it is known (then it is also the uplink's, :attr:`one_way_s`)."""
        recv_s, stamp_s = np.asarray(recv_s, dtype=float), np.asarray(stamp_s, dtype=float)
        known = downlink_s is not None
        includes = ("the autopilot only (the link's known delay kept apart)" if known
                    else "the autopilot and the link's round trip (no TIMESYNC in the log)")
        if window_s is not None:
            return cls(1.0, float(downlink_s or 0.0), downlink_s, includes, recv_s, recv_s - stamp_s, window_s)
        rate = _slope(recv_s, stamp_s)
        offset = float(np.max(stamp_s - rate * recv_s)) + rate * float(downlink_s or 0.0)
        return cls(rate, offset, downlink_s, includes)

    def __call__(self, t_s):
        """This machine's time(s) on the autopilot's clock."""
        t_s = np.asarray(t_s, dtype=float)
        if self._window_s is None:
            return self.rate * t_s + self.offset
        out = np.empty(t_s.shape)
        flat = out.reshape(-1)
        for k, t in enumerate(t_s.reshape(-1)):
            near = np.abs(self._recv - t) <= self._window_s
            flat[k] = t - float(np.min(self._lag[near] if near.any() else self._lag)) + self.offset
        return out

    def arrival(self, sent_s):
        """When commands sent at ``sent_s`` reached the autopilot, on its clock (without a known
        uplink: when they left, on its clock)."""
        return self(sent_s) + (self.one_way_s or 0.0)


def read_tlog(path: str) -> VelocityData:
    frames = read_tlog_frames(path)
    ap_sys, flavour = frames.autopilot, frames.flavour
    if ap_sys is None:
        raise LogError(f"--log {path}: no autopilot HEARTBEAT in the log")
    pos = frames.positions[frames.positions[:, 6] == ap_sys]
    sp = frames.setpoints[(frames.setpoints[:, 4] == ap_sys) & (frames.setpoints[:, 5] != ap_sys)]
    if not len(pos):
        raise LogError(f"--log {path}: no LOCAL_POSITION_NED from the autopilot (system {ap_sys})")
    if not len(sp):
        raise LogError(f"--log {path}: no SET_POSITION_TARGET_LOCAL_NED sent to the autopilot")
    P = pos[:, [0, 4, 5, 1]]   # (stamp s, vx, vy, unix s received)
    S = sp[:, :3].copy()
    mask = sp[:, 3].astype(int)
    velocity = ((mask & _POS_IGNORED) == _POS_IGNORED) & (mask & _VEL_IGNORED == 0) & ((mask & _ACC_IGNORED) == _ACC_IGNORED)
    S[~velocity, 1:] = math.nan   # not a velocity setpoint: a gap
    hb = frames.heartbeats
    want = modes.SETPOINT_MODE.get(flavour or "px4")
    notes = []
    # the setpoints that count: sent while the autopilot was armed in OFFBOARD / GUIDED
    if hb:
        H = sorted(hb)
        hb_t = np.array([h[0] for h in H])
        ok_hb = np.array([h[1] == want and h[2] for h in H])
        j = np.searchsorted(hb_t, S[:, 0], side="right") - 1
        in_mode = (j >= 0) & ok_hb[np.clip(j, 0, None)]
        S[~in_mode, 1:] = math.nan
    # the autopilot's clock against the log's (wall) clock
    if len(frames.timesync) >= 3:
        clock = AutopilotClock.from_timesync(frames.timesync)
    else:
        # telemetry: stamp = remote(received) - downlink; the lower envelope of the lag
        clock = AutopilotClock.from_telemetry(P[:, 3], P[:, 0])
        notes.append("no TIMESYNC round trips in the log: the dead time includes the link's delay both ways")
    t_cmd = clock.arrival(S[:, 0])
    good = np.isfinite(S[:, 1])
    if not good.any():
        raise LogError(f"--log {path}: no velocity setpoints while the autopilot was armed in {want}")
    data = VelocityData(P[:, 0], P[:, 1:3], t_cmd[good], S[good, 1:3], f"tlog {path}", flavour, clock.one_way_s,
                        clock.includes, notes)
    return data.window(~good)


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    """The clock rate: least squares slope (1 when the span is too short to tell)."""
    if len(x) < 2 or np.ptp(x) < 1.0:
        return 1.0
    return float(np.polyfit(x - x.mean(), y, 1)[0])


# -- ArduPilot dataflash -----------------------------------------------------------------------------

GUIDED_VELACCEL = 4   # ModeGuided::SubMode::VelAccel
GUIDED_MODE_NUMBER = 4


def read_dataflash(path: str) -> VelocityData:
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(path, zero_time_base=True)
    except Exception as exc:  # DFReader raises what its parser meets
        raise LogError(f"--log {path}: not an ArduPilot dataflash log ({exc})") from None
    guip, pn, pe, mode = [], {}, {}, []
    while True:
        try:
            m = log.recv_match(type=["GUIP", "PSCN", "PSCE", "MODE"])
        except Exception:
            break
        if m is None:
            break
        kind = m.get_type()
        t = m.TimeUS / 1e6
        if kind == "GUIP":
            guip.append((t, m.Type, m.vX, m.vY))
        elif kind == "PSCN":
            pn[m.TimeUS] = m.VN
        elif kind == "PSCE":
            pe[m.TimeUS] = m.VE
        elif kind == "MODE":
            mode.append((t, m.Mode))
    both = sorted(set(pn) & set(pe))
    if not both:
        raise LogError(f"--log {path}: no PSCN/PSCE (position controller) messages")
    t_meas = np.array(both) / 1e6
    v_meas = np.array([(pn[k], pe[k]) for k in both])
    G = np.array(guip) if guip else np.zeros((0, 4))
    good = G[:, 1] == GUIDED_VELACCEL if len(G) else np.zeros(0, bool)
    if mode and len(G):
        M = np.array(mode)
        j = np.searchsorted(M[:, 0], G[:, 0], side="right") - 1
        good &= (j >= 0) & (M[np.clip(j, 0, None), 1] == GUIDED_MODE_NUMBER)
    if not good.any():
        raise LogError(f"--log {path}: no GUIDED velocity targets (GUIP) in the log")
    data = VelocityData(t_meas, v_meas, G[good, 0], G[good][:, 2:4], f"ArduPilot log {path}", "ardupilot",
                        None, "the autopilot only (GUIP is logged when the setpoint arrives)")
    return data.window(~good)


# -- PX4 ULog ------------------------------------------------------------------------------------------

def read_ulog(path: str) -> VelocityData:
    try:
        from pyulog import ULog
    except ImportError:
        raise LogError(f"--log {path}: reading PX4 logs needs pyulog (pip install pyulog)") from None
    try:
        ulog = ULog(path, ["trajectory_setpoint", "vehicle_local_position_setpoint", "vehicle_local_position"])
    except Exception as exc:
        raise LogError(f"--log {path}: not a readable ULog ({exc})") from None
    topics = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}
    if "vehicle_local_position" not in topics:
        raise LogError(f"--log {path}: no vehicle_local_position topic")
    # the velocity loop's setpoint: vehicle_local_position_setpoint (what the velocity controller
    # tracks, position corrections included), else trajectory_setpoint (OFFBOARD's setpoint)
    t_parts, v_parts = [], []
    for name, fx, fy in (("vehicle_local_position_setpoint", "vx", "vy"),
                         ("trajectory_setpoint", "velocity[0]", "velocity[1]"),
                         ("trajectory_setpoint", "vx", "vy")):
        d = topics.get(name)
        if d is not None and fx in d and fy in d and np.isfinite(d[fx]).any():
            t_parts.append(d["timestamp"] / 1e6)
            v_parts.append(np.column_stack((d[fx], d[fy])).astype(float))
            break
    t_cmd = np.concatenate(t_parts)
    v_cmd = np.concatenate(v_parts)
    order = np.argsort(t_cmd, kind="stable")
    t_cmd, v_cmd = t_cmd[order], v_cmd[order]
    good = np.isfinite(v_cmd).all(axis=1)
    if not good.any():
        raise LogError(f"--log {path}: no velocity setpoints (all NaN: position-only control)")
    lp = topics["vehicle_local_position"]
    interval = float(np.median(np.diff(t_cmd[good]))) if good.sum() > 1 else 0.0
    notes = []
    if interval > 0.03:
        notes.append(f"setpoints logged every {interval * 1000:.0f} ms (PX4's default logging): the dead time "
                     f"is known to that much at best; a tlog of the same flight places it better")
    data = VelocityData(lp["timestamp"] / 1e6, np.column_stack((lp["vx"], lp["vy"])).astype(float),
                        t_cmd[good], v_cmd[good], f"PX4 log {path}", "px4", None,
                        "the autopilot only (the setpoint as PX4's controllers received it)", notes,
                        t_cmd_uncertainty_s=interval if interval > 0.03 else 0.0)
    return data.window(~good, max_gap_s=max(MAX_GAP_S, 3 * interval))
