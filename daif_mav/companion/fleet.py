"""A fleet behind one companion: per-vehicle options (the fleet file), the default path offset,
the connection list, the minimum-separation watch, the fleet's metrics and status line.

Fleet file (TOML, ``--fleet-file``)::

    [defaults]            # any of the per-vehicle keys, for every vehicle
    altitude = 8
    [vehicles.1]
    path = "line:0,0,200,0"
    speed = 2.0
    [vehicles.2]
    controller = "pi"
    offset = [0, 15]      # path moved 15 m east (north, east, m; its own local frame)
    home = [0, 40]        # its home in the fleet's common frame (north, east, m), for the
                          # separation watch (default: from HOME_POSITION / GLOBAL_POSITION_INT)

Offset rule: each vehicle flies the path in its own local frame (its home is the origin), so
the fleet flies the same path moved by each vehicle's home (an emulated fleet's homes are a grid
apart; real vehicles start from their own spots). Vehicles that share one home (separate
``daif-mav sim`` processes, say) need ``--fleet-spacing M``: system id ``s`` then flies the path
moved ``(s - 1) * M`` metres to the right of the path's first leg. A vehicle's ``offset`` in the
fleet file replaces the rule for it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np

from daif_mav.core.geodesy import WGS84_A, flat_ne, flat_offset
from daif_mav.link import timebase

from .config import CompanionConfig, ConfigError, build_path, parse_offset
from .flight import DONE, TAKEN_OVER, TRACKING

#: options a fleet file may set per vehicle (and in [defaults])
VEHICLE_KEYS = ("path", "altitude", "speed", "controller", "setpoint", "autopilot", "duration",
                "max_speed", "max_accel", "k1", "k2", "model_lag", "model_dead_time",
                "disturbance_rw", "profile", "settle", "telemetry_timeout", "offset", "home")


def _right_of_first_leg(cfg: CompanionConfig) -> np.ndarray:
    """Unit vector (north, east) to the right of the path's first leg."""
    pts = build_path(cfg.path, cfg.speed).points
    d = pts[1, :2] - pts[0, :2]
    n = float(np.hypot(*d))
    if n == 0:
        return np.array([0.0, 1.0])
    return np.array([-d[1], d[0]]) / n


