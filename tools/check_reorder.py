#!/usr/bin/env python3
"""What does an autopilot do with a late, overtaken SET_POSITION_TARGET_LOCAL_NED?

Flies one autopilot (a real SITL build, or `daif-mav sim` in either flavour), hovers it in
GUIDED / OFFBOARD, then sends velocity setpoints whose vx encodes their send order and delivers
some pairs out of order itself (setpoint k+1 first, k after a chosen gap). It watches the
autopilot's active target (POSITION_TARGET_LOCAL_NED, asked for at 50 Hz with
MAV_CMD_SET_MESSAGE_INTERVAL) and its velocity (LOCAL_POSITION_NED), and prints per phase what
acted, for how long, and a JSON summary:

* swap: 10 Hz setpoints vx = 0.40 + 0.01 i; every 6th pair is sent swapped with a gap of
  20/50/80 ms, each stamped (time_boot_ms) with its own slot time, so the late one is older.
  Arrival order means k acts after k+1 until k+2 arrives (200 ms - gap).
* stamps: setpoints stamped 1e6 ms in the future, then now, then 0, then 10 s old: does
  time_boot_ms gate anything (a newest-stamp filter would drop all after the future one)?
* hold: a stream of vx = 0, then the newest (vx = 0, stop) and, 50 ms later, an older one
  (vx = -0.5); then silence. Arrival order means the vehicle flies the old -0.5 m/s until the
  autopilot's own stale-setpoint timeout, which this phase times (target, velocity, mode).

    DAIF_ARDUCOPTER=.../build/sitl/bin/arducopter python tools/check_reorder.py --autopilot ardupilot
    DAIF_PX4=.../build/px4_sitl_default python tools/check_reorder.py --autopilot px4
    python tools/check_reorder.py --autopilot emulator-px4      # or emulator-ardupilot

Like daif_mav/real_sitl.py (whose SITL launchers it uses) it re-executes itself under `unshare -n`
so that SITL never listens on a real network.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from daif_mav.real_sitl import arducopter_command, px4_command, px4_lock, reexec_in_private_netns

from daif_mav.link import free_udp_port

VEL_MASK = 0x0DC7  # velocity only, yaw and yaw rate ignored
POSITION_TARGET_LOCAL_NED, LOCAL_POSITION_NED = 85, 32
PX4_OFFBOARD = 6 << 16
COPTER_GUIDED = 4


class Vehicle:
    """One MAVLink client on the autopilot: a reader thread that keeps what we analyse."""

    def __init__(self, url: str, ardupilot: bool):
        from pymavlink import mavutil
        self.ardupilot = ardupilot
        deadline = time.monotonic() + 60
        while True:
            try:
                self.conn = mavutil.mavlink_connection(url, source_system=245, source_component=191)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        self.lock = threading.Lock()
        self.targets: list[tuple] = []   # (t, time_boot_ms, vx, vy, vz, type_mask)
        self.velocity: list[tuple] = []  # (t, time_boot_ms, vx, vy, vz, z)
        self.modes: list[tuple] = []     # (t, custom_mode, armed)
        self.texts: list[tuple] = []
        self.acks: dict[int, int] = {}
        self.params: dict[str, float] = {}
        self.boot_offset_s = -math.inf   # autopilot boot clock - our clock (max seen)
        self._stop = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop:
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.1)
            except Exception:  # noqa: BLE001 - a bad frame or a closing socket
                continue
            if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            t, kind = time.monotonic(), m.get_type()
            with self.lock:
                if kind == "POSITION_TARGET_LOCAL_NED":
                    self.targets.append((t, m.time_boot_ms, m.vx, m.vy, m.vz, m.type_mask))
                elif kind == "LOCAL_POSITION_NED":
                    self.velocity.append((t, m.time_boot_ms, m.vx, m.vy, m.vz, m.z))
                    self.boot_offset_s = max(self.boot_offset_s, m.time_boot_ms / 1000 - t)
                elif kind == "HEARTBEAT":
                    state = (m.custom_mode, bool(m.base_mode & 128))
                    if not self.modes or self.modes[-1][1:] != state:
                        self.modes.append((t, *state))
                elif kind == "COMMAND_ACK":
                    self.acks[m.command] = m.result
                elif kind == "PARAM_VALUE":
                    self.params[m.param_id] = m.param_value
                elif kind == "STATUSTEXT":
                    self.texts.append((t, m.text))

    def boot_ms(self, t: float | None = None) -> int:
        t = time.monotonic() if t is None else t
        return max(0, int((t + self.boot_offset_s) * 1000)) if math.isfinite(self.boot_offset_s) else 0

    def command(self, cmd: int, *params: float, timeout_s: float = 1.5):
        self.acks.pop(cmd, None)
        self.conn.mav.command_long_send(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cmd in self.acks:
                return self.acks[cmd]
            time.sleep(0.01)
        return None

    def setpoint(self, vx: float, stamp_ms: int, vz: float = 0.0) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            stamp_ms & 0xFFFFFFFF, 1, 1, 1, VEL_MASK, 0, 0, 0, vx, 0.0, vz, 0, 0, 0, 0, 0)

    def param(self, name: str, timeout_s: float = 1.5):
        self.conn.mav.param_request_read_send(1, 1, name.encode(), -1)
        deadline = time.monotonic() + timeout_s
        while name not in self.params and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.params.get(name)

    def mode(self) -> tuple:
        with self.lock:
            return self.modes[-1][1:] if self.modes else (None, False)

    def altitude(self) -> float:
        with self.lock:
            return -self.velocity[-1][5] if self.velocity else 0.0

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        self.conn.close()


def wait(pred, timeout_s: float, what: str, every=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise SystemExit(f"check_reorder: gave up waiting {timeout_s:g} s for {what}")
        if every:
            every()
        time.sleep(0.2)


def stream(v: Vehicle, seconds: float, vx: float = 0.0, hz: float = 10.0, vz: float = 0.0) -> None:
    """Keep the autopilot fed (PX4 needs > 2 Hz in OFFBOARD)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        v.setpoint(vx, v.boot_ms(), vz)
        time.sleep(1.0 / hz)


