"""`daif-mav demo`: the SITL demo on embedded defaults.

Starts the bundled emulator (150 ms of latency each way by default) and the companion on
loopback in one process, flies the paper's line, and writes into ``--out``:
``summary.json`` (one metrics document per controller flown), ``flight.rrd`` (rerun
dashboard), ``flight.tlog`` (every MAVLink message), ``trajectory.png``; ``--compare`` flies the
same flight with every controller (files ``flight-<controller>.rrd/.tlog``).
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

from daif_mav.cli import UsageError
from daif_mav.companion import CompanionConfig, ConfigError, summary_table
from daif_mav.sitl import fly_sitl
from daif_mav.core import CONTROLLERS
from daif_mav.sim.plants import Disturbance

COMPARE = list(CONTROLLERS) + ["onboard"]  # every controller, and the autopilot's own loop
# a side gust across the paper's line (NED acceleration, m/s^2), ~15 s into the tracking
GUST = Disturbance(25.0, 27.0, (-1.0, 1.0, 0.0))


class TraceSink:
    """Keeps the track for the PNG and forwards everything to the dashboard sink (if any)."""

    def __init__(self, inner=None):
        self.inner = inner
        self.measured, self.truth, self.t = [], [], []
        self.path = None

    def log_step(self, rec) -> None:
        self.t.append(rec.t_flight_s)
        self.measured.append(rec.measured[:3].copy())
        if rec.truth is not None:
            self.truth.append(rec.truth[:3].copy())
        if self.inner is not None:
            self.inner.log_step(rec)

    def log_event(self, ev) -> None:
        if self.inner is not None:
            self.inner.log_event(ev)

    def log_path(self, points) -> None:
        self.path = np.asarray(points)
        if self.inner is not None:
            self.inner.log_path(points)

    def close(self) -> None:
        if self.inner is not None:
            self.inner.close()


async def fly_one(controller: str, args, out: Path, tag: str) -> tuple[dict, TraceSink]:
    from daif_mav.sim.emulator.emulator import EmulatorConfig
    from daif_mav.link.linkmodel import LinkParams

    inner = None
    try:
        from daif_mav.viz import RerunSink
        inner = RerunSink(app_id=f"daif-mav-demo-{controller}", rrd_path=str(out / f"flight{tag}.rrd"),
                          viewer=args.viewer)
    except ImportError:
        pass
    sink = TraceSink(inner)
    try:
        cfg = CompanionConfig(controller=controller, setpoint=args.setpoint, arm=True,
                              duration=args.duration, tlog=str(out / f"flight{tag}.tlog"),
                              quiet=args.quiet, autopilot=args.autopilot).validate()
        # the companion knows the autopilot family (as a HEARTBEAT says), never the airframe
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    emu_cfg = EmulatorConfig(autopilot=args.autopilot, speedup=args.speedup, seed=args.seed,
                             link=LinkParams(latency_up_s=args.latency, latency_down_s=args.latency),
                             sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                             disturbances=[GUST] if args.gust else [], airframe=args.airframe,
                             wind=args.wind_field)
    flight = await fly_sitl(cfg, emu_cfg, sink)
    doc = flight.metrics
    doc.update(configured_latency_s=args.latency, autopilot=args.autopilot, setpoint=args.setpoint)
    return doc, sink


def plot(traces: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    first = next(iter(traces.values()))
    if first.path is not None:
        ax.plot(first.path[:, 1], first.path[:, 0], "k--", lw=1, label="target path")
    for name, tr in traces.items():
        track = np.array(tr.truth if tr.truth else tr.measured)
        if len(track):
            ax.plot(track[:, 1], track[:, 0], label=f"{name} (true track)" if tr.truth else name)
    ax.set(xlabel="east (m)", ylabel="north (m)", title="SITL demo: tracks over the paper's line")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


async def demo(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    controllers = COMPARE if args.compare else [args.controller]
    docs, traces = [], {}
    for name in controllers:
        tag = f"-{name}" if args.compare else ""
        print(f"flying {name} ({args.setpoint} setpoints, {args.autopilot}, "
              f"{args.latency * 1000:.0f} ms each way, speedup x{args.speedup:g})...", file=sys.stderr)
        t0 = time.perf_counter()
        doc, trace = await fly_one(name, args, out, tag)
        doc["wall_s"] = time.perf_counter() - t0
        docs.append(doc)
        traces[name] = trace
    (out / "summary.json").write_text(json.dumps({"runs": docs}, indent=2))
    plot(traces, out / "trajectory.png")
    print(summary_table(docs))
    print(f"\nwrote {out}/summary.json, trajectory.png and the flight .rrd/.tlog files")
    return 0


def run(args) -> int:
    names = list(CONTROLLERS) + ["onboard"]
    if args.controller not in names:
        raise UsageError(f"--controller must be one of {', '.join(names)}, got {args.controller!r}")
    if args.setpoint not in ("velocity", "acceleration"):
        raise UsageError(f"--setpoint must be velocity or acceleration, got {args.setpoint!r}")
    from daif_mav.sim.airframes import AIRFRAMES
    from daif_mav.sim.emulator.cli import wind_from_args
    args.airframe, args.wind_field = wind_from_args(args, args.seed)
    if args.autopilot is None:
        args.autopilot = AIRFRAMES[args.airframe].autopilot if args.airframe else "px4"
    if args.autopilot not in ("px4", "ardupilot"):
        raise UsageError(f"--autopilot must be px4 or ardupilot, got {args.autopilot!r}")
    for name in ("duration", "speedup"):
        v = getattr(args, name)
        if not v > 0:
            raise UsageError(f"--{name} must be > 0, got {v}")
    if not 0 <= args.latency < 5:
        raise UsageError(f"--latency must be between 0 and 5 s, got {args.latency}")
    if args.viewer not in (None, "spawn", "serve"):
        raise UsageError(f"--viewer must be spawn or serve, got {args.viewer!r}")
    try:
        return asyncio.run(demo(args))
    except KeyboardInterrupt:
        return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="SITL demo: emulator + companion + recording on loopback",
                       description=__doc__)
    p.add_argument("--out", default="daif-demo", help="output folder (default ./daif-demo)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of tracking, flight time (default 30)")
    p.add_argument("--latency", type=float, default=0.15, help="emulated link latency each way, s (default 0.15)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated time runs K times wall time (default 1)")
    p.add_argument("--controller", default="daif", help="daif (default), aifc, pi, smith, onboard")
    p.add_argument("--compare", action="store_true", help="fly every controller and compare them")
    p.add_argument("--setpoint", default="velocity", help="velocity (default) or acceleration")
    p.add_argument("--autopilot", default=None,
                   help="emulated autopilot flavour: px4 (default; with --airframe, the preset's family) or ardupilot")
    p.add_argument("--viewer", default=None, help="rerun viewer: spawn or serve")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the emulator (default 0)")
    p.add_argument("--no-gust", dest="gust", action="store_false",
                   help="no side gust (default: 1.4 m/s^2 across the path for 2 s, 25-27 s after boot)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    from daif_mav.sim.emulator.cli import add_wind_arguments
    add_wind_arguments(p)
    p.set_defaults(func=run)
