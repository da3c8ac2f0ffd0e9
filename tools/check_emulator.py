#!/usr/bin/env python3
"""Probe an autopilot the way a GCS and an operator would, and print what it answered as JSON:
run it against the bundled emulator and against a real SITL build, and compare (issue 10: the
real autopilots are the truth, the emulator a stand-in that must be checked against them).

    python tools/check_emulator.py --autopilot ardupilot --target emulator
    DAIF_ARDUCOPTER=... python tools/check_emulator.py --autopilot ardupilot --target sitl
    DAIF_PX4=... python tools/check_emulator.py --autopilot px4 --target sitl

Probes: SYS_STATUS sensor bits; MISSION_REQUEST_LIST; REQUEST_DATA_STREAM (position group at
10 Hz); MAVFTP's first request; armed in GUIDED/OFFBOARD on the ground with horizontal (and, on
Copter, climb) velocity setpoints for 4 s; a MAVProxy `velocity` setpoint (force bit set,
accelerations ignored) in the air; RTL to the ground: the modes seen until disarmed. SITLs run in a
private network namespace (see tools/real_sitl.py).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_sitl  # noqa: E402  (the SITL launch recipe for a binary you built)

from pymavlink import mavutil  # noqa: E402

from daif_mav.link import free_udp_port  # noqa: E402
from daif_mav.link import modes  # noqa: E402

M = mavutil.mavlink
VEL_MASK = 0x0DC7
MAVPROXY_VELOCITY_MASK = 0b0000111111000111


class Probe:
    def __init__(self, url: str):
        self.c = mavutil.mavlink_connection(url, source_system=250, source_component=190)
        self.hb = self.c.wait_heartbeat(timeout=60)
        if self.hb is None:
            raise SystemExit(f"check_emulator: no HEARTBEAT on {url}")
        self.flavour = "px4" if self.hb.autopilot == M.MAV_AUTOPILOT_PX4 else "ardupilot"

    def beat(self):
        self.c.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, types, timeout):
        deadline = time.time() + timeout
        while time.time() < deadline:
            m = self.c.recv_match(type=types, blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == 1:
                return m
        return None

    def command(self, cmd, *p, timeout=3.0):
        p = list(p) + [0.0] * (7 - len(p))
        for _ in range(3):
            self.c.mav.command_long_send(1, 1, cmd, 0, *p)
            deadline = time.time() + timeout / 3
            while time.time() < deadline:
                m = self.c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
                if m is not None and m.command == cmd:
                    return m.result
        return None

    def interval(self, msg_id, hz):
        return self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz if hz > 0 else -1)

    def drain(self):
        """Drop what is queued: pymavlink returns the oldest message first, and a reading
        taken after seconds of streaming would be seconds old."""
        while self.c.recv_match(blocking=False) is not None:
            pass

    def mode(self):
        self.drain()
        m = self.recv("HEARTBEAT", 3)
        return None if m is None else int(m.custom_mode), bool(m.base_mode & 128)

    def stream(self, seconds, mask, vx=0.0, vy=0.0, vz=0.0):
        end = time.time() + seconds
        while time.time() < end:
            self.c.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask,
                                                          0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0)
            self.c.recv_match(blocking=False)
            time.sleep(0.05)

    def position(self):
        self.drain()
        m = self.recv("LOCAL_POSITION_NED", 3)
        return None if m is None else (round(m.x, 2), round(m.y, 2), round(m.z, 2))


def set_mode(p, name):
    return p.command(M.MAV_CMD_DO_SET_MODE, *modes.set_mode_params(p.flavour, name))


def mode_name(p, custom):
    return modes.mode_name(p.flavour, custom)


def run_probes(p: Probe) -> dict:
    out = {"flavour": p.flavour}
    p.beat()
    p.interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    deadline = time.time() + 120  # a cold Copter: position once its EKF uses GPS
    while p.recv("LOCAL_POSITION_NED", 1) is None and time.time() < deadline:
        p.beat()
    p.interval(M.MAVLINK_MSG_ID_SYS_STATUS, 5)
    st = p.recv("SYS_STATUS", 3)
    fence = M.MAV_SYS_STATUS_GEOFENCE
    out["sys_status"] = None if st is None else {
        "present": hex(st.onboard_control_sensors_present), "enabled": hex(st.onboard_control_sensors_enabled),
        "health": hex(st.onboard_control_sensors_health),
        "enabled_but_unhealthy": hex(st.onboard_control_sensors_enabled & ~st.onboard_control_sensors_health),
        "fence_breach_shown": bool(st.onboard_control_sensors_enabled & fence and not st.onboard_control_sensors_health & fence)}
    p.c.mav.mission_request_list_send(1, 1, M.MAV_MISSION_TYPE_MISSION)
    mc = p.recv("MISSION_COUNT", 3)
    out["mission_count"] = None if mc is None else mc.count
    if mc is not None and mc.count:
        p.c.mav.mission_ack_send(1, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
    req = bytearray(251)
    req[3] = 4  # OpenFileRO "@PARAM/param.pck"
    name = b"@PARAM/param.pck"
    req[4] = len(name)
    req[12:12 + len(name)] = name
    p.c.mav.file_transfer_protocol_send(0, 1, 1, list(req))
    ftp = p.recv("FILE_TRANSFER_PROTOCOL", 2)
    out["ftp_first_reply_opcode"] = None if ftp is None else bytes(ftp.payload)[3]  # 128 ACK, 129 NAK
    # REQUEST_DATA_STREAM: stop LOCAL_POSITION_NED by interval, then ask for the position group
    p.interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)
    time.sleep(0.5)
    p.c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 10, 1)
    n, end = 0, time.time() + 2.0
    while time.time() < end:
        if p.recv("LOCAL_POSITION_NED", 0.2) is not None and time.time() > end - 1.0:
            n += 1
    out["request_data_stream_position_hz"] = n
    p.interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
    # on the ground, armed in the setpoint mode
    want = "OFFBOARD" if p.flavour == "px4" else "GUIDED"
    vz = 0.0 if p.flavour == "px4" else -1.0
    if p.flavour == "px4":
        p.stream(0.5, VEL_MASK, vx=1.0, vz=vz)
    out["set_mode_result"] = set_mode(p, want)
    arm = None
    for _ in range(60):
        if p.flavour == "px4":
            p.stream(0.5, VEL_MASK, vx=1.0, vz=vz)
        arm = p.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if arm == M.MAV_RESULT_ACCEPTED:
            break
        time.sleep(1)
    out["arm_result"] = arm
    before = p.position()
    p.stream(4.0, VEL_MASK, vx=1.0, vz=vz)
    after = p.position()
    out["on_ground_setpoints"] = {"sent": {"vx": 1.0, "vz": vz}, "before": before, "after": after,
                                  "moved_m": None if not (before and after) else round(math.dist(before, after), 2)}
    # take off (Copter: NAV_TAKEOFF; PX4: climb in OFFBOARD)
    if p.flavour == "ardupilot":
        out["takeoff_result"] = p.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
        end = time.time() + 20
        while time.time() < end and (p.position() or (0, 0, 0))[2] > -4.5:
            pass
    else:
        p.stream(5.0, VEL_MASK, vz=-1.5)
        p.stream(1.0, VEL_MASK)
    out["altitude_m"] = -(p.position() or (0, 0, 0))[2]
    # MAVProxy's `velocity` (force bit set, accelerations ignored) in the air
    a = p.position()
    p.stream(2.0, MAVPROXY_VELOCITY_MASK, vx=1.0)
    b = p.position()
    out["mavproxy_velocity_moved_north_m"] = None if not (a and b) else round(b[0] - a[0], 2)
    p.stream(1.0, VEL_MASK)
    # RTL until disarmed: the modes seen
    out["rtl_result"] = set_mode(p, "RTL")
    seen, end = [], time.time() + 90
    while time.time() < end:
        m = p.recv("HEARTBEAT", 2)
        if m is None:
            continue
        name = mode_name(p, m.custom_mode)
        if not seen or seen[-1] != name:
            seen.append(name)
        if not m.base_mode & 128:
            seen.append("disarmed")
            break
    out["rtl_modes"] = seen
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--autopilot", choices=["ardupilot", "px4"], required=True)
    ap.add_argument("--target", choices=["emulator", "sitl"], required=True)
    args = ap.parse_args()
    procs = []
    out_dir = Path(tempfile.mkdtemp(prefix="check-emulator-"))
    try:
        if args.target == "sitl":
            real_sitl.reexec_in_private_netns()
            lock = real_sitl.px4_lock() if args.autopilot == "px4" else None  # noqa: F841
            cmd, env = (real_sitl.arducopter_command if args.autopilot == "ardupilot" else real_sitl.px4_command)(out_dir)
            procs.append(subprocess.Popen(cmd, cwd=out_dir, env={**os.environ, **env}, stdin=subprocess.DEVNULL,
                                          stdout=open(out_dir / "sitl.log", "w"), stderr=subprocess.STDOUT,
                                          start_new_session=True))
            url = real_sitl.LINKS[args.autopilot]["autopilot"]
            time.sleep(2.0)
        else:
            port = free_udp_port()
            procs.append(subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--autopilot", args.autopilot,
                                           "--connect", f"udpout:127.0.0.1:{port}"], stdin=subprocess.DEVNULL,
                                          stdout=open(out_dir / "sim.log", "w"), stderr=subprocess.STDOUT,
                                          start_new_session=True))
            url = f"udpin:127.0.0.1:{port}"
        result = {"target": args.target, **run_probes(Probe(url))}
    finally:
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(10)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
