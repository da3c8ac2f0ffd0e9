"""The companion's options: command line, TOML config file (same keys, underscores or dashes),
validation with one-line messages naming the option."""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path

from daif_mav.core import CONTROLLERS, line_path, paper_line, WaypointPath
from daif_mav.core.mission import load_mission, MissionError
from daif_mav.errors import UsageError
from daif_mav.outputs import check_file
from daif_mav.link import expand_connection, parse_connection
from daif_mav.link.signing import load_signing_key

from .profile_file import ProfileError, load_profile

#: what --controller flies: every controller of the registry, and ``onboard`` (the autopilot's
#: own loop tracks the streamed target position + velocity)
CONTROLLER_NAMES = (*CONTROLLERS, "onboard")
SETPOINTS = ("velocity", "acceleration")
AUTOPILOTS = ("auto", "px4", "ardupilot")


#: --model choices
MODELS = ("auto", "autopilot", "lag")
#: --viewer choices (none: no viewer)
VIEWERS = ("spawn", "serve")
#: --fallback choices (daif_mav.companion.fallback.FALLBACKS)
FALLBACKS = ("onboard", "hold", "off")


class ConfigError(UsageError):
    """A user mistake in an option or the config file."""


@dataclass
class CompanionConfig:
    connect: str = "udpin://0.0.0.0:14540"
    controller: str = "daif"
    setpoint: str = "velocity"
    path: str = "paper"
    altitude: float = 5.0
    speed: float = 1.0
    delay: str = "auto"
    arm: bool = False
    serve: bool = False
    duration: float | None = None
    rrd: str | None = None
    viewer: str | None = None
    serve_host: str = "127.0.0.1"
    tlog: str | None = None
    metrics: str | None = None
    sysid: int = 245
    target_sysid: str | None = None  # one system id, or with --fleet a list "1,2,5" (TOML: a list)
    target_compid: int = 1
    autopilot: str = "auto"
    max_speed: float = 5.0
    max_accel: float = 2.5
    rate: float = 50.0
    telemetry_timeout: float = 0.5
    connect_timeout: float = 30.0
    ready_timeout: float = 300.0
    settle: float = 5.0
    k1: float | None = None
    k2: float | None = None
    profile: str | None = None
    model_lag: float | None = None
    model_dead_time: float | None = None
    disturbance_rw: float | None = None
    model: str = "auto"
    quiet: bool = False
    path_offset: str | None = None
    fleet: bool = False
    fleet_file: str | None = None
    fleet_spacing: float = 0.0
    min_separation: float | None = None
    separation_hold: bool = False
    workers: int = 1
    approach_speed: float = 2.0
    max_approach: float = 500.0
    end_action: str = "plan"
    acceptance: float = 1.0
    fence: str = "auto"
    fallback: str = "onboard"
    max_horizon: float = 1.5
    signing_key: str | None = field(default=None, repr=False)  # never shown: key material
    # -- set by validate(), not options (copied by dataclasses.replace) ----------------------
    #: the --profile file's validated numbers
    profile_values: dict | None = field(default=None, repr=False, compare=False, metadata={"derived": True})
    #: the --path plan file's Mission (lat/lon)
    mission: object = field(default=None, repr=False, compare=False, metadata={"derived": True})

    # -- derived ---------------------------------------------------------------------------
    @property
    def fixed_delay_s(self) -> float | None:
        return None if self.delay == "auto" else float(self.delay)

    @property
    def is_mission(self) -> bool:
        """``--path`` is a mission: ``autopilot``, a QGroundControl .plan or a QGC WPL file."""
        return self.path == "autopilot" or mission_file(self.path)

    def make_path(self) -> WaypointPath:
        if self.is_mission:
            raise ValueError(f"{self.path}: a mission's path is built in flight, from the autopilot's origin")
        path = build_path(self.path, self.speed)
        if self.path_offset:
            path = shift_path(path, parse_offset(self.path_offset))
        return path

    @property
    def target_sysids(self) -> tuple[int, ...] | None:
        """``--target-sysid`` as system ids (None: every autopilot heard / the first one)."""
        v = self.target_sysid
        if v is None:
            return None
        if isinstance(v, (list, tuple)):
            return tuple(int(x) for x in v)
        if isinstance(v, int):
            return (v,)
        return tuple(int(x) for x in str(v).split(","))

    def validate(self) -> "CompanionConfig":
        try:
            for text in expand_connection(self.connect):
                parse_connection(text)
        except ValueError as exc:
            raise ConfigError(f"--connect: {exc}".replace("--connect: --connect:", "--connect:")) from None
        if self.controller not in CONTROLLER_NAMES:
            raise ConfigError(f"--controller must be one of {', '.join(CONTROLLER_NAMES)}, got {self.controller!r}")
        if self.setpoint not in SETPOINTS:
            raise ConfigError(f"--setpoint must be velocity or acceleration, got {self.setpoint!r}")
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError(f"--autopilot must be auto, px4 or ardupilot, got {self.autopilot!r}")
        if self.delay != "auto":
            try:
                d = float(self.delay)
            except ValueError:
                raise ConfigError(f"--delay must be 'auto' or seconds, got {self.delay!r}") from None
            if not (math.isfinite(d) and 0 <= d < 10):
                raise ConfigError(f"--delay must be between 0 and 10 s, got {self.delay!r}")
        positive = ("speed", "max_speed", "max_accel", "rate", "telemetry_timeout", "connect_timeout",
                    "ready_timeout")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"--{name.replace('_', '-')} must be a positive number, got {v!r}")
        for name in ("altitude", "settle", "duration", "k1", "k2", "model_lag", "model_dead_time", "disturbance_rw",
                     "fleet_spacing", "min_separation"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"--{name.replace('_', '-')} must be a number >= 0, got {v!r}")
        if self.rate > 1000:
            raise ConfigError(f"--rate must be <= 1000 Hz, got {self.rate}")
        if not (isinstance(self.sysid, int) and 1 <= self.sysid <= 255):
            raise ConfigError(f"--sysid must be between 1 and 255, got {self.sysid!r}")
        try:
            ids = self.target_sysids
        except (TypeError, ValueError):
            raise ConfigError(f"--target-sysid must be system ids 1..255 (with --fleet a list "
                              f"like 1,2,5), got {self.target_sysid!r}") from None
        if ids is not None:
            if not ids or any(not 1 <= i <= 255 for i in ids) or len(set(ids)) != len(ids):
                raise ConfigError(f"--target-sysid must be distinct system ids 1..255, got {self.target_sysid!r}")
            if len(ids) > 1 and not self.fleet:
                raise ConfigError(f"--target-sysid {self.target_sysid} names several vehicles: add --fleet")
        if self.path_offset is not None:
            try:
                parse_offset(self.path_offset)
            except ValueError as exc:
                raise ConfigError(f"--path-offset: {exc}") from None
        if not (isinstance(self.workers, int) and 1 <= self.workers <= 64):
            raise ConfigError(f"--workers must be between 1 and 64, got {self.workers!r}")
        if self.workers > 1 and not self.fleet:
            raise ConfigError("--workers shards a fleet: add --fleet")
        if self.serve and self.fleet:
            raise ConfigError("--serve flies one vehicle, segment after segment: no --fleet")
        if self.separation_hold and not self.min_separation:
            raise ConfigError("--separation-hold needs --min-separation M")
        if (self.fleet_file or self.min_separation) and not self.fleet:
            raise ConfigError(f"--{'fleet-file' if self.fleet_file else 'min-separation'} applies to a fleet: add --fleet")
        if self.signing_key is not None:
            try:
                load_signing_key(self.signing_key)
            except ValueError as exc:
                raise ConfigError(f"--signing-key: {exc}") from None
        if self.fallback not in FALLBACKS:
            raise ConfigError(f"--fallback must be one of {', '.join(FALLBACKS)}, got {self.fallback!r}")
        if not (isinstance(self.max_horizon, (int, float)) and 0.05 <= self.max_horizon <= 30):
            raise ConfigError(f"--max-horizon must be between 0.05 and 30 s, got {self.max_horizon!r}")
        if self.model not in MODELS:
            raise ConfigError(f"--model must be one of {', '.join(MODELS)}, got {self.model!r}")
        for name in ("metrics", "tlog", "rrd"):  # written at the end, or all along: checked now
            check_file(f"--{name}", getattr(self, name))
        if self.viewer not in (None, *VIEWERS):
            raise ConfigError(f"--viewer must be spawn or serve, got {self.viewer!r}")
        self.profile_values = None
        if self.profile is not None:
            try:
                self.profile_values = load_profile(self.profile)
            except ProfileError as exc:
                raise ConfigError(str(exc)) from None
            ap = self.profile_values.get("autopilot")
            if ap is not None and self.autopilot not in ("auto", ap):
                raise ConfigError(f"--profile {self.profile}: identified on {ap}, but --autopilot is {self.autopilot}")
            if self.setpoint != self.profile_values["setpoint"]:
                raise ConfigError(f"--profile {self.profile}: identified with {self.profile_values['setpoint']} "
                                  f"setpoints, but --setpoint is {self.setpoint}")
        self.mission = None
        for name in ("approach_speed", "max_approach", "acceptance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"--{name.replace('_', '-')} must be a positive number, got {v!r}")
        if self.end_action not in END_ACTIONS:
            raise ConfigError(f"--end-action must be one of {', '.join(END_ACTIONS)}, got {self.end_action!r}")
        if self.fence not in FENCES:
            raise ConfigError(f"--fence must be one of {', '.join(FENCES)}, got {self.fence!r}")
        if self.is_mission:
            if self.serve:
                raise ConfigError(f"--serve re-flies a plain path in each segment; --path {self.path} is a mission, "
                                  "flown once: no --serve")
            if self.fleet:
                raise ConfigError("--path: a mission flies one vehicle (no --fleet)")
            if self.path != "autopilot":
                try:
                    self.mission = load_mission(self.path, Path(self.path).read_text())
                except OSError as exc:
                    raise ConfigError(f"--path {self.path}: {exc.strerror}") from None
                except MissionError as exc:
                    raise ConfigError(f"--path: {exc}") from None
            elif self.fence == "plan":
                raise ConfigError("--fence plan: --path autopilot has no plan (use --fence autopilot)")
            return self
        if self.fence == "plan":
            raise ConfigError(f"--fence plan: --path {self.path} is not a plan (use --fence autopilot)")
        try:
            self.make_path()
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--path: {exc}") from None
        return self


END_ACTIONS = ("plan", "hold", "land", "rtl")
FENCES = ("auto", "plan", "autopilot", "none")


def mission_file(spec: str) -> bool:
    """A QGroundControl .plan (JSON) or QGC WPL file, by its start."""
    p = Path(spec)
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as fh:
            head = fh.read(64).lstrip()
    except OSError:
        return False
    return head.startswith(b"{") or head.startswith(b"QGC WPL")


def parse_offset(text) -> tuple[float, float]:
    """``"N,E"`` (metres) or a 2-list, as (north, east)."""
    parts = text if isinstance(text, (list, tuple)) else str(text).split(",")
    try:
        n, e = (float(v) for v in parts)
    except (TypeError, ValueError):
        raise ValueError(f"expected N,E in metres, got {text!r}") from None
    if not (math.isfinite(n) and math.isfinite(e)):
        raise ValueError(f"expected finite N,E in metres, got {text!r}")
    return n, e


def shift_path(path: WaypointPath, offset_ne: tuple[float, float]) -> WaypointPath:
    """The same path moved by ``offset_ne`` (north, east) metres."""
    pts = path.points.copy()
    pts[:, 0] += offset_ne[0]
    pts[:, 1] += offset_ne[1]
    return WaypointPath(pts, path.speed_mps, path.t0_s, extend=path.extend)


def build_path(spec: str, speed_mps: float) -> WaypointPath:
    """``paper`` | ``line:N0,E0,N1,E1`` (endless line through two points) | a waypoint file."""
    if spec == "paper":
        return paper_line(speed_mps)
    if spec.startswith("line:"):
        try:
            n0, e0, n1, e1 = (float(v) for v in spec[5:].split(","))
        except ValueError:
            raise ValueError(f"expected line:N0,E0,N1,E1 in metres, got {spec!r}") from None
        return line_path((n0, e0), (n1 - n0, e1 - e0), speed_mps)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"{spec!r} is not 'paper', 'line:N0,E0,N1,E1', 'autopilot' or a waypoint, .plan or "
                         ".waypoints file")
    return WaypointPath.from_file(path, speed_mps)


