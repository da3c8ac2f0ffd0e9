#!/usr/bin/env python3
"""How well `daif-mav identify` recovers the emulated autopilot's velocity loop: per vehicle and
link latency, the dead time error (ms) and the lag error (%), from a live excitation (<= 10 s),
from that flight's tlog, and from the tlog of an ordinary `daif` flight along the paper's line
(with its side gust). Prints a table and, with --json, the figures as JSON.

    python tools/check_identify.py                 # the default vehicles x latencies
    python tools/check_identify.py --speedup 2 --json
    python tools/check_identify.py --airframes all   # the airframe presets (sim.airframes), when present:
                                                     # truth = each preset's dead time and dominant time constant
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from pathlib import Path

from daif_mav.companion import CompanionConfig
from daif_mav.companion.flightlog import read_tlog
from daif_mav.companion.identify import identify_sitl
from daif_mav.core.identify import fit_velocity_loop
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim import airframes
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sim.emulator.vehicle import VehicleParams
from daif_mav.sim.plants import Disturbance
from daif_mav.sitl import fly_sitl

VEHICLES = {
    "px4": ("px4", VehicleParams.px4()),
    "ardupilot": ("ardupilot", VehicleParams.ardupilot()),
    "slow": ("px4", VehicleParams(dead_time_s=0.15, vel_lag_s=0.6, max_accel_m_s2=8.0)),
    "fast": ("px4", VehicleParams(dead_time_s=0.02, vel_lag_s=0.12, max_accel_m_s2=12.0)),
}


def _fit(data):
    fit = fit_velocity_loop(data.t_s, data.v_cmd, data.v_meas, t_cmd_s=data.t_cmd_s,
                            t_cmd_uncertainty_s=data.t_cmd_uncertainty_s)
    return fit


def _row(fit, truth, span_s):
    dead, lag = truth
    return {"ok": fit.ok, "refused": fit.refused, "model": fit.model, "span_s": round(span_s, 2),
            "dead_time_s": round(fit.dead_time_s, 4), "lag_s": round(fit.lag_s, 4),
            "dead_time_error_ms": round(1000 * (fit.dead_time_s - dead), 1),
            "lag_error_pct": round(100 * (fit.lag_s / lag - 1), 1),
            "dead_time_ci_ms": round(1000 * fit.dead_time_ci_s, 1), "r2": round(fit.r2, 4)}


def _airframe(name):
    return airframes.airframe(name)


async def one(name, latency_s, speedup, tmp: Path, preset: bool = False) -> dict:
    link = LinkParams(latency_up_s=latency_s, latency_down_s=latency_s)
    if preset:
        af = _airframe(name)
        autopilot, spec, truth = af.autopilot, {"airframe": name}, (af.dead_time_s, af.dominant_time_constant_s())
    else:
        autopilot, vehicle = VEHICLES[name]
        spec, truth = {"vehicle": vehicle}, (vehicle.dead_time_s, vehicle.vel_lag_s)

    def emu(**kw):
        return EmulatorConfig(autopilot=autopilot, speedup=speedup, seed=1, link=link,
                              sensor_noise=(0.02, 0.02), arm_delay_s=1.0, **spec, **kw)

    out = {"vehicle": name, "autopilot": autopilot, "true_dead_time_s": truth[0],
           "true_lag_s": truth[1], "latency_s": latency_s}
    tlog = tmp / f"{name}-{latency_s}-live.tlog"
    cfg = CompanionConfig(arm=True, quiet=True, tlog=str(tlog)).validate()
    flight, data = await identify_sitl(cfg, emu())
    fit = _fit(data)
    out["live"] = _row(fit, truth, data.t_s[-1] - data.t_s[0])
    out["live"]["link_one_way_s"] = round(data.link_one_way_s, 4)
    d = read_tlog(str(tlog))
    out["live_tlog"] = _row(_fit(d), truth, d.t_s[-1] - d.t_s[0])
    tlog = tmp / f"{name}-{latency_s}-flight.tlog"
    cfg = CompanionConfig(controller="daif", arm=True, duration=30.0, quiet=True, tlog=str(tlog)).validate()
    await fly_sitl(cfg, emu(disturbances=[Disturbance(25.0, 27.0, (-1.0, 1.0, 0.0))]))  # a side gust
    d = read_tlog(str(tlog))
    fit = _fit(d)
    out["flight_tlog"] = _row(fit, truth, d.t_s[-1] - d.t_s[0])
    out["flight_tlog"]["excluded_s"] = round(fit.excluded_s, 1)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicles", default=",".join(VEHICLES), help=f"comma-separated from {', '.join(VEHICLES)}")
    p.add_argument("--airframes", default=None,
                   help="comma-separated airframe presets (or 'all') instead of --vehicles")
    p.add_argument("--latencies", default="0.05,0.15,0.3", help="link latency each way, s (comma-separated)")
    p.add_argument("--speedup", type=float, default=4.0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.airframes:
            names = args.airframes.split(",")
            if names == ["all"]:
                names = list(airframes.AIRFRAMES)
        else:
            names = args.vehicles.split(",")
        for name in names:
            for lat in (float(x) for x in args.latencies.split(",")):
                rows.append(asyncio.run(one(name, lat, args.speedup, Path(tmp), preset=bool(args.airframes))))
    head = f"{'vehicle':<10}{'latency':>8}  " + "".join(f"{k:>24}" for k in ("live (<=10 s)", "live tlog", "flight tlog"))
    print(head)
    print(f"{'':<10}{'s':>8}  " + "".join(f"{'dead ms / lag %':>24}" for _ in range(3)))
    for r in rows:
        cells = []
        for k in ("live", "live_tlog", "flight_tlog"):
            c = r[k]
            cells.append(f"{c['dead_time_error_ms']:+7.1f} / {c['lag_error_pct']:+5.1f}" + ("" if c["ok"] else " REF"))
        print(f"{r['vehicle']:<10}{r['latency_s']:>8g}  " + "".join(f"{c:>24}" for c in cells))
    if args.json:
        print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
