#!/usr/bin/env python3
"""Benchmark of the SITL emulator (`daif-mav sim`, run as a subprocess).

1. CPU: 250 Hz LOCAL_POSITION_NED plus 100 Hz velocity setpoints in real time; the emulator
   process's CPU time (utime + stime from /proc, imports excluded) over the measured window,
   in % of one core. Target <= 25 %.
2. Speed-up: the same scripted 30 s flight (arm, takeoff, OFFBOARD velocity legs) at
   --speedup 1 and --speedup 10; wall time of the fast one (target <= 4 s) and the deviation
   between the two ground-truth trajectories (from --truth CSVs, compared at equal simulated
   times).

    python tools/bench_emulator.py [--cpu-s 10] [--flight-s 30] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from daif_mav.link import mavlink as mav  # noqa: E402
from daif_mav.link import open_endpoint  # noqa: E402

VEL_MASK = 0x09C7
CLK_TCK = os.sysconf("SC_CLK_TCK")



def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def start_emulator(port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--connect",
                             f"udpout:127.0.0.1:{port}", *extra], cwd=ROOT,
                            stderr=subprocess.PIPE, text=True)


def stop_emulator(proc: subprocess.Popen) -> dict:
    """SIGTERM, wait, and parse the counters of its summary line."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    for line in err.splitlines():
        if "stopped at" in line:
            return json.loads(line[line.index("{"):])
    raise RuntimeError(f"emulator gave no summary: {err[-500:]}")


class Client:
    """A minimal companion: tracks the autopilot's simulated clock from telemetry stamps."""

    def __init__(self, ep, speedup: float):
        self.ep, self.speedup = ep, speedup
        self.boot_ms, self.rx_mono = None, None
        self.m0 = None  # monotonic time of the emulator's boot, from the least delayed stamp
        self.counts: dict[str, int] = {}
        self.acks: dict[int, int] = {}
        ep.on_message = self._on

    def _on(self, rx) -> None:
        m = rx.msg
        t = m.get_type()
        self.counts[t] = self.counts.get(t, 0) + 1
        if hasattr(m, "time_boot_ms"):
            self.boot_ms, self.rx_mono = m.time_boot_ms, rx.rx_ns / 1e9
            m0 = self.rx_mono - m.time_boot_ms / 1e3 / self.speedup  # >= the true boot time
            self.m0 = m0 if self.m0 is None else min(self.m0, m0)
        if t == "COMMAND_ACK":
            self.acks[m.command] = m.result

    def sim_now(self) -> float | None:
        if self.m0 is None:
            return None
        return (time.monotonic() - self.m0) * self.speedup

    async def wait_sim(self, t: float) -> None:
        """Until simulated time t: sleep, then spin the last 3 ms (asyncio sleeps overshoot by
        up to 1 ms, which is 10 simulated ms at speedup 10)."""
        while (now := self.sim_now()) is None or now < t:
            left_wall = 0.001 if now is None else (t - now) / self.speedup
            if left_wall > 0.003:
                await asyncio.sleep(left_wall - 0.003)
            elif now is not None:
                while time.monotonic() < self.m0 + t / self.speedup:
                    pass
                return
            else:
                await asyncio.sleep(0.001)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.ep.send(self.ep.mav.command_long_encode(1, 1, cmd, 0, *p))

    def velocity(self, vn: float, ve: float, vd: float) -> None:
        self.ep.send(self.ep.mav.set_position_target_local_ned_encode(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))


# ------------------------------------------------------------------------------------- CPU
async def bench_cpu(duration_s: float) -> dict:
    ep = await open_endpoint("udpin:127.0.0.1:0")
    proc = start_emulator(ep.local_address[1], "--rate", "250")
    cli = Client(ep, 1.0)
    try:
        await cli.wait_sim(0.5)
        cli.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        cli.command(mav.MAV_CMD_NAV_TAKEOFF)
        await cli.wait_sim(4.0)
        period = 0.01  # 100 Hz setpoints
        next_t = time.monotonic()
        started = False
        t_cpu0 = t_wall0 = None
        n_lpn0 = 0
        while True:
            now = time.monotonic()
            if now >= next_t:
                cli.velocity(1.0 if started else 0.0, 0.0, 0.0)
                next_t += period
            if not started and cli.sim_now() > 4.3:
                cli.command(mav.MAV_CMD_DO_SET_MODE, 1, 6)
                started = True
                await asyncio.sleep(0.5)  # settle
                t_cpu0, t_wall0 = cpu_s(proc.pid), time.monotonic()
                n_lpn0 = cli.counts.get("LOCAL_POSITION_NED", 0)
            if t_wall0 is not None and now - t_wall0 >= duration_s:
                break
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
        cpu = cpu_s(proc.pid) - t_cpu0
        wall = time.monotonic() - t_wall0
        n_lpn = cli.counts.get("LOCAL_POSITION_NED", 0) - n_lpn0
    finally:
        counters = stop_emulator(proc)
        await ep.close()
    return {"cpu_percent_of_one_core": round(100 * cpu / wall, 1), "window_s": round(wall, 2),
            "local_position_ned_hz_received": round(n_lpn / wall, 1),
            "setpoints_applied": counters.get("setpoints_applied", 0),
            "offboard_acked": cli.acks.get(mav.MAV_CMD_DO_SET_MODE) == 0,
            "malformed": counters.get("malformed", 0)}


