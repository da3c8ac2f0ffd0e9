"""Fly the companion against a REAL autopilot SITL build, through `daif-mav proxy`, and print
what happened as JSON: exit status, metrics, every sent setpoint's bound (from the tlog), and the
operator's takeover as the companion's tlog saw it.

The SITL binaries are not part of this project: build them yourself and point at them with

    DAIF_ARDUCOPTER=/path/to/ardupilot/build/sitl/bin/arducopter
        (defaults file: DAIF_ARDUCOPTER_DEFAULTS, else Tools/autotest/default_params/copter.parm
         beside the build)
    DAIF_PX4=/path/to/PX4-Autopilot/build/px4_sitl_default   (its bin/px4 and etc/; SIH airframe 10040)

SITL listens on all interfaces, so this script runs everything (SITL, proxy, companion, the
operator's client) in a private network namespace: it re-executes itself under `unshare -n`
(root, or unprivileged user namespaces) unless it already sees nothing but loopback.

    python -m daif_mav.real_sitl --autopilot ardupilot --controller daif --duration 30
    python -m daif_mav.real_sitl --autopilot px4 --takeover-after 8
    python -m daif_mav.real_sitl --autopilot ardupilot --wind 6,90,15   # 6 m/s from 90 deg at +15 s
    python -m daif_mav.real_sitl --autopilot px4 --identify             # `daif-mav identify` live, then from the logs
    python -m daif_mav.real_sitl --autopilot ardupilot --identify-logs  # a companion flight, identified from its logs
    python -m daif_mav.real_sitl --autopilot ardupilot --duration 300 -- --path examples/mission-ardupilot-sitl.plan
    python -m daif_mav.real_sitl --autopilot ardupilot --duration 300 --upload examples/mission-ardupilot-sitl.plan -- --path autopilot
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from daif_mav.link import free_udp_port
from daif_mav.sim.wind import wind_from

HOME = "-35.363261,149.165230,584,353"


def only_loopback() -> bool:
    return [n for n in os.listdir("/sys/class/net") if n != "lo"] == []


def reexec_in_private_netns() -> None:
    if only_loopback() or os.environ.get("DAIF_NETNS_DONE"):
        return
    if shutil.which("unshare") is None:
        sys.exit("real_sitl: needs `unshare` (util-linux) to keep SITL off the network")
    main = sys.modules["__main__"]
    spec = getattr(main, "__spec__", None)
    # run as `python -m daif_mav.real_sitl` (or another module): re-run the module, not its file
    argv = [sys.executable, "-m", spec.name, *sys.argv[1:]] if spec is not None else [sys.executable, *sys.argv]
    inner = " ".join(shlex.quote(a) for a in argv)
    env = dict(os.environ, DAIF_NETNS_DONE="1")
    os.execvpe("unshare", ["unshare", "-n", "bash", "-c", f"ip link set lo up && exec {inner}"], env)


def arducopter_command(run_dir: Path) -> tuple[list[str], dict]:
    binary = os.environ.get("DAIF_ARDUCOPTER")
    if not binary or not os.access(binary, os.X_OK):
        raise SystemExit("real_sitl: set DAIF_ARDUCOPTER to an arducopter SITL binary")
    defaults = os.environ.get("DAIF_ARDUCOPTER_DEFAULTS") or str(
        Path(binary).resolve().parents[3] / "Tools/autotest/default_params/copter.parm")
    if not Path(defaults).is_file():
        raise SystemExit(f"real_sitl: no copter defaults file at {defaults} (set DAIF_ARDUCOPTER_DEFAULTS)")
    return [binary, "--model", "+", "--speedup", "1", "--defaults", defaults, "-I0", "--home", HOME, "-w"], {}


def px4_command(run_dir: Path) -> tuple[list[str], dict]:
    build = os.environ.get("DAIF_PX4")
    if not build or not os.access(Path(build) / "bin/px4", os.X_OK):
        raise SystemExit("real_sitl: set DAIF_PX4 to a PX4 px4_sitl_default build directory")
    build = Path(build).resolve()
    env = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx", "HEADLESS": "1"}
    return [str(build / "bin/px4"), "-d", str(build / "etc")], env


def px4_lock():
    """PX4 SITL instance 0 owns a UNIX socket under /tmp whatever the network namespace: one PX4
    at a time on this machine. Returns the open lock file (held while it stays open)."""
    import fcntl
    lock = open(os.path.join(tempfile.gettempdir(), "daif-real-sitl-px4.lock"), "w")
    fcntl.flock(lock, fcntl.LOCK_EX)
    return lock


# where each SITL serves MAVLink: the companion's port (behind the proxy) and the operator's
LINKS = {
    "ardupilot": {"autopilot": "tcp:127.0.0.1:5760", "operator": "tcp:127.0.0.1:5762", "rtl": ("RTL", 6, 0),
                  "upload": "tcp:127.0.0.1:5762"},  # before the operator connects there
    "px4": {"autopilot": "udpin:127.0.0.1:14540", "operator": "udpin:127.0.0.1:14550", "rtl": ("RTL", 4, 5),
            "upload": "udpin:127.0.0.1:14550"},
}


class Operator:
    """A second MAVLink client straight on the SITL (a GCS beside the companion)."""

    def __init__(self, url: str):
        from pymavlink import mavutil
        self.mavutil = mavutil
        deadline = time.monotonic() + 120
        while True:
            try:
                self.conn = mavutil.mavlink_connection(url, source_system=250, source_component=190,
                                                       autoreconnect=True)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        self.modes: list[tuple[float, int]] = []
        self._stop = False
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        last = None
        while not self._stop:
            try:
                m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            except Exception:  # noqa: BLE001 - a dropped TCP link reconnects
                time.sleep(0.1)
                continue
            if m is not None and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                if m.custom_mode != last:
                    self.modes.append((time.time(), m.custom_mode))
                    last = m.custom_mode

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)

    def ack(self, cmd: int, *params: float, timeout_s: float = 2.0):
        """COMMAND_LONG and its COMMAND_ACK result (None: no answer)."""
        self.conn.mav.command_long_send(1, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            m = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == cmd:
                return m.result
        return None

    def fly(self, autopilot: str, companion_log: Path) -> dict:
        """The operator's flow: once the companion waits for the operator, arm (retried until
        the autopilot is ready), take off, and hand over in GUIDED / OFFBOARD."""
        self.stop_watching()  # this client now reads its own ACKs
        deadline = time.time() + 180
        while "waiting for the operator" not in companion_log.read_text(errors="replace"):
            if time.time() > deadline:
                return {"error": "the companion never waited for the operator"}
            time.sleep(0.2)
        steps = self.arm(autopilot, deadline)
        time.sleep(3.0)  # armed on the ground: the companion must not fly yet
        steps["phase_on_ground"] = companion_log.read_text(errors="replace").count("tracking with")
        steps.update(self.take_off(autopilot))
        return steps

    def stop_watching(self) -> None:
        """Stop the HEARTBEAT watcher: the caller reads the connection from now on."""
        self._stop = True
        self.thread.join(1.0)

    def arm(self, autopilot: str, deadline: float) -> dict:
        """GUIDED first on ArduCopter, then arm, retried until the autopilot accepts (or the
        ``deadline``, a time.time())."""
        steps = {}
        if autopilot == "ardupilot":
            steps["guided"] = self.ack(176, 1, 4)
        while self.ack(400, 1) != 0 and time.time() < deadline:  # MAV_CMD_COMPONENT_ARM_DISARM
            time.sleep(1.0)
        steps["armed_s"] = time.time()
        return steps

    def take_off(self, autopilot: str) -> dict:
        """ArduCopter: NAV_TAKEOFF to 5 m in GUIDED. PX4: NAV_TAKEOFF to its default altitude,
        then OFFBOARD (setpoints must already stream: the caller's job)."""
        steps = {}
        if autopilot == "ardupilot":
            steps["takeoff"] = self.ack(22, 0, 0, 0, 0, 0, 0, 5.0)  # MAV_CMD_NAV_TAKEOFF, relative
        else:
            steps["takeoff"] = self.ack(22, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
            time.sleep(8.0)  # PX4 climbs to its default takeoff altitude, then holds
            steps["offboard"] = self.ack(176, 1, 6, 0)
        return steps

    def param_set(self, name: str, value: float) -> None:
        self.conn.mav.param_set_send(1, 1, name.encode(), float(value),
                                     self.mavutil.mavlink.MAV_PARAM_TYPE_REAL32)

    def close(self) -> None:
        self._stop = True
        self.thread.join(1.0)
        self.conn.close()


def analyse_tlog(path: Path, takeover_mode: int | None, max_speed: float, max_accel: float) -> dict:
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path))
    out = {"setpoints": 0, "max_speed_m_s": 0.0, "max_accel_m_s2": 0.0, "non_finite": 0,
           "over_limit": 0, "takeover_heartbeat_unix_s": None, "last_setpoint_unix_s": None,
           "sent_after_takeover": [], "first_setpoint_altitude_m": None}
    altitude = None
    while (m := log.recv_match()) is not None:
        t = m.get_type()
        if t == "BAD_DATA":
            continue
        src = m.get_srcSystem()
        if t == "LOCAL_POSITION_NED" and src == 1:
            altitude = -m.z
        if (t == "HEARTBEAT" and src == 1 and takeover_mode is not None
                and out["takeover_heartbeat_unix_s"] is None and m.custom_mode == takeover_mode):
            out["takeover_heartbeat_unix_s"] = m._timestamp
        if src != 245:
            continue
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            if out["setpoints"] == 0:
                out["first_setpoint_altitude_m"] = altitude
            out["setpoints"] += 1
            out["last_setpoint_unix_s"] = m._timestamp
            v = (m.vx, m.vy, m.vz)
            a = (m.afx, m.afy, m.afz)
            if not all(math.isfinite(x) for x in (*v, *a, m.x, m.y, m.z)):
                out["non_finite"] += 1
                continue
            speed, accel = math.sqrt(sum(x * x for x in v)), math.sqrt(sum(x * x for x in a))
            out["max_speed_m_s"] = max(out["max_speed_m_s"], speed)
            out["max_accel_m_s2"] = max(out["max_accel_m_s2"], accel)
            out["over_limit"] += int(speed > max_speed + 1e-4 or accel > max_accel + 1e-4)
        if out["takeover_heartbeat_unix_s"] is not None and t in (
                "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "COMMAND_INT", "SET_MODE"):
            out["sent_after_takeover"].append(t)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--autopilot", choices=sorted(LINKS), required=True)
    p.add_argument("--controller", default="daif")
    p.add_argument("--duration", type=float, default=30.0, help="seconds of tracking (default 30)")
    p.add_argument("--latency", type=float, default=0.15, help="proxy latency each way, s (default 0.15)")
    p.add_argument("--jitter", type=float, default=0.0)
    p.add_argument("--trace", default=None, metavar="FILE|NAME",
                   help="the proxy replays this recorded delay instead of --latency (daif-mav proxy --trace)")
    p.add_argument("--takeover-after", type=float, default=None,
                   help="the operator switches to RTL this many seconds after tracking starts")
    p.add_argument("--interrupt-after", type=float, default=None, help="Ctrl-C the companion after this many s of tracking")
    p.add_argument("--wind", default=None, help="SPEED,FROM_DEG,AT_S[,FOR_S]: a wind step at AT_S of tracking "
                   "(calm again FOR_S later, if given: a gust that comes and goes): ArduCopter's "
                   "SIM_WIND_* (the speed asked for at every altitude: SIM_WIND_T 1, SIM_WIND_TC 0.1), PX4 SIH's "
                   "SIH_WIND_N / SIH_WIND_E")
    p.add_argument("--turbulence", type=float, default=None,
                   help="ArduCopter: SIM_WIND_TURB (m/s) from the start, with --wind's mean speed")
    p.add_argument("--operator-flies", action="store_true",
                   help="the companion runs without --arm: the operator's client arms, takes off and hands over")
    p.add_argument("--start-delay", type=float, default=1.5, help="companion starts this long after SITL (s)")
    p.add_argument("--out", default=None, help="keep SITL/proxy/companion logs, tlog and metrics here")
    p.add_argument("--identify", action="store_true",
                   help="run `daif-mav identify` (a <= 10 s step excitation) instead of the companion, "
                        "then identify again from its tlog and from the autopilot's own log (.bin / .ulg)")
    p.add_argument("--identify-logs", action="store_true",
                   help="after the companion's flight, identify from its tlog and the autopilot's own log")
    p.add_argument("--upload", default=None, metavar="PLAN",
                   help="before the companion starts, upload this QGC plan's mission and fence to the SITL "
                        "(`daif-mav mission upload`, on a GCS port): fly it with `-- --path autopilot`")
    p.add_argument("companion_args", nargs="*", help="more `daif-mav companion` options (after --)")
    args = p.parse_args()
    reexec_in_private_netns()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="real-sitl-"))
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / "sitl-run"
    run_dir.mkdir(exist_ok=True)
    cmd, env = (arducopter_command if args.autopilot == "ardupilot" else px4_command)(run_dir)
    if args.autopilot == "px4":
        lock = px4_lock()  # noqa: F841 - held until exit
    links = LINKS[args.autopilot]
    procs: list[subprocess.Popen] = []
    logs = []

    def start(name, argv, extra_env=None, cwd=None):
        fh = open(out / f"{name}.log", "w")
        logs.append(fh)
        proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                cwd=cwd, env={**os.environ, **(extra_env or {})}, start_new_session=True)
        procs.append(proc)
        return proc

    result: dict = {"autopilot": args.autopilot, "controller": args.controller, "latency_s": args.latency}
    operator = None
    t_boot = time.time()
    try:
        start("sitl", cmd, env, cwd=run_dir)
        port = free_udp_port()
        daif = [sys.executable, "-m", "daif_mav"]
        start("proxy", daif + ["proxy", f"udpout:127.0.0.1:{port}", links["autopilot"],
                               "--latency", str(args.latency), "--jitter", str(args.jitter),
                               *(["--trace", args.trace] if args.trace else [])])
        time.sleep(max(0.0, args.start_delay - (time.time() - t_boot)))
        if args.identify:
            companion_cmd = daif + ["identify", "--connect", f"udpin:127.0.0.1:{port}",
                                    *([] if args.operator_flies else ["--arm"]), "--json",
                                    "--out", str(out / "profile.toml"), "--tlog", str(out / "flight.tlog"),
                                    "--quiet", *args.companion_args]
        else:
            companion_cmd = daif + ["companion", "--connect", f"udpin:127.0.0.1:{port}",
                                    *([] if args.operator_flies else ["--arm"]),
                                    "--controller", args.controller, "--duration", str(args.duration),
                                    "--metrics", str(out / "metrics.json"), "--tlog", str(out / "flight.tlog"),
                                    "--quiet", *args.companion_args]
        if args.upload:  # SITL runs once the proxy connects to it; uploaded before the companion
            # starts: PX4 SIH has a position estimate at once, and the companion asks for the
            # mission as soon as it has one (started beside the upload it found none)
            up = subprocess.run(daif + ["mission", "upload", args.upload, "--connect", links["upload"],
                                        "--timeout", "90"], capture_output=True, text=True, timeout=180)
            result["upload"] = {"exit_status": up.returncode, "output": (up.stdout + up.stderr).strip()}
        result["companion_started_s"] = round(time.time() - t_boot, 2)
        companion = start("companion", companion_cmd)
        operator = Operator(links["operator"])
        if args.operator_flies:
            result["operator"] = operator.fly(args.autopilot, out / "companion.log")
        log_path = out / "companion.log"
        t_track = None
        actions = []
        if args.takeover_after is not None:
            actions.append((args.takeover_after, "takeover"))
        if args.interrupt_after is not None:
            actions.append((args.interrupt_after, "interrupt"))
        if args.wind:
            speed, direction, at, *lasting = (float(v) for v in args.wind.split(","))
            actions.append((at, "wind"))
            if lasting:
                actions.append((at + lasting[0], "calm"))
            if args.autopilot == "ardupilot":
                # the wind asked for, as a step: SITL's default SIM_WIND_T scales the speed by
                # sqrt(altitude / 60 m) below 60 m (6 m/s is ~1.7 m/s at 5 m) and SIM_WIND_TC
                # slews it in over seconds
                operator.param_set("SIM_WIND_T", 1)
                operator.param_set("SIM_WIND_TC", 0.1)
                if args.turbulence is not None:
                    operator.param_set("SIM_WIND_TURB", args.turbulence)
        actions.sort()
        deadline = time.time() + 400 + args.duration
        while companion.poll() is None and time.time() < deadline:
            time.sleep(0.02)
            if t_track is None and "tracking with" in log_path.read_text(errors="replace"):
                t_track = time.time()
                result["tracking_after_boot_s"] = round(t_track - t_boot, 2)
            while t_track is not None and actions and time.time() - t_track >= actions[0][0]:
                _, what = actions.pop(0)
                if what == "takeover":
                    name, main_mode, sub = links["rtl"]
                    result["takeover_sent_unix_s"] = time.time()
                    operator.command(176, 1, main_mode, sub)  # MAV_CMD_DO_SET_MODE
                elif what == "interrupt":
                    companion.send_signal(signal.SIGINT)
                elif what in ("wind", "calm"):
                    spd = speed if what == "wind" else 0.0
                    if args.autopilot == "ardupilot":
                        operator.param_set("SIM_WIND_DIR", direction)
                        operator.param_set("SIM_WIND_SPD", spd)
                    else:   # SIH: the air's velocity, NED (from FROM_DEG: blowing the other way)
                        vn, ve, _ = wind_from(spd, direction)
                        operator.param_set("SIH_WIND_N", vn)
                        operator.param_set("SIH_WIND_E", ve)
                    result[f"{what}_set_at_tracking_s"] = round(time.time() - t_track, 2)
        if companion.poll() is None:
            companion.send_signal(signal.SIGINT)
            companion.wait(10)
            result["timed_out"] = True
        result["exit_status"] = companion.returncode
        metrics = out / "metrics.json"
        result["metrics"] = json.loads(metrics.read_text()) if metrics.is_file() else None
        takeover_mode = None
        if args.takeover_after is not None:
            name, main_mode, sub = links["rtl"]
            takeover_mode = main_mode if args.autopilot == "ardupilot" else (main_mode << 16) | (sub << 24)
            seen = [t for t, m in operator.modes if m == takeover_mode]
            result["takeover_at_autopilot_unix_s"] = seen[0] if seen else None
        cfg_speed = float(_opt(args.companion_args, "--max-speed", 5.0))
        cfg_accel = float(_opt(args.companion_args, "--max-accel", 2.5))
        if (out / "flight.tlog").is_file():
            result["tlog"] = analyse_tlog(out / "flight.tlog", takeover_mode, cfg_speed, cfg_accel)
            tl = result["tlog"]
            if takeover_mode is not None and tl["takeover_heartbeat_unix_s"] and tl["last_setpoint_unix_s"]:
                result["stop_after_notice_s"] = tl["last_setpoint_unix_s"] - tl["takeover_heartbeat_unix_s"]
                if result.get("takeover_at_autopilot_unix_s"):
                    result["stop_after_change_s"] = tl["last_setpoint_unix_s"] - result["takeover_at_autopilot_unix_s"]
        if args.identify or args.identify_logs:
            result["identify"] = identify_results(out, run_dir, args.identify, daif)
        result["final_modes"] = [m for _, m in operator.modes[-3:]]
        result["out"] = str(out)
    finally:
        if operator is not None:
            operator.close()
        stop_processes(procs, logs)
    text = json.dumps(result, indent=2)
    (out / "result.json").write_text(text)
    print(text)
    return 0


