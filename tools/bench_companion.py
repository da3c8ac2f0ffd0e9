#!/usr/bin/env python3
"""Benchmark of the companion: loop latency (telemetry datagram received -> its setpoint
datagram sent) and CPU, at 100 Hz and 250 Hz telemetry, against `daif-mav sim` running in its
own process (so the emulator's work is not charged to the companion), and beside it, in the same
run, the floor: a bare pymavlink decode + encode + sendto (`p50_over_bare` is the ratio).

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



async def one_run(rate_hz: float, duration_s: float, controller: str, viz: str | None) -> dict:
    port = free_udp_port()
    sink = None
    if viz:
        from daif_mav.viz import RerunSink
        sink = RerunSink(app_id="bench", rrd_path=viz)
    cfg = CompanionConfig(connect=f"udpin://127.0.0.1:{port}", controller=controller, arm=True,
                          duration=duration_s, rate=rate_hz, quiet=True, settle=2.0).validate()
    companion = Companion(cfg, sink=sink, out=open(os.devnull, "w"))
    emu = subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--connect", f"udpout:127.0.0.1:{port}",
                            "--latency", "0.05", "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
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


def bare_pymavlink_loop(n: int = 2000, rate_hz: float = 100.0) -> dict:
    """The floor of the loop, measured in this process: decode one LOCAL_POSITION_NED datagram
    with pymavlink, encode a SET_POSITION_TARGET_LOCAL_NED and sendto it, at ``rate_hz``, to a
    UDP socket that another process waits on (as the autopilot does: waking it is part of the
    sendto). Returns p50/p99 in ms, and the same loop sending to a socket nobody waits on."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytes(mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -5.0, 0.5, 0.5, 0.0).pack(tx))
    rx = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    child = subprocess.Popen([sys.executable, "-c", _RECEIVER], stdout=subprocess.PIPE, text=True)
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--duration", type=float, default=15.0, help="seconds of tracking per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per rate; medians are reported")
    ap.add_argument("--rates", default="100,250")
    ap.add_argument("--controller", default="daif")
    ap.add_argument("--viz", action="store_true", help="also measure with the rerun dashboard on (side by side)")
    args = ap.parse_args()
    rows = []
    for rate in (float(r) for r in args.rates.split(",")):
        for viz in ([None, "/tmp/bench_companion.rrd"] if args.viz else [None]):
            runs = [asyncio.run(one_run(rate, args.duration, args.controller, viz)) for _ in range(args.repeats)]
            row = dict(runs[0])
            for k in ("telemetry_hz", "setpoints_per_sample", "cpu_percent_of_core", "loop_latency_ms_p50",
                      "loop_latency_ms_p99"):
                row[k] = statistics.median(r[k] for r in runs)
            row["runs"] = runs
            bare = bare_pymavlink_loop()  # the same process run, beside it
            row.update(bare)
            row["p50_over_bare"] = row["loop_latency_ms_p50"] / bare["bare_loop_ms_p50"]
            rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'rate':>5} {'dash':>5} {'rx Hz':>7} {'sp/rx':>6} {'CPU %':>6} {'p50 ms':>7} {'p99 ms':>7}"
          f" {'bare p50':>9} {'ratio':>6}")
    for r in rows:
        print(f"{r['rate_hz']:>5.0f} {str(r['dashboard']):>5} {r['telemetry_hz']:>7.1f} "
              f"{r['setpoints_per_sample']:>6.3f} {r['cpu_percent_of_core']:>6.1f} "
              f"{r['loop_latency_ms_p50']:>7.3f} {r['loop_latency_ms_p99']:>7.3f} "
              f"{r['bare_loop_ms_p50']:>9.4f} {r['p50_over_bare']:>6.1f}")
    print(json.dumps([{k: v for k, v in r.items() if k != "runs"} for r in rows]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