# --------------------------------------------------------------------------------- speed-up
LEGS = [(5.0, (2.0, 0.0, 0.0)), (10.0, (0.0, 2.0, 0.0)), (15.0, (-2.0, 0.0, -0.5)),
        (20.0, (0.0, -2.0, 0.5)), (25.0, (0.0, 0.0, 0.0))]


def leg_velocity(t: float):
    v = (0.0, 0.0, 0.0)
    for start, vel in LEGS:
        if t >= start:
            v = vel
    return v


async def fly(speedup: float, flight_s: float, truth_path: str) -> dict:
    ep = await open_endpoint("udpin:127.0.0.1:0")
    proc = start_emulator(ep.local_address[1], "--speedup", str(speedup), "--truth", truth_path,
                          "--duration", str(flight_s + 0.5))
    cli = Client(ep, speedup)
    try:
        await cli.wait_sim(0.0)
        wall0, sim0 = time.monotonic(), cli.sim_now()
        await cli.wait_sim(0.5)
        cli.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        await cli.wait_sim(1.0)
        cli.command(mav.MAV_CMD_NAV_TAKEOFF)
        t = 4.5  # setpoints stream from 4.5 s at 20 Hz (simulated); OFFBOARD at 5 s
        offboard = False
        while t <= flight_s:
            await cli.wait_sim(t)
            cli.velocity(*leg_velocity(t))
            if not offboard and t >= 5.0:
                cli.command(mav.MAV_CMD_DO_SET_MODE, 1, 6)
                offboard = True
            t = round(t + 0.05, 6)
        proc.wait(timeout=30 + flight_s / speedup)
        wall = time.monotonic() - wall0 + sim0 / speedup
    finally:
        counters = stop_emulator(proc)
        await ep.close()
    return {"speedup": speedup, "wall_s": round(wall, 2), "sim_s": flight_s,
            "setpoints_applied": counters.get("setpoints_applied", 0)}


def read_truth(path: str) -> tuple[np.ndarray, np.ndarray]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["t_s"]) for r in rows])
    p = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in rows])
    return t, p


async def bench_speedup(flight_s: float, fast: float = 10.0) -> dict:
    with tempfile.TemporaryDirectory() as d:
        slow_csv, fast_csv = os.path.join(d, "slow.csv"), os.path.join(d, "fast.csv")
        slow = await fly(1.0, flight_s, slow_csv)
        quick = await fly(fast, flight_s, fast_csv)
        t1, p1 = read_truth(slow_csv)
        t2, p2 = read_truth(fast_csv)
    t = np.arange(0.0, flight_s, 0.02)
    a = np.stack([np.interp(t, t1, p1[:, i]) for i in range(3)], 1)
    b = np.stack([np.interp(t, t2, p2[:, i]) for i in range(3)], 1)
    dev = np.linalg.norm(a - b, axis=1)
    return {"flight_sim_s": flight_s, "wall_s_speedup_1": slow["wall_s"],
            f"wall_s_speedup_{fast:g}": quick["wall_s"],
            "max_position_deviation_m": round(float(dev.max()), 4),
            "rms_position_deviation_m": round(float(np.sqrt(np.mean(dev ** 2))), 4),
            "path_length_m": round(float(np.sum(np.linalg.norm(np.diff(a, axis=0), axis=1))), 2),
            "setpoints_applied": [slow["setpoints_applied"], quick["setpoints_applied"]]}


async def main_async(args) -> dict:
    out = {}
    if args.cpu_s > 0:
        out["cpu"] = await bench_cpu(args.cpu_s)
    if args.flight_s > 0:
        out["speedup"] = await bench_speedup(args.flight_s)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-s", type=float, default=10.0, help="CPU window, s (0 skips)")
    ap.add_argument("--flight-s", type=float, default=30.0, help="scripted flight, sim s (0 skips)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON only")
    args = ap.parse_args(argv)
    res = asyncio.run(main_async(args))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    if "cpu" in res:
        c = res["cpu"]
        print(f"CPU at 250 Hz LOCAL_POSITION_NED + 100 Hz setpoints: "
              f"{c['cpu_percent_of_one_core']} % of one core over {c['window_s']} s "
              f"(target <= 25 %); received {c['local_position_ned_hz_received']} Hz, "
              f"{c['setpoints_applied']} setpoints applied")
    if "speedup" in res:
        s = res["speedup"]
        print(f"{s['flight_sim_s']:g} s flight: {s['wall_s_speedup_1']} s wall at speedup 1, "
              f"{s['wall_s_speedup_10']} s at speedup 10 (target <= 4 s); trajectories differ by "
              f"max {s['max_position_deviation_m']} m, rms {s['rms_position_deviation_m']} m over "
              f"a {s['path_length_m']} m path")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
