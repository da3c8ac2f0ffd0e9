#!/usr/bin/env python3
"""Cost of the rerun dashboard sink on a 100 Hz control loop.

An asyncio task wakes at 100 Hz (standing in for telemetry arriving) and runs a D-AIF step (3 axes,
velocity setpoints, 0.3 s horizon). Three modes, alternated:

* ``off``: the controller step only;
* ``record``: + building the StepRecord (cross/along-track, SPE, free energy and its terms: what
  the companion computes for its metrics anyway), no sink;
* ``on``: + ``log_step`` into a live sink saving to an .rrd (optionally also serving the web viewer).

``on`` vs ``record`` is the sink's own cost (the enqueue and its worker thread); ``on`` vs ``off``
adds the record's construction. Measured per step:

* ``step``: telemetry "received" (wake-up) -> command ready (the companion's loop latency, minus I/O);
* ``tick``: scheduled tick -> command ready (adds the event loop's wake-up lateness, where a busy
  worker thread holding the GIL would show);
* ``enqueue``: the ``log_step`` call alone.

    python benchmarks/bench_viz.py                 # table
    python benchmarks/bench_viz.py --json          # JSON on stdout
    python benchmarks/bench_viz.py --duration 30 --serve   # 30 s per mode, web viewer too
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from daif_mav.core import ControllerConfig, first_order_velocity, line_path, make_controller
from daif_mav.records import StepRecord
from daif_mav.viz import RerunSink
from daif_mav.viz.sink import free_port


def _record(t_s, ctrl, y, u, path, delay_s) -> StepRecord:
    it = ctrl.internals
    fe = it.free_energy
    p = y[:2]
    return StepRecord(
        t_flight_s=t_s, controller="daif", measured=y.copy(), target=it.target.copy(),
        setpoint=u.copy(), setpoint_kind="velocity", cross_track_m=float(path.cross_track(p)),
        along_track_m=path.along_track(p, t_s), belief=it.belief.copy(), predicted=it.predicted.copy(),
        spe=float(np.linalg.norm(it.eps_obs)), free_energy=fe.total, free_energy_state=fe.state,
        free_energy_sensory=fe.sensory, free_energy_control=fe.control, delay_estimate_s=delay_s,
        telemetry_age_s=0.15, loop_latency_ms=None, saturated=bool(it.saturated), truth=None,
        configured_delay_s=delay_s)


MODES = ("off", "record", "on")


async def _loop(sink, blocks: int, block_steps: int, rate_hz: float, delay_s: float = 0.3) -> dict:
    """Blocks of ``block_steps`` steps in each mode in turn (so a machine's drifts and other loads
    hit every mode alike); the sink is flushed, untimed, after each "on" block."""
    model = first_order_velocity(3, 0.4)
    ctrl = make_controller("daif", model, ControllerConfig(max_command=5.0))
    path = line_path((0.0, 0.0, -5.0), (1.0, 1.0, 0.0))
    x = np.zeros(6)
    x[2] = -5.0
    dt = 1.0 / rate_hz
    loop = asyncio.get_running_loop()
    out = {m: {"step": [], "tick": [], "enqueue": []} for m in MODES}
    i = 0
    for b in range(blocks * len(MODES)):
        mode = MODES[b % len(MODES)]
        acc = out[mode]
        next_tick = loop.time() + dt
        for _ in range(block_steps):
            await asyncio.sleep(max(0.0, next_tick - loop.time()))
            t_wake = time.perf_counter()
            late_s = max(0.0, loop.time() - next_tick)
            t = i * dt
            y = x.copy()
            u = ctrl.step(t, y, t + delay_s, path.state)
            if mode != "off":
                rec = _record(t, ctrl, y, u, path, delay_s)
                if mode == "on":
                    t0 = time.perf_counter()
                    sink.log_step(rec)
                    acc["enqueue"].append(time.perf_counter() - t0)
            t_done = time.perf_counter()
            acc["step"].append(t_done - t_wake)
            acc["tick"].append(t_done - t_wake + late_s)
            # trivial plant: the velocity follows the command with a first-order lag
            x[3:] += (u - x[3:]) * min(1.0, dt / 0.4)
            x[:3] += x[3:] * dt
            next_tick += dt
            i += 1
        if mode == "on":
            sink.flush(10.0)
    if not np.all(np.abs(x) < 1e4):
        raise RuntimeError(f"the benchmark's closed loop diverged: {x}")
    return {m: {k: np.array(v) for k, v in d.items()} for m, d in out.items()}


def _stats_us(a: np.ndarray) -> dict:
    if not len(a):
        return {}
    return {"p50_us": float(np.percentile(a, 50) * 1e6), "p99_us": float(np.percentile(a, 99) * 1e6),
            "max_us": float(np.max(a) * 1e6)}


def run(duration_s: float, rate_hz: float, serve: bool, block_s: float = 1.0) -> dict:
    """``duration_s`` per mode."""
    block_steps = max(1, int(round(block_s * rate_hz)))
    blocks = max(1, int(round(duration_s / block_s)))
    out = {"rate_hz": rate_hz, "steps_per_mode": blocks * block_steps, "block_steps": block_steps,
           "serve": serve}
    with tempfile.TemporaryDirectory() as tmp:
        sink = RerunSink("bench-viz", rrd_path=Path(tmp) / "bench.rrd", viewer="serve" if serve else None,
                         web_port=free_port(), grpc_port=free_port(), out=sys.stderr)
        try:
            res = asyncio.run(_loop(sink, blocks, block_steps, rate_hz))
        finally:
            t0 = time.perf_counter()
            sink.close()
            out["close_s"] = time.perf_counter() - t0
    for mode in MODES:
        out[mode] = {k: _stats_us(v) for k, v in res[mode].items() if len(v)}
    out["records_logged"] = len(res["on"]["enqueue"])
    out["records_sent"] = sink.steps_sent
    for k in ("step", "tick"):
        out[f"{k}_p99_ratio_on_record"] = out["on"][k]["p99_us"] / out["record"][k]["p99_us"]
        out[f"{k}_p99_ratio_on_off"] = out["on"][k]["p99_us"] / out["off"][k]["p99_us"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per mode (default 10)")
    ap.add_argument("--rate", type=float, default=100.0, help="loop rate Hz (default 100)")
    ap.add_argument("--block", type=float, default=1.0, help="seconds per block of one mode (default 1)")
    ap.add_argument("--serve", action="store_true", help="sink also serves the web viewer")
    ap.add_argument("--json", action="store_true", help="print JSON only")
    args = ap.parse_args(argv)
    res = run(args.duration, args.rate, args.serve, args.block)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{args.rate:.0f} Hz D-AIF loop, {res['steps_per_mode']} steps per mode in blocks of "
          f"{res['block_steps']}, sink -> .rrd{' + web viewer' if args.serve else ''}")
    print(f"{'':18}{'p50 us':>10}{'p99 us':>10}{'max us':>10}")
    for mode in ("off", "record", "on"):
        for k, v in res[mode].items():
            print(f"{mode + ' ' + k:18}{v['p50_us']:>10.1f}{v['p99_us']:>10.1f}{v['max_us']:>10.1f}")
    print(f"p99 on/record (the sink's own cost): step {res['step_p99_ratio_on_record']:.2f}, "
          f"tick {res['tick_p99_ratio_on_record']:.2f}")
    print(f"p99 on/off (with building the record): step {res['step_p99_ratio_on_off']:.2f}, "
          f"tick {res['tick_p99_ratio_on_off']:.2f}")
    print(f"records sent {res['records_sent']}/{res['records_logged']}; last close {res['close_s'] * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