class FleetSpec:
    """Per-vehicle options: the base config, changed by the fleet file's ``[defaults]`` and
    ``[vehicles.<sysid>]`` tables, with the default path offset (module docstring)."""

    def __init__(self, base: CompanionConfig, defaults: dict | None = None,
                 vehicles: dict[int, dict] | None = None, source: str = "--fleet-file"):
        self.base = base
        self.defaults = dict(defaults or {})
        self.vehicles = {int(k): dict(v) for k, v in (vehicles or {}).items()}
        self.source = source
        self._configs: dict[int, CompanionConfig] = {}
        self.homes_ne: dict[int, tuple[float, float]] = {}
        for sysid in self.vehicles:  # every listed vehicle's options are checked now
            self.config_for(sysid)
        self.config_for(0)  # and the defaults (system id 0: no vehicle has it)

    @classmethod
    def load(cls, cfg: CompanionConfig) -> "FleetSpec":
        """From ``cfg.fleet_file`` (none: every vehicle on ``cfg`` with the offset rule).
        Raises :class:`ConfigError` naming the file and the key."""
        if not cfg.fleet_file:
            return cls(cfg)
        name = cfg.fleet_file
        src = f"--fleet-file {name}"
        try:
            data = tomllib.loads(Path(name).read_text())
        except OSError as exc:
            raise ConfigError(f"{src}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{src}: not valid TOML ({exc})") from None
        for key in data:
            if key not in ("defaults", "vehicles"):
                raise ConfigError(f"{src}: unknown key {key!r} (expected [defaults] and [vehicles.<sysid>])")
        defaults = data.get("defaults", {})
        if not isinstance(defaults, dict):
            raise ConfigError(f"{src}: 'defaults' must be a table")
        vehicles = {}
        table = data.get("vehicles", {})
        if not isinstance(table, dict):
            raise ConfigError(f"{src}: 'vehicles' must be tables [vehicles.<sysid>]")
        for key, value in table.items():
            if not key.isdigit() or not 1 <= int(key) <= 255:
                raise ConfigError(f"{src}: vehicles.{key}: a system id 1..255 is expected")
            if not isinstance(value, dict):
                raise ConfigError(f"{src}: vehicles.{key} must be a table")
            vehicles[int(key)] = value
        return cls(cfg, defaults, vehicles, src)

    def _options(self, sysid: int) -> tuple[dict, str]:
        opts, where = dict(self.defaults), "defaults"
        if sysid in self.vehicles:
            opts.update(self.vehicles[sysid])
            where = f"vehicles.{sysid}"
        return opts, where

    def config_for(self, sysid: int) -> CompanionConfig:
        """The options of vehicle ``sysid`` (cached; :class:`ConfigError` naming the key)."""
        if sysid in self._configs:
            return self._configs[sysid]
        opts, where = self._options(sysid)
        changes = {}
        for key, value in opts.items():
            name = key.replace("-", "_")
            if name not in VEHICLE_KEYS:
                raise ConfigError(f"{self.source}: unknown key {where}.{key} "
                                  f"(per-vehicle keys: {', '.join(VEHICLE_KEYS)})")
            if name in ("offset", "home"):
                try:
                    parse_offset(value)
                except ValueError as exc:
                    raise ConfigError(f"{self.source}: {where}.{key}: {exc}") from None
                continue
            changes[name] = value
        try:
            cfg = replace(self.base, **changes, fleet_file=None, metrics=None, tlog=None, rrd=None,
                          viewer=None).validate()
        except (ConfigError, TypeError) as exc:
            msg = str(exc)
            for name in changes:
                msg = msg.replace(f"--{name.replace('_', '-')}", f"{where}.{name}")
            raise ConfigError(f"{self.source}: {msg}") from None
        if "offset" in opts:
            offset = parse_offset(opts["offset"])
        else:
            offset = tuple(float(x) for x in max(sysid - 1, 0) * self.base.fleet_spacing * _right_of_first_leg(cfg))
        if any(offset):
            base_offset = parse_offset(cfg.path_offset) if cfg.path_offset else (0.0, 0.0)
            cfg = replace(cfg, path_offset=f"{base_offset[0] + offset[0]!r},{base_offset[1] + offset[1]!r}")
        if "home" in opts:
            self.homes_ne[sysid] = parse_offset(opts["home"])
        self._configs[sysid] = cfg
        return cfg


# -- the common frame ------------------------------------------------------------------------
def home_from_global(lat_deg: float, lon_deg: float, pos_ned) -> tuple[float, float]:
    """Home (lat, lon) from a GLOBAL_POSITION_INT fix and the local position at that time
    (flat earth: a fleet spans kilometres, not hundreds)."""
    home_lat = lat_deg - math.degrees(pos_ned[0] / WGS84_A)
    return home_lat, flat_offset(home_lat, lon_deg, 0.0, -pos_ned[1])[1]


def ne_of(lat_lon: tuple[float, float], ref: tuple[float, float]) -> tuple[float, float]:
    """(north, east) metres of ``lat_lon`` from ``ref`` (flat earth)."""
    return flat_ne(lat_lon, ref)


def homes_ne(vehicles: dict, fleet: FleetSpec | None = None) -> dict[int, tuple[float, float]]:
    """Each vehicle's home in the fleet's common frame (north, east m): the fleet file's
    ``home``, else its HOME_POSITION (or GLOBAL_POSITION_INT minus the local position) from the
    home of the lowest system id that has one (the frame's origin); else the origin."""
    fixed = fleet.homes_ne if fleet is not None else {}
    with_home = sorted(s for s, v in vehicles.items() if v.home_lat_lon is not None)
    ref = vehicles[with_home[0]].home_lat_lon if with_home else None
    out = {}
    for s, v in vehicles.items():
        if s in fixed:
            out[s] = fixed[s]
        elif v.home_lat_lon is not None:
            out[s] = ne_of(v.home_lat_lon, ref)
        else:
            out[s] = (0.0, 0.0)
    return out


def close_pairs(positions: np.ndarray, min_m: float) -> list[tuple[int, int, float]]:
    """Index pairs ``(i, j, distance)``, i < j, of rows of ``positions`` (k, 3) closer than ``min_m``."""
    if len(positions) < 2:
        return []
    d = np.linalg.norm(positions[:, None, :] - positions[None, :, :], axis=-1)
    i, j = np.nonzero(np.triu(d < min_m, 1))
    return [(int(a), int(b), float(d[a, b])) for a, b in zip(i, j)]


