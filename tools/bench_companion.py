#!/usr/bin/env python3
"""Benchmark of the companion: loop latency (telemetry datagram received -> its setpoint
datagram sent) and CPU, at 100 Hz and 250 Hz telemetry, against `daif-mav sim` running in its
own process (so the emulator's work is not charged to the companion), and beside it, in the same
run, the floor: a bare pymavlink decode + encode + sendto, measured twice:

* ``bare_loop``: a frame decoded in a loop paced at the telemetry rate, the setpoint sent to a
  process that only waits on its socket (``p50_over_bare`` is the companion's p50 over this);
* ``bare_emulator``: the same decode + encode + sendto as a companion runs it, on the
  LOCAL_POSITION_NED datagrams of a `daif-mav sim` (same options, same streams requested),
  answered to it, timed from the datagram's receipt (after recvfrom, where the companion takes
  its receive time) to after the sendto (``p50_over_bare_emulator``). The receiver is then the
  same process, woken the same way: on a busy machine a woken emulator may take the CPU from the
  sender inside its sendto, which the first bare loop never sees.

Each repeat runs the companion and both bare loops in turn; the table shows the medians of the
repeats, and of their per-repeat ratios.

The processes that receive the setpoints (the emulators, the bare loop's waiting receiver) run
as SCHED_BATCH (``--receivers batch``, the default): Linux then does not let a woken receiver
preempt the sender inside its sendto. Otherwise (``--receivers normal``), on a busy machine the
emulator woken by a setpoint lands on the sender's core and runs first: its own work (~0.1 ms,
more on a loaded machine) is counted in the sender's "datagram sent", and with other load
waiting the sender may get the core back only milliseconds later, though the datagram was
delivered at once. An autopilot is another processor; the companion's loop ends at its sendto.

    python tools/bench_companion.py               # table + JSON line
    python tools/bench_companion.py --json        # JSON only
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import time

from daif_mav.companion import Companion, CompanionConfig
from daif_mav.link import free_udp_port



def _receiver(proc: subprocess.Popen, policy: str) -> subprocess.Popen:
    """Give a process that receives setpoints the scheduling policy chosen (see the docstring)."""
    if policy == "batch":
        os.sched_setscheduler(proc.pid, os.SCHED_BATCH, os.sched_param(0))
    return proc


async def one_run(rate_hz: float, duration_s: float, controller: str, viz: str | None,
                  receivers: str = "batch") -> dict:
    port = free_udp_port()
    sink = None
    if viz:
        from daif_mav.viz import RerunSink  # lazy: rerun-sdk, only with --viz
        sink = RerunSink(app_id="bench", rrd_path=viz)
    cfg = CompanionConfig(connect=f"udpin://127.0.0.1:{port}", controller=controller, arm=True,
                          duration=duration_s, rate=rate_hz, quiet=True, settle=2.0).validate()
    companion = Companion(cfg, sink=sink, out=open(os.devnull, "w"))
    emu = _receiver(subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--connect", f"udpout:127.0.0.1:{port}",
                                      "--latency", "0.05", "--quiet"], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL), receivers)
    cpu = {}

    async def meter():
        while companion.phase != "tracking":
            await asyncio.sleep(0.01)
        cpu["t0"], cpu["c0"], cpu["n0"] = time.monotonic(), time.process_time(), companion.metrics.received
        cpu["s0"] = companion.metrics.setpoints
        while companion.phase == "tracking":
            cpu["t1"], cpu["c1"], cpu["n1"] = time.monotonic(), time.process_time(), companion.metrics.received
            cpu["s1"] = companion.metrics.setpoints
            await asyncio.sleep(0.05)

    m = asyncio.create_task(meter())
    try:
        doc = await asyncio.wait_for(companion.run(), duration_s + 60)
    finally:
        m.cancel()
        emu.terminate()
        emu.wait(10)
    wall = cpu["t1"] - cpu["t0"]
    return {"rate_hz": rate_hz, "controller": controller, "dashboard": bool(viz),
            "telemetry_hz": (cpu["n1"] - cpu["n0"]) / wall,
            # one setpoint per telemetry sample while tracking = the loop keeps up
            "setpoints_per_sample": (cpu["s1"] - cpu["s0"]) / max(1, cpu["n1"] - cpu["n0"]),
            "cpu_percent_of_core": 100.0 * (cpu["c1"] - cpu["c0"]) / wall,
            "loop_latency_ms_p50": doc["loop_latency_ms_p50"], "loop_latency_ms_p99": doc["loop_latency_ms_p99"],
            "telemetry_received": doc["telemetry_received"], "setpoints_sent": doc["setpoints_sent"]}


_RECEIVER = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
while s.recv(512) != b"end":
    pass
"""


