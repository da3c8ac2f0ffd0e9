#!/usr/bin/env python3
"""Benchmark of the SITL emulator (`daif-mav sim`, run as a subprocess).

1. CPU: 250 Hz LOCAL_POSITION_NED plus 100 Hz velocity setpoints in real time; the emulator
   process's CPU time (utime + stime from /proc, imports excluded) over the measured window,
   in % of one core. Target <= 25 %.
2. Speed-up: the same scripted 30 s flight (arm, takeoff, OFFBOARD velocity legs) at
   --speedup 1 and --speedup 10; wall time of the fast one (target <= 4 s) and the deviation
   between the two ground-truth trajectories (from --truth CSVs, compared at equal simulated
   times).
3. Fleet (``--fleet 1,10,50,100``): ``daif-mav sim --vehicles N`` (shared wiring, 50 Hz
   LOCAL_POSITION_NED plus the PX4 default streams, 150 ms each way) in its own process; a
   companion-like client answers every LOCAL_POSITION_NED with a velocity setpoint to its
   vehicle (all armed, OFFBOARD, flying). Per vehicle over the window: LOCAL_POSITION_NED rate
   received, interval jitter (std and p99 |interval - 20 ms|), lateness (arrival, stamped by the
   kernel, minus time_boot_ms, minus its minimum: how late the emulator delivers, p50 / p99),
   setpoints it applied (whole run); the emulator's CPU (% of one core; and per simulated
   second it produced, which is what it needs when the machine starves it) and its late
   main-loop ticks.

    python benchmarks/bench_emulator.py [--cpu-s 10] [--flight-s 30] [--json]
    python benchmarks/bench_emulator.py --fleet 1,10,50,100 [--fleet-s 10] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from daif_mav.link import mavlink as mav
from daif_mav.link import open_endpoint
from daif_mav.link.fastpack import SET_POSITION_TARGET_LOCAL_NED

VEL_MASK = 0x09C7
CLK_TCK = os.sysconf("SC_CLK_TCK")



def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def start_emulator(port: int, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--connect",
                             f"udpout:127.0.0.1:{port}", *extra], cwd=ROOT,
                            stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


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


# ------------------------------------------------------------------------------------ fleet
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; the cmsg carries a timespec
_TIMESPEC = struct.Struct("@qq")


def _recv_stamped(sock):
    """(datagram, kernel receive time ns) or (None, 0) when nothing is waiting."""
    try:
        data, anc, _, _ = sock.recvmsg(2048, 64)
    except BlockingIOError:
        return None, 0
    for level, kind, payload in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
            sec, ns = _TIMESPEC.unpack(payload[:_TIMESPEC.size])
            return data, sec * 1_000_000_000 + ns
    return data, time.time_ns()


def fleet_run(n: int, window_s: float, warmup_s: float = 4.0, latency_s: float = 0.15,
              rate_hz: float = 50.0) -> dict:
    """One fleet of n vehicles (see the module docstring, 3.)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    proc = start_emulator(sock.getsockname()[1], "--vehicles", str(n), "--rate", str(rate_hz),
                          "--latency", str(latency_s), "--json", "--quiet")
    enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    start = json.loads(proc.stdout.readline())  # where the emulator is bound
    peer = ("127.0.0.1", start["vehicles"][0]["bound"][1])
    stats = {s: ([], []) for s in range(1, n + 1)}  # sysid -> (kernel rx ns, time_boot_ms)
    commanded = False
    n_sent = 0
    t_start = time.monotonic()
    t_cpu0 = t_win0 = None
    client_cpu0 = 0.0
    try:
        while True:
            now = time.monotonic()
            if t_win0 is None and now - t_start >= warmup_s:
                t_win0, t_cpu0, client_cpu0 = now, cpu_s(proc.pid), time.process_time()
            if t_win0 is not None and now - t_win0 >= window_s:
                break
            if proc.poll() is not None:
                raise RuntimeError(f"the emulator exited: {proc.stderr.read()[-500:]}")
            if not commanded and now - t_start >= 1.0:
                for s in range(1, n + 1):  # setpoints stream already: OFFBOARD, then arm
                    for cmd, p1, p2 in ((mav.MAV_CMD_DO_SET_MODE, 1, 6),
                                        (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0)):
                        sock.sendto(mav.MAVLink_command_long_message(
                            s, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0).pack(enc), peer)
                commanded = True
            select.select([sock], [], [], 0.05)
            while True:
                data, rx_ns = _recv_stamped(sock)
                if data is None:
                    break
                if len(data) < 14 or data[0] != 0xFD:
                    continue
                sysid, msgid = data[5], data[7] | data[8] << 8 | data[9] << 16
                if msgid != 32 or sysid not in stats:
                    continue
                payload = data[10:10 + data[1]] + bytes(4)
                boot_ms = struct.unpack_from("<I", payload)[0]
                if t_win0 is not None:
                    stats[sysid][0].append(rx_ns)
                    stats[sysid][1].append(boot_ms)
                vz = -0.5 if now - t_start < warmup_s else 0.0  # climb, then fly level
                frame = SET_POSITION_TARGET_LOCAL_NED.pack(
                    enc, boot_ms, 0, 0, 0, 1.0, 0, vz, 0, 0, 0, 0, 0, VEL_MASK, sysid, 1,
                    mav.MAV_FRAME_LOCAL_NED)
                sock.sendto(frame, peer)
                n_sent += 1
        wall = time.monotonic() - t_win0
        emu_cpu = cpu_s(proc.pid) - t_cpu0
        client_cpu = time.process_time() - client_cpu0
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        sock.close()
    stop = next((json.loads(line) for line in out.splitlines() if '"event": "stop"' in line), {})
    per = []
    nominal_ms = 1e3 / rate_hz
    for s, (rx, boot) in stats.items():
        rx, boot = np.array(rx, dtype=np.int64), np.array(boot, dtype=np.int64)
        if len(rx) < 3:
            per.append({"sysid": s, "rate_hz": round(len(rx) / wall, 1)})
            continue
        iv = np.diff(rx) / 1e6
        late = (rx / 1e6 - boot) - np.min(rx / 1e6 - boot)
        applied = stop.get("vehicles", {}).get(str(s), {}).get("setpoints_applied", 0)
        per.append({"sysid": s, "rate_hz": round(len(rx) / wall, 2),
                    "interval_std_ms": round(float(np.std(iv)), 2),
                    "interval_p99_dev_ms": round(float(np.percentile(np.abs(iv - nominal_ms), 99)), 2),
                    "late_p50_ms": round(float(np.percentile(late, 50)), 2),
                    "late_p99_ms": round(float(np.percentile(late, 99)), 2),
                    "setpoints_applied": applied})

    boots = [b for _, b in stats.values() if b]
    sim_s = (max(max(b) for b in boots) - min(min(b) for b in boots)) / 1e3 if boots else 0.0

    def worst(key, fn=max):
        vals = [p[key] for p in per if key in p]
        return fn(vals) if vals else None

    return {"vehicles": n, "window_s": round(wall, 2),
            "emulator_cpu_percent_of_one_core": round(100 * emu_cpu / wall, 1),
            # what it needs: CPU per simulated second it produced (a starved emulator falls
            # behind the clock and produces fewer than the window's wall seconds)
            "emulator_cpu_percent_per_sim_s": round(100 * emu_cpu / sim_s, 1) if sim_s else None,
            "sim_s_produced": round(sim_s, 2),
            "client_cpu_percent_of_one_core": round(100 * client_cpu / wall, 1),
            "lpn_rate_hz_min": worst("rate_hz", min), "lpn_rate_hz_mean":
                round(float(np.mean([p["rate_hz"] for p in per])), 2),
            "interval_std_ms_max": worst("interval_std_ms"),
            "interval_p99_dev_ms_max": worst("interval_p99_dev_ms"),
            "late_p50_ms_max": worst("late_p50_ms"), "late_p99_ms_max": worst("late_p99_ms"),
            "ticks_late": stop.get("fleet", {}).get("ticks_late", 0),
            "setpoints_sent": n_sent,
            "emulator_received": stop.get("fleet", {}).get("received", 0),
            "link_up_delivered": stop.get("fleet", {}).get("link.up.delivered", 0),
            "per_vehicle": per}


