"""Geofence geometry and the stopping-point prediction, no I/O.

A :class:`Fence` is inclusion and exclusion zones (:class:`Polygon`, :class:`Circle`) in the
local horizontal frame (north, east, m). As PX4 and ArduPilot read them: with inclusion zones
the vehicle must be inside at least one of them, and outside every exclusion zone.

:func:`stopping_point` is where a vehicle comes to rest if told to stop once its command
acts: the companion's separation watch and its fence check both judge by it
(:meth:`Fence.allows` checks the straight run from the predicted position to that point).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from daif_mav.errors import MissionError

from .geodesy import geodetic_to_ned


def braking_distance(velocity, lag_s: float, max_accel_m_s2: float) -> np.ndarray:
    """How far a vehicle at ``velocity`` goes once a stop starts to act: along its velocity v,
    the larger of v x ``lag_s`` (a first-order velocity loop's lag) and v^2 / (2 a) (an
    autopilot brakes at a bounded deceleration a = ``max_accel_m_s2``)."""
    v = np.asarray(velocity, dtype=float)
    speed = float(np.linalg.norm(v))
    if speed == 0.0:
        return np.zeros_like(v)
    return v * max(lag_s, speed / (2.0 * max_accel_m_s2))


def stopping_point(position, velocity, lag_s: float, max_accel_m_s2: float) -> np.ndarray:
    """Where a vehicle at ``position`` moving at ``velocity`` (both at the time a stop would act:
    the delay horizon's prediction) comes to rest: position + :func:`braking_distance`."""
    return np.asarray(position, dtype=float) + braking_distance(velocity, lag_s, max_accel_m_s2)


def _segments_cross(a, b, c, d) -> bool:
    """Do the closed segments ab and cd (2-D) intersect?"""
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def on(p, q, r):
        return min(p[0], q[0]) - 1e-12 <= r[0] <= max(p[0], q[0]) + 1e-12 and \
            min(p[1], q[1]) - 1e-12 <= r[1] <= max(p[1], q[1]) + 1e-12

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    if ((o1 > 0) != (o2 > 0)) and ((o3 > 0) != (o4 > 0)) and o1 != 0 and o2 != 0 and o3 != 0 and o4 != 0:
        return True
    return ((o1 == 0 and on(a, b, c)) or (o2 == 0 and on(a, b, d)) or (o3 == 0 and on(c, d, a))
            or (o4 == 0 and on(c, d, b)))


@dataclass
class Polygon:
    """A fence polygon: vertices (lat, lon degrees before :meth:`to_local`, (north, east) m
    after), implicitly closed; ``inclusion`` or exclusion; ``where`` names it."""

    vertices: list
    inclusion: bool = True
    where: str = "fence polygon"

    def check(self) -> None:
        """A closed polygon: at least 3 distinct vertices, an area, no edge crossing another."""
        pts = [tuple(map(float, v)) for v in self.vertices]
        if pts and pts[0] == pts[-1]:
            pts = pts[:-1]  # a repeated first vertex closes it explicitly
        if len(set(pts)) < 3 or any(not all(math.isfinite(x) for x in p) for p in pts):
            raise MissionError(f"{self.where}: not a closed polygon ({len(set(pts))} distinct vertices, "
                               "at least 3 needed)")
        n = len(pts)
        area = 0.5 * sum(pts[i][0] * pts[(i + 1) % n][1] - pts[(i + 1) % n][0] * pts[i][1] for i in range(n))
        if abs(area) < 1e-14:
            raise MissionError(f"{self.where}: not a closed polygon (its vertices are in a line)")
        for i in range(n):
            for j in range(i + 2, n):
                if i == 0 and j == n - 1:
                    continue
                if _segments_cross(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n]):
                    raise MissionError(f"{self.where}: not a simple closed polygon (edges {i + 1} and "
                                       f"{j + 1} cross)")
        self.vertices = pts

    def to_local(self, lat0: float, lon0: float, alt0: float) -> "Polygon":
        ne = [tuple(float(c) for c in geodetic_to_ned(la, lo, alt0, lat0, lon0, alt0)[:2]) for la, lo in self.vertices]
        return Polygon(ne, self.inclusion, self.where)

    # local frame
    def contains(self, p) -> bool:
        """Point (north, east) inside (even-odd rule; on an edge counts as inside)."""
        x, y = float(p[0]), float(p[1])
        v = self.vertices
        inside = False
        n = len(v)
        for i in range(n):
            (x1, y1), (x2, y2) = v[i], v[(i + 1) % n]
            if (y1 > y) != (y2 > y):
                xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
                if xc == x:
                    return True
                if xc > x:
                    inside = not inside
        return inside

    def crosses(self, a, b) -> bool:
        """Does the segment a-b cross the polygon's boundary?"""
        v = self.vertices
        n = len(v)
        return any(_segments_cross(a, b, v[i], v[(i + 1) % n]) for i in range(n))

    def distance(self, p) -> float:
        """Distance (m) from p to the boundary."""
        best = math.inf
        v = np.asarray(self.vertices, dtype=float)
        q = np.asarray(p[:2], dtype=float)
        for i in range(len(v)):
            a, b = v[i], v[(i + 1) % len(v)]
            ab = b - a
            t = min(max(float((q - a) @ ab) / float(ab @ ab), 0.0), 1.0)
            best = min(best, float(np.linalg.norm(q - (a + t * ab))))
        return best


