#!/usr/bin/env python3
"""The gust peak no controller can beat: how far a side wind step pushes each airframe preset
before any correction computed from telemetry can act on it.

A wind step at t0 is first seen in the telemetry sample taken at t0 (best case); that sample
reaches the companion after the downlink delay, its setpoint reaches the autopilot after the
uplink delay, and acts after the preset's own dead time. Until then the aircraft flies on its
old setpoint, whatever the controller: the deviation it reaches by t0 + round trip + dead time
is a strict lower bound on every controller's gust peak (the correction still has to build up
through the velocity loop after that, so real peaks are higher). With the setpoint held, the
autopilot's own loop (its integral) is all that fights the wind.

    python tools/gust_floor.py                       # 6 m/s from the side, 0.1/0.3/0.5 s each way
    python tools/gust_floor.py --wind 6 --delays 0.1,0.2 --json
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from daif_mav.sim.airframes import AIRFRAMES, H_MAX_S, AirframePlant
from daif_mav.sim.wind import Wind, WindStep, wind_from


def held_setpoint_deviation(name: str, wind_m_s: float, horizon_s: float, t0_s: float = 1.0) -> np.ndarray:
    """Cross-wind deviation (m) of preset ``name`` hovering on a held zero-velocity setpoint,
    sampled every substep from the wind step at ``t0_s`` over ``horizon_s``."""
    af = AIRFRAMES[name]
    wind = Wind(steps=(WindStep(t0_s, wind_from(wind_m_s, 90.0)),))   # from the east: pushes west
    plant = AirframePlant(af, n_axes=2, wind=wind)
    plant.command(np.zeros(2), 0.0)
    n0, n = int(round(t0_s / H_MAX_S)), int(round(horizon_s / H_MAX_S))
    for _ in range(n0):
        plant.step(H_MAX_S)
    e0 = float(plant.position[1])
    out = np.zeros(n + 1)
    for i in range(n):
        plant.step(H_MAX_S)
        out[i + 1] = abs(float(plant.position[1]) - e0)
    return out


def floors(wind_m_s: float, delays_s: list[float]) -> list[dict]:
    rows = []
    for name, af in AIRFRAMES.items():
        worst = max(delays_s)
        dev = held_setpoint_deviation(name, wind_m_s, 2 * worst + af.dead_time_s + 0.1)
        for d in delays_s:
            t_first = 2 * d + af.dead_time_s
            rows.append({"airframe": name, "delay_each_way_s": d, "first_correction_s": t_first,
                         "floor_m": float(dev[int(round(t_first / H_MAX_S))])})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--wind", type=float, default=6.0, help="wind step, m/s (default 6)")
    p.add_argument("--delays", default="0.1,0.3,0.5", help="link delays each way, s (default 0.1,0.3,0.5)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    args = p.parse_args(argv)
    try:
        delays = [float(x) for x in args.delays.split(",")]
        if not delays or any(not 0 <= d < 5 for d in delays):
            raise ValueError
    except ValueError:
        print(f"gust_floor: --delays must be seconds in [0, 5), comma-separated, got {args.delays!r}", file=sys.stderr)
        return 2
    rows = floors(args.wind, delays)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print("| airframe | delay each way (s) | first correction acts (s) | floor: deviation by then (m) |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['airframe']} | {r['delay_each_way_s']:g} | {r['first_correction_s']:.3f} | {r['floor_m']:.3f} |")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
