#!/usr/bin/env python3
"""Issue 20's offline check: every airframe preset x link delay, each controller's gust peak
(the sweeps' 6 m/s step from the side) and calm RMS cross-track, against the cell's shaped
floor (tools/gust_floor.py), with daif+'s targets: never diverges, peak <= 1.2 x the floor and
below ppd's, calm RMS no worse than daif's.

    python tools/preset_table.py                                  # every preset, 0.1/0.3/0.5 s each way
    python tools/preset_table.py --presets heavy-lift --delays 0.3 --seeds 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from gust_floor import floors  # noqa: E402 - a sibling tool (this script's folder is on sys.path)

from daif_mav.sim.airframes import AIRFRAMES  # noqa: E402
from daif_mav.sim.closed_loop import airframe_scenario, simulate_batch  # noqa: E402
from daif_mav.sim.sweep import WIND_CASES  # noqa: E402

CONTROLLERS = ("daif+", "daif", "ppd", "smith")
PEAK_OVER_FLOOR = 1.2


def cell(controller: str, preset: str, each_way_s: float, seeds) -> dict:
    """Median gust peak and calm RMS cross-track over ``seeds`` (one batch: both winds, every seed)."""
    scs = [airframe_scenario(controller, preset, 2 * each_way_s, wind=WIND_CASES[w], seed=s)
           for w in ("step", "calm") for s in seeds]
    ms = simulate_batch(scs)
    n = len(seeds)
    step, calm = ms[:n], ms[n:]
    bad = lambda m: m["diverged"] or m["disturbance_peak_m"] is None  # noqa: E731
    return {"peak_m": None if any(map(bad, step)) else statistics.median(m["disturbance_peak_m"] for m in step),
            "calm_rms_m": None if any(m["diverged"] for m in calm) else statistics.median(m["rms_cross_track_m"] for m in calm),
            "diverged": any(m["diverged"] for m in ms)}


def table(presets, delays, seeds, controllers=CONTROLLERS) -> list[dict]:
    """One row per preset x delay: each controller's cell, the floors, and daif+'s verdicts."""
    fl = {(r["airframe"], r["delay_each_way_s"]): r for r in floors(6.0, list(delays))}
    rows = []
    for p in presets:
        for d in delays:
            row = {"airframe": p, "delay_each_way_s": d, "shaped_floor_m": fl[(p, d)]["shaped_floor_m"],
                   "floor_m": fl[(p, d)]["floor_m"]}
            for c in controllers:
                row[c] = cell(c, p, d, seeds)
            plus = row.get("daif+")
            if plus is not None:
                ok = plus["peak_m"] is not None and not plus["diverged"]
                row["checks"] = {
                    "daif+ never diverges": not plus["diverged"],
                    f"daif+ peak <= {PEAK_OVER_FLOOR} x floor": ok and plus["peak_m"] <= PEAK_OVER_FLOOR * row["shaped_floor_m"],
                    "daif+ peak < ppd's": ok and "ppd" in row and row["ppd"]["peak_m"] is not None
                    and plus["peak_m"] < row["ppd"]["peak_m"],
                    "daif+ calm <= daif's": ok and "daif" in row and row["daif"]["calm_rms_m"] is not None
                    and plus["calm_rms_m"] is not None and plus["calm_rms_m"] <= row["daif"]["calm_rms_m"],
                }
            rows.append(row)
    return rows


def markdown(rows, controllers=CONTROLLERS) -> str:
    fmt = lambda x, n=3: "div." if x is None else f"{x:.{n}f}"  # noqa: E731
    head = ["airframe", "delay each way (s)", "shaped floor (m)"] + [f"{c} peak / calm (m)" for c in controllers]
    lines = ["| " + " | ".join(head + ["daif+ peak / floor", "daif+ targets"]) + " |", "|" + "---|" * (len(head) + 2)]
    for r in rows:
        cells = [r["airframe"], f"{r['delay_each_way_s']:g}", fmt(r["shaped_floor_m"])]
        cells += [f"{fmt(r[c]['peak_m'])} / {fmt(r[c]['calm_rms_m'], 4)}" for c in controllers]
        plus = r.get("daif+")
        ratio = "-" if not plus or plus["peak_m"] is None else f"{plus['peak_m'] / r['shaped_floor_m']:.2f}"
        missed = [k for k, ok in r.get("checks", {}).items() if not ok]
        cells += [ratio, "all met" if not missed else "missed: " + "; ".join(missed)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", default=",".join(AIRFRAMES), help="comma-separated presets (default all)")
    p.add_argument("--delays", default="0.1,0.3,0.5", help="link delays each way, s (default 0.1,0.3,0.5)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell (default 3; medians)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    try:
        presets = args.presets.split(",")
        for name in presets:
            if name not in AIRFRAMES:
                raise ValueError(f"unknown preset {name!r}; choose from {', '.join(AIRFRAMES)}")
        delays = [float(x) for x in args.delays.split(",")]
        if args.seeds < 1 or any(not 0 <= d < 5 for d in delays):
            raise ValueError("--seeds must be >= 1 and --delays in [0, 5) s")
    except ValueError as exc:
        print(f"preset_table: {exc}", file=sys.stderr)
        return 2
    controllers = tuple(args.controllers.split(","))
    rows = table(presets, delays, range(args.seeds), controllers)
    print(markdown(rows, controllers))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
