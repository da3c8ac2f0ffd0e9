"""``daif-mav replay FILE.tlog``: a recorded MAVLink telemetry log as the dashboard.

Reads LOCAL_POSITION_NED (the measured track), SET_POSITION_TARGET_LOCAL_NED (the setpoints,
to the same system), HEARTBEAT (arming and mode changes) and STATUSTEXT of the vehicle, from a
tlog of this companion or of any MAVLink tool.

Time: ``flight_time`` is the autopilot's own clock (LOCAL_POSITION_NED ``time_boot_ms``).
Setpoints and events are placed on it through the tlog's receive/send stamps, shifted by the
smallest (stamp - boot time) seen; so ``delay/telemetry_age_s`` is each sample's age above the
freshest one (the constant part of the delay cannot be seen in a tlog). ``timing/loop_latency_ms``
is the time from a telemetry record to the first setpoint record after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from daif_mav.core import WaypointPath, paper_line
from daif_mav.errors import UsageError
from daif_mav.outputs import check_file
from daif_mav.records import Event


from .dashboard import StepColumns
from .sink import (DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT, RerunSink, add_viewer_args, display_available,
                   sigterm_as_interrupt, wait_forever)

# SET_POSITION_TARGET_LOCAL_NED type_mask: a group is used when none of its bits is set
_POS, _VEL, _ACC = 0b111, 0b111000, 0b111000000
_SEVERITY = ["ERROR"] * 4 + ["WARN", "INFO", "INFO", "DEBUG"]   # MAV_SEVERITY 0..7


@dataclass
class TlogTrack:
    """What a tlog holds for the dashboard (times in s)."""

    sysid: int
    boot_s: np.ndarray                 # LOCAL_POSITION_NED time_boot_ms / 1000
    stamp_s: np.ndarray                # their tlog stamps (unix)
    state: np.ndarray                  # (N, 6) n, e, d, vn, ve, vd
    sp_stamp_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sp_kind: list = field(default_factory=list)
    sp_value: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sp_latency_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # NaN: no fresh sample
    events: list = field(default_factory=list)   # (stamp_s, kind, text, level)

    @property
    def offset_s(self) -> float:
        """tlog stamp - autopilot clock, for the freshest sample."""
        return float(np.min(self.stamp_s - self.boot_s))


def _setpoint(msg) -> tuple[str, list] | None:
    mask = msg.type_mask
    if mask & _POS == 0:
        return "position", [msg.x, msg.y, msg.z]
    if mask & _VEL == 0:
        return "velocity", [msg.vx, msg.vy, msg.vz]
    if mask & _ACC == 0:
        return "acceleration", [msg.afx, msg.afy, msg.afz]
    return None


def read_tlog(path) -> TlogTrack:
    """Parse a tlog; the vehicle is the first system sending LOCAL_POSITION_NED."""
    from pymavlink import mavutil

    if not Path(path).is_file():
        raise UsageError(f"{path}: no such file")
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    sysid = None
    boot, stamp, state = [], [], []
    sp_stamp, sp_kind, sp_value, sp_lat = [], [], [], []
    events = []
    last_pos_stamp = None
    armed, mode = None, None
    try:
        while True:
            msg = conn.recv_match(blocking=False)
            if msg is None:
                break
            kind = msg.get_type()
            ts = float(getattr(msg, "_timestamp", 0.0))
            src = msg.get_srcSystem()
            if kind == "LOCAL_POSITION_NED":
                if sysid is None:
                    sysid = src
                if src != sysid:
                    continue
                vals = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz]
                if not all(math.isfinite(v) for v in vals):
                    events.append((ts, "reject", "non-finite LOCAL_POSITION_NED skipped", "WARN"))
                    continue
                boot.append(msg.time_boot_ms / 1000.0)
                stamp.append(ts)
                state.append(vals)
                last_pos_stamp = ts
            elif kind == "SET_POSITION_TARGET_LOCAL_NED":
                if sysid is not None and msg.target_system not in (sysid, 0):
                    continue
                sp = _setpoint(msg)
                if sp is None:
                    continue
                sp_stamp.append(ts)
                sp_kind.append(sp[0])
                sp_value.append(sp[1])
                sp_lat.append((ts - last_pos_stamp) * 1000.0 if last_pos_stamp is not None else math.nan)
                last_pos_stamp = None
            elif kind == "HEARTBEAT" and (sysid is None or src == sysid) and msg.type != 6:  # 6: GCS
                is_armed = bool(msg.base_mode & 128)
                name = mavutil.mode_string_v10(msg)
                if is_armed != armed:
                    if armed is not None or is_armed:
                        events.append((ts, "arm", "armed" if is_armed else "disarmed", "INFO"))
                    armed = is_armed
                if name != mode:
                    events.append((ts, "mode", f"mode {name}", "INFO"))
                    mode = name
            elif kind == "STATUSTEXT" and (sysid is None or src == sysid):
                events.append((ts, "info", f"autopilot: {msg.text}", _SEVERITY[min(msg.severity, 7)]))
    finally:
        conn.close()
    if not boot:
        raise UsageError(f"{path}: no LOCAL_POSITION_NED telemetry in this tlog")
    return TlogTrack(sysid, np.array(boot), np.array(stamp), np.array(state),
                     np.array(sp_stamp), sp_kind, np.array(sp_value).reshape(-1, 3),
                     np.array(sp_lat), events)


def track_columns(track: TlogTrack, path=None) -> list[StepColumns]:
    """The dashboard columns of a track: one for telemetry, one per setpoint kind."""
    off = track.offset_s
    scalars = {"telemetry_age_s": track.stamp_s - off - track.boot_s}
    if path is not None:
        scalars["cross_track_m"] = np.asarray(path.cross_track(track.state[:, :2]), dtype=float)
    out = [StepColumns(track.boot_s, measured=track.state, scalars=scalars)]
    if len(track.sp_stamp_s):
        t_sp = track.sp_stamp_s - off
        # arrow origin: the latest measured position at each setpoint
        idx = np.clip(np.searchsorted(track.boot_s, t_sp, side="right") - 1, 0, len(track.boot_s) - 1)
        kinds = np.array(track.sp_kind)
        for kind in dict.fromkeys(track.sp_kind):
            m = kinds == kind
            out.append(StepColumns(t_sp[m], setpoint=track.sp_value[m], setpoint_kind=kind,
                                   arrow_origin=track.state[idx[m]],
                                   scalars={"loop_latency_ms": track.sp_latency_ms[m]}))
    return out


def replay(tlog_path, rrd_path=None, viewer=None, path_spec: str | None = None,
           web_port: int | None = None, grpc_port: int | None = None, out=None):
    """Write the dashboard of ``tlog_path``; returns (sink, track). The caller closes the sink
    (after keeping a served viewer up, if it wants)."""
    import sys

    track = read_tlog(tlog_path)
    wp = _target_path(path_spec)
    sink = RerunSink("daif-mav-replay", rrd_path=rrd_path, viewer=viewer,
                     web_port=web_port or DEFAULT_WEB_PORT, grpc_port=grpc_port or DEFAULT_GRPC_PORT,
                     out=out or sys.stderr)
    if wp is not None:
        sink.log_path(wp.points if not wp.extend else
                      [wp.state(t)[:2] for t in (wp.t0_s, wp.t0_s + _span_s(track, wp))])
    for cols in track_columns(track, wp):
        sink.log_columns(cols)
    off = track.offset_s
    for ts, kind, text, level in track.events:
        sink.log_event(Event(ts - off, kind, text, level))
    sink.log_event(Event(float(track.boot_s[0]), "info",
                         f"replay of {Path(tlog_path).name}: system {track.sysid}, "
                         f"{len(track.boot_s)} positions, {len(track.sp_stamp_s)} setpoints"))
    sink.flush()
    return sink, track


def _span_s(track: TlogTrack, wp) -> float:
    """How long an endless line is drawn: far enough to cover the flown track."""
    extent = float(np.max(np.linalg.norm(track.state[:, :2] - wp.points[0][:2], axis=1)))
    return (extent + 5.0) / wp.speed_mps


def _target_path(spec):
    if spec is None:
        return None
    if spec == "paper":
        return paper_line()
    try:
        return WaypointPath.from_file(spec)
    except OSError as exc:
        raise UsageError(f"--path {spec}: {exc.strerror}") from None


def run(args) -> int:
    check_file("--rrd", args.rrd)
    for name in ("web_port", "grpc_port"):
        port = getattr(args, name)
        if not 0 < port < 65536:
            raise UsageError(f"--{name.replace('_', '-')} must be a TCP port (1-65535), got {port}")
    if args.rrd is None and (args.viewer is None or (args.viewer == "spawn" and not display_available())):
        args.rrd = str(Path(args.tlog).with_suffix(".rrd"))
    with sigterm_as_interrupt():
        _replay_and_serve(args)
    return 0


def _replay_and_serve(args) -> None:
    sink, track = replay(args.tlog, args.rrd, args.viewer, args.path, args.web_port, args.grpc_port)
    try:
        print(f"replayed {len(track.boot_s)} positions and {len(track.sp_stamp_s)} setpoints "
              f"of system {track.sysid}" + (f" to {args.rrd}" if args.rrd else ""), flush=True)
        if sink.url:
            wait_forever("serving the web viewer")
    finally:
        sink.close()


def register(sub) -> None:
    p = sub.add_parser("replay", help="show a MAVLink .tlog as the rerun dashboard",
                       description=__doc__)
    p.add_argument("tlog", help="telemetry log (.tlog)")
    add_viewer_args(p, "save the dashboard to this .rrd file (default: FILE.rrd next to the tlog "
                       "when no --viewer)")
    p.add_argument("--path", default=None, metavar="paper|FILE",
                   help="target path for the map and the cross-track error: 'paper' (the paper's "
                        "line, X = north, Y = east) or a waypoint file (north,east[,down] per line)")
    p.set_defaults(func=run)
