"""`daif-mav demo`: the SITL demo on embedded defaults.

Starts the bundled emulator (150 ms of latency each way by default) and the companion on
loopback in one process, flies the paper's line, and writes into ``--out``:
``summary.json`` (one metrics document per controller flown), ``flight.rrd`` (rerun
dashboard), ``flight.tlog`` (every MAVLink message), ``trajectory.png``; ``--compare`` flies the
same flight with every controller (files ``flight-<controller>.rrd/.tlog``). ``--vehicles N``
flies a fleet: ``daif-mav sim --vehicles N`` in its own process (every vehicle on one port, as
behind a MAVLink router, homes a grid apart) and ``companion --fleet``; the same files, with
``summary.json`` the fleet's metrics document and every vehicle on one dashboard map.
``--lockstep``: emulator and companion on one simulated clock (:mod:`daif_mav.link.lockstep`):
as fast as the CPU allows, and the same seed gives a byte-identical ``flight.tlog`` and the
same ``summary.json`` except its ``host_*`` figures (and ``loop_latency_*``: a step's CPU time).
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

from daif_mav.companion import Companion, CompanionConfig, ConfigError, summary_table
from daif_mav.companion.config import CONTROLLER_NAMES, SETPOINTS, VIEWERS
from daif_mav.companion.daemon import fly
from daif_mav.companion.report import fleet_table
from daif_mav.errors import UsageError
from daif_mav.outputs import make_folder
from daif_mav.link import free_udp_port, lockstep
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.airframes import AIRFRAMES
from daif_mav.sim.emulator.cli import add_wind_arguments, wind_argv, wind_from_args
from daif_mav.sim.emulator import loops
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sim.plants import Disturbance
from daif_mav.sitl import fly_emulated, fly_sitl

COMPARE = CONTROLLER_NAMES  # every controller, and the autopilot's own loop
# a side gust across the paper's line (NED acceleration, m/s^2), ~15 s into the tracking
GUST = Disturbance(25.0, 27.0, (-1.0, 1.0, 0.0))


class TraceSink:
    """Keeps the track for the PNG and forwards everything to the dashboard sink (if any)."""

    def __init__(self, inner=None):
        self.inner = inner
        self.measured, self.truth, self.t = [], [], []
        self.path = None
        self.home = (0.0, 0.0)  # a fleet vehicle's home on the common map (north, east m)
        self.vehicles: dict[int, TraceSink] = {}

    def vehicle(self, sysid: int) -> "TraceSink":
        """A fleet vehicle's trace (its dashboard entities under ``vehicles/<sysid>/``)."""
        self.vehicles[sysid] = TraceSink(self.inner.vehicle(sysid) if self.inner is not None else None)
        return self.vehicles[sysid]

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

    def set_home(self, north_east) -> None:
        self.home = tuple(north_east)
        if self.inner is not None:
            self.inner.set_home(north_east)

    def close(self) -> None:
        if self.inner is not None:
            self.inner.close()


async def fly_one(controller: str, args, out: Path, tag: str) -> tuple[dict, TraceSink]:
    inner = None
    try:
        from daif_mav.viz import RerunSink  # lazy: rerun-sdk takes seconds to load; only a dashboard needs it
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
    emu_cfg = EmulatorConfig(autopilot=args.autopilot, speedup=args.speedup or 1.0, seed=args.seed,
                             link=LinkParams(latency_up_s=args.latency, latency_down_s=args.latency),
                             sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                             disturbances=[GUST] if args.gust else [], airframe=args.airframe,
                             wind=args.wind_field)
    loops.warm()  # numba's start-up (the compiled kernels from its disk cache): the process's, not the flight's
    t0, cpu0 = time.perf_counter(), time.process_time()
    flight = await fly_sitl(cfg, emu_cfg, sink)
    doc = flight.metrics
    # the flight alone (not the dashboard writer's start, nor the plot): wall and this process's CPU
    doc.update(host_flight_wall_s=time.perf_counter() - t0, host_flight_cpu_s=time.process_time() - cpu0)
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


