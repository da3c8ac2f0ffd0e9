"""``daif-mav sim``: run the SITL MAVLink plant emulator until Ctrl-C or ``--duration``."""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import sys

from daif_mav.link import parse_connection
from daif_mav.link.signing import load_signing_key
from daif_mav.sim.airframes import AIRFRAMES
from daif_mav.sim.plants import Disturbance
from daif_mav.sim.wind import INTENSITY_W20_KT, Gust, Turbulence, Wind, WindStep, wind_from

from .autopilot import Home
from .emulator import FAULT_KINDS, REBOOT_DOWN_S, WIRINGS, Emulator, EmulatorConfig, Fault, instance_connection
from daif_mav.errors import UsageError
from daif_mav.outputs import check_file
from daif_mav.link.proxy import add_link_arguments, describe_delay, link_params_from_args
from .vehicle import PLANT_KINDS

#: the link options that may give one value per vehicle (comma-separated)
LINK_OPTIONS = ("latency", "latency_up", "latency_down", "jitter", "loss", "loss_up", "loss_down",
                "trace", "trace_up", "trace_down")


def _num(opt: str, value, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{opt} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise UsageError(f"{opt} must be finite, got {value!r}")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        if hi is not None:
            raise UsageError(f"{opt} must be between {lo:g} and {hi:g}, got {value}")
        raise UsageError(f"{opt} must be {'>' if lo_open else '>='} {lo:g}, got {value}")
    if hi is not None and x > hi:
        raise UsageError(f"{opt} must be between {lo:g} and {hi:g}, got {value}")
    return x


def _vector(opt: str, text: str, n_min: int, n_max: int) -> list[float]:
    parts = [p for p in text.split(",")]
    if not n_min <= len(parts) <= n_max:
        raise UsageError(f"{opt} needs {n_min}{'' if n_min == n_max else f'..{n_max}'} "
                           f"comma-separated numbers, got {text!r}")
    return [_num(opt, p) for p in parts]


def _int(opt: str, value, lo: int, hi: int) -> int:
    x = _num(opt, value, lo, hi)
    if x != int(x):
        raise UsageError(f"{opt} must be an integer, got {value}")
    return int(x)


def _faults(texts: list[str], sysids: list[int]) -> list[Fault]:
    out = []
    for text in texts:
        parts = text.split(":")
        if len(parts) < 2 or parts[1] not in FAULT_KINDS:
            raise UsageError(f"--fault needs SYSID:KIND[:AT_S[:DUR_S]] with KIND one of "
                               f"{', '.join(FAULT_KINDS)}, got {text!r}")
        sysid, kind = _int("--fault SYSID", parts[0], 1, 255), parts[1]
        if sysid not in sysids:
            raise UsageError(f"--fault {text!r}: sysid {sysid} is not one of the vehicles "
                               f"({sysids[0]}..{sysids[-1]})")
        n_times = {"link-down": (2, 2), "reboot": (1, 2), "takeover": (1, 1),
                   "refuse-arm": (0, 0)}[kind]
        times = [_num(f"--fault {kind}", x, 0) for x in parts[2:]]
        if not n_times[0] <= len(times) <= n_times[1]:
            want = {"link-down": "AT_S:DUR_S", "reboot": "AT_S[:DUR_S]", "takeover": "AT_S",
                    "refuse-arm": "nothing"}[kind]
            raise UsageError(f"--fault {kind} needs SYSID:{kind}"
                               f"{'' if kind == 'refuse-arm' else ':' + want}, got {text!r}")
        if kind == "reboot" and len(times) == 1:
            times.append(REBOOT_DOWN_S)
        out.append(Fault(sysid, kind, *times))
    return out


def _per_vehicle_links(args, n: int) -> list:
    """One LinkParams per vehicle from the link options, each a value or N comma-separated
    values (a one-line error naming the option on a wrong count)."""
    lists = {}
    for name in LINK_OPTIONS:
        value = getattr(args, name)
        parts = [None] if value is None else str(value).split(",")
        if len(parts) not in (1, n):
            opt = "--" + name.replace("_", "-")
            raise UsageError(f"{opt} needs one value or one per vehicle ({n}), got "
                               f"{len(parts)}: {value!r}")
        lists[name] = parts
    links = []
    for i in range(n):
        one = argparse.Namespace(**{k: v[i if len(v) > 1 else 0] for k, v in lists.items()},
                                 trace_stretch=args.trace_stretch, trace_once=args.trace_once,
                                 trace_reorder=args.trace_reorder)
        try:
            links.append(link_params_from_args(one))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    return links


def add_wind_arguments(p) -> None:
    """--airframe and the wind options (``daif-mav sim`` and ``daif-mav demo``)."""
    a = p.add_argument
    a("--airframe", default=None, metavar="NAME",
      help=f"fly an airframe preset instead of the flavour's first-order loop: {', '.join(AIRFRAMES)} "
           "(the companion is not told)")
    a("--wind-steady", default=None, metavar="SPEED,FROM_DEG",
      help="steady wind (air velocity), m/s and the direction it blows from, deg (needs --airframe)")
    a("--wind-step", action="append", default=[], metavar="SPEED,FROM_DEG,AT_S",
      help="from AT_S on, add a wind of SPEED m/s from FROM_DEG (repeatable; needs --airframe)")
    a("--gust", dest="gusts", action="append", default=[], metavar="SPEED,FROM_DEG,START_S,DURATION_S",
      help="a 1-cos discrete gust peaking at SPEED m/s (repeatable; needs --airframe)")
    a("--turbulence", default=None, metavar="LEVEL",
      help=f"Dryden turbulence (MIL-F-8785C): {', '.join(INTENSITY_W20_KT)} (needs --airframe)")
    a("--turbulence-alt", default="10", metavar="M", help="altitude of the turbulence scales, m (default 10)")


def wind_argv(args) -> list[str]:
    """The options of :func:`add_wind_arguments` as given (for a ``daif-mav sim`` subprocess)."""
    out = ["--airframe", args.airframe] if args.airframe else []
    if args.wind_steady:
        out += ["--wind-steady", args.wind_steady]
    for opt, texts in (("--wind-step", args.wind_step), ("--gust", args.gusts)):
        for text in texts:
            out += [opt, text]
    if args.turbulence is not None:
        out += ["--turbulence", args.turbulence, "--turbulence-alt", str(args.turbulence_alt)]
    return out


def wind_from_args(args, seed: int = 0) -> tuple[str | None, Wind]:
    """(airframe, wind) from the options, one-line errors naming the option."""
    if args.airframe is not None and args.airframe not in AIRFRAMES:
        raise UsageError(f"--airframe must be one of {', '.join(AIRFRAMES)}, got {args.airframe!r}")
    steady = (0.0, 0.0, 0.0)
    if args.wind_steady:
        speed, frm = _vector("--wind-steady", args.wind_steady, 2, 2)
        steady = wind_from(speed, frm)
    steps = []
    for text in args.wind_step:
        speed, frm, at = _vector("--wind-step", text, 3, 3)
        if at < 0:
            raise UsageError(f"--wind-step AT_S must be >= 0, got {text!r}")
        steps.append(WindStep(at, wind_from(speed, frm)))
    gusts = []
    for text in args.gusts:
        speed, frm, start, dur = _vector("--gust", text, 4, 4)
        if dur <= 0:
            raise UsageError(f"--gust DURATION_S must be > 0, got {text!r}")
        gusts.append(Gust(start, dur, wind_from(speed, frm)))
    turb = None
    if args.turbulence is not None:
        if args.turbulence.lower() not in INTENSITY_W20_KT:
            raise UsageError(f"--turbulence must be one of {', '.join(INTENSITY_W20_KT)}, "
                               f"got {args.turbulence!r}")
        turb = Turbulence(args.turbulence.lower(), _num("--turbulence-alt", args.turbulence_alt, 0, lo_open=True),
                          seed=seed)
    wind = Wind(steady, tuple(steps), tuple(gusts), turb)
    if not wind.calm and args.airframe is None:
        raise UsageError("wind options need --airframe (wind acts through an airframe's drag; "
                           "--wind is an acceleration)")
    return args.airframe, wind


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="SITL MAVLink plant emulator (PX4 or ArduPilot flavour) with a laggy link",
        description="Run the SITL MAVLink plant emulator until Ctrl-C or --duration. All times "
                    "(latencies, delays, durations, MAVLink stamps) are simulated seconds.",
        epilog="Plants: double-integrator = the autopilot's loops drive a point mass (with "
               "acceleration limits); paper-uav = the same plus the paper's yaw-rate coupling of "
               "the horizontal axes; velocity-loop = the offline first-order velocity plant fed "
               "the velocity reference directly (linear, no acceleration limit). Dynamics per "
               "flavour: px4 0.05 s dead time + 0.25 s velocity lag, 5 m/s^2; ardupilot 0.28 s + "
               "0.4 s, 2.5 m/s^2 (sim.emulator.vehicle.VehicleParams). Airframes (--airframe): "
               "second-order velocity loops with jerk, acceleration and tilt-rate limits, drag and "
               "unequal axes (sim.airframes): " + "; ".join(
                   f"{n} ({af.autopilot}, {af.dead_time_s:g} s dead time)" for n, af in AIRFRAMES.items())
               + "; tools/step_response.py measures their step responses.")
    a = p.add_argument
    a("--connect", default="udpout:127.0.0.1:14540",
      help="where to talk MAVLink: udpout:HOST:PORT (default, like PX4 SITL's offboard link), "
           "udpin:HOST:PORT, tcpin:HOST:PORT, tcp:HOST:PORT, udp://:PORT, udpout://HOST:PORT, ...")
    a("--gcs", default=None,
      help="a second MAVLink port without the link model, for a GCS or MAVProxy beside the "
           "companion (e.g. udpout:127.0.0.1:14550, as PX4 SITL's GCS link)")
    a("--ekf-origin", default="0",
      help="no position estimate until this simulated time, s (a cold-booted ArduCopter: 30-40)")
    a("--autopilot", default="px4", help="flavour to imitate: px4 (default) or ardupilot")
    a("--sysid", default="1", help="MAVLink system id (1..255, default 1) of the first vehicle; "
                                   "component id is 1")
    a("--vehicles", default="1",
      help="fly N aircraft in this process (default 1), system ids SYSID..SYSID+N-1, each with "
           "its own autopilot, link model (seed + index), home and noise")
    a("--wiring", default="shared",
      help="shared (default): every vehicle on the --connect endpoint, as behind a MAVLink "
           "router (a message for target_system S reaches vehicle S only, 0 reaches all); "
           "per-port: one endpoint per vehicle, the --connect port + i for px4 (multi-instance "
           "SITL's 14540 + i; instances from 10 on share + 9, as PX4 does) and + 10 i for "
           "ardupilot (-I i: 5760 + 10 i)")
    a("--spacing", default="5",
      help="metres between the vehicles' homes: a grid of ceil(sqrt(N)) columns eastwards, "
           "rows northwards (N <= 3: a line eastwards); default 5")
    a("--fault", action="append", default=[], metavar="SYSID:KIND[:AT_S[:DUR_S]]",
      help="a fault of one vehicle (repeatable): SYSID:link-down:AT_S:DUR_S (its link drops "
           "everything both ways), SYSID:reboot:AT_S[:DUR_S] (power cycle, silent DUR_S, "
           "default 3), SYSID:takeover:AT_S (its operator switches to hold: PX4 Hold, Copter "
           "LOITER), SYSID:refuse-arm (arming refused: no position estimate)")
    a("--json", action="store_true",
      help="print the start (which sysid is on which endpoint, homes, links) and the stop "
           "summary as one JSON line each on stdout")
    add_link_arguments(p)
    a("--rate", default=None,
      help="LOCAL_POSITION_NED rate, Hz (default: px4 30; ardupilot 0 = until asked)")
    a("--plant", default="double-integrator",
      help=f"body physics: {', '.join(PLANT_KINDS)} (default double-integrator)")
    a("--wind", default=None, metavar="AN,AE[,AD]",
      help="a constant disturbance ACCELERATION, m/s^2 (not an air velocity: see --wind-step)")
    add_wind_arguments(p)
    a("--disturbance", action="append", default=[],
      help="[SYSID:]START:END:AN,AE,AD acceleration window (repeatable; with SYSID only that "
           "vehicle's)")
    a("--noise", default="0", help="process noise q of the body, m^2/s^3 (default 0)")
    a("--sensor-noise", default="0", help="telemetry noise std POS_M[,VEL_M_S] (default 0)")
    a("--seed", default="0", help="seed of link and noise randomness (default 0)")
    a("--speedup", default="1", help="simulated time runs K times wall time (default 1)")
    a("--arm-delay", default=None,
      help="arming refused until this time after boot, s (default px4 0, ardupilot 2)")
    a("--setpoint-timeout", default=None,
      help="px4 COM_OF_LOSS_T (default 1) / ardupilot GUID_TIMEOUT (default 3), s")
    a("--home", default=None, help="home LAT,LON,ALT_AMSL (default PX4 SITL's Zurich home)")
    a("--duration", default=None, help="stop after this simulated time, s (default: Ctrl-C)")
    a("--truth", default=None, help="write the true state to this CSV file")
    a("--truth-rate", default="50", help="ground-truth CSV rate, Hz (default 50)")
    a("--tlog", default=None, help="record the link (both directions) to this .tlog")
    a("--signing-key", default=None, metavar="HEX|FILE",
      help="MAVLink 2 signing: 64 hex digits or a key file with mode 0600; unsigned, wrongly "
           "signed and replayed input is ignored (counted)")
    a("--quiet", action="store_true", help="no start and summary lines on stderr")
    p.set_defaults(func=run)