def ask_streams(v: Vehicle) -> None:
    for mid in (LOCAL_POSITION_NED, POSITION_TARGET_LOCAL_NED):
        v.command(511, mid, 20000, timeout_s=0.3)  # MAV_CMD_SET_MESSAGE_INTERVAL, 50 Hz


def take_off(v: Vehicle, notes: dict) -> None:
    """Arm, take off and hover under setpoint control (GUIDED / OFFBOARD)."""
    t0 = time.monotonic()
    wait(lambda: v.velocity, 120, "LOCAL_POSITION_NED (the EKF origin)", every=lambda: ask_streams(v))
    ask_streams(v)
    for name in ("GUID_TIMEOUT",) if v.ardupilot else ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_FAIL_ACT_T"):
        notes[name] = v.param(name)  # before OFFBOARD: a missing one would starve the stream
    if v.ardupilot:
        notes["guided"] = v.command(176, 1, COPTER_GUIDED)
    wait(lambda: v.command(400, 1) == 0, 120, "arming to be accepted")
    notes["armed_after_s"] = round(time.monotonic() - t0, 1)
    if v.ardupilot:
        notes["takeoff"] = v.command(22, 0, 0, 0, 0, 0, 0, 5.0)
        wait(lambda: v.altitude() > 4.5, 40, "the climb to 5 m")
    else:
        notes["takeoff"] = v.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        wait(lambda: v.altitude() > 2.0, 40, "the climb to PX4's takeoff altitude")
        time.sleep(2.0)
        stream(v, 1.0)
        ack = None
        for _ in range(5):
            v.setpoint(0.0, v.boot_ms())
            ack = v.command(176, 1, 6, 0, timeout_s=0.3)
            if ack == 0:
                break
        notes["offboard"] = ack
    stream(v, 3.0)
    notes["mode_at_test"] = v.mode()
    notes["target_stream_hz"] = round(_rate(v.targets), 1)
    notes["position_stream_hz"] = round(_rate(v.velocity), 1)


