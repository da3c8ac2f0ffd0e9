#!/usr/bin/env python3
"""D-AIF's PI law on psi(t + tau) (the default: the error predicted at the instant the command
takes effect) against eq. 12's paper-literal Phi(t) = e^{-A tau} psi(t + tau)
(``ControllerConfig(phi_literal=True)``), side by side in the paper's experiment (seed 0, the
paper's gains and disturbance) at each delay.

    python tools/phi_vs_psi.py                  # table
    python tools/phi_vs_psi.py --json           # JSON only
    python tools/phi_vs_psi.py --duration 12    # shorter runs
"""

from __future__ import annotations

import argparse
import json

from daif_mav.core import ControllerConfig
from daif_mav.sim.closed_loop import Scenario, simulate_batch

DELAYS = (0.1, 0.2, 0.3, 0.4, 0.5)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print JSON only")
    ap.add_argument("--duration", type=float, default=30.0, help="run length in s (default 30, the paper's)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    for literal in (False, True):
        cfg = ControllerConfig(phi_literal=literal)
        scs = [Scenario(controller="daif", config=cfg, delay_s=d, duration_s=args.duration, seed=args.seed)
               for d in DELAYS]
        for d, m in zip(DELAYS, simulate_batch(scs)):
            rows.append({"error": "Phi (paper-literal)" if literal else "psi (default)", "delay_s": d,
                         "rms_cross_track_m": m["rms_cross_track_m"], "max_cross_track_m": m["max_cross_track_m"],
                         "disturbance_peak_m": m["disturbance_peak_m"], "diverged": m["diverged"]})
    if not args.json:
        print(f"{'error':22s} {'delay':>6s} {'RMS D':>8s} {'peak D':>8s} {'dist peak':>9s}")
        for r in rows:
            f = lambda v: "  -" if v is None else f"{v:8.3f}"
            print(f"{r['error']:22s} {r['delay_s']:6.2f} {f(r['rms_cross_track_m'])} {f(r['max_cross_track_m'])} "
                  f"{f(r['disturbance_peak_m'])}{'  diverged' if r['diverged'] else ''}")
    print(json.dumps({"duration_s": args.duration, "seed": args.seed, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
