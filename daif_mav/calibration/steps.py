"""Velocity step responses of a real autopilot SITL (ArduCopter in GUIDED, PX4 SIH in OFFBOARD) or
of the emulator flying any airframe preset, measured the same way over MAVLink: the flying
(:mod:`.analysis` reads what it records).

It boots the target (SITL in a private network namespace, as :mod:`daif_mav.real_sitl` does; the
emulator as `daif-mav sim --airframe NAME`), arms, takes off, then sends velocity setpoints
(SET_POSITION_TARGET_LOCAL_NED, velocity only, streamed at 20 Hz) that step through levels on
each axis in turn (default: north and east 0 -> 1 -> 2 -> 0 m/s, down 0 -> -1 -> 0 -> 1 -> 0), and
logs LOCAL_POSITION_NED at 50 Hz with each message's arrival time. Per step it prints (and
writes as JSON) the figures of :func:`.analysis.analyse`.

    python -m daif_mav.calibration.steps --target ardupilot --out sr-ardupilot     # DAIF_ARDUCOPTER
    python -m daif_mav.calibration.steps --target px4 --out sr-px4                 # DAIF_PX4
    python -m daif_mav.calibration.steps --target emulator --airframe arducopter --out sr-emu

``--trace DIR/trace.json`` analyses a recorded trace instead of flying; fitting a preset to it
is ``python -m daif_mav.calibration.fit AIRFRAME DIR/trace.json`` (the fit builds on the analysis,
and imports nothing of the flying).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


from daif_mav import real_sitl  # the SITL launchers, netns and the operator's client
from daif_mav.companion.flight import MASK_VELOCITY
from daif_mav.link import free_udp_port
from daif_mav.sim.airframes import AIRFRAMES

from .analysis import analyse, print_table

AXES = {"n": 0, "e": 1, "d": 2}


class Recorder:
    """One MAVLink connection: a sender thread streaming the current velocity setpoint (and a
    GCS HEARTBEAT) and, once ``start_reading()``, a reader logging LOCAL_POSITION_NED."""

    def __init__(self, operator: real_sitl.Operator, rate_hz: float = 20.0):
        self.op, self.conn = operator, operator.conn
        self.velocity = (0.0, 0.0, 0.0)
        self.commands: list[tuple[float, tuple]] = []   # (send time, velocity) at each change
        self.samples: list[tuple] = []                  # (arrival, time_boot_s, vn, ve, vd, z)
        self.period_s = 1.0 / rate_hz
        self._changed = threading.Event()
        self._stop = False
        self._reading = False
        self.sender = threading.Thread(target=self._send, daemon=True)
        self.reader = threading.Thread(target=self._read, daemon=True)

    def set(self, velocity) -> None:
        self.velocity = tuple(float(v) for v in velocity)
        self._changed.set()

    def _send(self) -> None:
        mav, last_hb, last = self.conn.mav, 0.0, None
        while not self._stop:
            now = time.time()
            v = self.velocity
            mav.set_position_target_local_ned_send(int(time.monotonic() * 1000) & 0xFFFFFFFF, 1, 1, 1,
                                                   MASK_VELOCITY, 0, 0, 0, *v, 0, 0, 0, 0, 0)
            if v != last:
                self.commands.append((now, v))
                last = v
            if now - last_hb > 1.0:
                mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
                last_hb = now
            self._changed.wait(self.period_s)
            self._changed.clear()

    def start_sending(self) -> None:
        self.sender.start()

    def start_reading(self) -> None:
        self._reading = True
        self.reader.start()

    def _read(self) -> None:
        while not self._stop:
            m = self.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == 1:
                self.samples.append((m._timestamp, m.time_boot_ms / 1000.0, m.vx, m.vy, m.vz, m.z))

    def close(self) -> None:
        self._stop = True
        self._changed.set()
        for th in (self.sender, self.reader):
            if th.is_alive():
                th.join(1.0)


def wait_position(op: real_sitl.Operator, timeout_s: float) -> object:
    """Ask for LOCAL_POSITION_NED at 50 Hz (repeated: Copter honours it once its EKF has an
    origin) until one arrives; returns it."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        op.command(511, 32, 20000)  # MAV_CMD_SET_MESSAGE_INTERVAL
        m = op.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=2.0)
        if m is not None:
            return m
    raise SystemExit("daif_mav.calibration.steps: no LOCAL_POSITION_NED from the target")


def schedule(axes: str, levels_xy: list[float], levels_z: list[float]) -> list[tuple[int, float]]:
    out = []
    for name in axes.split(","):
        ax = AXES[name.strip()]
        for level in (levels_z if ax == 2 else levels_xy):
            out.append((ax, level))
    return out