async def fly_fleet(args, out: Path) -> tuple[dict, TraceSink]:
    """``--vehicles N``: the fleet emulator in its own process, the fleet companion here
    (``--lockstep``: both here, on the lockstep loop)."""
    import subprocess


    inner = None
    try:
        from daif_mav.viz import FleetSink  # lazy: rerun-sdk takes seconds to load; only a dashboard needs it
        inner = FleetSink(app_id="daif-mav-demo-fleet", rrd_path=str(out / "flight.rrd"), viewer=args.viewer,
                          sysids=range(1, args.vehicles + 1))
    except ImportError:
        pass
    sink = TraceSink(inner)
    port = 0 if args.lockstep else free_udp_port()
    try:
        cfg = CompanionConfig(connect=f"udpin://127.0.0.1:{port}", fleet=True, controller=args.controller,
                              setpoint=args.setpoint, arm=True, duration=args.duration,
                              tlog=str(out / "flight.tlog"), quiet=args.quiet, autopilot=args.autopilot,
                              connect_timeout=60.0).validate()
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if args.lockstep:
        emu_cfg = EmulatorConfig(vehicles=args.vehicles, autopilot=args.autopilot, seed=args.seed,
                                 link=LinkParams(latency_up_s=args.latency, latency_down_s=args.latency),
                                 sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                                 disturbances=[GUST] if args.gust else [], airframe=args.airframe,
                                 wind=args.wind_field)
        flight = await fly_emulated(cfg, [emu_cfg], sink=sink)
        doc = flight.metrics
        doc["fleet"].update(configured_latency_s=args.latency, autopilot=args.autopilot, setpoint=args.setpoint)
        return doc, sink
    cmd = [sys.executable, "-m", "daif_mav", "sim", "--vehicles", str(args.vehicles), "--connect",
           f"udpout:127.0.0.1:{port}", "--autopilot", args.autopilot, "--latency", str(args.latency),
           "--speedup", str(args.speedup or 1.0), "--seed", str(args.seed), "--arm-delay", "1",
           "--sensor-noise", "0.02,0.02", "--quiet"]
    if args.gust:
        g = GUST
        cmd += ["--disturbance", f"{g.start_s:g}:{g.end_s:g}:{','.join(f'{a:g}' for a in g.accel)}"]
    cmd += wind_argv(args)  # --airframe and the wind, as given
    emu = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    try:
        companion = Companion(cfg, sink=sink, configured_delay_s=2 * args.latency)
        doc = await fly(companion)
    finally:
        emu.terminate()
        emu.wait(10)
    doc["fleet"].update(configured_latency_s=args.latency, autopilot=args.autopilot, setpoint=args.setpoint)
    return doc, sink


