#!/usr/bin/env python3
"""Benchmark of the pure core: one controller step (2 axes, position + velocity state) with 5
and with 500 commands in flight, and the whole `daif-mav paper` run; with ``--fleet``, what
stepping a fleet's vehicles as one batch would save: B vehicles' samples (each on its own
clock: per-row times) stepped by one controller of batch B, against B controllers of batch 1
stepped one after another (what the fleet companion does), per vehicle-sample.

    python benchmarks/bench_core.py            # table
    python benchmarks/bench_core.py --json     # JSON on stdout
    python benchmarks/bench_core.py --no-paper --fleet 1,4,16,50
    python benchmarks/bench_core.py --no-paper --idle-ms 0,1,10   # the step after the CPU idled

``--idle-ms``: the D-AIF step's median when each step follows an idle gap (a sleep) of that
many ms, as in a companion at 1000 / 100 Hz telemetry: what the machine charges for cold caches
and a sleeping core, which no code path avoids.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from daif_mav.core import CONTROLLERS, double_integrator, make_controller, paper_line
from daif_mav.sim.plants import Plant


def step_times_us(name: str, in_flight: int, steps: int = 10000, dt: float = 1e-3) -> dict:
    """Median/p99 of one step at the paper's 1 ms loop while ``in_flight`` commands are
    buffered across the delay horizon (delay = in_flight * dt)."""
    delay_s = in_flight * dt
    model = double_integrator(2)
    ctrl = make_controller(name, model)
    target = paper_line().state
    plant = Plant(model, [-3.0, -3.0, 0.0, 0.0])   # closed loop, so the numbers stay realistic
    rng = np.random.default_rng(0)
    ys = rng.normal(0, 0.03, (steps, 4))
    out = np.empty(steps)
    clock = time.perf_counter_ns
    for i in range(steps):
        t = i * dt
        y = plant.state + ys[i]
        t0 = clock()
        u = ctrl.step(t, y, t + delay_s, target)
        out[i] = clock() - t0
        plant.command(np.clip(u, -10.0, 10.0), t + delay_s)  # bounded even where a baseline diverges
        plant.step(dt)
    out = out[steps // 10:] / 1e3  # drop warm-up
    buffered = len(ctrl.predictor) if hasattr(ctrl, "predictor") else 0
    return {"controller": name, "in_flight": in_flight, "buffered": buffered,
            "median_us": float(np.median(out)), "p99_us": float(np.percentile(out, 99))}


def fleet_step_us(name: str, vehicles: int, steps: int = 2000, dt: float = 0.02,
                  delay_s: float = 0.35) -> dict:
    """Per vehicle-sample: B = ``vehicles`` samples stepped as one batch, and one by one by B
    controllers of batch 1 (50 Hz telemetry, ``delay_s`` horizon, per-vehicle clock offsets)."""
    model = double_integrator(2)
    target = paper_line().state
    rng = np.random.default_rng(0)
    offset = rng.uniform(0.0, dt, vehicles)         # the vehicles' samples are not simultaneous
    ys = rng.normal(0, 0.03, (steps, vehicles, 4)) + np.array([-3.0, -3.0, 0.0, 0.0])
    batch = make_controller(name, model, batch=vehicles)
    singles = [make_controller(name, model) for _ in range(vehicles)]
    clock = time.perf_counter_ns
    t_batch, t_single = np.empty(steps), np.empty(steps)
    for i in range(steps):
        t = i * dt + offset
        t0 = clock()
        batch.step(t, ys[i], t + delay_s, target)
        t1 = clock()
        for v, ctrl in enumerate(singles):
            ctrl.step(float(t[v]), ys[i, v], float(t[v]) + delay_s, target)
        t2 = clock()
        t_batch[i], t_single[i] = t1 - t0, t2 - t1
    warm = steps // 10
    per_batch = float(np.median(t_batch[warm:])) / 1e3 / vehicles
    per_single = float(np.median(t_single[warm:])) / 1e3 / vehicles
    return {"controller": name, "vehicles": vehicles, "batched_us_per_vehicle": per_batch,
            "one_by_one_us_per_vehicle": per_single, "saved_us_per_vehicle": per_single - per_batch}


def idle_step_us(idle_ms: float, steps: int = 400) -> float:
    """Median D-AIF step (2 axes, 300 ms horizon) when each follows ``idle_ms`` of sleep."""
    model = double_integrator(2)
    ctrl = make_controller("daif", model)
    target = paper_line().state
    y = np.array([-3.0, -3.0, 0.0, 0.0])
    out = np.empty(steps)
    for i in range(steps):
        t = i * 0.01
        t0 = time.perf_counter_ns()
        ctrl.step(t, y, t + 0.3, target)
        out[i] = time.perf_counter_ns() - t0
        if idle_ms > 0:
            time.sleep(idle_ms / 1e3)
    return float(np.median(out[steps // 4:])) / 1e3


def paper_run_s(repeats: int = 1) -> float:
    import subprocess
    import tempfile
    times = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "daif_mav", "paper", "--out", out],
                           check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print JSON only")
    ap.add_argument("--repeats", type=int, default=3, help="repeat each measurement, report the median")
    ap.add_argument("--no-paper", action="store_true", help="skip timing the whole paper run")
    ap.add_argument("--fleet", help="vehicle counts (e.g. 1,4,16,50): batched vs one-by-one steps")
    ap.add_argument("--idle-ms", help="idle gaps before each step, ms (e.g. 0,1,10): the cold-CPU cost")
    args = ap.parse_args()
    idles = []
    if args.idle_ms:
        try:
            idles = [float(v) for v in args.idle_ms.split(",")]
        except ValueError:
            idles = [-1.0]
        if min(idles) < 0:
            ap.error(f"--idle-ms must be gaps >= 0 ms separated by commas, got {args.idle_ms!r}")
    counts = []
    if args.fleet:
        try:
            counts = [int(v) for v in args.fleet.split(",")]
        except ValueError:
            counts = [0]
        if min(counts) < 1:
            ap.error(f"--fleet must be vehicle counts >= 1 separated by commas, got {args.fleet!r}")
    rows = []
    for name in CONTROLLERS:
        for n in (5, 500):
            reps = [step_times_us(name, n) for _ in range(args.repeats)]
            row = dict(reps[0])
            row["median_us"] = statistics.median(r["median_us"] for r in reps)
            row["p99_us"] = statistics.median(r["p99_us"] for r in reps)
            rows.append(row)
    result = {"steps": rows}
    daif = {r["in_flight"]: r for r in rows if r["controller"] == "daif"}
    result["daif_ratio_500_vs_5"] = daif[500]["median_us"] / daif[5]["median_us"]
    if not args.no_paper:
        result["paper_run_s"] = paper_run_s(args.repeats)
    if idles:
        result["idle"] = [{"idle_ms": ms, "daif_step_median_us": statistics.median(
            idle_step_us(ms) for _ in range(args.repeats))} for ms in idles]
    if counts:
        result["fleet"] = []
        for n in counts:
            reps = [fleet_step_us("daif", n) for _ in range(args.repeats)]
            row = dict(reps[0])
            for key in ("batched_us_per_vehicle", "one_by_one_us_per_vehicle", "saved_us_per_vehicle"):
                row[key] = statistics.median(r[key] for r in reps)
            result["fleet"].append(row)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{'controller':<10} {'in flight':>9} {'buffered':>9} {'median us':>10} {'p99 us':>8}")
    for r in rows:
        print(f"{r['controller']:<10} {r['in_flight']:>9} {r['buffered']:>9} {r['median_us']:>10.1f} {r['p99_us']:>8.1f}")
    print(f"\nD-AIF step median, 500 vs 5 commands in flight: x{result['daif_ratio_500_vs_5']:.2f}")
    if "paper_run_s" in result:
        print(f"daif-mav paper (all controllers, all delays): {result['paper_run_s']:.1f} s wall")
    if "idle" in result:
        print(f"\n{'idle ms':>8} {'D-AIF step median us':>21}")
        for r in result["idle"]:
            print(f"{r['idle_ms']:>8g} {r['daif_step_median_us']:>21.1f}")
    if "fleet" in result:
        print(f"\n{'vehicles':>8} {'batched us/veh':>15} {'one by one us/veh':>18} {'saved us/veh':>13}")
        for r in result["fleet"]:
            print(f"{r['vehicles']:>8} {r['batched_us_per_vehicle']:>15.1f} "
                  f"{r['one_by_one_us_per_vehicle']:>18.1f} {r['saved_us_per_vehicle']:>13.1f}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
