"""Operators' missions, as they have them: parsing and conversion to the local frame, no I/O.

Three sources give the same :class:`Mission` (items in the MAVLink mission encoding, a fence,
rally points):

* a QGroundControl ``.plan`` (JSON): ``mission.items`` (simple items; complex items such as a
  survey are refused by name), ``geoFence`` (polygons and circles, inclusion or exclusion) and
  ``rallyPoints`` (:func:`parse_plan`);
* a ``QGC WPL 110`` ``.waypoints`` file, whose item 0 is the planned home (:func:`parse_wpl`);
* the items downloaded from an autopilot (:func:`from_items`).

:meth:`Mission.to_local` maps it onto the autopilot's local NED frame from its origin: the
waypoints to fly with their speeds, hold times and acceptance radii, the end action and the
fence (:class:`LocalMission`). What the companion does not fly is refused with a one-line
:class:`MissionError` naming the item, never skipped.

Commands flown: NAV_WAYPOINT (16; param 1 hold s, param 2 acceptance radius m), NAV_LOITER_TIME
(19; param 1 s), NAV_LOITER_UNLIM (17, last: hold there), NAV_RETURN_TO_LAUNCH (20, last: RTL),
NAV_LAND (21, last: fly there, land), NAV_TAKEOFF (22: its altitude), DO_CHANGE_SPEED (178;
param 2 m/s, from the next leg on). Frames: GLOBAL (0, 5: AMSL) and GLOBAL_RELATIVE_ALT (3, 6:
above home); terrain frames (10, 11) and local frames are refused by name.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from daif_mav.errors import MissionError

from .fence import Circle, Fence, Polygon
from .geodesy import geodetic_to_ned
from .mission_paths import SmoothPath

NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TURNS, NAV_LOITER_TIME = 16, 17, 18, 19
NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF, DO_CHANGE_SPEED = 20, 21, 22, 178
FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION = 5001, 5002
FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION, RALLY_POINT = 5003, 5004, 5100

#: MAV_CMD names of the commands the refusals name (the common ones of QGC plans)
COMMAND_NAMES = {
    16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 18: "NAV_LOITER_TURNS", 19: "NAV_LOITER_TIME",
    20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND", 22: "NAV_TAKEOFF", 30: "NAV_CONTINUE_AND_CHANGE_ALT",
    31: "NAV_LOITER_TO_ALT", 80: "NAV_ROI", 81: "NAV_PATHPLANNING", 82: "NAV_SPLINE_WAYPOINT",
    84: "NAV_VTOL_TAKEOFF", 85: "NAV_VTOL_LAND", 92: "NAV_GUIDED_ENABLE", 93: "NAV_DELAY",
    94: "NAV_PAYLOAD_PLACE", 112: "CONDITION_DELAY", 113: "CONDITION_CHANGE_ALT",
    114: "CONDITION_DISTANCE", 115: "CONDITION_YAW", 176: "DO_SET_MODE", 177: "DO_JUMP",
    178: "DO_CHANGE_SPEED", 179: "DO_SET_HOME", 181: "DO_SET_RELAY", 183: "DO_SET_SERVO",
    189: "DO_LAND_START", 195: "DO_SET_ROI_LOCATION", 197: "DO_SET_ROI_NONE", 201: "DO_SET_ROI",
    203: "DO_DIGICAM_CONTROL", 205: "DO_MOUNT_CONTROL", 206: "DO_SET_CAM_TRIGG_DIST",
    207: "DO_FENCE_ENABLE", 211: "DO_GRIPPER", 214: "DO_SET_CAM_TRIGG_INTERVAL",
    530: "SET_CAMERA_MODE", 2000: "IMAGE_START_CAPTURE", 2001: "IMAGE_STOP_CAPTURE",
    2500: "VIDEO_START_CAPTURE", 2501: "VIDEO_STOP_CAPTURE", 3000: "DO_VTOL_TRANSITION",
    5001: "NAV_FENCE_POLYGON_VERTEX_INCLUSION", 5002: "NAV_FENCE_POLYGON_VERTEX_EXCLUSION",
    5003: "NAV_FENCE_CIRCLE_INCLUSION", 5004: "NAV_FENCE_CIRCLE_EXCLUSION", 5100: "NAV_RALLY_POINT",
}
FLOWN = {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF,
         DO_CHANGE_SPEED}
#: commands that need a position (a waypoint without one is refused)
POSITIONAL = {NAV_WAYPOINT}
#: commands whose position may be left out (0, 0 or NaN: where the vehicle is then)
POSITION_OPTIONAL = {NAV_LOITER_TIME, NAV_LOITER_UNLIM, NAV_LAND, NAV_TAKEOFF}

FRAME_GLOBAL, FRAME_LOCAL_NED, FRAME_MISSION, FRAME_GLOBAL_RELATIVE_ALT = 0, 1, 2, 3
FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT, FRAME_TERRAIN, FRAME_TERRAIN_INT = 5, 6, 10, 11
FRAME_NAMES = {0: "GLOBAL", 1: "LOCAL_NED", 2: "MISSION", 3: "GLOBAL_RELATIVE_ALT", 4: "LOCAL_ENU",
               5: "GLOBAL_INT", 6: "GLOBAL_RELATIVE_ALT_INT", 7: "LOCAL_OFFSET_NED", 8: "BODY_NED",
               9: "BODY_OFFSET_NED", 10: "GLOBAL_TERRAIN_ALT", 11: "GLOBAL_TERRAIN_ALT_INT"}
AMSL_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_INT}
RELATIVE_FRAMES = {FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT}

END_ACTIONS = ("hold", "land", "rtl")
#: the most a waypoint's position may be from the origin (m): a plan for somewhere else
MAX_MISSION_RANGE_M = 50_000.0


def command_name(cmd: int) -> str:
    name = COMMAND_NAMES.get(cmd)
    return f"MAV_CMD_{name} ({cmd})" if name else f"unknown command id {cmd}"


@dataclass(frozen=True)
class MissionItem:
    """One mission item, MAVLink's encoding: command, frame, params 1-4, x = lat, y = lon
    (degrees), z = altitude (m, in ``frame``); ``where`` names it in messages."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    lat: float
    lon: float
    alt: float
    where: str

    @property
    def has_position(self) -> bool:
        return (math.isfinite(self.lat) and math.isfinite(self.lon)
                and not (self.lat == 0.0 and self.lon == 0.0))


