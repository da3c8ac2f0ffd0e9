#!/usr/bin/env python3
"""Velocity step responses of a real autopilot SITL (ArduCopter in GUIDED, PX4 SIH in OFFBOARD) or
of the emulator flying any airframe preset, measured the same way over MAVLink.

It boots the target (SITL in a private network namespace, as tools/real_sitl.py does; the
emulator as `daif-mav sim --airframe NAME`), arms, takes off, then sends velocity setpoints
(SET_POSITION_TARGET_LOCAL_NED, velocity only, streamed at 20 Hz) that step through levels on
each axis in turn (default: north and east 0 -> 1 -> 2 -> 0 m/s, down 0 -> -1 -> 0 -> 1 -> 0), and
logs LOCAL_POSITION_NED at 50 Hz with each message's arrival time. Per step it prints (and
writes as JSON) the dead time (command to 5 % of the step), the time to 63 %, the rise time
(10 -> 90 %), the overshoot and the settling time (into +-5 % of the final value for good), all
from the command's send time. The autopilot's clock is mapped to this machine's by the
smallest arrival-minus-time_boot_ms offset near each command (the least delayed sample).

    python tools/step_response.py --target ardupilot --out sr-ardupilot     # DAIF_ARDUCOPTER
    python tools/step_response.py --target px4 --out sr-px4                 # DAIF_PX4
    python tools/step_response.py --target emulator --airframe arducopter --out sr-emu

``--trace DIR/trace.json`` analyses a recorded trace; fitting a preset to it is
``tools/fit_airframe.py AIRFRAME DIR/trace.json`` (the fit builds on this analysis).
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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_sitl  # noqa: E402  (the SITL launchers, netns and the operator's client)

from daif_mav.link import free_udp_port  # noqa: E402
from daif_mav.sim.airframes import AIRFRAMES  # noqa: E402
from daif_mav.sim.wind import wind_from  # noqa: E402

MASK_VELOCITY = 0x0DC7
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
    raise SystemExit("step_response: no LOCAL_POSITION_NED from the target")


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


def to_autopilot_clock(trace: dict) -> tuple[np.ndarray, list]:
    """Samples as (t, vn, ve, vd) on the autopilot's clock and the commands on the same clock.

    A SITL under load runs its clock slower than the wall's, so each command is mapped by the
    offset of the least delayed sample within 2 s of it (arrival - time_boot_ms)."""
    s = np.array(trace["samples"], dtype=float)
    lag = s[:, 0] - s[:, 1]
    cmds = []
    for t, v in trace["commands"]:
        near = np.abs(s[:, 0] - t) <= 2.0
        offset = float(np.min(lag[near])) if near.any() else float(np.min(lag))
        cmds.append((t - offset, tuple(v)))
    return np.column_stack((s[:, 1], s[:, 2:5])), cmds


def crossing(t: np.ndarray, frac: np.ndarray, level: float) -> float:
    """First time frac reaches level (linear between samples); NaN if never."""
    idx = np.nonzero(frac >= level)[0]
    if not len(idx):
        return math.nan
    i = idx[0]
    if i == 0:
        return float(t[0])
    f0, f1 = frac[i - 1], frac[i]
    return float(t[i - 1] + (level - f0) / (f1 - f0) * (t[i] - t[i - 1]))


def step_figures(t: np.ndarray, v: np.ndarray, t_cmd: float, v0: float, v1: float) -> dict:
    """Figures of one step from v0 to v1 commanded at t_cmd (t, v: the samples until the next
    command). The final value is the mean of the last second."""
    final = float(np.mean(v[t >= t[-1] - 1.0]))
    start = v0
    span = final - start
    frac = (v - start) / span
    tr = t - t_cmd
    dead = crossing(tr, frac, 0.05)
    t10, t63, t90 = (crossing(tr, frac, x) for x in (0.1, 0.632, 0.9))
    outside = np.nonzero(np.abs(frac - 1.0) > 0.05)[0]
    settle = float(tr[outside[-1] + 1]) if len(outside) and outside[-1] + 1 < len(tr) else (
        math.nan if len(outside) else 0.0)
    return {"from_m_s": v0, "to_m_s": v1, "final_m_s": round(final, 4),
            "dead_time_s": round(dead, 3), "t63_s": round(t63, 3), "tau63_s": round(t63 - dead, 3),
            "rise_10_90_s": round(t90 - t10, 3),
            "overshoot_pct": round(max(0.0, float(np.max(frac)) - 1.0) * 100, 1),
            "settling_5pct_s": round(settle, 3)}


def analyse(trace: dict) -> dict:
    samples, cmds = to_autopilot_clock(trace)
    t = samples[:, 0]
    steps = []
    for i in range(1, len(cmds)):
        t_cmd, v = cmds[i]
        prev = cmds[i - 1][1]
        changed = [a for a in range(3) if v[a] != prev[a]]
        if len(changed) != 1:
            continue
        ax = changed[0]
        t_end = cmds[i + 1][0] if i + 1 < len(cmds) else t[-1]
        sel = (t >= t_cmd) & (t < t_end)
        if sel.sum() < 10:
            continue
        fig = step_figures(t[sel], samples[sel, 1 + ax], t_cmd, prev[ax], v[ax])
        fig["axis"] = "ned"[ax]
        steps.append(fig)
    return {"steps": steps, "summary": summarise(steps), "wind": wind_figures(trace)}


def wind_events(trace: dict) -> list[tuple[float, tuple]]:
    """Each wind change as (time on the autopilot's clock, its NED air-velocity change)."""
    if not trace.get("winds"):
        return []
    lagged = {"commands": [(t, (0.0, 0.0, 0.0)) for t, _, _ in trace["winds"]], "samples": trace["samples"]}
    times = [t for t, _ in to_autopilot_clock(lagged)[1]]
    out, prev = [], np.zeros(3)
    for t, (_, speed, frm) in zip(times, trace["winds"]):
        w = np.array(wind_from(speed, frm))
        out.append((t, tuple(w - prev)))
        prev = w
    return out


def wind_figures(trace: dict, window_s: float = 8.0) -> list[dict]:
    """Per wind change while holding zero velocity: the peak horizontal speed it caused, when,
    and the time until the speed is back under 10 % of that peak for good."""
    if not trace.get("winds"):
        return []
    samples, _ = to_autopilot_clock(trace)
    out = []
    for t0, dw in wind_events(trace):
        sel = (samples[:, 0] >= t0) & (samples[:, 0] < t0 + window_s)
        t, speed = samples[sel, 0] - t0, np.hypot(samples[sel, 1], samples[sel, 2])
        i = int(np.argmax(speed))
        above = np.nonzero(speed > 0.1 * speed[i])[0]
        out.append({"wind_change_m_s": round(float(np.hypot(dw[0], dw[1])), 2),
                    "peak_speed_m_s": round(float(speed[i]), 3), "peak_at_s": round(float(t[i]), 3),
                    "recovered_10pct_s": round(float(t[above[-1]]), 3) if len(above) else 0.0})
    return out


def summarise(steps: list[dict]) -> dict:
    """Medians per axis group (horizontal, vertical) over the 1 m/s steps, and over all."""
    out = {}
    for group, axes in (("horizontal", "ne"), ("vertical", "d")):
        for size, pick in (("1 m/s", lambda s: abs(s["to_m_s"] - s["from_m_s"]) == 1.0), ("all", lambda s: True)):
            sel = [s for s in steps if s["axis"] in axes and pick(s)]
            if not sel:
                continue
            keys = ("dead_time_s", "t63_s", "tau63_s", "rise_10_90_s", "overshoot_pct", "settling_5pct_s")
            out[f"{group}, {size} steps"] = {k: round(float(np.nanmedian([s[k] for s in sel])), 3) for k in keys} | {"n": len(sel)}
    return out


def start_target(args, out: Path, procs: list, logs: list) -> tuple[str, str]:
    """Boot the target; returns (its MAVLink URL for us, the autopilot family)."""
    def start(name, argv, extra_env=None, cwd=None):
        fh = open(out / f"{name}.log", "w")
        logs.append(fh)
        procs.append(subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      cwd=cwd, env={**os.environ, **(extra_env or {})}, start_new_session=True))

    if args.target == "emulator":
        if args.airframe not in AIRFRAMES:
            raise SystemExit(f"step_response: --airframe must be one of {', '.join(AIRFRAMES)}")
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


def print_table(result: dict) -> None:
    print(f"{'axis':4} {'from':>5} {'to':>5} {'dead s':>7} {'t63 s':>6} {'tau63 s':>7} {'rise s':>7} "
          f"{'over %':>6} {'settle s':>8}")
    for s in result["steps"]:
        print(f"{s['axis']:4} {s['from_m_s']:5.1f} {s['to_m_s']:5.1f} {s['dead_time_s']:7.3f} {s['t63_s']:6.3f} "
              f"{s['tau63_s']:7.3f} {s['rise_10_90_s']:7.3f} {s['overshoot_pct']:6.1f} {s['settling_5pct_s']:8.3f}")
    for k, v in result["summary"].items():
        print(f"{k}: {json.dumps(v)}")
    for w in result.get("wind", []):
        print(f"wind step: {json.dumps(w)}")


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