def _rate(samples: list) -> float:
    recent = [s[0] for s in samples if s[0] > time.monotonic() - 2.0]
    return (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 2 else 0.0


# ---- the phases ------------------------------------------------------------------------------
def value(i: int) -> float:
    return round(0.40 + 0.01 * i, 2)


def index_of(vx: float) -> int | None:
    if not math.isfinite(vx):
        return None
    i = round((vx - 0.40) / 0.01)
    return i if 0 <= i < 100 and abs(vx - value(i)) < 2e-3 else None


def run_swap(v: Vehicle, n: int = 48, period_s: float = 0.1, gaps_ms=(20, 50, 80)) -> dict:
    """Setpoint i is due at slot i; every 6th pair (k, k+1) goes out as k+1 at slot k, k at
    slot k + gap. Each is stamped with its own slot time."""
    t0 = time.monotonic() + 0.05
    sends, swaps = [], {}
    for j, k in enumerate(range(2, n - 2, 6)):
        swaps[k] = gaps_ms[j % len(gaps_ms)] / 1000
    plan = []
    for i in range(n):
        slot = t0 + i * period_s
        if i in swaps:
            plan += [(slot, i + 1, t0 + (i + 1) * period_s), (slot + swaps[i], i, slot)]
        elif i - 1 not in swaps:
            plan.append((slot, i, slot))
    for when, i, stamp_t in plan:
        time.sleep(max(0.0, when - time.monotonic()))
        t = time.monotonic()
        v.setpoint(value(i), v.boot_ms(stamp_t))
        sends.append((t, i))
    time.sleep(0.4)
    with v.lock:
        seen = [(t, tb, index_of(vx)) for t, tb, vx, *_ in v.targets if t >= t0 - 0.2]
    runs = _runs(seen)
    pairs = []
    for k, gap in swaps.items():
        t_late = next(t for t, i in sends if i == k)
        t_next = next(t for t, i in sends if i == k + 2)
        order = [i for i, *_ in runs if i in (k, k + 1)]
        late = [r for r in runs if r[0] == k]
        pairs.append({
            "k": k, "gap_ms": round(gap * 1000),
            "target_order": order,  # [k+1, k] = arrival order; [k+1] = the late one rejected
            "late_acted": bool(late),  # k was sent after k+1: on the target at all = it acted
            "late_shown_ms": round(late[0][2] * 1000) if late else 0,
            "late_shown_boot_ms": late[0][3] if late else 0,
            "expected_if_arrival_order_ms": round((t_next - t_late) * 1000),
        })
    return {"sent": len(sends), "target_samples": len(seen),
            "unknown_target_samples": sum(1 for s in seen if s[2] is None),
            "target_runs": [(i, round(d * 1000)) for i, _, d, _ in runs], "pairs": pairs}


def _runs(seen: list) -> list:
    """Consecutive target samples with the same index: (index, first_t, shown_s, shown_boot_ms).
    A run lasts from its first sample to the next run's first sample."""
    runs = []
    for t, tb, i in seen:
        if runs and runs[-1][0] == i:
            continue
        runs.append([i, t, tb])
    out = []
    for a, b in zip(runs, runs[1:] + [None]):
        if b is None:
            out.append((a[0], a[1], 0.0, 0))
        else:
            out.append((a[0], a[1], b[1] - a[1], b[2] - a[2]))
    return out


def run_stamps(v: Vehicle, hold_s: float = 0.4) -> dict:
    """Setpoints 60.. (after the swap phase's), each streamed at 10 Hz for hold_s with its
    time_boot_ms offset from now (None: stamped 0)."""
    cases = [("now", 60, 0), ("future_1e6_ms", 61, 1_000_000), ("now_after_future", 62, 0),
             ("zero", 63, None), ("now_again", 64, 0), ("10_s_old", 65, -10_000), ("now_last", 66, 0)]
    marks = []
    for name, i, dt in cases:
        t = time.monotonic()
        end = t + hold_s
        while time.monotonic() < end:
            now = v.boot_ms()
            v.setpoint(value(i), 0 if dt is None else max(0, now + dt))
            time.sleep(0.1)
        marks.append((name, i, t))
    time.sleep(0.3)
    with v.lock:
        seen = [(t, index_of(vx)) for t, tb, vx, *_ in v.targets]
    out = {}
    for (name, i, t), (_, _, t_next) in zip(marks, marks[1:] + [(None, None, time.monotonic())]):
        window = [j for tt, j in seen if t + 0.1 <= tt < t_next]
        out[name] = {"acted": window.count(i) > len(window) / 2, "samples": len(window)}
    return out


def run_hold(v: Vehicle, gap_s: float = 0.05, watch_s: float = 6.0) -> dict:
    """Stop (vx = 0, newest) then an older vx = -0.5 arriving late, then silence."""
    stream(v, 1.5, 0.0)
    t_new = time.monotonic()
    v.setpoint(0.0, v.boot_ms())
    time.sleep(gap_s)
    t_last = time.monotonic()
    v.setpoint(-0.5, v.boot_ms(t_new - 0.1))
    time.sleep(watch_s)
    with v.lock:
        tg = [(t - t_last, vx) for t, _, vx, *_ in v.targets if t > t_new - 0.2]
        trace = [(round(t - t_last, 2), round(vx, 3), round(vz, 3), mask)
                 for t, _, vx, _, vz, mask in v.targets[::5] if t > t_new - 0.2]
        vel = [(t - t_last, vx) for t, _, vx, *_ in v.velocity if t > t_new - 0.2]
        modes = [(round(t - t_last, 2), m, a) for t, m, a in v.modes if t > t_new - 1]
        texts = [(round(t - t_last, 2), s) for t, s in v.texts if t > t_new - 1]
    acting = [t for t, vx in tg if abs(vx + 0.5) < 0.01]
    out = {"target_minus_0_5_from_s": round(acting[0], 3) if acting else None,
           "target_minus_0_5_until_s": round(acting[-1], 3) if acting else None,
           "target_after": sorted({round(vx, 3) for t, vx in tg if acting and t > acting[-1]})[:6],
           "min_vx_m_s": round(min((vx for _, vx in vel), default=math.nan), 3),
           "vx_at_s": {s: _at(vel, s) for s in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0)},
           "modes": modes, "texts": texts, "target_trace_t_vx_vz_mask": trace[:40]}
    return out