def plot_fleet(trace: TraceSink, path: Path) -> None:
    """Every vehicle's measured track and target path, each at its home (north up)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 7))
    for sysid, tr in sorted(trace.vehicles.items()):
        n0, e0 = tr.home
        if tr.path is not None:
            ax.plot(tr.path[:, 1] + e0, tr.path[:, 0] + n0, "k--", lw=0.6)
        track = np.array(tr.measured)
        if len(track):
            ax.plot(track[:, 1] + e0, track[:, 0] + n0, lw=1, label=f"vehicle {sysid}")
    ax.set(xlabel="east (m)", ylabel="north (m)",
           title=f"SITL fleet demo: {len(trace.vehicles)} vehicles (measured tracks, dashed: paths)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    if len(trace.vehicles) <= 12:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pace(args) -> str:
    return "lockstep" if args.lockstep else f"speedup x{args.speedup or 1.0:g}"


def _host_figures(doc: dict, t0: float, sim0: float) -> None:
    """The run's host figures (they differ run to run; everything else of a lockstep run does
    not): wall seconds, and with ``--lockstep`` simulated seconds per wall second."""
    wall = time.perf_counter() - t0
    doc["host_wall_s"] = wall
    sim = _sim_s() - sim0
    if sim > 0:
        doc["host_sim_s_per_wall_s"] = sim / wall


def _sim_s() -> float:
    """Simulated seconds flown so far on a lockstep loop (0 on a real one)."""
    return getattr(getattr(asyncio.get_running_loop(), "clock", None), "elapsed_s", 0.0)


async def demo(args) -> int:
    out = Path(args.out)  # made by run()
    if args.vehicles > 1:
        print(f"flying a fleet of {args.vehicles} ({args.controller}, {args.setpoint} setpoints, {args.autopilot}, "
              f"{args.latency * 1000:.0f} ms each way, {_pace(args)})...", file=sys.stderr)
        t0, sim0 = time.perf_counter(), _sim_s()
        doc, trace = await fly_fleet(args, out)
        _host_figures(doc["fleet"], t0, sim0)
        (out / "summary.json").write_text(json.dumps(doc, indent=2))
        plot_fleet(trace, out / "trajectory.png")
        print(fleet_table(doc))
        print(f"\nwrote {out}/summary.json, trajectory.png, flight.rrd and flight.tlog")
        return 0
    controllers = COMPARE if args.compare else [args.controller]
    docs, traces = [], {}
    for name in controllers:
        tag = f"-{name}" if args.compare else ""
        print(f"flying {name} ({args.setpoint} setpoints, {args.autopilot}, "
              f"{args.latency * 1000:.0f} ms each way, {_pace(args)})...", file=sys.stderr)
        t0, sim0 = time.perf_counter(), _sim_s()
        doc, trace = await fly_one(name, args, out, tag)
        _host_figures(doc, t0, sim0)
        docs.append(doc)
        traces[name] = trace
    (out / "summary.json").write_text(json.dumps({"runs": docs}, indent=2))
    plot(traces, out / "trajectory.png")
    print(summary_table(docs))
    print(f"\nwrote {out}/summary.json, trajectory.png and the flight .rrd/.tlog files")
    return 0


def run(args) -> int:
    if args.controller not in CONTROLLER_NAMES:
        raise UsageError(f"--controller must be one of {', '.join(CONTROLLER_NAMES)}, got {args.controller!r}")
    if args.setpoint not in ("velocity", "acceleration"):
        raise UsageError(f"--setpoint must be velocity or acceleration, got {args.setpoint!r}")
    args.airframe, args.wind_field = wind_from_args(args, args.seed)
    if args.autopilot is None:
        args.autopilot = AIRFRAMES[args.airframe].autopilot if args.airframe else "px4"
    if args.autopilot not in ("px4", "ardupilot"):
        raise UsageError(f"--autopilot must be px4 or ardupilot, got {args.autopilot!r}")
    if args.lockstep and args.speedup is not None:
        raise UsageError("--speedup and --lockstep exclude each other (lockstep runs as fast as the CPU allows)")
    if args.lockstep and args.viewer is not None:
        raise UsageError("--viewer shows a flight as it happens: not with --lockstep (open flight.rrd after)")
    for name in ("duration", "speedup"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name} must be > 0, got {v}")
    if not 0 <= args.latency < 5:
        raise UsageError(f"--latency must be between 0 and 5 s, got {args.latency}")
    if not 1 <= args.vehicles <= 255:
        raise UsageError(f"--vehicles must be between 1 and 255, got {args.vehicles}")
    if args.vehicles > 1 and args.compare:
        raise UsageError("--compare flies one vehicle per controller: not with --vehicles")
    if args.viewer not in (None, *VIEWERS):
        raise UsageError(f"--viewer must be spawn or serve, got {args.viewer!r}")
    make_folder("--out", args.out)
    try:
        if args.lockstep:
            return lockstep.run(demo(args))
        return asyncio.run(demo(args))
    except KeyboardInterrupt:
        return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="SITL demo: emulator + companion + recording on loopback",
                       description=__doc__)
    p.add_argument("--out", default="daif-demo", help="output folder (default ./daif-demo)")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of tracking, flight time (default 30)")
    p.add_argument("--latency", type=float, default=0.15, help="emulated link latency each way, s (default 0.15)")
    p.add_argument("--speedup", type=float, default=None, help="simulated time runs K times wall time (default 1)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time: the flight runs as fast as the CPU allows, the same for the same --seed "
                        "(byte-identical flight.tlog)")
    p.add_argument("--controller", default="daif", metavar="{" + ",".join(CONTROLLER_NAMES) + "}",
                   help="the controller flown (default daif); onboard: the autopilot's own loop")
    p.add_argument("--compare", action="store_true", help="fly every controller and compare them")
    p.add_argument("--setpoint", default="velocity", metavar="{" + ",".join(SETPOINTS) + "}",
                   help="the setpoints sent (default velocity)")
    p.add_argument("--autopilot", default=None, metavar="{px4,ardupilot}",
                   help="emulated autopilot flavour: px4 (default; with --airframe, the preset's family) or ardupilot")
    p.add_argument("--viewer", default=None, metavar="{" + ",".join(VIEWERS) + "}",
                   help="rerun viewer: spawn (native window) or serve (web viewer on localhost)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the emulator (default 0)")
    p.add_argument("--no-gust", dest="gust", action="store_false",
                   help="no side gust (default: 1.4 m/s^2 across the path for 2 s, 25-27 s after boot)")
    p.add_argument("--vehicles", type=int, default=1,
                   help="fly a fleet of N: the emulator's --vehicles N in its own process, companion --fleet (default 1)")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    add_wind_arguments(p)
    p.set_defaults(func=run)
