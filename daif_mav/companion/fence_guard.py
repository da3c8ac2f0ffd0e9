"""The fence as a hard limit in flight: one vehicle held at the boundary, then back on its path.

:class:`FenceGuard` owns the hold (every control step, before the setpoint leaves: the
predicted stopping point of the command, the vehicle's shared delay-horizon prediction, must
stay inside the fence, else the vehicle holds), its release (once the path is back inside over
the next :data:`FENCE_LOOKAHEAD_S` and the straight way to it is clear) and the rejoin at
``--approach-speed``; and the fence's figures in the metrics document.
"""

from __future__ import annotations

import math

import numpy as np

from daif_mav.core.mission_paths import ApproachedPath
from daif_mav.link import timebase

#: a path starting farther than this from the vehicle (m) is approached first
APPROACH_MIN_M = 2.0
#: the target's acceleration along a mission path and on its approach, as a share of --max-accel
PATH_ACCEL_SHARE = 0.4
#: a fence hold is released once the target is this far inside (m) and the straight way to it
#: clears the exclusion circles by as much: no release on the boundary itself
RELEASE_MARGIN_M = 1.0
#: ... and once the path stays that far inside over the next this many seconds, and the hold
#: lasted at least FENCE_MIN_HOLD_S (autopilot s): no release just before the path leaves again
FENCE_LOOKAHEAD_S = 3.0
#: how far ahead along the path (s) a fence hold looks for a point to rejoin it at
REJOIN_SEARCH_S = 60.0
FENCE_MIN_HOLD_S = 1.0
#: fence holds and releases are said at most this often (s of wall time); all are counted
FENCE_SAY_EVERY_S = 5.0


class FenceGuard:
    """The fence hold of one vehicle's mission (``mission``: its
    :class:`~daif_mav.companion.mission.MissionFlight`)."""

    def __init__(self, mission, fence):
        self.m, self.v, self.cfg, self.fence = mission, mission.v, mission.cfg, fence
        self.holding = False
        self.stats = {"holds": 0, "held_steps": 0}
        self.rejoins = 0
        self._said = -math.inf
        self._held_since = -math.inf

    def blocks(self, t_s: float, y: np.ndarray, cmd, horizon_s: float) -> bool:
        """Would the command's predicted stopping point leave the fence? Then hold (True) until
        the path is back inside and the way to it is clear."""
        fence = self.fence
        if fence is None:
            return False
        v = self.v
        fl = v.flight
        it = getattr(fl.ctrl, "internals", None) if fl.ctrl is not None else None
        predicted = it.predicted if it is not None else None
        if fl.kind == "velocity":
            vel_cmd = np.asarray(cmd[:3], dtype=float)
        elif fl.kind == "acceleration":
            base = predicted[3:6] if predicted is not None else y[3:6]
            vel_cmd = base + np.asarray(cmd[:3], dtype=float) * max(self.m.lag_s, 0.1)
        else:
            vel_cmd = np.asarray(cmd[3:6], dtype=float)
        lag = fl.lag_s
        stop, _ = v.predicted_stop(predicted, y, horizon_s, lag, velocity=vel_cmd)
        here, _ = v.predicted_stop(predicted, y, horizon_s, lag, velocity=np.zeros(3))
        ok = fence.allows(here[:2], stop[:2])
        if self.holding:
            self.stats["held_steps"] += 1
            if t_s - self._held_since < FENCE_MIN_HOLD_S:
                return True
            join = self._join_point(t_s, y, predicted, horizon_s, lag)
            if join is not None:
                self.holding = False
                self._rejoin(t_s, y, join)
            return True  # this step still a stop: the controller restarts on the next one
        if not ok:
            self.holding = True
            self._held_since = t_s
            self.stats["holds"] += 1
            where = y[:3]
            if timebase.monotonic() - self._said >= FENCE_SAY_EVERY_S:
                self._said = timebase.monotonic()
                self.m.say(f"fence: the predicted stopping point ({stop[0]:.1f}, {stop[1]:.1f}) leaves the fence: "
                          f"holding at N {where[0]:.1f} E {where[1]:.1f} (hold {self.stats['holds']})", "WARN")
                self.m.statustext("fence: holding at the boundary")
            return True
        return False

    def _join_point(self, t_s: float, y, predicted, horizon_s: float, lag: float) -> float | None:
        """The first autopilot time from now (within REJOIN_SEARCH_S) at which the target is
        back inside the fence, stays inside over the next FENCE_LOOKAHEAD_S, and can be reached
        straight from the vehicle without touching the fence: None while there is none."""
        fence, v, fl = self.fence, self.v, self.v.flight
        # the way there keeps clear of every boundary, never closer than the vehicle already is
        m = min(RELEASE_MARGIN_M, 0.9 * fence.clearance_m(y[:2]))
        now_stop, _ = v.predicted_stop(predicted, y, horizon_s, lag)
        for dt in np.arange(0.0, REJOIN_SEARCH_S, 0.5):
            target = fl.target(t_s + dt)
            if fence.clearance_m(target[:2]) < RELEASE_MARGIN_M:
                continue
            if not fence.allows(y[:2], target[:2], m) or not fence.allows(now_stop[:2], target[:2], m):
                continue
            ahead = [fl.target(t_s + dt + a) for a in np.linspace(0.5, FENCE_LOOKAHEAD_S, 6)]
            if all(fence.clearance_m(x[:2]) >= RELEASE_MARGIN_M for x in ahead):
                return t_s + dt
        return None

    def _rejoin(self, t_s: float, y: np.ndarray, join_t_s: float) -> None:
        """Released from a fence hold: fly straight to where the target is at ``join_t_s``
        (skipping the path between) at --approach-speed, it waiting there, then the path goes
        on: no dash at the clamp."""
        v, cfg, fl = self.v, self.cfg, self.v.flight
        path = fl.path
        tau = t_s - fl.target.t0_s
        join = join_t_s - fl.target.t0_s
        k = path.n_axes
        here = y[:k]
        d = float(np.linalg.norm(path.state(join)[:k] - here))
        if d <= APPROACH_MIN_M and join == tau:
            if timebase.monotonic() - self._said >= FENCE_SAY_EVERY_S:
                self.m.say("fence: the path is back inside: resuming")
            return
        ap = ApproachedPath(path, here, cfg.approach_speed, PATH_ACCEL_SHARE * cfg.max_accel, at_s=tau,
                            join_s=join)
        fl.path = ap
        fl.target.path = ap
        # flight time (and the mission's) waits for the rejoin, then goes on from the join point
        v.t_track0 += ap.approach_s - (join - tau)
        self.m.skip_until_t_s = t_s + ap.approach_s
        self.rejoins += 1
        self.m.say(f"fence: the path is back inside: rejoining it, {d:.1f} m at {cfg.approach_speed:g} m/s")

    def document(self) -> dict:
        return dict(self.stats, zones=len(self.fence.zones), rejoins=self.rejoins)