def _at(series: list, s: float):
    later = [vx for t, vx in series if t >= s]
    return round(later[0], 3) if later else None


# ---- processes -------------------------------------------------------------------------------
def launch(autopilot: str, out: Path, procs: list) -> tuple[str, bool]:
    run_dir = out / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    log = open(out / "autopilot.log", "w")
    if autopilot.startswith("emulator-"):
        flavour = autopilot.split("-", 1)[1]
        port = free_udp_port()
        cmd = [sys.executable, "-m", "daif_mav", "sim", "--autopilot", flavour,
               "--connect", f"udpout:127.0.0.1:{port}", "--quiet"]
        env, url = {}, f"udpin:127.0.0.1:{port}"
    elif autopilot == "ardupilot":
        cmd, env = arducopter_command(run_dir)
        url = "tcp:127.0.0.1:5760"
    else:
        cmd, env = px4_command(run_dir)
        url = "udpin:127.0.0.1:14540"
    procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                  cwd=run_dir, env={**os.environ, **env}, start_new_session=True))
    return url, autopilot.endswith("ardupilot")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--autopilot", required=True,
                   choices=["ardupilot", "px4", "emulator-ardupilot", "emulator-px4"])
    p.add_argument("--out", default=None, help="keep the autopilot's log and result.json here")
    args = p.parse_args()
    reexec_in_private_netns()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="check-reorder-"))
    out.mkdir(parents=True, exist_ok=True)
    if args.autopilot == "px4":
        lock = px4_lock()  # noqa: F841 - one PX4 at a time; held until exit
    procs: list[subprocess.Popen] = []
    result: dict = {"autopilot": args.autopilot}
    v = None
    try:
        url, ardupilot = launch(args.autopilot, out, procs)
        v = Vehicle(url, ardupilot)
        take_off(v, result.setdefault("setup", {}))
        result["swap"] = run_swap(v)
        stream(v, 1.0, 0.0)
        result["stamps"] = run_stamps(v)
        result["hold"] = run_hold(v)
        if not ardupilot:
            v.command(176, 1, 4, 3)  # PX4: Hold, before its failsafe flies RTL
        result["setpoints_ignore_time_boot_ms"] = all(c["acted"] for c in result["stamps"].values())
        pairs = result["swap"]["pairs"]
        result["late_setpoint_acts"] = f"{sum(p['late_acted'] for p in pairs)}/{len(pairs)} pairs"
    finally:
        if v is not None:
            v.close()
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
    print_figures(result)
    text = json.dumps(result, indent=1)
    (out / "result.json").write_text(text)
    print(text)
    return 0


def print_figures(r: dict) -> None:
    print(f"== {r['autopilot']}: setup {r.get('setup')}")
    for pr in r.get("swap", {}).get("pairs", []):
        print(f"swap k={pr['k']:2d} gap {pr['gap_ms']:3d} ms: target order {pr['target_order']}, "
              f"late one acted {pr['late_acted']} for {pr['late_shown_ms']} ms "
              f"(arrival order predicts {pr['expected_if_arrival_order_ms']} ms)")
    for name, c in r.get("stamps", {}).items():
        print(f"stamp {name:17s}: acted {c['acted']} ({c['samples']} target samples)")
    h = r.get("hold", {})
    print(f"hold: old vx=-0.5 on target from {h.get('target_minus_0_5_from_s')} s to "
          f"{h.get('target_minus_0_5_until_s')} s after it arrived, then {h.get('target_after')}; "
          f"vx {h.get('vx_at_s')}; modes {h.get('modes')}")


if __name__ == "__main__":
    sys.exit(main())