def config_from_args(args) -> tuple[EmulatorConfig, float | None]:
    """Validate every option (one-line errors naming it) and build the config."""
    for opt, value in (("--connect", args.connect), ("--gcs", args.gcs)):
        try:
            if value is not None:
                parse_connection(value)
        except ValueError as exc:
            raise UsageError(f"{opt}: {exc}") from None
    if args.autopilot not in ("px4", "ardupilot"):
        raise UsageError(f"--autopilot must be px4 or ardupilot, got {args.autopilot!r}")
    sysid = _num("--sysid", args.sysid, 1, 255)
    if sysid != int(sysid):
        raise UsageError(f"--sysid must be an integer, got {args.sysid}")
    n = _int("--vehicles", args.vehicles, 1, 256 - int(sysid))
    sysids = list(range(int(sysid), int(sysid) + n))
    if args.wiring not in WIRINGS:
        raise UsageError(f"--wiring must be shared or per-port, got {args.wiring!r}")
    if args.wiring == "per-port" and n > 1:
        for i in (0, n - 1):
            try:
                instance_connection(args.connect, args.autopilot, i)
            except ValueError as exc:
                raise UsageError(f"--wiring per-port with --connect {args.connect}: {exc}") from None
        spec = parse_connection(args.connect)
        if args.autopilot == "px4" and n > 10 and spec.is_listener and spec.port != 0:
            raise UsageError("--wiring per-port: PX4 instances from 10 on share one port "
                               "(instance 9's), which a listening --connect cannot bind twice; use "
                               "udpout (as PX4 does) or at most 10 vehicles")
    spacing = _num("--spacing", args.spacing, 0, 1e5)
    faults = _faults(args.fault, sysids)
    links = _per_vehicle_links(args, n)
    link = links[0]
    if args.plant not in PLANT_KINDS:
        raise UsageError(f"--plant must be one of {', '.join(PLANT_KINDS)}, got {args.plant!r}")
    disturbances = []
    own_disturbances: dict[int, list] = {}  # sysid -> windows of that vehicle only
    if args.wind:
        w = _vector("--wind", args.wind, 2, 3) + [0.0]
        disturbances.append(Disturbance(0.0, math.inf, tuple(w[:3])))
    for text in args.disturbance:
        parts = text.split(":")
        if len(parts) not in (3, 4):
            raise UsageError(f"--disturbance needs [SYSID:]START:END:AN,AE,AD, got {text!r}")
        into = disturbances
        if len(parts) == 4:
            who = _int("--disturbance SYSID", parts.pop(0), 1, 255)
            if who not in sysids:
                raise UsageError(f"--disturbance {text!r}: sysid {who} is not one of the "
                                   f"vehicles ({sysids[0]}..{sysids[-1]})")
            into = own_disturbances.setdefault(who, [])
        start, end = _num("--disturbance", parts[0], 0), _num("--disturbance", parts[1], 0)
        if end <= start:
            raise UsageError(f"--disturbance END must be after START, got {text!r}")
        into.append(Disturbance(start, end, tuple(_vector("--disturbance", parts[2], 3, 3))))
    per_vehicle = []
    if n > 1 or own_disturbances:
        per_vehicle = [{"link": links[i],
                        "disturbances": disturbances + own_disturbances.get(s, [])}
                       for i, s in enumerate(sysids)]
    sensor = _vector("--sensor-noise", args.sensor_noise, 1, 2) + [0.0]
    if min(sensor) < 0:
        raise UsageError(f"--sensor-noise must be >= 0, got {args.sensor_noise!r}")
    seed = _num("--seed", args.seed, 0)
    if seed != int(seed):
        raise UsageError(f"--seed must be a non-negative integer, got {args.seed}")
    home = Home()
    if args.home:
        la, lo, al = _vector("--home", args.home, 3, 3)
        if not (-90 <= la <= 90 and -180 <= lo <= 180):
            raise UsageError(f"--home latitude/longitude out of range, got {args.home!r}")
        home = Home(la, lo, al)
    duration = _num("--duration", args.duration, 0, lo_open=True) if args.duration else None
    airframe, wind = wind_from_args(args, int(seed))
    if args.signing_key is not None:
        try:
            load_signing_key(args.signing_key)
        except ValueError as exc:
            raise UsageError(f"--signing-key: {exc}") from None
    check_file("--truth", args.truth)
    check_file("--tlog", args.tlog)
    cfg = EmulatorConfig(
        connect=args.connect, gcs_connect=args.gcs, ekf_origin_s=_num("--ekf-origin", args.ekf_origin, 0, 3600), autopilot=args.autopilot, sysid=int(sysid),
        speedup=_num("--speedup", args.speedup, 0, 1000, lo_open=True),
        link=link, plant=args.plant, process_noise=_num("--noise", args.noise, 0),
        sensor_noise=(sensor[0], sensor[1]), disturbances=disturbances, seed=int(seed), home=home,
        position_rate_hz=_num("--rate", args.rate, 0, 1000) if args.rate is not None else None,
        arm_delay_s=_num("--arm-delay", args.arm_delay, 0) if args.arm_delay is not None else None,
        setpoint_timeout_s=(_num("--setpoint-timeout", args.setpoint_timeout, 0, lo_open=True)
                            if args.setpoint_timeout is not None else None),
        truth_path=args.truth, truth_rate_hz=_num("--truth-rate", args.truth_rate, 0, 1000,
                                                  lo_open=True),
        tlog_path=args.tlog, signing_key=args.signing_key, vehicles=n, wiring=args.wiring,
        spacing_m=spacing, per_vehicle=per_vehicle, faults=faults, airframe=airframe, wind=wind)
    try:
        cfg.validate()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return cfg, duration