#: a vehicle of a close pair moving towards the other faster than this is held (m/s)
CLOSING_M_S = 0.1
#: a held vehicle is released once its pairs have been apart this long (s): a hold takes the
#: uplink, the dead time and the lag to act, and a release at the first sample apart would let it
#: accelerate back into the conflict before the stop had taken hold
RELEASE_AFTER_S = 1.0


def _closing_m_s(velocity, towards) -> float:
    """Speed along ``towards`` (a vector; 0 when it or the velocity is unknown or zero)."""
    norm = float(np.linalg.norm(towards))
    if velocity is None or norm == 0.0:
        return 0.0
    return float(np.dot(velocity, towards)) / norm


class SeparationWatch:
    """Warns when two tracking vehicles' predicted stopping points (``Vehicle.stop_point_ned``:
    each controller's delay-horizon prediction plus its braking distance, where the vehicle
    would come to rest if told to stop now; in the fleet's common frame) come within
    ``min_m``; with ``hold``, each vehicle of such a pair that is closing on the other (its
    velocity towards the other's stopping point above CLOSING_M_S) holds (zero velocity), and
    when neither is, the higher system id does, until the pair is ``min_m`` apart again; the
    other flies on, so the conflict clears. A hold acts only once it has crossed the uplink and
    the autopilot's loop: judging by where the vehicles would stop, not where they will be, and
    stopping whichever closes (a held vehicle in the lower's way would otherwise be flown into),
    is what keeps a fast closing pair apart.

    Common frame: each vehicle's local position plus its home, from the fleet file's ``home``,
    else from HOME_POSITION (or GLOBAL_POSITION_INT minus the local position) relative to the
    home of the lowest system id that has one; a vehicle without either counts as at the origin.
    """

    def __init__(self, min_m: float, hold: bool, say, release_after_s: float = RELEASE_AFTER_S):
        self.min_m, self.hold, self.say = float(min_m), bool(hold), say
        self.release_after_s = float(release_after_s)
        self._apart_since: dict[int, float] = {}  # held vehicle -> when its conflicts cleared
        self.active: set[tuple[int, int]] = set()
        self.warnings = 0
        self.held: set[int] = set()
        self.min_distance_m: float | None = None

    def check(self, vehicles: dict, fleet: FleetSpec | None = None, now_s: float | None = None) -> None:
        ids = [s for s, v in vehicles.items() if v.phase == TRACKING and v.stop_point_ned is not None]
        homes = homes_ne(vehicles, fleet)
        pos = np.array([[vehicles[s].stop_point_ned[0] + homes[s][0], vehicles[s].stop_point_ned[1] + homes[s][1],
                         vehicles[s].stop_point_ned[2]] for s in ids]).reshape(-1, 3)
        now, held = set(), set()
        for i, j, dist in close_pairs(pos, self.min_m):
            pair = (min(ids[i], ids[j]), max(ids[i], ids[j]))
            now.add(pair)
            closing = [s for s, other in ((ids[i], pos[j] - pos[i]), (ids[j], pos[i] - pos[j]))
                       if _closing_m_s(vehicles[s].velocity_ned, other) > CLOSING_M_S]
            stop = sorted(closing or [pair[1]])
            held.update(stop)
            self.min_distance_m = dist if self.min_distance_m is None else min(self.min_distance_m, dist)
            if pair not in self.active:
                self.warnings += 1
                act = (f": vehicle{'s' * (len(stop) > 1)} {' and '.join(map(str, stop))} "
                       f"hold{'s' * (len(stop) == 1)}") if self.hold else ""
                self.say(f"separation: vehicles {pair[0]} and {pair[1]} predicted {dist:.1f} m apart "
                         f"(< --min-separation {self.min_m:g} m){act}", "separation", "WARN")
        for pair in self.active - now:
            self.say(f"separation: vehicles {pair[0]} and {pair[1]} apart again", "separation")
        self.active = now
        held = held if self.hold else set()
        now_s = timebase.monotonic() if now_s is None else now_s
        keep = set()
        for s in self.held - held:  # its conflicts cleared: released once apart for release_after_s
            if now_s - self._apart_since.setdefault(s, now_s) < self.release_after_s:
                keep.add(s)
        for s in list(self._apart_since):  # in conflict again, or released: the clock stops
            if s in held or s not in keep:
                del self._apart_since[s]
        held |= keep
        for s, v in vehicles.items():
            v.held = s in held
        self.held = held