@dataclass
class Mission:
    """Items, fence and rally points in lat/lon, as a plan or an autopilot has them."""

    source: str
    items: list[MissionItem]
    fence: list[Polygon | Circle] = field(default_factory=list)  # in lat/lon degrees (radius m)
    rally: list[tuple[float, float, float]] = field(default_factory=list)
    hover_speed_mps: float | None = None
    planned_home: tuple[float, float, float] | None = None

    def validate(self) -> "Mission":
        """Refuse (MissionError) what is not flown; returns self."""
        for it in self.items:
            if it.command not in FLOWN:
                raise MissionError(f"{it.where}: {command_name(it.command)} is not flown by the companion")
            if it.command in POSITIONAL and not it.has_position:
                raise MissionError(f"{it.where}: {command_name(it.command)} has no coordinates (lat/lon)")
            if it.command == DO_CHANGE_SPEED:
                continue
            if it.command in (NAV_RETURN_TO_LAUNCH,) or (it.command in POSITION_OPTIONAL and not it.has_position
                                                          and it.command != NAV_TAKEOFF):
                continue  # in place: no frame, no altitude needed
            if it.frame in (FRAME_TERRAIN, FRAME_TERRAIN_INT):
                raise MissionError(f"{it.where}: altitude frame {FRAME_NAMES[it.frame]} ({it.frame}) "
                                   "is not flown (the companion has no terrain data)")
            if it.frame not in AMSL_FRAMES | RELATIVE_FRAMES:
                raise MissionError(f"{it.where}: frame {FRAME_NAMES.get(it.frame, '?')} ({it.frame}) is not "
                                   "flown (use GLOBAL or GLOBAL_RELATIVE_ALT)")
            if not math.isfinite(it.alt) and it.command != NAV_RETURN_TO_LAUNCH:
                raise MissionError(f"{it.where}: {command_name(it.command)} has no altitude")
        ends = [i for i, it in enumerate(self.items)
                if it.command in (NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_LOITER_UNLIM)]
        if ends and ends[0] != len(self.items) - 1:
            it = self.items[ends[0]]
            raise MissionError(f"{it.where}: {command_name(it.command)} ends the mission, but items follow it")
        if not any(it.command in (NAV_WAYPOINT, NAV_LOITER_TIME, NAV_LAND, NAV_LOITER_UNLIM) and it.has_position
                   for it in self.items):
            raise MissionError(f"{self.source}: no waypoint to fly")
        for zone in self.fence:
            zone.check()
        return self

    def to_local(self, origin: tuple[float, float, float], home_alt_m: float | None = None,
                 speed_mps: float = 1.0, acceptance_m: float = 1.0) -> "LocalMission":
        """The mission in the local NED frame whose origin is ``origin`` (lat, lon degrees, alt
        AMSL m; the EKF origin). Relative altitudes are above ``home_alt_m`` (AMSL; default the
        origin's). ``speed_mps``: the first legs' speed without a plan speed (the plan's
        hoverSpeed wins); ``acceptance_m``: a waypoint's radius when its param 2 is 0."""
        lat0, lon0, alt0 = origin
        home_alt = alt0 if home_alt_m is None else home_alt_m
        speed = self.hover_speed_mps if self.hover_speed_mps else speed_mps
        wps: list[Waypoint] = []
        takeoff_alt = None
        end = "hold"
        for it in self.items:
            if it.command == DO_CHANGE_SPEED:
                if math.isfinite(it.params[1]) and it.params[1] > 0:
                    speed = float(it.params[1])
                elif it.params[1] not in (-1.0, -2.0):
                    raise MissionError(f"{it.where}: {command_name(it.command)} speed {it.params[1]!r} m/s "
                                       "must be positive (or -1: unchanged)")
                continue
            if it.command == NAV_RETURN_TO_LAUNCH:
                end = "rtl"
                continue
            alt_amsl = it.alt + (home_alt if it.frame in RELATIVE_FRAMES else 0.0)
            if it.command == NAV_TAKEOFF:
                takeoff_alt = alt_amsl - home_alt
                continue
            if it.has_position:
                n, e, d = geodetic_to_ned(it.lat, it.lon, alt_amsl, lat0, lon0, alt0)
                pos = np.array([float(n), float(e), float(d)])
                if math.hypot(pos[0], pos[1]) > MAX_MISSION_RANGE_M:
                    raise MissionError(f"{it.where}: {math.hypot(pos[0], pos[1]) / 1000:.0f} km from the "
                                       f"autopilot's origin (more than {MAX_MISSION_RANGE_M / 1000:g} km)")
            else:
                pos = None  # in place: where the vehicle is then
            hold = 0.0
            accept = acceptance_m
            if it.command == NAV_WAYPOINT:
                hold = it.params[0] if math.isfinite(it.params[0]) and it.params[0] > 0 else 0.0
                if math.isfinite(it.params[1]) and it.params[1] > 0:
                    accept = float(it.params[1])
            elif it.command == NAV_LOITER_TIME:
                hold = it.params[0] if math.isfinite(it.params[0]) and it.params[0] > 0 else 0.0
            if it.command == NAV_LAND:
                end = "land"
            elif it.command == NAV_LOITER_UNLIM:
                end = "hold"
            if pos is None:  # a loiter or land in place: a hold at the last waypoint, or the end
                if wps and hold:
                    w = wps[-1]
                    wps[-1] = Waypoint(w.ned, w.speed_mps, w.hold_s + hold, w.acceptance_m, w.where)
                continue
            if wps and np.linalg.norm(pos - wps[-1].ned) < 1e-6:
                wps[-1] = Waypoint(wps[-1].ned, wps[-1].speed_mps, wps[-1].hold_s + hold,
                                   min(wps[-1].acceptance_m, accept), wps[-1].where)
                continue
            wps.append(Waypoint(pos, speed, float(hold), float(accept), it.where))
        fence = Fence([z.to_local(lat0, lon0, alt0) for z in self.fence])
        rally = [np.array(geodetic_to_ned(la, lo, al + home_alt, lat0, lon0, alt0), dtype=float)
                 for la, lo, al in self.rally]
        return LocalMission(self.source, wps, end, takeoff_alt, fence, rally)


