"""The mission side of a vehicle's flight (:class:`MissionFlight`, one per :class:`~daif_mav.companion.vehicle.Vehicle`).

* **prepare** (before the flight is built): the local frame's origin (GPS_GLOBAL_ORIGIN, else
  HOME_POSITION), the mission (the ``--path`` plan, or ``--path autopilot``: downloaded with the
  mission protocol) and the fence (the plan's, or the autopilot's mission type 1), in the local
  NED frame; the path through the waypoints (:class:`~daif_mav.core.mission_paths.SmoothPath`);
* **check_start**: a path starting farther than ``--max-approach`` is refused (exit 2);
* **begin** (tracking starts): a start more than :data:`APPROACH_MIN_M` away is approached
  first (:class:`~daif_mav.core.mission_paths.ApproachedPath`, at ``--approach-speed``);
* **guard** (every control step, before the setpoint leaves; :mod:`.fence_guard`): the
  predicted stopping point of the command (the vehicle's shared prediction,
  ``Vehicle.predicted_stop``) must stay inside the fence, else the vehicle holds at the
  boundary until the path is back inside;
* **step** (after each step): the current item (MISSION_CURRENT + STATUSTEXT to the GCS, an
  event on the dashboard), per-leg figures, the end of the mission;
* **end_action** (the vehicle's finish): hold, land or RTL, from the plan or ``--end-action``.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from daif_mav.core.fence import Fence
from daif_mav.core.mission import (MissionError, MissionItem, from_items, fence_from_items,
                                   mission_path)
from daif_mav.core.mission_progress import MissionProgress
from daif_mav.core.mission_paths import ApproachedPath
from daif_mav.errors import CompanionError, PathRefused
from daif_mav.link import mavlink as mav, timebase
from daif_mav.link.mission import FENCE, MISSION, MissionClient, MissionTransferError, is_mission_message

from .fence_guard import APPROACH_MIN_M, PATH_ACCEL_SHARE, FenceGuard

#: after the target reached the mission's end, how long (s) the vehicle has to reach the last
#: waypoint before the mission counts as complete anyway
COMPLETE_GRACE_S = 10.0
#: how long (s) the origin (GPS_GLOBAL_ORIGIN / HOME_POSITION) may take to come
ORIGIN_TIMEOUT_S = 30.0


class MissionFlight:
    """Everything mission-like of one vehicle's flight; inactive (no cost) on a plain path."""

    def __init__(self, vehicle):
        self.v = vehicle
        self.cfg = vehicle.cfg
        self.path = None            # the mission's SmoothPath (None: the --path is not a mission)
        self.local = None           # its LocalMission
        self.progress: MissionProgress | None = None
        self.fence: Fence | None = None
        self.guard: FenceGuard | None = None  # holds the vehicle at the fence (with a fence)
        self.origin: tuple[float, float, float] | None = None        # GPS_GLOBAL_ORIGIN
        self.home: tuple[float, float, float] | None = None          # HOME_POSITION
        self.client: MissionClient | None = None
        self.active = False         # an approach or a mission is flown
        self.approach_s = 0.0
        self.approach = None        # {"distance_m", "speed_mps", "duration_s", "saturations"}
        self.end = None             # the end action taken: {"action", "result", "accepted"}
        self._end_wanted: str | None = None
        self._complete_said = False
        self.lag_s = 0.0
        self.skip_until_t_s = -math.inf  # autopilot time: approaching (no path metrics) until then

    # -- messages ----------------------------------------------------------------------------
    def on_message(self, msg) -> bool:
        """The vehicle's messages of the mission protocol and the origin; True if taken."""
        mid = msg.get_msgId()
        if mid == mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            self.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:  # (the vehicle also reads it)
            self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)
        elif is_mission_message(msg):
            if self.client is not None:
                self.client.feed(msg)
        else:
            return False
        return True

    def say(self, text: str, level: str = "INFO") -> None:
        self.v.say(text, "mission", level)

    def statustext(self, text: str) -> None:
        self.v.send(mav.MAVLink_statustext_message(mav.MAV_SEVERITY_INFO, text.encode()[:50]))

    # -- before the flight -------------------------------------------------------------------
    def _client(self) -> MissionClient:
        v = self.v
        if self.client is None:
            self.client = MissionClient(
                v.send, v.target_sysid or 1, self.cfg.target_compid,
                timeout_s=lambda: max(0.5, 4.0 * (v.clock.rtt_s or 0.0) / max(v.clock.rate, 1e-3)))
        return self.client

    def _wants_autopilot_fence(self) -> bool:
        return self.cfg.fence == "autopilot" or (self.cfg.fence == "auto" and self.cfg.path == "autopilot")

    async def prepare(self, ready_by: float) -> None:
        """Origin, mission, fence and path, before the flight is built (nothing for a plain path
        without ``--fence autopilot``). Raises ``PathRefused`` for a mission that cannot be flown."""
        cfg, v = self.cfg, self.v
        autopilot_fence = self._wants_autopilot_fence()
        if not cfg.is_mission and not autopilot_fence:
            return
        await self._wait_origin(min(ready_by, timebase.monotonic() + ORIGIN_TIMEOUT_S))
        origin = self.origin or self.home
        home_alt = self.home[2] if self.home is not None else origin[2]
        self.say(f"local origin {origin[0]:.7f}, {origin[1]:.7f}, {origin[2]:.1f} m AMSL "
                  f"({'EKF origin' if self.origin else 'home'})")
        try:
            if cfg.path == "autopilot":
                mission = await self._download_mission()
            else:
                mission = cfg.mission
            fence_zones = []
            if autopilot_fence:
                fence_zones = await self._download_fence()
            elif mission is not None and cfg.fence in ("auto", "plan"):
                fence_zones = mission.fence
        except (MissionTransferError, MissionError) as exc:
            raise PathRefused(f"--path {cfg.path}: {exc}") from None
        self.fence = Fence([z.to_local(*origin) for z in fence_zones]) if fence_zones else None
        self.guard = FenceGuard(self, self.fence) if self.fence else None
        if self.fence:
            kinds = [("inclusion" if z.inclusion else "exclusion") + (" circle" if hasattr(z, "radius_m") else
                     " polygon") for z in self.fence.zones]
            self.say(f"fence: {', '.join(kinds)} (a hard limit: the vehicle holds at it)")
        if mission is None:
            return
        try:
            self.local = mission.to_local(origin, home_alt, cfg.speed, cfg.acceptance)
            pos = v.telemetry.position[0]
            self.path = mission_path(self.local, start=pos, accel_m_s2=PATH_ACCEL_SHARE * cfg.max_accel)
        except (MissionError, ValueError) as exc:
            raise PathRefused(f"--path {cfg.path}: {exc}") from None
        self.progress = MissionProgress(self.path)
        if self.local.takeoff_alt_m is not None and self.local.takeoff_alt_m > 0:
            cfg.altitude = self.local.takeoff_alt_m  # the plan's takeoff altitude
        wps = self.local.waypoints
        self.say(f"mission {mission.source}: {len(wps)} waypoints, {self.path.length_m:.0f} m, "
                  f"{self.path.duration_s:.0f} s at {', '.join(f'{s:g}' for s in sorted(set(self.path.leg_speeds)))} "
                  f"m/s, then {self._end_action_name()}")

    async def _wait_origin(self, deadline: float) -> None:
        v = self.v

        def request():
            for mid in (mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mav.MAVLINK_MSG_ID_HOME_POSITION):
                v.send(mav.MAVLink_command_long_message(
                    v.target_sysid or 1, self.cfg.target_compid, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                    float(mid), 0, 0, 0, 0, 0, 0))

        # the origin if it comes soon after home; home alone once the first second is over
        t_home = [None]

        def have():
            if self.origin is not None:
                return True
            if self.home is not None:
                t_home[0] = t_home[0] or timebase.monotonic()
                return timebase.monotonic() - t_home[0] > 1.0
            return False

        try:
            await v.sequence.wait_ready(have, deadline, "the local origin (GPS_GLOBAL_ORIGIN or HOME_POSITION)",
                                        request=request)
        except CompanionError as exc:
            raise PathRefused(f"--path {self.cfg.path}: a mission in lat/lon needs the autopilot's origin: {exc}") from None

    async def _download(self, mission_type: int) -> list[MissionItem]:
        raw = await self._client().download(mission_type)
        if mission_type == MISSION and self.v.flavour == "ardupilot" and raw and raw[0].seq == 0:
            raw = raw[1:]  # ArduPilot's item 0 is home
        name = "autopilot mission" if mission_type == MISSION else "autopilot fence"
        return [MissionItem(r.command, r.frame, r.params, r.lat, r.lon, r.alt, f"{name} item {r.seq}")
                for r in raw]

    async def _download_mission(self):
        items = await self._download(MISSION)
        self.say(f"downloaded the autopilot's mission: {len(items)} items "
                  f"({self.client.counters['retries']} retries)")
        if not items:
            raise MissionError("the autopilot has no mission (upload one first)")
        return from_items(items, source="autopilot mission")

    async def _download_fence(self) -> list:
        items = await self._download(FENCE)
        zones = fence_from_items(items, "autopilot fence")
        for z in zones:
            z.check()
        self.say(f"downloaded the autopilot's fence: {len(zones)} zones")
        return zones

    def check_start(self) -> None:
        """Refuse (PathRefused) a path whose start is farther than --max-approach."""
        v, cfg = self.v, self.cfg
        path = getattr(v.flight, "path", None)
        if path is None or v.telemetry.position is None:
            return
        start = path.state(path.t0_s)[:2]
        d = float(np.hypot(*(start - v.telemetry.position[0][:2])))
        if d > cfg.max_approach:
            raise PathRefused(f"--path {cfg.path}: its start is {d:.0f} m from the vehicle, farther than "
                              f"--max-approach {cfg.max_approach:g} m")

    # -- tracking ----------------------------------------------------------------------------
    def begin(self) -> float:
        """Tracking starts: approach the path's start if it is away; returns the approach's
        duration (s, 0 without one): the flight's time (and its metrics) start after it."""
        v, cfg, fl = self.v, self.cfg, self.v.flight
        profile = getattr(fl, "profile", None)
        self.lag_s = profile.lag_s if profile is not None else 0.0
        path = getattr(fl, "path", None)
        self.active = self.path is not None
        if not hasattr(path, "state") or not hasattr(fl, "target") or v.telemetry.position is None:
            return 0.0
        if cfg.fleet:  # a fleet's paths start where its file or spacing puts them: no approach
            return 0.0
        k = path.n_axes
        here = v.telemetry.position[0].copy()
        if k == 2:
            here = here[:2]
        start = path.state(path.t0_s)[:k]
        d = float(np.linalg.norm(start - here))
        if d <= APPROACH_MIN_M:
            return 0.0
        ap = ApproachedPath(path, here, cfg.approach_speed, PATH_ACCEL_SHARE * cfg.max_accel)
        fl.path = ap
        fl.target.path = ap
        self.approach_s = ap.approach_s
        self.skip_until_t_s = v.telemetry.last_t_s + ap.approach_s
        self.active = True
        self.approach = {"distance_m": d, "speed_mps": cfg.approach_speed, "duration_s": ap.approach_s,
                         "saturations": 0}
        self.say(f"approaching the path's start: {d:.1f} m at {cfg.approach_speed:g} m/s "
                  f"({ap.approach_s:.1f} s), then the target sets off")
        if self.progress is not None:  # the approach flies to the first waypoint
            n = len(self.path.points)
            v.send(mav.MAVLink_mission_current_message(0, n, mav.MISSION_STATE_ACTIVE))
            self.statustext(f"mission: to waypoint 1/{n} (approach)")
        return ap.approach_s

    def approaching(self, t_s: float) -> bool:
        """An approach (to the start, or a rejoin after a fence hold) is flown at time t_s: the
        path's metrics and progress wait for its end."""
        return t_s < self.skip_until_t_s

    def approach_step(self, rec) -> None:
        if self.approach is not None and rec.saturated:
            self.approach["saturations"] += 1

    @property
    def fence_holding(self) -> bool:
        """The fence holds the vehicle (zero velocity) until the path is back inside."""
        return self.guard is not None and self.guard.holding

    def step(self, t_track: float, y: np.ndarray) -> None:
        """After a control step: progress, the current item, the end of the mission."""
        pr = self.progress
        if pr is None or self._complete_said:
            return
        for ev in pr.update(t_track, y[:3], scored=not self.fence_holding):
            n = len(self.path.points)
            if ev[0] == "current":
                i = ev[1]
                self.v.send(mav.MAVLink_mission_current_message(i, n, mav.MISSION_STATE_ACTIVE))
                self.statustext(f"mission: to waypoint {i + 1}/{n}")
                self.say(f"mission: to waypoint {i + 1}/{n} ({self.path.waypoints[i].where})")
            else:
                i, d = ev[1], ev[2]
                self.statustext(f"mission: waypoint {i + 1}/{n} reached")
                self.say(f"mission: waypoint {i + 1}/{n} reached (within {self.path.acceptance_m[i]:g} m)")
        if pr.done:
            last = self.path.points[-1]
            d = float(np.linalg.norm(y[:3] - last))
            if d <= self.path.acceptance_m[-1] or t_track > self.path.duration_s + COMPLETE_GRACE_S:
                self._complete(t_track)

    def _complete(self, t_track: float) -> None:
        self._complete_said = True
        doc = self.progress.document()
        reached = sum(w["reached"] for w in doc["waypoints"])
        legs = ", ".join(f"{leg['rms_cross_track_m']:.3f}" if leg["rms_cross_track_m"] is not None else "-"
                         for leg in doc["legs"])
        self._end_wanted = self._end_action_name()
        self.say(f"mission complete at {t_track:.1f} s: {reached}/{len(doc['waypoints'])} waypoints reached, "
                  f"RMS cross-track per leg {legs} m; end action {self._end_wanted}")
        self.v.send(mav.MAVLink_mission_current_message(len(self.path.points) - 1, len(self.path.points),
                                                         mav.MISSION_STATE_COMPLETE))
        self.statustext(f"mission complete: {self._end_wanted}")
        self.v.stop("mission complete")

    def duration_ended(self) -> None:
        """--duration ran out: an explicit --end-action is taken then too."""
        if self.cfg.end_action != "plan" and self._end_wanted is None:
            self._end_wanted = self.cfg.end_action

    def _end_action_name(self) -> str:
        if self.cfg.end_action != "plan":
            return self.cfg.end_action
        return self.local.end_action if self.local is not None else "hold"

    async def end_action(self) -> bool:
        """At the vehicle's finish: take the end action if it is land or RTL (True: taken,
        no hold to send); hold is the vehicle's own finish (False)."""
        action = self._end_wanted
        if action is None:
            return False
        v = self.v
        if action == "hold":
            self.end = {"action": "hold", "result": None, "accepted": None}
            return False  # the vehicle's hold, reported there
        v.offboard.stop()
        cmd = mav.MAV_CMD_NAV_RETURN_TO_LAUNCH if action == "rtl" else mav.MAV_CMD_NAV_LAND
        try:
            result = await asyncio.wait_for(v.commands.command(cmd, 0, 0, 0, math.nan, math.nan, math.nan, math.nan,
                                                      retries=3), 5.0)
        except asyncio.TimeoutError:
            result = None
        ok = result == mav.MAV_RESULT_ACCEPTED
        self.end = {"action": action, "result": result, "accepted": ok}
        self.say(f"end action {action.upper()}: {'accepted' if ok else f'result {result}'}",
                  "INFO" if ok else "WARN")
        if not ok:
            return False  # not accepted: hold instead
        return True

    # -- output ------------------------------------------------------------------------------
    def document(self) -> dict:
        """What the metrics document gains: the mission's figures, the approach, the fence."""
        out = {}
        if self.progress is not None:
            out["mission"] = self.progress.document()
            out["mission"]["end_action"] = self.end
        elif self.end is not None:
            out["end_action"] = self.end
        if self.approach is not None:
            out["approach"] = dict(self.approach)
        if self.fence is not None:
            out["fence"] = self.guard.document()
        return out
