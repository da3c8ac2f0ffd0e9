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

On a real autopilot (``--tlog``) the floor is taken from a measured flight instead of a preset,
and it counts what the autopilot does to every command: ArduCopter (GUIDED) passes a velocity or
acceleration setpoint through a jerk-limited shaper (PSC_JERK_XY, 5 m/s^3 by default) before its
own position and velocity loops see it, so by t - t_c after the first correction arrives no
command sequence can have moved the shaper's output by more than J (t - t_c)^3 / 6. The flight
must hold its setpoint against the wind (the companion's feed-forward alone: ``--controller ppd``
with ``--k2 0``), which measures the autopilot's own response e(t); any controller's peak is then
at least max_t (|e(t)| - J (t - t_c)^3 / 6), under generous assumptions: the gust seen in the
first sample that shows it, no computing time, no dead time on board, and the autopilot's loops
following the shaped target exactly (superposition on a linear loop).

    python -m daif_mav.real_sitl --autopilot ardupilot --controller ppd --wind 6,135,8 --out held -- --k2 0
    python tools/gust_floor.py --tlog held/flight.tlog --latency 0.15 --jerk 5
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from daif_mav.calibration.replay import cross_deviation, read_flight, wind_onset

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


def shaper_reach(t: np.ndarray, t_first: float, jerk_m_s3: float) -> np.ndarray:
    """The most any command sequence can move a jerk-limited shaper's output by t, when the
    first command reaches it at ``t_first``: J (t - t_first)^3 / 6."""
    return jerk_m_s3 * np.maximum(t - t_first, 0.0) ** 3 / 6.0


def floors(wind_m_s: float, delays_s: list[float]) -> list[dict]:
    """Per preset and delay: ``floor_m``, the deviation when the first correction can act, and
    ``shaped_floor_m``, the same bound counting how fast the preset can answer (J, its setpoint
    shaper's jerk limit or, without a shaper (PX4) or if lower, its tilt rate's:
    :meth:`Airframe.correction_jerk_m_s3`; max_t deviation(t) - J (t - t_first)^3 / 6, as
    :func:`shaped_floor` for a real flight)."""
    rows = []
    for name, af in AIRFRAMES.items():
        worst = max(delays_s)
        dev = held_setpoint_deviation(name, wind_m_s, 2 * worst + af.dead_time_s + 4.0)
        t = np.arange(len(dev)) * H_MAX_S
        jerk = af.correction_jerk_m_s3()
        for d in delays_s:
            t_first = 2 * d + af.dead_time_s
            reach = shaper_reach(t, t_first, jerk)
            rows.append({"airframe": name, "delay_each_way_s": d, "first_correction_s": t_first,
                         "floor_m": float(dev[int(round(t_first / H_MAX_S))]),
                         "shaped_floor_m": float(np.max(dev - reach))})
    return rows


def held_response(tlog: str, latency_s: float = 0.15) -> dict:
    """The cross-track deviation after a wind step in a flight that held its setpoint
    (:mod:`flight_replay`: the vehicle's samples on its clock, the onset where the velocity
    across the path first departs, the drift before it removed)."""
    flight = read_flight(tlog, latency_s)
    i_on, i_seen = wind_onset(flight)
    t = flight["t_s"]
    return {"t_s": t - t[i_on], "deviation_m": cross_deviation(flight, i_on), "seen_s": float(t[i_seen] - t[i_on])}


def shaped_floor(held: dict, latency_s: float, jerk_m_s3: float, dead_time_s: float = 0.0) -> dict:
    """max_t (|e(t)| - J (t - t_c)^3 / 6): the peak no controller beats through a jerk-limited
    setpoint shaper, t_c = the first sample showing the gust + the round trip (+ the
    autopilot's own dead time, if given)."""
    t, e = held["t_s"], np.abs(held["deviation_m"])
    t_c = held["seen_s"] + 2.0 * latency_s + dead_time_s
    after = t >= 0.0
    bound = np.where(after, e - shaper_reach(t, t_c, jerk_m_s3), -np.inf)
    i = int(np.argmax(bound))
    return {"latency_each_way_s": latency_s, "jerk_m_s3": jerk_m_s3, "dead_time_s": dead_time_s,
            "first_correction_s": round(t_c, 3),
            "held_peak_m": round(float(e[after].max()), 4), "floor_m": round(float(bound[i]), 4),
            "floor_at_s": round(float(t[i]), 3)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--wind", type=float, default=6.0, help="wind step, m/s (default 6)")
    p.add_argument("--delays", default="0.1,0.3,0.5", help="link delays each way, s (default 0.1,0.3,0.5)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    p.add_argument("--tlog", default=None, help="a real flight that held its setpoint through a wind step: "
                   "the floor through the autopilot's setpoint shaper (see above)")
    p.add_argument("--latency", type=float, default=0.15, help="with --tlog: link delay each way, s (default 0.15)")
    p.add_argument("--jerk", type=float, default=5.0,
                   help="with --tlog: the shaper's jerk limit, m/s^3 (ArduCopter PSC_JERK_XY, default 5)")
    p.add_argument("--dead-time", type=float, default=0.0,
                   help="with --tlog: the autopilot's dead time from a setpoint's arrival to its first effect, s "
                        "(default 0: the floor gives it none)")
    args = p.parse_args(argv)
    if args.tlog is not None:
        if not (0 <= args.latency < 5 and args.jerk > 0 and 0 <= args.dead_time < 5):
            print("gust_floor: --latency and --dead-time must be in [0, 5) s and --jerk > 0", file=sys.stderr)
            return 2
        try:
            row = shaped_floor(held_response(args.tlog, args.latency), args.latency, args.jerk, args.dead_time)
        except (OSError, ValueError) as exc:
            print(f"gust_floor: {exc}", file=sys.stderr)
            return 2
        if not args.json:
            print(f"held setpoint: peak {row['held_peak_m']:.3f} m; first correction acts {row['first_correction_s']:.3f} s "
                  f"after the step; floor {row['floor_m']:.3f} m (at {row['floor_at_s']:.2f} s)")
        print(json.dumps(row))
        return 0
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
    print("| airframe | delay each way (s) | first correction acts (s) | floor: deviation by then (m) | through the shaper (m) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['airframe']} | {r['delay_each_way_s']:g} | {r['first_correction_s']:.3f} | {r['floor_m']:.3f} "
              f"| {r['shaped_floor_m']:.3f} |")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