@dataclass(frozen=True)
class Waypoint:
    """A point to fly through (local NED, m): the speed of the leg that ends here, the hold
    there (s), its acceptance radius (m) and the item it comes from."""

    ned: np.ndarray
    speed_mps: float
    hold_s: float
    acceptance_m: float
    where: str


@dataclass
class LocalMission:
    """A mission in the local frame: waypoints, end action (hold / land / rtl), the takeoff
    altitude above home (None: not in the plan), the fence and the rally points."""

    source: str
    waypoints: list[Waypoint]
    end_action: str
    takeoff_alt_m: float | None
    fence: Fence
    rally: list[np.ndarray]


# -- parsers ---------------------------------------------------------------------------------
def _num(v) -> float:
    """A plan number: JSON null is NaN (QGC writes unused params as null)."""
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(v)
    return float(v)


def parse_plan(text: str, source: str = "plan") -> Mission:
    """A QGroundControl ``.plan`` (JSON, ``fileType`` "Plan")."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionError(f"{source}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionError(f"{source}: not a QGroundControl plan (no \"fileType\": \"Plan\")")
    mission = doc.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items"), list):
        raise MissionError(f"{source}: no mission.items list")
    items = []
    for i, raw in enumerate(mission["items"]):
        where = f"{source}: mission item {i + 1}"
        if not isinstance(raw, dict):
            raise MissionError(f"{where}: not an object")
        kind = raw.get("type")
        if kind == "ComplexItem":
            name = raw.get("complexItemType", "?")
            raise MissionError(f"{where}: complex item {name!r} is not flown (QGroundControl can turn it "
                               "into waypoints)")
        if kind != "SimpleItem":
            raise MissionError(f"{where}: unknown item type {kind!r}")
        where = f"{where} (doJumpId {raw['doJumpId']})" if isinstance(raw.get("doJumpId"), int) else where
        cmd, frame, params = raw.get("command"), raw.get("frame", FRAME_GLOBAL_RELATIVE_ALT), raw.get("params")
        if not isinstance(cmd, int) or isinstance(cmd, bool):
            raise MissionError(f"{where}: no command id")
        if not isinstance(frame, int) or not isinstance(params, list) or len(params) != 7:
            raise MissionError(f"{where}: {command_name(cmd)} needs a frame and 7 params")
        try:
            p = [_num(v) for v in params]
        except TypeError as exc:
            raise MissionError(f"{where}: {command_name(cmd)} has a non-number param {exc.args[0]!r}") from None
        items.append(MissionItem(cmd, frame, tuple(p[:4]), p[4], p[5], p[6], where))
    fence = _plan_fence(doc.get("geoFence"), source)
    rally = []
    rp = doc.get("rallyPoints")
    if isinstance(rp, dict):
        for k, pt in enumerate(rp.get("points", [])):
            try:
                la, lo, al = (_num(v) for v in pt)
            except (TypeError, ValueError):
                raise MissionError(f"{source}: rally point {k + 1} is not [lat, lon, alt]") from None
            rally.append((la, lo, al))
    hover = mission.get("hoverSpeed")
    home = mission.get("plannedHomePosition")
    planned = tuple(float(v) for v in home) if isinstance(home, list) and len(home) == 3 and all(
        isinstance(v, (int, float)) for v in home) else None
    return Mission(source, items, fence, rally,
                   float(hover) if isinstance(hover, (int, float)) and hover > 0 else None, planned).validate()


def _plan_fence(fence, source: str) -> list:
    zones: list = []
    if fence is None:
        return zones
    if not isinstance(fence, dict):
        raise MissionError(f"{source}: geoFence is not an object")
    for k, poly in enumerate(fence.get("polygons", [])):
        where = f"{source}: fence polygon {k + 1}"
        pts = poly.get("polygon") if isinstance(poly, dict) else None
        try:
            vertices = [(float(a), float(b)) for a, b in pts]
        except (TypeError, ValueError):
            raise MissionError(f"{where}: not a list of [lat, lon] vertices") from None
        zones.append(Polygon(vertices, bool(poly.get("inclusion", True)), where))
    for k, circ in enumerate(fence.get("circles", [])):
        where = f"{source}: fence circle {k + 1}"
        c = circ.get("circle") if isinstance(circ, dict) else None
        try:
            (la, lo), r = c["center"], float(c["radius"])
            center = (float(la), float(lo))
        except (TypeError, ValueError, KeyError):
            raise MissionError(f"{where}: needs a center [lat, lon] and a radius") from None
        zones.append(Circle(center, r, bool(circ.get("inclusion", True)), where))
    return zones


def parse_wpl(text: str, source: str = "waypoints") -> Mission:
    """A ``QGC WPL 110`` file: tab-separated ``seq current frame command p1 p2 p3 p4 lat lon alt
    autocontinue``; item 0 is the planned home (not flown)."""
    lines = text.splitlines()
    if not lines or not lines[0].strip().startswith("QGC WPL 110"):
        raise MissionError(f"{source}:1: not a 'QGC WPL 110' file")
    items, home = [], None
    for lineno, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        parts = line.split()
        where = f"{source}:{lineno}"
        if len(parts) != 12:
            raise MissionError(f"{where}: expected 12 fields (seq current frame command p1-p4 lat lon alt "
                               f"autocontinue), got {len(parts)}")
        try:
            seq, frame, cmd = int(parts[0]), int(parts[2]), int(parts[3])
            p = [float(v) for v in parts[4:11]]
        except ValueError:
            raise MissionError(f"{where}: not numbers") from None
        if seq == 0 and not items and home is None:
            home = (p[4], p[5], p[6])
            continue
        items.append(MissionItem(cmd, frame, tuple(p[:4]), p[4], p[5], p[6], f"{where} (item {seq})"))
    return Mission(source, items, planned_home=home).validate()


def from_items(items: list[MissionItem], fence_items: list[MissionItem] | None = None,
               rally_items: list[MissionItem] | None = None, source: str = "autopilot") -> Mission:
    """A mission downloaded from an autopilot (mission type 0; fence type 1, rally type 2), items
    as MissionItem (lat/lon in degrees)."""
    return Mission(source, list(items), fence_from_items(fence_items or [], source),
                   [(it.lat, it.lon, it.alt) for it in rally_items or []]).validate()


def fence_from_items(items: list[MissionItem], source: str = "autopilot") -> list:
    """Fence zones from mission-type-1 items: polygon vertices (param 1: the vertex count, the
    vertices of one polygon consecutive), circles (param 1: radius)."""
    zones: list = []
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (FENCE_CIRCLE_INCLUSION, FENCE_CIRCLE_EXCLUSION):
            zones.append(Circle((it.lat, it.lon), it.params[0], it.command == FENCE_CIRCLE_INCLUSION, it.where))
            i += 1
        elif it.command in (FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION):
            n = int(it.params[0]) if math.isfinite(it.params[0]) else 0
            group = items[i:i + n]
            if n < 3 or len(group) < n or any(g.command != it.command for g in group):
                raise MissionError(f"{it.where}: fence polygon of {n} vertices is not a closed polygon")
            zones.append(Polygon([(g.lat, g.lon) for g in group], it.command == FENCE_POLYGON_INCLUSION,
                                 it.where))
            i += n
        elif it.command == RALLY_POINT:
            i += 1
        else:
            raise MissionError(f"{it.where}: {command_name(it.command)} is not a fence item")
    return zones


def fence_to_items(zones: list) -> list[tuple[int, float, float, float]]:
    """Fence zones (lat/lon) as mission-type-1 items: (command, param 1, lat, lon)."""
    out = []
    for z in zones:
        if isinstance(z, Circle):
            out.append((FENCE_CIRCLE_INCLUSION if z.inclusion else FENCE_CIRCLE_EXCLUSION, z.radius_m, *z.center))
        else:
            cmd = FENCE_POLYGON_INCLUSION if z.inclusion else FENCE_POLYGON_EXCLUSION
            out += [(cmd, float(len(z.vertices)), la, lo) for la, lo in z.vertices]
    return out


def load_mission(path: str, text: str) -> Mission:
    """A plan file's mission, by its content: JSON (a .plan) or QGC WPL."""
    head = text.lstrip()[:20]
    if head.startswith("QGC WPL"):
        return parse_wpl(text, path)
    return parse_plan(text, path)


# -- flying it ---------------------------------------------------------------------------------
def mission_path(mission: LocalMission, start=None, accel_m_s2: float = 1.0):
    """The :class:`~daif_mav.core.mission_paths.SmoothPath` through a local mission's waypoints (3-D),
    each leg at its plan speed. ``start`` (NED): where the vehicle is, the first point when the
    mission's first waypoint is a loiter or land in place (None: not needed)."""
    wps = mission.waypoints
    if len(wps) < 2:
        if start is None or not wps:
            raise MissionError(f"{mission.source}: a mission path needs at least two waypoints")
        wps = [Waypoint(np.asarray(start, dtype=float), wps[0].speed_mps, 0.0, wps[0].acceptance_m, "start")] + wps
    path = SmoothPath([w.ned for w in wps], [w.speed_mps for w in wps[1:]], accel_m_s2,
                      holds_s=[w.hold_s for w in wps], acceptance_m=[w.acceptance_m for w in wps])
    path.waypoints = wps
    return path