# -- output ------------------------------------------------------------------------------------
def vehicle_documents(vehicles: dict) -> list[dict]:
    """Each vehicle's metrics document, by system id, with its id, autopilot, final phase,
    error, exit reason and the number of scored cross-track samples."""
    docs = []
    for sysid in sorted(vehicles):
        v = vehicles[sysid]
        doc = {"sysid": sysid, "autopilot": v.flavour, "phase": v.phase, "error": v.error,
               "exit_reason": v.exit_reason, "cross_track_samples": v.metrics.cross.n}
        doc.update(v.document())
        docs.append(doc)
    return docs


def fleet_document(docs: list[dict], cpu_s: float, wall_s: float, separation: SeparationWatch | None = None,
                   workers: int = 1) -> dict:
    """``{"vehicles": docs, "fleet": {...}}`` from the vehicles' documents
    (:func:`vehicle_documents`, maybe from several workers): pooled RMS and max cross-track,
    the worst p99 loop latency (and whose), the least setpoints per telemetry sample, companion
    CPU seconds (every process) and CPU per vehicle-sample (every sample received)."""
    docs = sorted(docs, key=lambda d: d["sysid"])
    p99 = [(d["loop_latency_ms_p99"], d["sysid"]) for d in docs if d["loop_latency_ms_p99"] is not None]
    sps = [d["setpoints_per_sample"] for d in docs if d["setpoints_per_sample"] is not None]
    cross = [d["max_cross_track_m"] for d in docs if d["max_cross_track_m"] is not None]
    scored = [(d["rms_cross_track_m"], d["cross_track_samples"]) for d in docs if d["rms_cross_track_m"] is not None]
    n_scored = sum(n for _, n in scored)
    received = sum(d["telemetry_received"] for d in docs)
    worst = max(p99) if p99 else (None, None)
    fleet = {
        "vehicles": len(docs),
        "tracked": len(scored),
        "errors": sum(1 for d in docs if d["error"]),
        "takeovers": sum(1 for d in docs if d["operator_takeover"]),
        "rms_cross_track_m": math.sqrt(sum(r * r * n for r, n in scored) / n_scored) if n_scored else None,
        "max_cross_track_m": max(cross) if cross else None,
        "worst_loop_latency_ms_p99": worst[0],
        "worst_loop_latency_sysid": worst[1],
        "setpoints_per_sample_min": min(sps) if sps else None,
        "telemetry_received": received,
        "frames_lost": sum(d["frames_lost"] for d in docs),
        "companion_cpu_s": cpu_s,
        "cpu_us_per_vehicle_sample": 1e6 * cpu_s / received if received else None,
        "wall_s": wall_s,
        "workers": workers,
        "separation_warnings": separation.warnings if separation is not None else None,
        "min_predicted_separation_m": separation.min_distance_m if separation is not None else None,
    }
    return {"vehicles": docs, "fleet": fleet}


def fleet_status_line(vehicles: dict) -> str:
    """One line (< 80 columns): vehicles per state, fleet cross-track, the worst loop latency
    since the last line, telemetry received."""
    vs = list(vehicles.values())
    trk = sum(1 for v in vs if v.phase == TRACKING and not v.failsafe and not v.held)
    fs = sum(1 for v in vs if v.phase == TRACKING and v.failsafe)
    held = sum(1 for v in vs if v.phase == TRACKING and v.held)
    off = sum(1 for v in vs if v.phase in (TAKEN_OVER, DONE))
    other = len(vs) - trk - fs - held - off
    last = [abs(v.metrics.cross.last) for v in vs if v.phase == TRACKING and v.metrics.cross.last is not None]
    worst_ms = 0.0
    for v in vs:
        worst_ms = max(worst_ms, v.metrics.window_latency_max_ms)
        v.metrics.window_latency_max_ms = 0.0
    rx = sum(v.metrics.received for v in vs)
    xt = f"xtrk max {max(last):5.2f} m" if last else "xtrk   -    "
    line = (f"fleet {len(vs)}: {trk} trk {fs} fs {held} hold {other} prep {off} off | {xt} | "
            f"lat {worst_ms:5.1f} ms | {rx} rx")
    return line[:79]
