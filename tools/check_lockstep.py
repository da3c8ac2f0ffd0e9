"""Issue 21's done-when checks for `daif-mav demo --lockstep`, with their figures.

Runs the lockstep demo twice (the second with ``--busy N`` busy-loop processes beside it) and
compares ``flight.tlog`` byte for byte and ``summary.json`` without its host figures (keys with
``latency``, ``cpu`` or ``host``); prints each run's flight wall time, CPU and simulated seconds per
wall second. ``--realtime`` also flies the real-time demo and compares the RMS cross-track.
``--vehicles N`` does the same for a fleet. Prints one JSON document.

    python tools/check_lockstep.py [--busy 3] [--realtime] [--vehicles 10 --duration 10]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

HOST_WORDS = ("latency", "cpu", "host")


def without_host(doc):
    if isinstance(doc, dict):
        return {k: without_host(v) for k, v in doc.items() if not any(w in k for w in HOST_WORDS)}
    if isinstance(doc, list):
        return [without_host(v) for v in doc]
    return doc


def demo(out: str, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "daif_mav", "demo", "--out", out, "--quiet", *extra]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr[-2000:]}")
    doc = json.loads(open(os.path.join(out, "summary.json")).read())
    with open(os.path.join(out, "flight.tlog"), "rb") as fh:
        digest = hashlib.sha256(fh.read()).hexdigest()
    return {"command": " ".join(["daif-mav", *cmd[3:]]), "command_wall_s": wall, "doc": doc, "tlog_sha256": digest}


def figures(run: dict) -> dict:
    doc = run["doc"]
    d = doc["fleet"] if "fleet" in doc else doc["runs"][0]
    keys = ("rms_cross_track_m", "duration_s", "host_flight_wall_s", "host_flight_cpu_s", "host_wall_s",
            "host_sim_s_per_wall_s", "companion_cpu_s", "wall_s")
    return {"command": run["command"], "command_wall_s": round(run["command_wall_s"], 2),
            "tlog_sha256": run["tlog_sha256"][:16], **{k: d[k] for k in keys if k in d}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--busy", type=int, default=3, help="busy-loop processes beside the second run (default 3)")
    ap.add_argument("--realtime", action="store_true", help="also fly the real-time demo (30 s of wall time)")
    ap.add_argument("--vehicles", type=int, default=1)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    extra = ["--duration", f"{args.duration:g}"] + (["--vehicles", str(args.vehicles)] if args.vehicles > 1 else [])
    tmp = tempfile.mkdtemp(prefix="check-lockstep-")
    out = {"load_before": os.getloadavg()}
    a = demo(os.path.join(tmp, "a"), ["--lockstep", *extra])
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        out["load_busy"] = os.getloadavg()
        b = demo(os.path.join(tmp, "b"), ["--lockstep", *extra])
    finally:
        for p in busy:
            p.kill()
            p.wait()
    out["quiet_run"], out["busy_run"] = figures(a), figures(b)
    out["busy_loops"] = args.busy
    out["tlog_identical"] = a["tlog_sha256"] == b["tlog_sha256"]
    out["summary_identical_host_figures_aside"] = without_host(a["doc"]) == without_host(b["doc"])
    if args.realtime:
        rt = demo(os.path.join(tmp, "rt"), extra)
        out["realtime_run"] = figures(rt)
        ls_rms, rt_rms = out["quiet_run"]["rms_cross_track_m"], out["realtime_run"]["rms_cross_track_m"]
        out["rms_lockstep_over_realtime"] = ls_rms / rt_rms
    print(json.dumps(out, indent=2))
    return 0 if out["tlog_identical"] and out["summary_identical_host_figures_aside"] else 1


if __name__ == "__main__":
    sys.exit(main())