HELP = {
    "connect": "MAVLink connection: udpin://0.0.0.0:14540, udp://:14540, 127.0.0.1:14550 (UDP, listening), udpout:HOST:PORT, tcp:HOST:5760, /dev/ttyACM0, /dev/ttyUSB0,57600, COM3, serial:/dev/ttyUSB0:921600; a fleet: a port range udpin://0.0.0.0:14541-14550 (one port per vehicle) or several separated by spaces",
    "controller": "the controller flown (default daif); onboard: the autopilot's own loop tracks the streamed target position + velocity",
    "setpoint": "the setpoints sent (default velocity)",
    "path": "'paper' (the paper's line, default), 'line:N0,E0,N1,E1', a waypoint file (lines 'north,east[,down]' in m from home), a mission in lat/lon: a QGroundControl .plan or QGC WPL 110 .waypoints file, or 'autopilot' (the mission uploaded to the autopilot, downloaded at start)",
    "altitude": "flight altitude above home in m (default 5)",
    "speed": "speed of the target point along the path in m/s (default 1)",
    "delay": "predictor horizon: 'auto' (measured with TIMESYNC + telemetry timestamps, default) or a fixed total delay in s",
    "arm": "arm, take off and switch to OFFBOARD/GUIDED itself (default: wait for the operator to)",
    "serve": "stay up across flights (a service): after an operator's takeover wait for the hand-back (the setpoint mode again), after a link outage or an autopilot restart wait for it, then fly a new segment of the metrics; arms on its own only with --arm, at the start and after an autopilot restart; runs until Ctrl-C / SIGTERM (--connect-timeout and --ready-timeout then only retry)",
    "duration": "stop tracking after this many seconds of flight time (default: until Ctrl-C; with --serve: each segment's)",
    "rrd": "record the rerun dashboard to this .rrd file",
    "viewer": "rerun viewer: 'spawn' (native window, where a display exists) or 'serve' (web viewer on --serve-host)",
    "serve_host": "address --viewer serve listens on (default 127.0.0.1: this machine only; 0.0.0.0: every interface)",
    "tlog": "write every MAVLink message both ways to this .tlog file",
    "metrics": "write the flight's metrics to this JSON file at the end",
    "sysid": "this companion's MAVLink system id (default 245)",
    "target_sysid": "autopilot system id to fly (default: the first autopilot heard); with --fleet a list, e.g. 1,2,5 (default: every autopilot heard)",
    "target_compid": "autopilot component id (default 1)",
    "autopilot": "the autopilot's family (default auto: from its HEARTBEAT)",
    "max_speed": "clamp of every velocity command, m/s (default 5)",
    "max_accel": "clamp of every acceleration command, m/s^2 (default 2.5)",
    "rate": "LOCAL_POSITION_NED rate to ask for, Hz (default 50)",
    "telemetry_timeout": "no telemetry for this long (s) -> stop commanding motion (default 0.5)",
    "connect_timeout": "how long to wait for the autopilot's first HEARTBEAT, s (default 30)",
    "ready_timeout": "after the HEARTBEAT, how long to wait (while the autopilot keeps talking) for a position estimate, TIMESYNC and, with --arm, arming: a cold-booted ArduCopter needs ~40 s (default 300)",
    "settle": "metrics ignore the first seconds of tracking (default 5)",
    "k1": "override the PI integral gain of the setpoint profile",
    "k2": "override the PI proportional gain of the setpoint profile",
    "profile": "a profile TOML written by `daif-mav identify`: its dead_time_s and lag_s replace the built-in profile's (--model-lag / --model-dead-time still win)",
    "model_lag": "override the modelled velocity-loop lag, s",
    "model_dead_time": "override the modelled autopilot dead time, s",
    "disturbance_rw": "daif+: random-walk density of the inferred disturbance, (m/s^2)^2/s (base, default 1e-4; it speeds up only while the model cannot explain the innovations)",
    "model": "what daif, daif+ and smith predict with: autopilot (its shaper and loops, read from its parameters at start), lag (dead time + first-order lag), or auto (default: autopilot for ArduPilot velocity setpoints and for missions, lag otherwise, and with --profile, --model-lag or --model-dead-time)",
    "quiet": "no live status line",
    "path_offset": "move the path by N,E metres (the vehicle's own local frame)",
    "fleet": "fly every autopilot heard (or those of --target-sysid), each with its own controller, clock, sequence and failsafe",
    "fleet_file": "TOML file of per-vehicle options: [vehicles.<sysid>] path, altitude, speed, controller, offset, home, ... ([defaults] for all)",
    "fleet_spacing": "vehicles sharing one home: system id s flies the path moved (s - 1) x this many metres to the right of its first leg (default 0: each flies the path in its own local frame, apart by their homes)",
    "min_separation": "warn when two vehicles' predicted positions (common frame) come within this many metres",
    "separation_hold": "with --min-separation: the higher system id of each close pair holds (zero velocity) until they are apart",
    "workers": "with --fleet: shard the vehicles over K processes behind one link (default 1)",
    "approach_speed": "a path that starts more than 2 m from the vehicle is approached first, straight, at this speed in m/s (default 2); then the target sets off",
    "max_approach": "refuse a path whose start is farther than this from the vehicle, m (default 500)",
    "end_action": "at the end of a mission (or of --duration): plan (the mission's last item: RTL, LAND, else hold; default), hold, land or rtl",
    "acceptance": "a mission waypoint's acceptance radius when the plan gives none, m (default 1): corners are turned within half of it",
    "fence": "geofence as a hard limit: auto (the plan's, or with --path autopilot the autopilot's; default), plan, autopilot (download mission type 1) or none",
    "fallback": "when the link is beyond what the controller can fly (horizon past --max-horizon, jitter past half the law's delay margin, a telemetry gap over 0.5 s, half the telemetry lost): onboard (default: stream the target's position + velocity for the autopilot's own loop), hold (zero velocity) or off (only say so); the controller again after 3 s back inside",
    "max_horizon": "the longest prediction horizon (telemetry age + uplink + the autopilot's dead time, s) the controller flies with before --fallback (default 1.5)",
    "signing_key": "MAVLink 2 signing: 64 hex digits or a key file with mode 0600; unsigned or replayed telemetry is ignored (counted)",
}


