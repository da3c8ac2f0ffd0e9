#!/usr/bin/env python3
"""Gust flights on a real SITL, every controller back to back, and their figures side by side.

Each flight is ``tools/real_sitl.py`` (cold boot, the companion through ``daif-mav proxy``) with
a wind step across the paper's 45 deg line that comes and goes; the autopilot's own held setpoint
(``ppd --k2 0``: the path's velocity only) is flown among them for the floor. Per flight, from
its tlog: the gust peak (the cross-track deviation from the wind's onset, the drift before it
removed: ``tools/gust_floor.py``'s definition), the calm RMS cross-track (the residual to the
line fitted to the positions before the gust, from 5 s of tracking on) and, from the metrics,
the RMS along-track of the whole flight. Medians over ``--repeats``; JSON at the end. The floor
is given twice: with no dead time on board (the most generous bound) and with the autopilot's own
dead time (its model's, the arducopter preset's fitted 0.093 s: the bound the emulator's preset
floors use).

    python tools/gust_flights.py --autopilot ardupilot --latency 0.15 --repeats 3
    python tools/gust_flights.py --autopilot ardupilot --controllers daif+,ppd --wind 6,90,12,5
    python tools/gust_flights.py --autopilot ardupilot --turbulence 2 --wind 4,90,0 --duration 60

Needs DAIF_ARDUCOPTER / DAIF_PX4 (see tools/real_sitl.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from flight_replay import cross_deviation, read_flight, wind_onset  # noqa: E402
from gust_floor import shaped_floor  # noqa: E402

from daif_mav.core.autopilot import autopilot_params  # noqa: E402

HELD = "held"   # the autopilot's own response: the path's velocity, no correction
CALM_S = 6.0    # the calm window: the seconds before the gust (after --settle's 5 s of tracking)


def fly(autopilot: str, controller: str, latency: float, wind: str | None, turbulence: float | None,
        duration: float, out: Path, extra: list[str]) -> dict:
    ctrl, more = (("ppd", ["--k2", "0"]) if controller == HELD else (controller, []))
    argv = [sys.executable, str(HERE / "real_sitl.py"), "--autopilot", autopilot, "--controller", ctrl,
            "--latency", str(latency), "--duration", str(duration), "--out", str(out)]
    if wind:
        argv += ["--wind", wind]
    if turbulence is not None:
        argv += ["--turbulence", str(turbulence)]
    argv += ["--", *more, *extra]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=duration + 600)
    result_file = out / "result.json"
    if not result_file.is_file():
        raise RuntimeError(f"{controller}: real_sitl.py wrote no result ({proc.stderr[-400:]})")
    return json.loads(result_file.read_text())


def calm_rms(flight: dict, t0: float, t1: float, speed_m_s: float = 1.0) -> tuple[float | None, float | None]:
    """(cross, along): the RMS residual of the positions in [t0, t1) across the line fitted to
    them, and along it from the path's uniform motion at ``speed_m_s`` (the target's; its start
    is not in the tlog, so a constant lag behind it is left out here: it is in the metrics'
    whole-flight RMS along-track)."""
    t, pos = flight["t_s"], flight["position"]
    keep = (t >= t0) & (t < t1)
    if keep.sum() < 20:
        return None, None
    p = pos[keep] - pos[keep].mean(axis=0)
    _, _, vt = np.linalg.svd(p, full_matrices=False)
    along = p @ vt[0]
    along = along * np.sign(np.polyfit(t[keep], along, 1)[0])   # increasing along the path
    resid = along - speed_m_s * (t[keep] - t[keep].mean())
    resid = resid - resid.mean()
    return float(np.sqrt(np.mean((p @ vt[1]) ** 2))), float(np.sqrt(np.mean(resid ** 2)))


def figures(result: dict, latency: float, gust: bool) -> dict:
    tlog = Path(result["out"]) / "flight.tlog"
    m = result.get("metrics") or {}
    row = {"exit_status": result.get("exit_status"), "rms_cross_track_m": m.get("rms_cross_track_m"),
           "rms_along_track_m": m.get("rms_along_track_m"), "out": result["out"]}
    try:
        flight = read_flight(str(tlog), latency)
    except ValueError as exc:   # `onboard` streams positions, not velocities: the metrics only
        row["note"] = str(exc)
        return row
    if gust:
        try:
            i_on, i_seen = wind_onset(flight)
        except ValueError as exc:   # the controller never held still before the gust (it oscillates)
            row["note"] = str(exc)
            row["gust_peak_m"] = m.get("max_cross_track_m")   # the flight's largest cross-track, then
            return row
        dev = cross_deviation(flight, i_on)
        t = flight["t_s"] - flight["t_s"][i_on]
        row["gust_peak_m"] = float(np.abs(dev[(t >= 0) & (t <= 8.0)]).max())
        t_on = flight["t_s"][i_on]
        row["calm_rms_cross_m"], row["calm_rms_along_m"] = calm_rms(flight, t_on - CALM_S - 0.2, t_on - 0.2)
        row["_held"] = {"t_s": t, "deviation_m": dev, "seen_s": float(t[i_seen])}
    else:   # the last CALM_S of the flight... of tracking: its setpoints' span
        t_end = float(flight["t_cmd_s"][-1])
        row["calm_rms_cross_m"], row["calm_rms_along_m"] = calm_rms(flight, t_end - 20.0, t_end)
    return row


def median(rows: list[dict], key: str):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(vals) if vals else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    p.add_argument("--controllers", default="ppd,smith,daif,daif+,onboard",
                   help=f"comma-separated; '{HELD}' (the floor's flight) is always flown too")
    p.add_argument("--latency", type=float, default=0.15, help="proxy delay each way, s (default 0.15)")
    p.add_argument("--wind", default="6,90,12,5", help="SPEED,FROM_DEG,AT_S[,FOR_S] (default 6,90,12,5; '' for calm)")
    p.add_argument("--turbulence", type=float, default=None, help="ArduCopter SIM_WIND_TURB, m/s")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--jerk", type=float, default=5.0, help="the shaper's jerk limit for the floor (PSC_JERK_XY)")
    p.add_argument("--dead-time", type=float, default=None,
                   help="the autopilot's own dead time for the second floor, s (default: its model's, "
                        "daif_mav.core.autopilot.autopilot_params(AUTOPILOT).dead_time_s)")
    p.add_argument("--out", default=None)
    p.add_argument("companion_args", nargs="*", help="more companion options for every controller (after --)")
    args = p.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="gust-flights-"))
    gust = bool(args.wind) and args.turbulence is None
    names = [c for c in args.controllers.split(",") if c]
    if gust and HELD not in names:
        names.append(HELD)
    rows: dict[str, list] = {c: [] for c in names}
    for rep in range(args.repeats):   # back to back: every controller once per round
        for c in names:
            res = fly(args.autopilot, c, args.latency, args.wind or None, args.turbulence, args.duration,
                      out / f"{c}-{rep}", args.companion_args)
            row = figures(res, args.latency, gust)
            rows[c].append(row)
            print(json.dumps({"controller": c, "round": rep, **{k: v for k, v in row.items() if k != "_held"}}),
                  flush=True)
    table = {}
    for c, rs in rows.items():
        table[c] = {k: median(rs, k) for k in ("gust_peak_m", "calm_rms_cross_m", "calm_rms_along_m",
                                                "rms_cross_track_m", "rms_along_track_m")}
        table[c]["flights"] = len(rs)
    if gust and rows[HELD]:
        floors = [shaped_floor(r["_held"], args.latency, args.jerk)["floor_m"] for r in rows[HELD] if "_held" in r]
        table["floor_m"] = statistics.median(floors)
        dead = autopilot_params(args.autopilot).dead_time_s if args.dead_time is None else args.dead_time
        table["floor_dead_time_s"] = dead
        table["floor_with_dead_time_m"] = statistics.median(
            shaped_floor(r["_held"], args.latency, args.jerk, dead)["floor_m"] for r in rows[HELD] if "_held" in r)
    print("| controller | gust peak (m) | calm RMS cross (m) | calm RMS along (m) | RMS cross (m) | RMS along (m) |")
    print("|---|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    for c in names:
        r = table[c]
        print(f"| {c} | {fmt(r['gust_peak_m'])} | {fmt(r['calm_rms_cross_m'])} | {fmt(r['calm_rms_along_m'])} "
              f"| {fmt(r['rms_cross_track_m'])} | {fmt(r['rms_along_track_m'])} |")
    if "floor_m" in table:
        print(f"floor through the shaper: {table['floor_m']:.4f} m with no dead time on board, "
              f"{table['floor_with_dead_time_m']:.4f} m with the autopilot's {table['floor_dead_time_s']:.3f} s")
        for c in names:
            if c != HELD and table[c]["gust_peak_m"] is not None:
                print(f"  {c}: {table[c]['gust_peak_m'] / table['floor_m']:.2f} x the first, "
                      f"{table[c]['gust_peak_m'] / table['floor_with_dead_time_m']:.2f} x the second")
    print(json.dumps({"autopilot": args.autopilot, "latency_s": args.latency, "wind": args.wind,
                      "turbulence": args.turbulence, "repeats": args.repeats, "table": table}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
