"""A mission's target paths: :class:`SmoothPath` (legs at their speeds, corners turned on arcs
within the acceptance radius, holds) and :class:`ApproachedPath` (a path with an approach or a
rejoin flown straight to it first). The same interface as :class:`~daif_mav.core.paths.WaypointPath`."""

from __future__ import annotations

import math

import numpy as np

from .paths import _points


class SmoothPath:
    """A target that flies a mission: through ``points`` (N, k) leg by leg at each leg's speed,
    from rest to rest, speeding up and slowing down at ``accel_m_s2``; a point with a hold stops
    the target there for that many seconds; every other corner is turned on a circular arc
    (a fillet) that passes within half the corner's acceptance radius of it, at a speed whose
    centripetal acceleration is at most ``accel_m_s2``. So the target never overshoots a corner
    and the legs between the arcs are straight.

    ``leg_speeds`` (N - 1,): m/s of the leg from point i to i + 1; ``holds_s`` (N,) and
    ``acceptance_m`` (N,) per point (defaults 0 s and 1 m). The same interface as
    :class:`WaypointPath` (``state``, ``cross_track``, ``along_track``, ``points``), plus the
    times the target passes each point (``point_times_s``), its duration and the straight part of
    each leg (``straight_s``: (start, end) arc length).
    """

    extend = False
    GRID_M = 0.05  # arc-length step of the speed profile and the distance look-up

    def __init__(self, points, leg_speeds, accel_m_s2: float = 1.0, holds_s=None, acceptance_m=None,
                 t0_s: float = 0.0):
        pts = _points("points", points)
        n = len(pts)
        if n < 2:
            raise ValueError("a path needs at least two points")
        speeds = np.broadcast_to(np.asarray(leg_speeds, dtype=float), (n - 1,)).copy()
        if not np.all(np.isfinite(speeds)) or np.any(speeds <= 0):
            raise ValueError(f"leg speeds must be positive, got {speeds}")
        if not (math.isfinite(accel_m_s2) and accel_m_s2 > 0):
            raise ValueError(f"accel must be positive, got {accel_m_s2}")
        holds = np.zeros(n) if holds_s is None else np.asarray(holds_s, dtype=float)
        accept = np.ones(n) if acceptance_m is None else np.asarray(acceptance_m, dtype=float)
        seg = np.diff(pts, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        if np.any(lengths <= 0):
            raise ValueError("consecutive path points must differ")
        self.points, self.n_axes, self.t0_s = pts, pts.shape[1], float(t0_s)
        self.speed_mps = float(speeds.max())
        self.leg_speeds, self.holds_s, self.acceptance_m, self.accel = speeds, holds, accept, float(accel_m_s2)
        u = seg / lengths[:, None]
        # corner i (1..n-2): tangent length T_i and radius r_i of its fillet (0: a sharp stop)
        tang, radius = np.zeros(n), np.zeros(n)
        for i in range(1, n - 1):
            cosd = float(np.clip(u[i - 1] @ u[i], -1.0, 1.0))
            delta = math.acos(cosd)
            if holds[i] > 0 or delta < 1e-6:
                continue
            if delta > math.pi - 1e-3:
                holds[i] = max(holds[i], 0.0)  # a U-turn: stop and turn back
                continue
            e = 0.5 * accept[i]
            c = math.cos(delta / 2)
            r = e * c / (1.0 - c)
            T = r * math.tan(delta / 2)
            cap = 0.45 * min(lengths[i - 1], lengths[i])
            if T > cap:
                T, r = cap, cap / math.tan(delta / 2)
            tang[i], radius[i] = T, r
        # elements: ("line", A, u, L, leg) or ("arc", A, u_in, n, r, delta, corner)
        elems = []
        for i in range(n - 1):
            a = pts[i] + u[i] * tang[i]
            b = pts[i + 1] - u[i] * tang[i + 1]
            L = float(np.linalg.norm(b - a))
            if L > 1e-9:
                elems.append(("line", a, u[i], L, i))
            if i + 1 < n - 1 and radius[i + 1] > 0:
                j = i + 1
                w = u[j] - (u[i] @ u[j]) * u[i]
                nv = w / np.linalg.norm(w)
                delta = math.acos(float(np.clip(u[i] @ u[j], -1.0, 1.0)))
                elems.append(("arc", b, u[i], nv, float(radius[j]), delta, j))
        self._elems = elems
        lens = [e[3] if e[0] == "line" else e[4] * e[5] for e in elems]
        self._e_start = np.concatenate([[0.0], np.cumsum(lens)])
        self.length_m = float(self._e_start[-1])
        # the grid: s, speed limit; the stop points (start, end, holds, U-turns)
        s_list, vmax_list, stop_at = [], [], {}
        corner_s = np.zeros(n)
        corner_s[0] = 0.0
        for k, e in enumerate(elems):
            s0, L = self._e_start[k], lens[k]
            m = max(2, int(math.ceil(L / self.GRID_M)) + 1)
            ss = np.linspace(s0, s0 + L, m)
            if e[0] == "line":
                leg = e[4]
                vm = np.full(m, speeds[leg])
                if tang[leg + 1] == 0 and leg + 1 < n - 1:
                    corner_s[leg + 1] = s0 + L
            else:
                j = e[6]
                vm = np.full(m, min(speeds[j - 1], speeds[j], math.sqrt(self.accel * e[4])))
                corner_s[j] = s0 + L / 2
            if s_list:
                ss, vm = ss[1:], vm[1:]
                vmax_list[-1] = min(vmax_list[-1], vm[0]) if len(vm) else vmax_list[-1]
            s_list.extend(ss.tolist())
            vmax_list.extend(vm.tolist())
        corner_s[-1] = self.length_m
        s_arr, vmax = np.array(s_list), np.array(vmax_list)
        vmax[0] = vmax[-1] = 0.0
        stops = [0, len(s_arr) - 1]
        for i in range(1, n - 1):
            if tang[i] == 0:
                k = int(np.argmin(np.abs(s_arr - corner_s[i])))
                vmax[k] = 0.0
                stops.append(k)
        v = vmax.copy()
        ds = np.diff(s_arr)
        for k in range(1, len(v)):
            v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + 2 * self.accel * ds[k - 1]))
        for k in range(len(v) - 2, -1, -1):
            v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * self.accel * ds[k]))
        # time at each grid point; a hold repeats its point for its hold time
        hold_at = {int(np.argmin(np.abs(s_arr - corner_s[i]))): float(holds[i])
                   for i in range(n) if holds[i] > 0}
        t_list, S, V = [0.0], [s_arr[0]], [v[0]]
        if 0 in hold_at:
            t_list.append(hold_at[0]); S.append(s_arr[0]); V.append(0.0)
        for k in range(1, len(s_arr)):
            vs = v[k - 1] + v[k]
            dt = 2 * ds[k - 1] / vs if vs > 0 else 0.0
            t_list.append(t_list[-1] + dt); S.append(s_arr[k]); V.append(v[k])
            if k in hold_at:
                t_list.append(t_list[-1] + hold_at[k]); S.append(s_arr[k]); V.append(0.0)
        self._t, self._s, self._v = np.array(t_list), np.array(S), np.array(V)
        self.duration_s = float(self._t[-1])
        self.corner_s = corner_s
        self.point_times_s = np.interp(corner_s, self._s, self._t)
        # (start s, end s) of the straight part of each leg
        self.straight_s = [(None, None)] * (n - 1)
        for k, e in enumerate(elems):
            if e[0] == "line":
                self.straight_s[e[4]] = (float(self._e_start[k]), float(self._e_start[k] + lens[k]))
        # a dense polyline of the path for distances
        self._grid_p = np.array([self._at(s)[0] for s in s_arr])
        self._grid_s = s_arr

    # -- geometry ----------------------------------------------------------------------------
    def _at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, unit tangent) at arc length s."""
        s = min(max(s, 0.0), self.length_m)
        k = int(min(max(np.searchsorted(self._e_start, s, side="right") - 1, 0), len(self._elems) - 1))
        e = self._elems[k]
        x = s - self._e_start[k]
        if e[0] == "line":
            return e[1] + e[2] * x, e[2]
        _, a, u1, nv, r, _, _ = e
        phi = x / r
        pos = a + r * math.sin(phi) * u1 + r * (1.0 - math.cos(phi)) * nv
        return pos, u1 * math.cos(phi) + nv * math.sin(phi)

    def s_at(self, t: float) -> tuple[float, float]:
        """(arc length, speed) of the target at path time t (0 = the start)."""
        T = self._t
        if t <= 0.0:
            return 0.0, 0.0
        if t >= T[-1]:
            return self.length_m, 0.0
        k = int(np.searchsorted(T, t, side="right") - 1)
        dt = T[k + 1] - T[k]
        tau = t - T[k]
        v0, v1 = self._v[k], self._v[k + 1]
        if dt <= 0 or self._s[k + 1] == self._s[k]:
            return float(self._s[k]), 0.0
        acc = (v1 - v0) / dt
        return float(self._s[k] + v0 * tau + 0.5 * acc * tau * tau), float(v0 + acc * tau)

    def velocities(self, t: np.ndarray) -> np.ndarray:
        """The target's velocity (N, k) at path times t (N,) (0 = the start), vectorized: the
        speed as :meth:`s_at`'s, the direction the dense polyline's (within its 5 cm chords)."""
        t = np.asarray(t, dtype=float)
        T, S, V = self._t, self._s, self._v
        k = np.clip(np.searchsorted(T, t, side="right") - 1, 0, len(T) - 2)
        dt = T[k + 1] - T[k]
        moving = (dt > 0) & (S[k + 1] != S[k]) & (t > 0.0) & (t < T[-1])
        tau = t - T[k]
        acc = np.where(moving, (V[k + 1] - V[k]) / np.where(dt > 0, dt, 1.0), 0.0)
        speed = np.where(moving, V[k] + acc * tau, 0.0)
        s = np.where(moving, S[k] + V[k] * tau + 0.5 * acc * tau * tau, np.where(t >= T[-1], self.length_m, 0.0))
        gs, gp = self._grid_s, self._grid_p
        j = np.clip(np.searchsorted(gs, s, side="right") - 1, 0, len(gs) - 2)
        d = gp[j + 1] - gp[j]
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        return d * speed[:, None]

    def state(self, t) -> np.ndarray:
        """Target [position, velocity] at time t: (2k,) for a float, (B, 2k) for times (B,)."""
        if isinstance(t, np.ndarray):
            return np.stack([self.state(float(ti)) for ti in t])
        s, v = self.s_at(t - self.t0_s)
        p, d = self._at(s)
        return np.concatenate((p, d * v))

    def __call__(self, t: float) -> np.ndarray:
        return self.state(t)

    #: the nearest point is looked for this many grid steps around the last one first
    NEAR_WINDOW = 200

    def nearest(self, p, near_last: bool = True) -> tuple[float, float]:
        """(signed horizontal distance to the path, left of travel positive; arc length of the
        nearest point) of one point. Searched near the last answer first (a flight moves
        along), the whole path when the best there is at the window's edge; ``near_last``
        False: the whole path."""
        q = np.asarray(p, dtype=float)[:2]
        if not near_last:
            res = self._nearest_in(q, 0, len(self._grid_s) - 1)
            return res[0], res[1]
        key = (float(q[0]), float(q[1]))
        if key == getattr(self, "_last_key", None):
            return self._last_near
        m = len(self._grid_s) - 1
        k0 = getattr(self, "_hint", 0)
        lo, hi = max(0, k0 - self.NEAR_WINDOW), min(m, k0 + self.NEAR_WINDOW)
        res = self._nearest_in(q, lo, hi)
        if (res[2] == lo and lo > 0) or (res[2] == hi - 1 and hi < m):
            res = self._nearest_in(q, 0, m)
        self._hint = res[2]
        self._last_key, self._last_near = key, (res[0], res[1])
        return self._last_near

    def _nearest_in(self, q, lo: int, hi: int):
        A = self._grid_p[lo:hi, :2]
        B = self._grid_p[lo + 1:hi + 1, :2]
        AB = B - A
        L2 = np.einsum("ij,ij->i", AB, AB)
        L2[L2 == 0] = 1e-18
        t = np.clip(np.einsum("ij,ij->i", q - A, AB) / L2, 0.0, 1.0)
        C = A + AB * t[:, None]
        d2 = np.einsum("ij,ij->i", q - C, q - C)
        k = int(np.argmin(d2))
        ab = AB[k]
        cross = ab[0] * (q[1] - A[k, 1]) - ab[1] * (q[0] - A[k, 0])
        dist = math.sqrt(d2[k])
        s = float(self._grid_s[lo + k] + t[k] * (self._grid_s[lo + k + 1] - self._grid_s[lo + k]))
        return (dist if cross >= 0 else -dist), s, lo + k

    def cross_track(self, p):
        """Signed horizontal distance to the (smoothed) path: a float, or (N,) for (N, k)."""
        P = np.asarray(p, dtype=float)
        if P.ndim == 1:
            return self.nearest(P)[0]
        return np.array([self.nearest(q)[0] for q in P])

    def along_track(self, p, t: float):
        """Signed distance of p ahead (+) or behind (-) the moving target point, along the
        path's tangent there (horizontal)."""
        s, _ = self.s_at(t - self.t0_s)
        pos, d = self._at(s)
        d2 = d[:2]
        n = float(np.hypot(*d2))
        P = np.asarray(p, dtype=float)
        rel = P[..., :2] - pos[:2]
        out = (rel[..., 0] * d2[0] + rel[..., 1] * d2[1]) / n if n > 0 else np.zeros(rel.shape[:-1])
        return float(out) if P.ndim == 1 else out


