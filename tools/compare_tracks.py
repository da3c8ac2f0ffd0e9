#!/usr/bin/env python3
"""Two flights of one plan, the same track? Each flight's offset from the plan's path against
the distance along it (its LOCAL_POSITION_NED, read from the companion's tlog), compared:

    python tools/compare_tracks.py PLAN first.tlog second.tlog

prints JSON: the RMS difference (m) and how much of the path the second flight covers. The
local origin is the autopilot's GPS_GLOBAL_ORIGIN (else HOME_POSITION) from the first tlog.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from daif_mav.core.mission import load_mission, mission_path
from daif_mav.core.mission_progress import track_difference_m


def read(tlog: str):
    log = mavutil.mavlink_connection(tlog)
    track, origin, home = [], None, None
    while (m := log.recv_match()) is not None:
        t = m.get_type()
        if m.get_srcSystem() != 1:
            continue
        if t == "LOCAL_POSITION_NED":
            track.append((m.x, m.y, m.z))
        elif t == "GPS_GLOBAL_ORIGIN":
            origin = (m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)
        elif t == "HOME_POSITION":
            home = (m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)
    return np.array(track), origin or home


def main() -> int:
    if len(sys.argv) != 4:
        print("usage: python tools/compare_tracks.py PLAN first.tlog second.tlog", file=sys.stderr)
        return 2
    plan, a, b = sys.argv[1:4]
    track_a, origin = read(a)
    track_b, _ = read(b)
    mission = load_mission(plan, Path(plan).read_text())
    path = mission_path(mission.to_local(origin), accel_m_s2=1.0)
    rms, covered = track_difference_m(path, track_a, track_b)
    print(json.dumps({"rms_difference_m": rms, "covered": covered, "origin": origin}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