def fly_steps(op: real_sitl.Operator, autopilot: str, plan, hold_s: float, hold_z_s: float,
              wind: tuple[float, float] | None = None, wind_hold_s: float = 10.0) -> dict:
    """Arm, take off, then the velocity steps (and with ``wind`` = (speed, from_deg), on
    ArduCopter SITL, a wind step on and off while holding zero velocity); returns the raw trace."""
    info = op.arm(autopilot, time.time() + 150)
    rec = Recorder(op)
    if autopilot == "px4":  # OFFBOARD needs the stream first
        rec.start_sending()
    info.update(op.take_off(autopilot))
    climb = 4.0 if autopilot == "ardupilot" else 2.0
    deadline = time.time() + 40
    while time.time() < deadline:
        m = op.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
        if m is not None and -m.z > climb:
            break
    time.sleep(3.0)
    if autopilot == "ardupilot":
        rec.start_sending()
    rec.start_reading()
    time.sleep(2.0)
    for ax, level in plan:
        v = [0.0, 0.0, 0.0]
        v[ax] = level
        rec.set(v)
        time.sleep(hold_z_s if ax == 2 else hold_s)
    rec.set((0.0, 0.0, 0.0))
    time.sleep(hold_s)
    winds = []
    if wind is not None and autopilot == "ardupilot":
        # SITL's defaults scale the wind by sqrt(altitude / 60 m) and slew it with a 5 s "time
        # constant" (a low-pass of cutoff 1/5 Hz): ask for the wind itself, at once
        for name, value in (("SIM_WIND_T", 1), ("SIM_WIND_TC", 0.1), ("SIM_WIND_DIR", wind[1])):
            op.param_set(name, value)
        time.sleep(2.0)
        for speed in (wind[0], 0.0):
            winds.append((time.time(), speed, wind[1]))
            op.param_set("SIM_WIND_SPD", speed)
            time.sleep(wind_hold_s)
    elif wind is not None:  # PX4 SIH: SIH_WIND_N/E, the components of where it blows from
        a = math.radians(wind[1])
        for speed in (wind[0], 0.0):
            winds.append((time.time(), speed, wind[1]))
            op.param_set("SIH_WIND_N", speed * math.cos(a))
            op.param_set("SIH_WIND_E", speed * math.sin(a))
            time.sleep(wind_hold_s)
    rec.close()
    return {"info": info, "commands": rec.commands, "samples": rec.samples, "winds": winds}


def start_target(args, out: Path, procs: list, logs: list) -> tuple[str, str]:
    """Boot the target; returns (its MAVLink URL for us, the autopilot family)."""
    def start(name, argv, extra_env=None, cwd=None):
        fh = open(out / f"{name}.log", "w")
        logs.append(fh)
        procs.append(subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      cwd=cwd, env={**os.environ, **(extra_env or {})}, start_new_session=True))

    if args.target == "emulator":
        if args.airframe not in AIRFRAMES:
            raise SystemExit(f"daif_mav.calibration.steps: --airframe must be one of {', '.join(AIRFRAMES)}")
        family = args.autopilot or AIRFRAMES[args.airframe].autopilot
        port = free_udp_port()
        start("emulator", [sys.executable, "-m", "daif_mav", "sim", "--airframe", args.airframe,
                           "--autopilot", family, "--connect", f"udpout:127.0.0.1:{port}",
                           "--speedup", "1", "--quiet"])
        return f"udpin:127.0.0.1:{port}", family
    run_dir = out / "sitl-run"
    run_dir.mkdir(exist_ok=True)
    cmd, env = (real_sitl.arducopter_command if args.target == "ardupilot" else real_sitl.px4_command)(run_dir)
    start("sitl", cmd, env, cwd=run_dir)
    return real_sitl.LINKS[args.target]["autopilot"], args.target


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--target", choices=("ardupilot", "px4", "emulator"))
    p.add_argument("--airframe", default=None, help="emulator: the airframe preset to fly")
    p.add_argument("--autopilot", default=None, help="emulator: flavour (default: the preset's)")
    p.add_argument("--axes", default="n,e,d", help="axes in order (default n,e,d)")
    p.add_argument("--levels", default="1,2,0", help="horizontal levels, m/s (default 1,2,0)")
    p.add_argument("--levels-down", default="-1,0,1,0", help="vertical (down) levels, m/s (default -1,0,1,0)")
    p.add_argument("--hold", type=float, default=5.0, help="seconds per horizontal level (default 5)")
    p.add_argument("--hold-down", type=float, default=3.0, help="seconds per vertical level (default 3)")
    p.add_argument("--wind", default=None, metavar="SPEED,FROM_DEG",
                   help="then a wind step on and off while holding zero velocity, set as the SITLs' "
                        "parameters (ArduCopter SIM_WIND_*, PX4 SIH_WIND_N/E; the emulator takes both)")
    p.add_argument("--out", default=None, help="directory for trace.json, result.json and logs")
    p.add_argument("--trace", default=None, help="a trace.json to analyse instead of flying")
    args = p.parse_args()
    if args.trace:
        trace = json.loads(Path(args.trace).read_text())
        result = analyse(trace)
        print_table(result)
        print(json.dumps(result))
        return 0
    if args.target is None:
        p.error("--target is required (or --trace)")
    if args.target != "emulator":
        real_sitl.reexec_in_private_netns()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="step-response-"))
    out.mkdir(parents=True, exist_ok=True)
    procs: list = []
    logs: list = []
    lock = real_sitl.px4_lock() if args.target == "px4" else None  # noqa: F841 - held until exit
    op = None
    try:
        url, family = start_target(args, out, procs, logs)
        op = real_sitl.Operator(url)
        op.stop_watching()  # this script reads the connection itself
        wait_position(op, 150)
        plan = schedule(args.axes, [float(x) for x in args.levels.split(",")],
                        [float(x) for x in args.levels_down.split(",")])
        wind = tuple(float(x) for x in args.wind.split(",")) if args.wind else None
        trace = fly_steps(op, family, plan, args.hold, args.hold_down, wind)
        trace.update(target=args.target, airframe=args.airframe, autopilot=family)
    finally:
        if op is not None:
            op.conn.close()
        real_sitl.stop_processes(procs, logs)
    (out / "trace.json").write_text(json.dumps(trace))
    result = analyse(trace)
    result.update(target=args.target, airframe=args.airframe, autopilot=family, out=str(out))
    (out / "result.json").write_text(json.dumps(result, indent=1))
    print_table(result)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