def bench_fleet(sizes: list[int], window_s: float) -> list[dict]:
    return [fleet_run(n, window_s) for n in sizes]


async def main_async(args) -> dict:
    out = {}
    if args.cpu_s > 0:
        out["cpu"] = await bench_cpu(args.cpu_s)
    if args.flight_s > 0:
        out["speedup"] = await bench_speedup(args.flight_s)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-s", type=float, default=None, help="CPU window, s (0 skips; default 10, "
                                                               "0 with --fleet)")
    ap.add_argument("--flight-s", type=float, default=None,
                    help="scripted flight, sim s (0 skips; default 30, 0 with --fleet)")
    ap.add_argument("--fleet", default=None, metavar="N,N,...",
                    help="fleet sizes to measure (e.g. 1,10,50,100)")
    ap.add_argument("--fleet-s", type=float, default=10.0, help="fleet measuring window, s")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON only")
    args = ap.parse_args(argv)
    for name, default in (("cpu_s", 10.0), ("flight_s", 30.0)):
        if getattr(args, name) is None:
            setattr(args, name, 0.0 if args.fleet else default)
    res = asyncio.run(main_async(args))
    if args.fleet:
        try:
            sizes = [int(x) for x in args.fleet.split(",")]
        except ValueError:
            ap.error(f"--fleet needs comma-separated vehicle counts, got {args.fleet!r}")
        res["fleet"] = bench_fleet(sizes, args.fleet_s)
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
    for f in res.get("fleet", []):
        print(f"fleet of {f['vehicles']:3d}: emulator CPU {f['emulator_cpu_percent_of_one_core']:5.1f} % "
              f"of one core ({f['emulator_cpu_percent_per_sim_s']} % per simulated s, "
              f"{f['sim_s_produced']} of {f['window_s']} s produced); LOCAL_POSITION_NED per vehicle min {f['lpn_rate_hz_min']} Hz (mean "
              f"{f['lpn_rate_hz_mean']}), interval std <= {f['interval_std_ms_max']} ms, p99 "
              f"|dev| <= {f['interval_p99_dev_ms_max']} ms, late p50 <= {f['late_p50_ms_max']} ms "
              f"p99 <= {f['late_p99_ms_max']} ms; {f['ticks_late']} late ticks; client CPU "
              f"{f['client_cpu_percent_of_one_core']} %")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
