"""How far a vehicle is along a mission path: the current item, per-leg figures, and the
comparison of two flown tracks along one path (:func:`track_difference_m`). Pure."""

from __future__ import annotations

import math

import numpy as np


class MissionProgress:
    """Where a flight is in its mission, and how well each leg and corner was flown.

    ``update(t, pos)`` (path time, measured NED position) returns the events of that sample:
    ``("current", i)`` when the target sets off for waypoint i, ``("reached", i, distance)``
    the first time the vehicle is within waypoint i's acceptance radius. Per leg: RMS and max
    cross-track of the samples whose nearest path point is on its straight part; per corner:
    the overshoot, how far the vehicle went beyond the outgoing leg's line on the outside of the
    turn while near the corner (0 if it never did), and the closest approach to every waypoint.
    """

    def __init__(self, path):
        self.path, self.waypoints = path, path.waypoints
        n = len(path.points)
        self.current = -1  # the first update says the first waypoint
        self.closest = [math.inf] * n
        self.reached = [False] * n
        self.overshoot = [0.0] * n
        self._sq = [0.0] * (n - 1)
        self._count = [0] * (n - 1)
        self._max = [0.0] * (n - 1)
        seg = np.diff(path.points, axis=0)
        self._u = [s[:2] / np.linalg.norm(s[:2]) if np.linalg.norm(s[:2]) > 0 else np.zeros(2) for s in seg]
        # per corner: the turn's sense (+1 left, -1 right, 0 straight on or a U-turn)
        self._turn = [0.0] * n
        for i in range(1, n - 1):
            a, b = self._u[i - 1], self._u[i]
            c = float(a[0] * b[1] - a[1] * b[0])
            self._turn[i] = 0.0 if abs(c) < 1e-9 else math.copysign(1.0, c)
        self.done = False

    def update(self, t: float, pos, scored: bool = True) -> list:
        P = self.path
        events = []
        times = P.point_times_s
        cur = int(np.searchsorted(times, t, side="right"))
        cur = min(cur, len(times) - 1)
        if cur != self.current:
            self.current = cur
            events.append(("current", cur))
        p = np.asarray(pos, dtype=float)
        for i in sorted({max(cur - 1, 0), cur}):
            d = float(np.linalg.norm(p - P.points[i])) if P.n_axes == 3 else float(np.linalg.norm(p[:2] - P.points[i]))
            if d < self.closest[i]:
                self.closest[i] = d
            if not self.reached[i] and d <= P.acceptance_m[i]:
                self.reached[i] = True
                events.append(("reached", i, d))
        cross, s = P.nearest(p)
        s_target = P.s_at(t)[0]
        for leg, (a, b) in enumerate(P.straight_s):
            # scored: the vehicle's nearest point and the target both on the leg's straight part
            if scored and a is not None and a <= s <= b and a <= s_target <= b:
                self._sq[leg] += cross * cross
                self._count[leg] += 1
                self._max[leg] = max(self._max[leg], abs(cross))
                break
        # corner overshoot: how far beyond the outgoing leg's line, on the outside of the turn
        for i in range(1, len(P.points) - 1):
            sigma = self._turn[i]
            if sigma == 0.0:
                continue
            if abs(s - P.corner_s[i]) < 0.5 * min(P.corner_s[i] - P.corner_s[i - 1], P.corner_s[i + 1] - P.corner_s[i]):
                u = self._u[i]
                r = p[:2] - P.points[i][:2]
                beyond = -sigma * float(u[0] * r[1] - u[1] * r[0])
                if beyond > self.overshoot[i]:
                    self.overshoot[i] = beyond
        if t >= P.duration_s and not self.done:
            self.done = True
        return events

    def document(self) -> dict:
        legs = []
        for i in range(len(self._sq)):
            n = self._count[i]
            legs.append({"leg": i + 1, "to": self.waypoints[i + 1].where if i + 1 < len(self.waypoints) else None,
                         "speed_mps": float(self.path.leg_speeds[i]), "samples": n,
                         "rms_cross_track_m": math.sqrt(self._sq[i] / n) if n else None,
                         "max_cross_track_m": self._max[i] if n else None})
        wps = [{"waypoint": i + 1, "item": self.waypoints[i].where if i < len(self.waypoints) else None,
                "acceptance_m": float(self.path.acceptance_m[i]),
                "closest_m": self.closest[i] if math.isfinite(self.closest[i]) else None,
                "reached": self.reached[i], "corner_overshoot_m": self.overshoot[i]}
               for i in range(len(self.path.points))]
        return {"legs": legs, "waypoints": wps, "current": max(self.current, 0) + 1, "complete": self.done,
                "all_reached": all(self.reached)}


def track_offsets(path, track, near_m: float = 2.0, ends_m: float = 0.5):
    """A flown track's signed offset from ``path`` (a SmoothPath) against the distance along
    it: (s, offset) arrays sorted by s, of the samples within ``near_m`` of the path and more
    than ``ends_m`` from its ends (not the takeoff, the approach or the return)."""
    pts = []
    for p in np.asarray(track, dtype=float):
        cross, s = path.nearest(p, near_last=False)
        if abs(cross) < near_m and ends_m < s < path.length_m - ends_m:
            pts.append((s, cross))
    pts = np.array(sorted(pts)).reshape(-1, 2)
    return pts[:, 0], pts[:, 1]


def track_difference_m(path, track_a, track_b) -> tuple[float, float]:
    """(RMS difference of two tracks' offsets from ``path`` at the same distance along it, m;
    the share of the path track_b covers)."""
    sa, ca = track_offsets(path, track_a)
    sb, cb = track_offsets(path, track_b)
    diff = cb - np.interp(sb, sa, ca)
    return float(np.sqrt(np.mean(diff ** 2))), float((sb.max() - sb.min()) / path.length_m)
