#!/usr/bin/env python3
"""How far past its plan's fence did a flight go? The autopilot's own position
(LOCAL_POSITION_NED in the companion's tlog) against the plan's fence in the local frame of the
autopilot's GPS_GLOBAL_ORIGIN (else HOME_POSITION):

    python tools/fence_breach.py PLAN flight.tlog      # prints JSON: max breach (m), samples
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from compare_tracks import read

from daif_mav.core.mission import load_mission


def main() -> int:
    plan, tlog = sys.argv[1:3]
    track, origin = read(tlog)
    fence = load_mission(plan, Path(plan).read_text()).to_local(origin).fence
    breach = [fence.breach_m(p[:2]) for p in track]
    print(json.dumps({"max_breach_m": max(breach), "samples": len(breach), "origin": origin}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
