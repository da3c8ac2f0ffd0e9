"""``daif-mav sweep --companion``: Monte Carlo over whole companion flights, in lockstep.

Each run is the companion's real code path (endpoint, TIMESYNC clock, sequence, controller,
setpoints, metrics) against the bundled emulator (PX4 flavour, velocity setpoints, the demo's
side gust and sensor noise), on a :class:`daif_mav.link.lockstep.LockstepLoop`: simulated time, so
a run is as fast as the CPU allows and the same seed gives the same flight. The grid is
controllers x one-way link latencies x seeds; runs go to parallel processes (``--workers``).
Writes ``companion_sweep.csv`` and ``companion_sweep.json`` (every run, the summary, the wall
time) into ``--out`` and prints the summary table: per controller and latency the mean and std
of the RMS cross-track over the seeds.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from daif_mav.companion import CompanionConfig
from daif_mav.companion.config import CONTROLLER_NAMES
from daif_mav.demo import GUST
from daif_mav.errors import UsageError
from daif_mav.link import lockstep
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sitl import fly_sitl

DEFAULT_CONTROLLERS = ("daif", "aifc", "pi", "smith")
DEFAULT_LATENCIES = (0.05, 0.1, 0.2, 0.3, 0.5)
DEFAULT_SEEDS = 10
#: the batched sweep's options that mean nothing for whole companion flights
BATCH_ONLY = ("config", "mismatch", "disturbance", "dt", "plant", "airframes", "winds", "batch_size", "dask")
COLUMNS = ("controller", "latency_s", "seed", "rms_cross_track_m", "max_cross_track_m", "delay_estimate_s",
           "telemetry_received", "setpoints_sent", "flight_s", "sim_s", "error")


@dataclass(frozen=True)
class Run:
    controller: str
    latency_s: float
    seed: int
    duration_s: float


def fly(run: Run) -> dict:
    """One whole companion flight in lockstep; its row (an error is a row too, never raised)."""
    import asyncio


    row = {"controller": run.controller, "latency_s": run.latency_s, "seed": run.seed}

    async def main():
        cfg = CompanionConfig(controller=run.controller, setpoint="velocity", arm=True, duration=run.duration_s,
                              quiet=True, autopilot="px4").validate()
        emu = EmulatorConfig(autopilot="px4", seed=run.seed, sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                             link=LinkParams(latency_up_s=run.latency_s, latency_down_s=run.latency_s),
                             disturbances=[GUST])
        flight = await asyncio.wait_for(fly_sitl(cfg, emu), 20 * run.duration_s + 120)
        return flight.metrics, asyncio.get_running_loop().clock.elapsed_s

    try:
        with contextlib.redirect_stderr(io.StringIO()):  # the companion's event lines
            m, sim_s = lockstep.run(main())
        row.update({k: m.get(k) for k in ("rms_cross_track_m", "max_cross_track_m", "delay_estimate_s",
                                          "telemetry_received", "setpoints_sent")})
        row.update(flight_s=m.get("duration_s"), sim_s=sim_s, error=None)
    except Exception as exc:  # noqa: BLE001 - one failed flight is a row, the sweep goes on
        row.update({k: None for k in COLUMNS if k not in row}, error=f"{type(exc).__name__}: {exc}")
    return row


def summary(rows: list[dict], controllers, latencies) -> list[dict]:
    """Per controller and latency: runs, mean and std (sample) of the RMS cross-track, worst max."""
    out = []
    for c in controllers:
        for lat in latencies:
            cell = [r for r in rows if r["controller"] == c and r["latency_s"] == lat]
            rms = [r["rms_cross_track_m"] for r in cell if r["rms_cross_track_m"] is not None]
            mean = sum(rms) / len(rms) if rms else None
            std = (math.sqrt(sum((x - mean) ** 2 for x in rms) / (len(rms) - 1)) if len(rms) > 1 else None)
            worst = max((r["max_cross_track_m"] for r in cell if r["max_cross_track_m"] is not None), default=None)
            out.append({"controller": c, "latency_s": lat, "runs": len(cell), "failed": len(cell) - len(rms),
                        "rms_cross_track_mean_m": mean, "rms_cross_track_std_m": std, "max_cross_track_m": worst})
    return out


def table(cells: list[dict], controllers, latencies) -> str:
    """Mean +- std of the RMS cross-track (m): one row per controller, one column per latency."""
    def f(c):
        if c["rms_cross_track_mean_m"] is None:
            return "failed"
        std = c["rms_cross_track_std_m"]
        text = f"{c['rms_cross_track_mean_m']:.4f}" + (f" +-{std:.4f}" if std is not None else "")
        return text + (f" ({c['failed']} failed)" if c["failed"] else "")

    head = f"{'RMS cross-track (m)':<20}" + "".join(f"{f'{lat * 1000:g} ms each way':>20}" for lat in latencies)
    lines = [head]
    for c in controllers:
        row = {x["latency_s"]: x for x in cells if x["controller"] == c}
        lines.append(f"{c:<20}" + "".join(f"{f(row[lat]):>20}" for lat in latencies))
    best = []
    for lat in latencies:
        scored = [x for x in cells if x["latency_s"] == lat and x["rms_cross_track_mean_m"] is not None]
        best.append(min(scored, key=lambda x: x["rms_cross_track_mean_m"])["controller"] if scored else "-")
    lines.append(f"{'best':<20}" + "".join(f"{b:>20}" for b in best))
    return "\n".join(lines)


def _floats(text: str | None, default, what: str) -> tuple:
    if text is None:
        return tuple(default)
    try:
        vals = tuple(float(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--{what} must be comma-separated numbers, got {text!r}") from None
    if not vals or not all(0 <= v < 5 for v in vals):
        raise ValueError(f"--{what}: one-way latencies between 0 and 5 s, got {text!r}")
    return vals


def _seeds(text: str | None) -> tuple:
    if text is None:
        return tuple(range(DEFAULT_SEEDS))
    try:
        if "," not in str(text):
            n = int(text)
            if n < 1:
                raise ValueError
            return tuple(range(n))
        return tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--seeds must be a count >= 1 or comma-separated integers, got {text!r}") from None


def grid(args) -> tuple[list[Run], tuple, tuple]:
    """The runs of ``args`` (bad values: ``ValueError``, one line)."""
    for name in BATCH_ONLY:
        if getattr(args, name, None) not in (None, False):
            raise ValueError(f"--{name.replace('_', '-')} is for the batched sweep, not with --companion")
    if getattr(args, "infer_delay", False):
        raise ValueError("--infer-delay is for the batched sweep, not with --companion")
    names = CONTROLLER_NAMES
    controllers = (tuple(c.strip() for c in args.controllers.split(",") if c.strip())
                   if args.controllers else DEFAULT_CONTROLLERS)
    bad = [c for c in controllers if c not in names]
    if bad or not controllers:
        raise ValueError(f"--controllers must be from {','.join(names)}, got {args.controllers!r}")
    latencies = _floats(args.delays, DEFAULT_LATENCIES, "delays")
    seeds = _seeds(args.seeds)
    duration = 30.0 if args.duration is None else float(args.duration)
    if not 0 < duration <= 3600:
        raise ValueError(f"--duration must be in (0, 3600] s, got {args.duration}")
    runs = [Run(c, lat, s, duration) for c in controllers for lat in latencies for s in seeds]
    return runs, controllers, latencies


def run(args) -> int:
    try:
        runs, controllers, latencies = grid(args)
        workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
        if workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} exists and is not a directory")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for k, row in enumerate(pool.map(fly, runs, chunksize=1), 1):
            rows.append(row)
            if not args.no_progress:
                print(f"\r{k}/{len(runs)} flights", end="", file=__import__("sys").stderr, flush=True)
    if not args.no_progress:
        print(file=__import__("sys").stderr)
    wall = time.perf_counter() - t0
    cells = summary(rows, controllers, latencies)
    sim = sum(r["sim_s"] or 0.0 for r in rows)
    with open(out / "companion_sweep.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    doc = {"runs": rows, "summary": cells, "workers": workers, "flights": len(rows),
           "host_wall_s": wall, "host_sim_s_per_wall_s": sim / wall if wall > 0 else None}
    (out / "companion_sweep.json").write_text(json.dumps(doc, indent=2))
    print(table(cells, controllers, latencies))
    failed = sum(1 for r in rows if r["error"])
    print(f"\n{len(rows)} companion flights ({runs[0].duration_s:g} s of tracking each, lockstep) on {workers} "
          f"processes in {wall:.1f} s wall ({sim:.0f} simulated s, {sim / wall:.1f} sim s per wall s); "
          f"{failed} failed")
    print(f"wrote {out / 'companion_sweep.csv'} and {out / 'companion_sweep.json'}")
    return 0