def stop_processes(procs: list, logs: list) -> None:
    """SIGTERM the process groups started (newest first), SIGKILL what is left after 10 s,
    close the log files."""
    for proc in reversed(procs):
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    for fh in logs:
        fh.close()


def _json_in(text: str):
    """The JSON document `daif-mav identify --json` printed (amid the companion's log lines)."""
    start, end = text.find("\n{"), text.rfind("}")
    if start < 0 or end < start:
        return None
    try:
        return json.loads(text[start:end + 1])
    except ValueError:
        return None


def identify_results(out: Path, run_dir: Path, live: bool, daif: list[str]) -> dict:
    """`daif-mav identify`'s answers: live (from the companion's log), from the flight's tlog and
    from the autopilot's own newest log (ArduPilot logs/*.BIN, PX4 **/*.ulg under its run dir)."""
    res = {}
    if live:
        res["live"] = _json_in((out / "companion.log").read_text(errors="replace"))
    logs = {"tlog": out / "flight.tlog"}
    own = sorted([*run_dir.rglob("*.BIN"), *run_dir.rglob("*.bin"), *run_dir.rglob("*.ulg")],
                 key=lambda q: q.stat().st_mtime)
    if own:
        logs["autopilot_log"] = own[-1]
    for name, path in logs.items():
        if not path.is_file():
            res[name] = {"error": f"no {path}"}
            continue
        proc = subprocess.run(daif + ["identify", "--log", str(path), "--json", "--out", str(out / f"profile-{name}.toml")],
                              capture_output=True, text=True, timeout=300)
        res[name] = _json_in("\n" + proc.stdout) or {"error": (proc.stderr or proc.stdout).strip()[-500:]}
        res[name]["log"] = str(path)
    return res


def _opt(argv: list[str], name: str, default):
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(name + "="):
            return a.split("=", 1)[1]
    return default


if __name__ == "__main__":
    sys.exit(main())
