#!/usr/bin/env python3
"""Real flights through a wind step replayed into an airframe preset (tools/flight_replay.py):
each flight's RMS cross-track residual over the 3 s after the step, and with ``--fit`` the
preset's body numbers (those no parameter gives) fitted to them by least squares.

    python tools/replay_residuals.py arducopter /work/flights/g150b/*/flight.tlog --wind 6,90
    python tools/replay_residuals.py arducopter FLIGHTS... --wind 6,90 --fit dead_time_s,drag_lin_1_s,attitude_lag_s
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from daif_mav.calibration.replay import read_flight, replay  # noqa: E402

from daif_mav.sim.airframes import AIRFRAMES, Body  # noqa: E402


def residuals(af, flights: dict, wind_m_s: float, wind_from_deg: float) -> dict[str, np.ndarray]:
    """Real minus replayed cross-track deviation (m) of each flight, every 5th substep."""
    out = {}
    for name, f in flights.items():
        _, real, sim = replay(f, af, wind_m_s, wind_from_deg)
        out[name] = (real - sim)[::5]
    return out


def fit_body(af, flights: dict, names: list[str], wind_m_s: float, wind_from_deg: float):
    """The preset with its body's ``names`` fitted (bounded at >= 0) to the flights' residuals."""
    def trial(x):
        return replace(af, body=replace(af.body, **dict(zip(names, map(float, x)))))

    x0 = [getattr(af.body, n) for n in names]
    r = least_squares(lambda x: np.concatenate(list(residuals(trial(x), flights, wind_m_s, wind_from_deg).values())),
                      x0, bounds=(0.0, np.inf), diff_step=0.03, max_nfev=40)
    return trial(r.x)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("preset")
    p.add_argument("tlogs", nargs="+")
    p.add_argument("--latency", type=float, default=0.15, help="the flights' link latency each way, s (default 0.15)")
    p.add_argument("--wind", default="6,90", help="their wind step: SPEED,FROM_DEG (default 6,90)")
    p.add_argument("--fit", default=None, help=f"comma-separated body fields to fit, of {', '.join(Body.__dataclass_fields__)}")
    args = p.parse_args(argv)
    try:
        af = AIRFRAMES[args.preset] if args.preset in AIRFRAMES else None
        if af is None:
            raise ValueError(f"unknown preset {args.preset!r}; choose from {', '.join(AIRFRAMES)}")
        speed, from_deg = (float(x) for x in args.wind.split(","))
        names = [] if args.fit is None else args.fit.split(",")
        bad = [n for n in names if n not in Body.__dataclass_fields__]
        if bad:
            raise ValueError(f"not a body field: {', '.join(bad)}")
        flights = {t: read_flight(t, args.latency) for t in args.tlogs}
    except (OSError, ValueError) as exc:
        print(f"replay_residuals: {exc}", file=sys.stderr)
        return 2
    if names:
        af = fit_body(af, flights, names, speed, from_deg)
        print(json.dumps({n: round(getattr(af.body, n), 4) for n in names}))
    res = residuals(af, flights, speed, from_deg)
    rms = lambda r: float(np.sqrt(np.mean(r ** 2)))  # noqa: E731
    for name, r in res.items():
        print(f"{rms(r):.4f} m  {name}")
    print(json.dumps({"preset": args.preset, "rms_m": rms(np.concatenate(list(res.values()))),
                      "per_flight_m": {n: round(rms(r), 4) for n, r in res.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