def _start_lines(emu: Emulator) -> list[str]:
    cfg = emu.config
    body = f"airframe {cfg.airframe}{'' if cfg.wind.calm else ' in wind'}, " if cfg.airframe else ""
    if len(emu.aircraft) == 1:
        L = cfg.link
        return [f"daif-mav sim: {cfg.autopilot} sysid {cfg.sysid} on {cfg.connect} "
                f"(bound {emu.local_address[0]}:{emu.local_address[1]}), latency up "
                f"{describe_delay(L.latency_up_s, L.trace_up)} down {describe_delay(L.latency_down_s, L.trace_down)}, "
                f"jitter {L.jitter_s:g} s, loss "
                f"{L.loss_up:g}/{L.loss_down:g}, {body}speedup {cfg.speedup:g}"
                f"{', signed' if cfg.signing_key else ''}"]
    lines = [f"daif-mav sim: {len(emu.aircraft)} {cfg.autopilot} vehicles, {cfg.wiring} wiring, "
             f"{body}speedup {cfg.speedup:g}{', signed' if cfg.signing_key else ''}"]
    for v in emu.layout():
        b = v["bound"]
        faults = "".join(f", {f['kind']}" + (f" at {f['at_s']:g} s" if f["kind"] != "refuse-arm"
                                              else "") for f in v["faults"])
        lines.append(f"daif-mav sim:   sysid {v['sysid']} on {v['connect']} (bound {b[0]}:{b[1]}), "
                     f"home {v['home_offset_ned_m'][0]:+g} N {v['home_offset_ned_m'][1]:+g} E m, "
                     f"latency up {v['latency_up_s']:g} s down {v['latency_down_s']:g} s, jitter "
                     f"{v['jitter_s']:g} s, loss {v['loss_up']:g}/{v['loss_down']:g}{faults}")
    return lines


