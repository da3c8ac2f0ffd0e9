#!/usr/bin/env python3
"""Benchmark of the fleet companion: N vehicles x 50 Hz telemetry, 150 ms each way, the
emulator(s) in their own processes (their work is not charged to the companion).

For each N: companion CPU per vehicle-sample (process CPU over the window where every vehicle
tracks, over the telemetry samples received in it), p50 / p99 loop latency (telemetry datagram
received -> its setpoint sent; the worst vehicle's), setpoints per telemetry sample (the least of
any vehicle), frames lost (gaps in the autopilots' MAVLink sequence numbers: on a lossless link,
datagrams the companion's socket dropped because it fell behind), the worst median predictor
horizon (it grows when samples wait in the socket: the loop latency starts at the read), and
whether every vehicle took off and tracked within the single-vehicle bound (RMS cross-track
< 0.35 m after 5 s of settling, tests/test_companion_sitl.py). "keeps up": p99 <= 5 ms and
>= 0.99 setpoints per sample for every vehicle (the issue's bar), every vehicle heard, and at
most 1 % of the autopilots' frames lost.

Emulator: ``daif-mav sim --vehicles N`` (one process) when the installed emulator has it
(``--emulator fleet``), else N ``daif-mav sim --sysid s`` processes with homes 10 m apart
(``--emulator processes``; N of them cost far more CPU than one fleet emulator). Wiring:
``shared`` (every vehicle on one companion port, as behind a MAVLink router) or ``per-port``
(one companion port per vehicle).

    python tools/bench_fleet.py --vehicles 1,10,50,100          # table + JSON line
    python tools/bench_fleet.py --vehicles 10 --faults          # fault isolation (in-process emulators)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time

from daif_mav.companion import Companion, CompanionConfig
from daif_mav.core.geodesy import flat_offset
from daif_mav.link import free_udp_port
from daif_mav.sitl import fault_isolation

SINGLE_VEHICLE_BOUND_M = 0.35
HOME = (47.397742, 8.545594, 488.0)  # the emulator's default home (PX4 SITL's Zurich)


def emulator_has_fleet() -> bool:
    out = subprocess.run([sys.executable, "-m", "daif_mav", "sim", "--help"], capture_output=True, text=True)
    return "--vehicles" in out.stdout


def grid_home(k: int, spacing_m: float = 10.0) -> str:
    """Home of the k-th vehicle: a grid ``spacing_m`` apart (as a fleet emulator lays them)."""
    cols = 10
    n, e = (k // cols) * spacing_m, (k % cols) * spacing_m
    lat, lon = flat_offset(HOME[0], HOME[1], n, e)
    return f"{lat:.8f},{lon:.8f},{HOME[2]}"


def start_emulators(n: int, ports: list[int], args, mode: str) -> list[subprocess.Popen]:
    common = ["--latency", str(args.latency), "--rate", str(args.rate), "--arm-delay", "1", "--quiet",
              *getattr(args, "emulator_extra", [])]
    if mode == "fleet":
        cmd = [sys.executable, "-m", "daif_mav", "sim", "--vehicles", str(n), "--connect",
               f"udpout:127.0.0.1:{ports[0]}", "--wiring", args.wiring, *common]
        procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    else:
        procs = [subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--sysid", str(k + 1),
                                   "--seed", str(k), "--home", grid_home(k), "--connect",
                                   f"udpout:127.0.0.1:{ports[k % len(ports)]}", *common],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for k in range(n)]
    if args.receivers == "batch":  # see tools/bench_companion.py: a woken receiver must not preempt the sender
        for p in procs:
            os.sched_setscheduler(p.pid, os.SCHED_BATCH, os.sched_param(0))
    return procs


async def one_run(n: int, args, mode: str, keep_docs: bool = False) -> dict:
    if args.wiring == "shared":
        ports = [free_udp_port()]
        connect = f"udpin://127.0.0.1:{ports[0]}"
    else:  # one port per vehicle (the fleet emulator's per-port wiring counts up from the first)
        base = free_udp_port()
        ports = list(range(base, base + n))
        connect = f"udpin://127.0.0.1:{base}-{base + n - 1}" if n > 1 else f"udpin://127.0.0.1:{base}"
    cfg = CompanionConfig(connect=connect, fleet=True, arm=True, duration=args.duration, rate=args.rate,
                          quiet=True, settle=5.0, connect_timeout=60.0, ready_timeout=120.0,
                          controller=args.controller).validate()
    companion = Companion(cfg, out=open(os.devnull, "w"))
    window = {}

    async def meter():
        # the window: from when every vehicle tracks (or, 60 s after the first does, those that
        # do) until the first of them stops
        first = None
        while True:
            tracking = [v for v in companion.vehicles.values() if v.phase == "tracking"]
            if tracking and first is None:
                first = time.monotonic()
            if len(tracking) == n or (first is not None and time.monotonic() - first > 60.0):
                break
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)
        vs = [v for v in companion.vehicles.values() if v.phase == "tracking"]
        window["tracking"] = len(vs)
        window["t0"], window["c0"], window["u0"] = time.monotonic(), time.process_time(), os.times().user
        window["n0"] = sum(v.metrics.received for v in vs)
        while all(v.phase == "tracking" for v in vs):
            window["t1"], window["c1"], window["u1"] = time.monotonic(), time.process_time(), os.times().user
            window["n1"] = sum(v.metrics.received for v in vs)
            await asyncio.sleep(0.05)

    procs = start_emulators(n, ports, args, mode)
    m = asyncio.create_task(meter())
    try:
        doc = await asyncio.wait_for(companion.run(), args.duration + 120)
    finally:
        m.cancel()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:  # an overloaded emulator: do not wait for it
                p.kill()
                p.wait(10)
    vs, fl = doc["vehicles"], doc["fleet"]
    wall = window.get("t1", 0) - window.get("t0", 0)
    samples = window.get("n1", 0) - window.get("n0", 0)
    cpu = window.get("c1", 0) - window.get("c0", 0)
    p50 = [v["loop_latency_ms_p50"] for v in vs if v["loop_latency_ms_p50"] is not None]
    p99 = [v["loop_latency_ms_p99"] for v in vs if v["loop_latency_ms_p99"] is not None]
    sps = [v["setpoints_per_sample"] or 0.0 for v in vs]
    rms = [v["rms_cross_track_m"] for v in vs]
    tracked = len(vs) == n and all(r is not None and r < SINGLE_VEHICLE_BOUND_M for r in rms)
    row = {
        "vehicles": n, "emulator": mode, "wiring": args.wiring, "heard": len(vs),
        "tracking_in_window": window.get("tracking"), "load_average_1min": os.getloadavg()[0],
        "window_s": wall,
        "telemetry_hz_per_vehicle": samples / wall / n if wall > 0 else None,
        "cpu_us_per_vehicle_sample": 1e6 * cpu / samples if samples else None,
        "cpu_percent_of_core": 100.0 * cpu / wall if wall > 0 else None,
        "cpu_user_share": (window.get("u1", 0) - window.get("u0", 0)) / cpu if cpu > 0 else None,
        "loop_latency_ms_p50_worst": max(p50) if p50 else None,
        "loop_latency_ms_p99_worst": max(p99) if p99 else None,
        "loop_latency_ms_p99_median": sorted(p99)[len(p99) // 2] if p99 else None,
        "setpoints_per_sample_min": min(sps) if sps else None,
        "frames_lost": fl["frames_lost"],
        "horizon_s_worst": max((v["delay_estimate_s"] or 0.0) for v in vs) if vs else None,
        "rms_cross_track_m_max": max((r for r in rms if r is not None), default=None),
        "all_tracked_within_bound": tracked,
        "errors": [v["error"] for v in vs if v["error"]],
    }
    if keep_docs:
        row["docs"] = vs
    row["frames_lost_share"] = fl["frames_lost"] / max(1, fl["telemetry_received"])
    row["keeps_up"] = bool(p99 and max(p99) <= 5.0 and sps and min(sps) >= 0.99 and len(vs) == n
                           and row["frames_lost_share"] <= 0.01)
    return row


def one_run_workers(n: int, args, mode: str) -> dict:
    """The same flight with ``daif-mav companion --fleet --workers K`` as a process (its own
    document: CPU of every process over the whole run, startup included)."""
    import tempfile
    port = free_udp_port()
    metrics = os.path.join(tempfile.mkdtemp(prefix="bench-fleet-"), "m.json")
    procs = start_emulators(n, [port], args, mode)
    try:
        subprocess.run([sys.executable, "-m", "daif_mav", "companion", "--fleet", "--workers", str(args.workers),
                        "--connect", f"udpin://127.0.0.1:{port}", "--arm", "--duration", str(args.duration),
                        "--rate", str(args.rate), "--settle", "5", "--connect-timeout", "60", "--ready-timeout", "120",
                        "--controller", args.controller, "--quiet", "--metrics", metrics],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=args.duration + 180)
    finally:
        for p in procs:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
    doc = json.loads(open(metrics).read())
    vs, fl = doc["vehicles"], doc["fleet"]
    p50 = [v["loop_latency_ms_p50"] for v in vs if v["loop_latency_ms_p50"] is not None]
    p99 = [v["loop_latency_ms_p99"] for v in vs if v["loop_latency_ms_p99"] is not None]
    sps = [v["setpoints_per_sample"] or 0.0 for v in vs]
    rms = [v["rms_cross_track_m"] for v in vs]
    row = {"vehicles": n, "emulator": mode, "wiring": f"shared/{args.workers}w", "heard": len(vs),
           "load_average_1min": os.getloadavg()[0],
           "cpu_us_per_vehicle_sample": fl["cpu_us_per_vehicle_sample"],
           "cpu_percent_of_core": 100.0 * fl["companion_cpu_s"] / fl["wall_s"],
           "loop_latency_ms_p50_worst": max(p50) if p50 else None,
           "loop_latency_ms_p99_worst": max(p99) if p99 else None,
           "setpoints_per_sample_min": min(sps) if sps else None,
           "frames_lost": fl["frames_lost"],
           "frames_lost_share": fl["frames_lost"] / max(1, fl["telemetry_received"]),
           "horizon_s_worst": max((v["delay_estimate_s"] or 0.0) for v in vs) if vs else None,
           "rms_cross_track_m_max": max((r for r in rms if r is not None), default=None),
           "all_tracked_within_bound": len(vs) == n and all(r is not None and r < SINGLE_VEHICLE_BOUND_M for r in rms),
           "link": fl.get("link"), "errors": [v["error"] for v in vs if v["error"]]}
    row["keeps_up"] = bool(p99 and max(p99) <= 5.0 and sps and min(sps) >= 0.99 and len(vs) == n
                           and row["frames_lost_share"] <= 0.01)
    return row


def table(rows: list[dict]) -> str:
    head = (f"{'N':>4} {'emulator':<9} {'wiring':<8} {'us/veh-sample':>13} {'CPU %':>6} {'p50 ms':>7} "
            f"{'p99 ms':>7} {'sp/sample':>9} {'lost':>5} {'horizon s':>9} {'rms max m':>9} {'tracked':>7} {'keeps up':>8}")
    lines = [head]

    def f(v, spec):
        return "-" if v is None else format(v, spec)

    for r in rows:
        lines.append(f"{r['vehicles']:>4} {r['emulator']:<9} {r['wiring']:<8} {f(r['cpu_us_per_vehicle_sample'], '13.0f')} "
                     f"{f(r['cpu_percent_of_core'], '6.1f')} {f(r['loop_latency_ms_p50_worst'], '7.2f')} "
                     f"{f(r['loop_latency_ms_p99_worst'], '7.2f')} {f(r['setpoints_per_sample_min'], '9.3f')} "
                     f"{r['frames_lost']:>5} {f(r['horizon_s_worst'], '9.3f')} {f(r['rms_cross_track_m_max'], '9.3f')} "
                     f"{str(r['all_tracked_within_bound']):>7} {str(r['keeps_up']):>8}")
    return "\n".join(lines)


#: --faults --emulator fleet: the fleet emulator's own faults (simulated s since boot; tracking
#: starts some 10 s after boot)
EMULATOR_FAULTS = ["--fault", "1:link-down:18:3", "--fault", "2:reboot:20", "--fault", "3:takeover:22"]


def faults_run(args) -> dict:
    """Fault isolation: the fleet flown clean, then with one link dark for 3 s, one autopilot
    rebooted and one taken over by its operator; the other vehicles' RMS cross-track compared.
    ``--emulator inprocess`` (default for --faults): emulators in this process, faults injected
    from the flight's own clock (daif_mav.sitl.fault_isolation); ``--emulator fleet``: ``daif-mav
    sim --vehicles N --fault ...`` in its own process."""
    if args.emulator != "fleet":
        return asyncio.run(fault_isolation(args.vehicles_list[0], duration_s=args.duration,
                                           speedup=args.speedup, latency_s=args.latency, rate_hz=args.rate,
                                           wiring=args.wiring))
    import math
    n = args.vehicles_list[0]
    docs = {}
    for name, extra in (("clean", []), ("faulted", EMULATOR_FAULTS)):
        args.emulator_extra = extra
        docs[name] = asyncio.run(one_run(n, args, "fleet", keep_docs=True))["docs"]
    rc = {v["sysid"]: v["rms_cross_track_m"] for v in docs["clean"]}
    rf = {v["sysid"]: v["rms_cross_track_m"] for v in docs["faulted"]}
    others = [s for s in sorted(rc) if s > 3]
    ratio = {s: rf[s] / rc[s] if rc.get(s) and rf.get(s) is not None else None for s in others}

    def pooled(r):
        vals = [r[s] for s in others if r.get(s) is not None]
        return math.sqrt(sum(v * v for v in vals) / len(vals)) if vals else None

    return {"vehicles": n, "emulator": "fleet", "faults": " ".join(EMULATOR_FAULTS), "others": others,
            "rms_clean_m": {s: rc[s] for s in others}, "rms_faulted_m": {s: rf[s] for s in others},
            "ratio": ratio, "worst_ratio": max((abs(x - 1) for x in ratio.values() if x is not None), default=None),
            "pooled_rms_clean_m": pooled(rc), "pooled_rms_faulted_m": pooled(rf),
            "faulted_vehicles": {v["sysid"]: {"phase": v["phase"], "operator_takeover": v["operator_takeover"],
                                              "error": v["error"]} for v in docs["faulted"] if v["sysid"] <= 3},
            "within_10_percent": bool(others) and all(x is not None and abs(x - 1) <= 0.10 for x in ratio.values())}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicles", default="1,10,50,100", help="fleet sizes, comma-separated (default 1,10,50,100)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of tracking per vehicle (default 20)")
    p.add_argument("--rate", type=float, default=50.0, help="telemetry rate per vehicle, Hz (default 50)")
    p.add_argument("--latency", type=float, default=0.15, help="link latency each way, s (default 0.15)")
    p.add_argument("--wiring", default="shared", choices=("shared", "per-port"))
    p.add_argument("--emulator", default="auto", choices=("auto", "fleet", "processes", "inprocess"),
                   help="auto: the fleet emulator if installed, else processes; --faults: inprocess unless fleet")
    p.add_argument("--controller", default="daif")
    p.add_argument("--workers", type=int, default=1, help="companion --workers K (as a process; default 1: in this process)")
    p.add_argument("--receivers", default="normal", choices=("normal", "batch"),
                   help="emulator scheduling: normal (default: on a loaded machine SCHED_BATCH starves a "
                        "50-vehicle emulator) or batch (as tools/bench_companion.py)")
    p.add_argument("--faults", action="store_true", help="fault isolation instead (first --vehicles size)")
    p.add_argument("--speedup", type=float, default=1.0, help="--faults: emulator speedup (default 1)")
    p.add_argument("--json", action="store_true", help="JSON only")
    args = p.parse_args()
    args.vehicles_list = [int(x) for x in args.vehicles.split(",")]
    if args.faults:
        result = faults_run(args)
        if not args.json:
            for k, v in result.items():
                if k != "runs":
                    print(f"{k:<34} {v}")
        print(json.dumps(result))
        return 0 if result["within_10_percent"] else 1
    mode = args.emulator
    if mode == "auto":
        mode = "fleet" if emulator_has_fleet() else "processes"
    rows = []
    for n in args.vehicles_list:
        row = one_run_workers(n, args, mode) if args.workers > 1 else asyncio.run(one_run(n, args, mode))
        rows.append(row)
        if not args.json:
            print(table([row]).splitlines()[-1] if len(rows) > 1 else table([row]), flush=True)
    print(json.dumps({"bench": "fleet", "rate_hz": args.rate, "latency_s": args.latency, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