def bare_pymavlink_loop(n: int = 2000, rate_hz: float = 100.0, receivers: str = "batch") -> dict:
    """The floor of the loop, measured in this process: decode one LOCAL_POSITION_NED datagram
    with pymavlink, encode a SET_POSITION_TARGET_LOCAL_NED and sendto it, at ``rate_hz``, to a
    UDP socket that another process waits on (as the autopilot does: waking it is part of the
    sendto). Returns p50/p99 in ms, and the same loop sending to a socket nobody waits on."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytes(mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -5.0, 0.5, 0.5, 0.0).pack(tx))
    rx = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    child = _receiver(subprocess.Popen([sys.executable, "-c", _RECEIVER], stdout=subprocess.PIPE, text=True), receivers)
    waiting = ("127.0.0.1", int(child.stdout.readline()))
    idle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    idle.bind(("127.0.0.1", 0))
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    result = {}
    for name, dest in (("bare_loop", waiting), ("bare_loop_no_wakeup", idle.getsockname())):
        lat = []
        for i in range(n):
            t0 = time.perf_counter_ns()
            msg = rx.parse_char(frame)
            sp = mavlink.MAVLink_set_position_target_local_ned_message(
                msg.time_boot_ms, 1, 1, 1, 0x0DC7, 0, 0, 0, msg.vx, msg.vy, 0.0, 0, 0, 0, 0, 0)
            out.sendto(sp.pack(rx), dest)
            lat.append(time.perf_counter_ns() - t0)
            if dest is not waiting and i % 64 == 0:  # keep the idle socket's buffer from filling
                idle.setblocking(False)
                try:
                    while True:
                        idle.recv(512)
                except BlockingIOError:
                    pass
            time.sleep(1.0 / rate_hz)  # the receiver goes back to sleep between samples
        lat.sort()
        result[f"{name}_ms_p50"] = lat[len(lat) // 2] / 1e6
        result[f"{name}_ms_p99"] = lat[int(len(lat) * 0.99)] / 1e6
    out.sendto(b"end", waiting)
    child.wait(5)
    for sock in (idle, out):
        sock.close()
    return result


def bare_emulator_loop(duration_s: float = 15.0, rate_hz: float = 100.0, warmup_s: float = 2.0,
                       receivers: str = "batch") -> dict:
    """The bare loop against `daif-mav sim`, as the companion meets it: receive a datagram,
    decode it with pymavlink, and for a LOCAL_POSITION_NED encode a SET_POSITION_TARGET_LOCAL_NED
    and sendto it back; timed from after ``recvfrom`` to after ``sendto``. The emulator is asked
    for the streams the companion asks for (position and HEARTBEAT at ``rate_hz``, ...).
    Returns p50/p99 in ms over ``duration_s`` after ``warmup_s``."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(5.0)
    emu = _receiver(subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--connect",
                                      f"udpout:127.0.0.1:{sock.getsockname()[1]}", "--latency", "0.05", "--quiet"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), receivers)
    mav = mavlink.MAVLink(None, srcSystem=245, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    position = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    streams = ((position, rate_hz), (mavlink.MAVLINK_MSG_ID_HEARTBEAT, rate_hz),
               (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0), (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1.0),
               (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 1.0))
    lat, n_rx = [], 0
    t_start = next_request = time.monotonic()
    try:
        while time.monotonic() < t_start + warmup_s + duration_s:
            data, addr = sock.recvfrom(2048)
            t0 = time.monotonic_ns()
            for msg in mav.parse_buffer(data) or ():
                if msg.get_msgId() != position:
                    continue
                sp = mavlink.MAVLink_set_position_target_local_ned_message(
                    msg.time_boot_ms, 1, 1, 1, 0x0DC7, 0, 0, 0, msg.vx, msg.vy, 0.0, 0, 0, 0, 0, 0)
                sock.sendto(sp.pack(mav), addr)
                t1 = time.monotonic_ns()
                n_rx += 1
                if t0 / 1e9 > t_start + warmup_s:
                    lat.append(t1 - t0)
            if time.monotonic() >= next_request:  # fire and forget, repeated (as the companion)
                next_request = time.monotonic() + 1.0
                for mid, hz in streams:
                    sock.sendto(mavlink.MAVLink_command_long_message(
                        1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, float(mid), 1e6 / hz, 0, 0, 0, 0, 0).pack(mav), addr)
    finally:
        emu.terminate()
        emu.wait(10)
        sock.close()
    lat.sort()
    return {"bare_emulator_ms_p50": lat[len(lat) // 2] / 1e6, "bare_emulator_ms_p99": lat[int(len(lat) * 0.99)] / 1e6,
            "bare_emulator_telemetry_hz": len(lat) / duration_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=15.0, help="seconds of tracking per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per rate; medians are reported")
    ap.add_argument("--rates", default="100,250")
    ap.add_argument("--controller", default="daif")
    ap.add_argument("--viz", action="store_true", help="also measure with the rerun dashboard on (side by side)")
    ap.add_argument("--receivers", choices=("batch", "normal"), default="batch",
                    help="scheduling policy of the setpoint receivers (emulators, bare receiver); see above")
    args = ap.parse_args()
    rows = []
    for rate in (float(r) for r in args.rates.split(",")):
        for viz in ([None, "/tmp/bench_companion.rrd"] if args.viz else [None]):
            runs = []
            for _ in range(args.repeats):  # each repeat: the companion, then both floors beside it
                run = asyncio.run(one_run(rate, args.duration, args.controller, viz, args.receivers))
                run.update(bare_pymavlink_loop(rate_hz=rate, receivers=args.receivers))
                run.update(bare_emulator_loop(args.duration, rate, receivers=args.receivers))
                run["receivers"] = args.receivers
                run["p50_over_bare"] = run["loop_latency_ms_p50"] / run["bare_loop_ms_p50"]
                run["p50_over_bare_emulator"] = run["loop_latency_ms_p50"] / run["bare_emulator_ms_p50"]
                runs.append(run)
            row = dict(runs[0])
            for k in ("telemetry_hz", "setpoints_per_sample", "cpu_percent_of_core", "loop_latency_ms_p50",
                      "loop_latency_ms_p99", "bare_loop_ms_p50", "bare_loop_ms_p99", "bare_loop_no_wakeup_ms_p50",
                      "bare_loop_no_wakeup_ms_p99", "bare_emulator_ms_p50", "bare_emulator_ms_p99",
                      "p50_over_bare", "p50_over_bare_emulator"):
                row[k] = statistics.median(r[k] for r in runs)
            row["runs"] = runs
            rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'rate':>5} {'dash':>5} {'rx Hz':>7} {'sp/rx':>6} {'CPU %':>6} {'p50 ms':>7} {'p99 ms':>7}"
          f" {'bare p50':>9} {'ratio':>6} {'bare-emu p50':>13} {'ratio':>6}")
    for r in rows:
        print(f"{r['rate_hz']:>5.0f} {str(r['dashboard']):>5} {r['telemetry_hz']:>7.1f} "
              f"{r['setpoints_per_sample']:>6.3f} {r['cpu_percent_of_core']:>6.1f} "
              f"{r['loop_latency_ms_p50']:>7.3f} {r['loop_latency_ms_p99']:>7.3f} "
              f"{r['bare_loop_ms_p50']:>9.4f} {r['p50_over_bare']:>6.1f} "
              f"{r['bare_emulator_ms_p50']:>13.4f} {r['p50_over_bare_emulator']:>6.1f}")
    for r in rows:  # every repeat, as measured side by side
        for i, run in enumerate(r["runs"]):
            print(f"  run {i + 1}: p50 {run['loop_latency_ms_p50']:.3f} p99 {run['loop_latency_ms_p99']:.3f}"
                  f" | bare p50 {run['bare_loop_ms_p50']:.4f} p99 {run['bare_loop_ms_p99']:.4f}"
                  f" ratio {run['p50_over_bare']:.1f} | bare-emu p50 {run['bare_emulator_ms_p50']:.4f}"
                  f" p99 {run['bare_emulator_ms_p99']:.4f} ratio {run['p50_over_bare_emulator']:.1f}")
    print(json.dumps([{k: v for k, v in r.items() if k != "runs"} for r in rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
