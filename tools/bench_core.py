#!/usr/bin/env python3
"""Benchmark of the pure core: one controller step (2 axes, position + velocity state) with 5
and with 500 commands in flight, and the whole `daif-mav paper` run.

    python tools/bench_core.py            # table
    python tools/bench_core.py --json     # JSON on stdout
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
    args = ap.parse_args()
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
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"{'controller':<10} {'in flight':>9} {'buffered':>9} {'median us':>10} {'p99 us':>8}")
    for r in rows:
        print(f"{r['controller']:<10} {r['in_flight']:>9} {r['buffered']:>9} {r['median_us']:>10.1f} {r['p99_us']:>8.1f}")
    print(f"\nD-AIF step median, 500 vs 5 commands in flight: x{result['daif_ratio_500_vs_5']:.2f}")
    if "paper_run_s" in result:
        print(f"daif-mav paper (all controllers, all delays): {result['paper_run_s']:.1f} s wall")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
