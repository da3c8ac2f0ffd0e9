"""Target trajectories: a moving target point along a path, and the tracking errors against it.

A path's ``state(t)`` is the target state ``[p_1..p_k, v_1..v_k]`` at time t (the paper's
moving target (X_bar, Y_bar)); errors are measured in the horizontal plane (the first two axes,
north/east). The sign of the cross-track error follows the paper's D(t): positive on the left
of the direction of travel.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .path_kernel import along, alongs, line_offset, line_offsets, line_states

def _points(name: str, value) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name} must be a list of finite 2-D or 3-D points, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:  # which one, counted from 1 as a file's lines are
        k = int(bad[0])
        raise ValueError(f"{name}: waypoint {k + 1} of {len(arr)} is not finite: "
                         f"({', '.join(f'{v:g}' for v in arr[k])})")
    return arr


_LOADED = []


def _load_kernels() -> None:
    """Load the errors' compiled functions once per process (from numba's disk cache), when the
    first line is built: before tracking, never on a flight's first sample."""
    if not _LOADED:
        _LOADED.append(line_offset(0.0, 0.0, 1.0, 0.0, 0.0, 0.0) + along(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0))


class WaypointPath:
    """A target moving at constant ``speed_mps`` along the polyline through ``points``.

    It starts at points[0] at ``t0_s`` and stops at the last point. A two-point path is a
    straight line that goes on past its last point when ``extend`` is true.
    """

    def __init__(self, points, speed_mps: float = 1.0, t0_s: float = 0.0, extend: bool = False):
        pts = _points("points", points)
        if len(pts) < 2:
            raise ValueError("a path needs at least two points")
        if not (math.isfinite(speed_mps) and speed_mps > 0):
            raise ValueError(f"speed must be positive, got {speed_mps}")
        seg = np.diff(pts, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        if np.any(lengths <= 0):
            raise ValueError("consecutive path points must differ")
        self.points, self.speed_mps, self.t0_s, self.extend = pts, float(speed_mps), float(t0_s), extend
        self.n_axes = pts.shape[1]
        self._tangents = seg / lengths[:, None]
        self._cum = np.concatenate([[0.0], np.cumsum(lengths)])
        self.length_m = float(self._cum[-1])
        self._line = (pts[0], self._tangents[0] * self.speed_mps) if extend and len(pts) == 2 else None
        if self._line is not None:
            self._line_floats = tuple(self._line[0].tolist() + self._line[1].tolist())
        # per segment, the norm of its horizontal direction; for an endless line, its start and
        # unit horizontal direction (the constants of along_track and cross_track)
        self._norms2 = [float(np.linalg.norm(d[:2])) for d in self._tangents]
        if self._line is not None:
            (a0, a1), (d0, d1) = self.points[0, :2], self._tangents[0, :2] / np.hypot(*self._tangents[0, :2])
            self._frame = (a0, a1, d0, d1)
            _load_kernels()

    def _segment(self, s: float) -> int:
        if len(self._tangents) == 1:
            return 0
        return int(min(max(np.searchsorted(self._cum, s, side="right") - 1, 0), len(self._tangents) - 1))

    def state(self, t) -> np.ndarray:
        """Target [position, velocity] at time t: (2k,) for a float, (B, 2k) for times (B,)."""
        if isinstance(t, np.ndarray):
            if self._line is not None:   # every t after t0: the endless line's hot path
                out = np.empty((len(t), 2 * self.n_axes))
                if line_states(*self._line, self.t0_s, t, out):
                    return out
            return np.stack([self.state(float(ti)) for ti in t])
        s = (t - self.t0_s) * self.speed_mps
        if self._line is not None and s > 0.0:  # endless straight line: the hot path
            start, vel = self._line
            if len(start) == 2:   # on floats: a fifth of the numpy calls' cost, the same bits
                a0, a1, v0, v1 = self._line_floats
                h = t - self.t0_s
                return np.array((a0 + v0 * h, a1 + v1 * h, v0, v1))
            return np.concatenate((start + vel * (t - self.t0_s), vel))
        k = self.n_axes
        out = np.zeros(2 * k)
        if s <= 0.0:
            out[:k] = self.points[0]
            return out
        if s >= self.length_m and not self.extend:
            out[:k] = self.points[-1]
            return out
        i = self._segment(s)
        d = self._tangents[i]
        out[:k] = self.points[i] + d * (s - self._cum[i])
        out[k:] = d * self.speed_mps
        return out

    def __call__(self, t: float) -> np.ndarray:
        return self.state(t)

    def cross_track(self, p):
        """Signed horizontal distance to the nearest segment (the paper's D(t) on a line).

        ``p`` is one point or an (N, k) array of points; the result is a float or an (N,) array.
        """
        P = np.asarray(p, dtype=float)
        single = P.ndim == 1
        if self._line is not None:  # endless straight line: D = d x (p - a), the paper's formula
            if single:
                return line_offset(*self._frame, float(P[0]), float(P[1]))
            D = np.empty(len(P))
            line_offsets(*self._frame, P, D)
            return D
        P = np.atleast_2d(P)[:, :2]
        best = np.full(len(P), np.inf)
        last = len(self._tangents) - 1
        for i in range(len(self._tangents)):
            a, b = self.points[i, :2], self.points[i + 1, :2]
            seg = b - a
            seg_len = float(np.hypot(*seg))
            if seg_len == 0.0:
                continue
            d = seg / seg_len
            rel = P - a
            along = rel @ d
            lo = -np.inf if i == 0 and self.extend else 0.0
            hi = np.inf if i == last and self.extend else seg_len
            along_c = np.clip(along, lo, hi)
            signed = d[0] * rel[:, 1] - d[1] * rel[:, 0]  # left of travel is positive
            dist = np.hypot(rel[:, 0] - along_c * d[0], rel[:, 1] - along_c * d[1])
            value = np.where(signed < 0, -dist, dist)
            best = np.where(np.abs(value) < np.abs(best), value, best)
        best[~np.isfinite(best)] = 0.0
        return float(best[0]) if single else best

    def along_frame(self, t: float) -> tuple[float, float, float, float, float]:
        """What the along-track distance at time t is measured from: the target point's
        horizontal position, the horizontal direction of its segment and that direction's norm
        (the arguments of :func:`daif_mav.core.path_kernel.along` before the point)."""
        s = (t - self.t0_s) * self.speed_mps
        i = self._segment(min(max(s, 0.0), self.length_m))
        target = self.state(t)
        d2 = self._tangents[i]
        return float(target[0]), float(target[1]), float(d2[0]), float(d2[1]), self._norms2[i]

    def along_track(self, p, t: float):
        """Signed distance of p ahead (+) or behind (-) the moving target point, along the path:
        a float for one point (k,), an (N,) array for points (N, k)."""
        P = np.asarray(p, dtype=float)
        frame = self.along_frame(t)
        if P.ndim == 1:
            return along(*frame, float(P[0]), float(P[1]))
        out = np.empty(P.shape[0])
        alongs(*frame, np.ascontiguousarray(P), out)
        return out

    @classmethod
    def from_file(cls, path: str | Path, speed_mps: float = 1.0) -> "WaypointPath":
        """Read a waypoint file: one point per line, ``north,east`` or ``north,east,down`` in
        metres (local NED), '#' starts a comment."""
        rows = []
        text = Path(path).read_text()
        for lineno, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            try:
                rows.append([float(v) for v in line.replace(";", ",").split(",")])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: expected 'north,east[,down]' numbers, got {line!r}") from None
            if not all(math.isfinite(v) for v in rows[-1]):
                raise ValueError(f"{path}:{lineno}: waypoint {len(rows)} is not finite: {line!r}")
        if len({len(r) for r in rows}) > 1:
            raise ValueError(f"{path}: every point must have the same number of coordinates")
        return cls(rows, speed_mps)


def line_path(start, direction, speed_mps: float = 1.0, t0_s: float = 0.0) -> WaypointPath:
    """An endless straight line: the target is at ``start`` at t0 and moves along ``direction``."""
    start = np.asarray(start, dtype=float)
    d = np.asarray(direction, dtype=float)
    if d.shape != start.shape or not np.linalg.norm(d) > 0:
        raise ValueError("direction must be a non-zero vector of the same size as start")
    d = d / np.linalg.norm(d)
    return WaypointPath([start, start + d], speed_mps, t0_s, extend=True)


def paper_line(speed_mps: float = 1.0) -> WaypointPath:
    """The paper's line -X + Y + 1 = 0 with target (sqrt(2)/2 t, sqrt(2)/2 t - 1) (section V)."""
    return line_path((0.0, -1.0), (1.0, 1.0), speed_mps)