class ApproachedPath:
    """``path`` with an approach: until path time ``at_s`` the target flies ``path``; then it
    flies straight from ``start`` (the vehicle's position) to where ``path`` is at ``at_s``, at
    ``speed_mps`` (from rest to rest, at ``accel_m_s2``); then ``path`` goes on from there, its
    time shifted by the approach's duration ``approach_s`` (with ``join_s`` > ``at_s``: the
    approach goes to where the path is at ``join_s``, and the path between is skipped).
    ``at_s = 0``: the approach to the path's start before it begins; later: a rejoin (after a
    hold). The errors (``cross_track``,
    ``along_track``) are the path's."""

    def __init__(self, path, start, speed_mps: float, accel_m_s2: float, at_s: float = 0.0,
                 join_s: float | None = None):
        self.path = path
        k = path.n_axes
        self.at_s = float(at_s)
        #: the path time the approach joins it at (default at_s; later: the part between skipped)
        self.join_s = self.at_s if join_s is None else float(join_s)
        begin = path.state(path.t0_s + self.join_s)[:k]
        start = np.asarray(start, dtype=float)[:k]
        self.approach = SmoothPath([start, begin], speed_mps, accel_m_s2)
        self.approach_s = self.approach.duration_s
        self.points, self.n_axes, self.extend = path.points, k, path.extend
        self.speed_mps, self.t0_s = path.speed_mps, 0.0
        self.length_m = path.length_m

    def part(self, t: float):
        """(the path flown at time t: ``path`` or the approach, the time to ask its ``state``)."""
        if t < self.at_s:
            return self.path, self.path.t0_s + t
        if t < self.at_s + self.approach_s:
            return self.approach, t - self.at_s
        return self.path, self.path.t0_s + t - self.approach_s - self.at_s + self.join_s

    def state(self, t) -> np.ndarray:
        if isinstance(t, np.ndarray):
            return np.stack([self.state(float(ti)) for ti in t])
        path, tp = self.part(t)
        return path.state(tp)

    def __call__(self, t: float) -> np.ndarray:
        return self.state(t)

    def cross_track(self, p):
        return self.path.cross_track(p)

    def along_track(self, p, t: float):
        return self.path.along_track(p, t if t < self.at_s else
                                     max(self.join_s, t - self.approach_s - self.at_s + self.join_s))