def option_fields() -> list:
    """The fields of :class:`CompanionConfig` that are options (not what ``validate()`` derives)."""
    return [f for f in fields(CompanionConfig) if not f.metadata.get("derived")]


def choices() -> dict[str, tuple]:
    """The options with a fixed set of values (shown in --help as ``{a,b,c}``)."""
    return {"controller": CONTROLLER_NAMES, "setpoint": SETPOINTS, "autopilot": AUTOPILOTS, "model": MODELS,
            "viewer": VIEWERS, "end_action": END_ACTIONS, "fence": FENCES, "fallback": FALLBACKS}


def add_arguments(p: argparse.ArgumentParser, only: tuple[str, ...] | None = None) -> None:
    """One option per CompanionConfig field (``only``: just those, no --config); defaults are
    None so a config file can fill them."""
    if only is None:
        p.add_argument("--config", help="TOML file whose keys match these options (command line wins)")
    for f in option_fields():
        if only is not None and f.name not in only:
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.type in (bool, "bool"):
            p.add_argument(flag, action="store_true", default=None, help=HELP[f.name])
        else:
            kind = {"int": int, "int | None": int, "float": float, "float | None": float}.get(str(f.type), str)
            listed = choices().get(f.name)
            metavar = "{" + ",".join(listed) + "}" if listed else f.name.upper()
            p.add_argument(flag, type=kind, default=None, metavar=metavar, help=HELP[f.name])