@dataclass
class Circle:
    """A fence circle: centre (lat, lon degrees before :meth:`to_local`, (north, east) m
    after), radius (m), ``inclusion`` or exclusion."""

    center: tuple
    radius_m: float
    inclusion: bool = True
    where: str = "fence circle"

    def check(self) -> None:
        if not (all(math.isfinite(float(c)) for c in self.center) and math.isfinite(self.radius_m)
                and self.radius_m > 0):
            raise MissionError(f"{self.where}: needs a finite centre and a positive radius, got "
                               f"{self.radius_m!r} m")

    def to_local(self, lat0: float, lon0: float, alt0: float) -> "Circle":
        n, e, _ = geodetic_to_ned(self.center[0], self.center[1], alt0, lat0, lon0, alt0)
        return Circle((float(n), float(e)), self.radius_m, self.inclusion, self.where)

    def contains(self, p) -> bool:
        return math.hypot(p[0] - self.center[0], p[1] - self.center[1]) <= self.radius_m

    def crosses(self, a, b, margin_m: float = 0.0) -> bool:
        """Does the segment a-b cross the circle (grown by ``margin_m``)?"""
        if margin_m:
            return Circle(self.center, self.radius_m + margin_m, self.inclusion).crosses(a, b)
        ca, cb = self.contains(a), self.contains(b)
        if ca != cb:
            return True
        if ca:
            return False
        c = np.asarray(self.center, dtype=float)
        a, b = np.asarray(a[:2], dtype=float), np.asarray(b[:2], dtype=float)
        ab = b - a
        L2 = float(ab @ ab)
        t = 0.0 if L2 == 0 else min(max(float((c - a) @ ab) / L2, 0.0), 1.0)
        return float(np.linalg.norm(a + t * ab - c)) <= self.radius_m

    def distance(self, p) -> float:
        return abs(math.hypot(p[0] - self.center[0], p[1] - self.center[1]) - self.radius_m)


class Fence:
    """Inclusion and exclusion zones in the local frame (north, east m)."""

    def __init__(self, zones=()):
        self.zones = list(zones)
        self.inclusions = [z for z in self.zones if z.inclusion]
        self.exclusions = [z for z in self.zones if not z.inclusion]

    def __bool__(self) -> bool:
        return bool(self.zones)

    def contains(self, p) -> bool:
        """Inside at least one inclusion zone (if any) and outside every exclusion zone."""
        if self.inclusions and not any(z.contains(p) for z in self.inclusions):
            return False
        return not any(z.contains(p) for z in self.exclusions)

    def allows(self, a, b, margin_m: float = 0.0) -> bool:
        """May the vehicle run straight from a to b (north, east)? b inside, the run crossing no
        exclusion zone (exclusion circles grown by ``margin_m``) and leaving no inclusion zone
        it is in (any one inclusion zone holding the whole run will do). From a point already
        past a boundary (a vehicle that stopped a little beyond it), only a run back is allowed:
        out of an exclusion circle, away from its centre; out of an exclusion polygon, to a point
        outside it; back into an inclusion zone, to a point inside one."""
        a, b = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        for z in self.exclusions:
            if isinstance(z, Circle):
                grown = Circle(z.center, z.radius_m + margin_m, False) if margin_m else z
                if grown.contains(a):
                    c = z.center
                    outward = (b[0] - a[0]) * (a[0] - c[0]) + (b[1] - a[1]) * (a[1] - c[1]) >= 0
                    if not outward or z.contains(b):
                        return False
                elif grown.contains(b) or grown.crosses(a, b):
                    return False
            elif z.contains(a):
                if z.contains(b):
                    return False
            elif z.contains(b) or z.crosses(a, b):
                return False
        if not self.inclusions:
            return True
        if not any(z.contains(a) for z in self.inclusions):
            return any(z.contains(b) for z in self.inclusions)
        return any(z.contains(a) and z.contains(b) and not z.crosses(a, b) if isinstance(z, Polygon)
                   else z.contains(a) and z.contains(b) for z in self.inclusions)

    def clearance_m(self, p) -> float:
        """How far (m) p is inside the fence: the distance to the nearest boundary (0 outside)."""
        if not self.contains(p):
            return 0.0
        ds = [z.distance(p) for z in self.exclusions]
        inside = [z.distance(p) for z in self.inclusions if z.contains(p)]
        if inside:
            ds.append(max(inside))
        return min(ds) if ds else math.inf

    def breach_m(self, p) -> float:
        """How far (m) p is past the fence: 0 inside, else the distance back to the nearest
        boundary it is on the wrong side of (the largest of them)."""
        worst = 0.0
        for z in self.exclusions:
            if z.contains(p):
                worst = max(worst, z.distance(p))
        if self.inclusions and not any(z.contains(p) for z in self.inclusions):
            worst = max(worst, min(z.distance(p) for z in self.inclusions))
        return worst
