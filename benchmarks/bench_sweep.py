"""Benchmark of `daif-mav sweep`'s engine: runs/s of the 30 s paper scenario, serial vs parallel.

    python benchmarks/bench_sweep.py                 # 1000 runs: daif, daif+ x 5 delays x 100 seeds
    python benchmarks/bench_sweep.py --runs 200 --json

The issue's target: 1,000 runs in <= 60 s on this 2-core machine (the parallel figure).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from daif_mav.sim.sweep import SweepSpec, run_sweep


def spec_for(runs: int, controllers: tuple[str, ...], duration_s: float) -> SweepSpec:
    delays = (0.1, 0.2, 0.3, 0.4, 0.5)
    per = max(1, round(runs / (len(controllers) * len(delays))))
    return SweepSpec(controllers=controllers, delays_s=delays, seeds=tuple(range(per)),
                     duration_s=duration_s)


def timed(spec: SweepSpec, workers: int) -> tuple[float, list[dict]]:
    t0 = time.perf_counter()
    rows = run_sweep(spec, workers=workers)
    return time.perf_counter() - t0, rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1000, help="runs in the parallel measurement")
    ap.add_argument("--serial-runs", type=int, help="runs in the serial one (default: --runs)")
    ap.add_argument("--controllers", default="daif,daif+")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    args = ap.parse_args(argv)
    ctrls = tuple(c for c in args.controllers.split(",") if c)
    par_spec = spec_for(args.runs, ctrls, args.duration)
    ser_spec = spec_for(args.serial_runs or args.runs, ctrls, args.duration)
    t_ser, rows_ser = timed(ser_spec, 1)
    t_par, rows_par = timed(par_spec, args.workers)
    same = None
    if ser_spec == par_spec:
        same = rows_ser == rows_par
    out = {
        "scenario": f"paper, {args.duration:g} s at dt 1 ms, controllers {','.join(ctrls)}",
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "serial": {"runs": ser_spec.n_runs, "wall_s": round(t_ser, 3), "runs_per_s": round(ser_spec.n_runs / t_ser, 2)},
        "parallel": {"runs": par_spec.n_runs, "workers": args.workers, "wall_s": round(t_par, 3),
                     "runs_per_s": round(par_spec.n_runs / t_par, 2)},
        "identical_results": same,
        "target": "1000 runs <= 60 s",
        "meets_target": par_spec.n_runs / t_par >= 1000 / 60.0,
    }
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"serial:   {out['serial']['runs']} runs in {t_ser:.1f} s = {out['serial']['runs_per_s']} runs/s")
        print(f"parallel: {out['parallel']['runs']} runs in {t_par:.1f} s on {args.workers} workers "
              f"= {out['parallel']['runs_per_s']} runs/s")
        print(f"identical results: {same}; 1000 runs <= 60 s: {out['meets_target']} "
              f"(load avg {out['load_avg_1min']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