_SUMMARY_KEYS = ("received", "malformed", "link.up.dropped", "link.up.delivered",
                 "link.down.dropped", "link.down.delivered", "setpoints_applied")
_EXTRA_KEYS = ("reboots", "takeovers", "ticks_late")


def _summary(c: dict) -> dict:
    out = {k: c.get(k, 0) for k in _SUMMARY_KEYS}
    out.update({k: v for k, v in c.items()
                if k.startswith(("malformed.", "ignored.", "signing.", "link.up.outage",
                                 "link.down.outage", "routed.")) or k in _EXTRA_KEYS})
    return out


async def _run(cfg: EmulatorConfig, duration: float | None, quiet: bool,
               as_json: bool = False) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # not the main thread / platform
            pass
    emu = Emulator(cfg)
    await emu.start()
    if not quiet:
        for line in _start_lines(emu):
            print(line, file=sys.stderr, flush=True)
    if as_json:
        print(json.dumps({"event": "start", "autopilot": cfg.autopilot, "wiring": cfg.wiring,
                          "speedup": cfg.speedup, "vehicles": emu.layout()}), flush=True)
    try:
        waits = [asyncio.ensure_future(stop.wait())]
        if duration is not None:
            emu.end_s = duration
            waits.append(asyncio.ensure_future(
                emu.wait_for(lambda e: e.ticked_s >= duration, timeout_s=None)))
        done, pending = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
        for p in pending:
            p.cancel()
    finally:
        await emu.stop()
    summary = _summary(emu.counters())
    if not quiet:
        print(f"daif-mav sim: stopped at t={max(0.0, emu.ticked_s):.1f} s {json.dumps(summary)}",
              file=sys.stderr, flush=True)
    if as_json:
        per = {str(ac.sysid): _summary(emu.counters(ac.sysid)) for ac in emu.aircraft}
        print(json.dumps({"event": "stop", "t_s": round(emu.now(), 3), "fleet": summary,
                          "vehicles": per}), flush=True)


def run(args: argparse.Namespace) -> int:
    cfg, duration = config_from_args(args)
    try:
        asyncio.run(_run(cfg, duration, args.quiet, args.json))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        raise UsageError(f"--connect {args.connect}: {exc.strerror or exc}") from None
    return 0