#: the service's config file (contrib/daif-mav.service passes it with --config)
DEFAULT_CONFIG_PATH = "/etc/daif-mav/companion.toml"
#: options that name files: relative in a config file, they are relative to that file
PATH_OPTIONS = ("tlog", "metrics", "rrd", "profile", "fleet_file", "path", "signing_key")


def resolve_config_path(name: str, value, base: Path):
    """A config file's ``value`` for option ``name``, a relative file name resolved against the
    file's folder ``base`` (``path``: only a file, not ``paper``, ``autopilot`` or ``line:...``;
    ``signing_key``: only a key file, not 64 hex digits)."""
    if name not in PATH_OPTIONS or not isinstance(value, str) or not value:
        return value
    if name == "path" and (value in ("paper", "autopilot") or value.startswith("line:")):
        return value
    if name == "signing_key" and len(value) == 64 and all(ch in "0123456789abcdefABCDEF" for ch in value):
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else base / p)


def from_args(args: argparse.Namespace) -> CompanionConfig:
    """Defaults < config file < command line."""
    values = {}
    names = {f.name: f for f in option_fields()}
    if getattr(args, "config", None):
        try:
            data = tomllib.loads(Path(args.config).read_text())
        except OSError as exc:
            raise ConfigError(f"--config {args.config}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--config {args.config}: not valid TOML ({exc})") from None
        base = Path(args.config).resolve().parent
        for key, value in data.items():
            name = key.replace("-", "_")
            if name not in names:
                raise ConfigError(f"--config {args.config}: unknown key {key!r}")
            values[name] = resolve_config_path(name, value, base)
    for name in names:
        v = getattr(args, name, None)
        if v is not None:
            values[name] = v
    if "delay" in values:
        values["delay"] = str(values["delay"])
    return CompanionConfig(**values).validate()
