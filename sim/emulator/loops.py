"""The emulated autopilot's loops of :class:`sim.emulator.vehicle.VehicleBatch`, compiled (numba,
cached on disk): one source over the fleet axis, a lone vehicle being a fleet of one.

Per row, every tick (the vehicle module's docstring has the loops): the velocity reference from
the position and velocity targets, clipped to the speed limits; the velocity loop's acceleration,
clipped to the acceleration limits; the ground (resting, falling); the yaw slew. After the
plant's step: touchdown. When telemetry asks: the attitude. The row's loop terms live in one array (:data:`ROW_COLUMNS`), set when
its target changes. The arithmetic is numpy's, operation for operation (the same bits as the
vectorised loops these replaced): ``np.minimum`` / ``np.maximum`` with their NaN propagation,
``np.mod``'s floor remainder for angles.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from daif_mav.core.kernels import njit
from daif_mav.core.models import AxisModel
from daif_mav.sim.airframes import GRAVITY_M_S2
from daif_mav.sim.plants import Plant

_TWO_PI = 2.0 * math.pi

#: the columns of a batch's row array: the loop terms of each row's target (kp: the position
#: gain on axes with a position target; p_ref, v_ff, a_ff: the targets, 0 where none; closed: 0
#: on open-loop axes; up, down: vertical speed limits; yaw_t, has_yaw, rate_t: the yaw target or
#: rate) and its parameters
ROW_COLUMNS = ("kp", 3), ("p_ref", 3), ("v_ff", 3), ("a_ff", 3), ("closed", 3), ("up", 1), ("down", 1), \
    ("yaw_t", 1), ("has_yaw", 1), ("rate_t", 1), ("gain", 1), ("lag", 1), ("vmax_xy", 1), ("amax", 1), \
    ("yaw_rate_max", 1)
_OFF = dict(zip((name for name, _ in ROW_COLUMNS), itertools.accumulate((w for _, w in ROW_COLUMNS), initial=0)))
KP, P_REF, V_FF, A_FF, CLOSED, UP, DOWN, YAW_T, HAS_YAW, RATE_T, GAIN, LAG, VMAX_XY, AMAX, YAW_RATE_MAX = \
    (_OFF[n] for n, _ in ROW_COLUMNS)
WIDTH = sum(w for _, w in ROW_COLUMNS)


@njit(cache=True)
def _maximum(a, b):   # pragma: no cover (compiled)
    """np.maximum of two floats (NaN propagates; of two equal ones, b: -0.0 vs 0.0)."""
    return a if (a > b or a != a) else b


@njit(cache=True)
def _minimum(a, b):   # pragma: no cover (compiled)
    """np.minimum of two floats (NaN propagates; of two equal ones, b)."""
    return a if (a < b or a != a) else b


@njit(cache=True)
def _wrap(x):   # pragma: no cover (compiled)
    """An angle into [-pi, pi): np.mod(x + pi, 2 pi) - pi."""
    return np.mod(x + math.pi, _TWO_PI) - math.pi


@njit(cache=True)
def loops(R, x, armed, on_ground, yaw, yaw_rate, dt, velocity_input, v_ref, a, u, falling):   # pragma: no cover
    """One tick of every row's loops before the plant's step, in place: v_ref (N, 3), the clipped
    acceleration a (N, 3), the plant's input u (N, 3: a, or with ``velocity_input`` the velocity
    the velocity-loop plant is fed), ``falling`` (disarmed in the air), ``on_ground`` (now: resting
    on the ground unless asked to climb; a resting row's velocity in x zeroed), yaw and yaw_rate
    slewed over dt. Returns the number of falling rows."""
    n = x.shape[0]
    n_falling = 0
    any_yaw = False
    for r in range(n):
        if R[r, HAS_YAW] != 0.0:
            any_yaw = True
    turning = False
    for r in range(n):
        for i in range(3):
            v_ref[r, i] = R[r, V_FF + i] + R[r, KP + i] * (R[r, P_REF + i] - x[r, i])
        h = math.hypot(v_ref[r, 0], v_ref[r, 1])
        vmax = R[r, VMAX_XY]
        if h > vmax:
            s = vmax / h
            v_ref[r, 0] *= s
            v_ref[r, 1] *= s
        v_ref[r, 2] = _minimum(_maximum(v_ref[r, 2], -R[r, UP]), R[r, DOWN])
        lag = R[r, LAG]
        for i in range(3):
            a[r, i] = (v_ref[r, i] - x[r, 3 + i]) / lag * R[r, CLOSED + i] + R[r, A_FF + i]
        amax = R[r, AMAX]
        h = math.hypot(a[r, 0], a[r, 1])
        if h > amax:
            s = amax / h
            a[r, 0] *= s
            a[r, 1] *= s
        a[r, 2] = _minimum(_maximum(a[r, 2], -amax), amax)
        fall = not (armed[r] or on_ground[r])
        rest = on_ground[r] and not (armed[r] and a[r, 2] < 0.0)
        falling[r] = fall
        if fall:
            n_falling += 1
            a[r, 0], a[r, 1], a[r, 2] = 0.0, 0.0, GRAVITY_M_S2
        if rest:
            for i in range(3):
                a[r, i] = 0.0
                x[r, 3 + i] = 0.0
        on_ground[r] = rest
        for i in range(3):
            if not velocity_input:
                u[r, i] = a[r, i]
            elif rest:
                u[r, i] = 0.0
            elif R[r, CLOSED + i] > 0.0 and armed[r]:
                u[r, i] = v_ref[r, i]
            else:
                u[r, i] = x[r, 3 + i] + a[r, i] * lag
        # yaw slews to its target (or turns at the target rate) at most max_yaw_rate
        rmax = R[r, YAW_RATE_MAX]
        want = R[r, RATE_T]
        if any_yaw and R[r, HAS_YAW] != 0.0:
            want = _wrap(R[r, YAW_T] - yaw[r]) / max(dt, 1e-9)
        rate = _minimum(_maximum(want, -rmax), rmax)
        if rest:
            rate = 0.0
        yaw_rate[r] = rate
        if rate != 0.0:
            turning = True
    if turning:  # every row wrapped once one turns (the vectorised loops' bits)
        for r in range(n):
            yaw[r] = _wrap(yaw[r] + yaw_rate[r] * dt)
    return n_falling


@njit(cache=True)
def touchdown(x, on_ground, touchdown_t, t):   # pragma: no cover (compiled)
    """After the plant's step: a row at or below the ground (z >= 0) in the air touches down at t;
    a row on the ground has z and its velocity zeroed."""
    for r in range(x.shape[0]):
        if x[r, 2] >= 0.0 and not on_ground[r]:
            on_ground[r] = True
            touchdown_t[r] = t
        if on_ground[r]:
            for i in range(2, x.shape[1]):
                x[r, i] = 0.0


@njit(cache=True)
def attitude(yaw, accel, roll, pitch):   # pragma: no cover (compiled)
    """(roll, pitch) per row, rad, that would produce the commanded horizontal acceleration
    (``math``'s cos, sin and atan2: libm's, as numpy's ufuncs on hosts without SVML)."""
    for r in range(yaw.shape[0]):
        c, s = math.cos(yaw[r]), math.sin(yaw[r])
        an, ae = accel[r, 0], accel[r, 1]
        roll[r] = math.atan2(-s * an + c * ae, GRAVITY_M_S2)
        pitch[r] = -math.atan2(c * an + s * ae, GRAVITY_M_S2)


_WARM: list = []


def warm() -> None:
    """Run the kernels once per process (loaded from numba's disk cache, compiled on the very
    first run), and the plant's compiled step: before a flight,
    never on its first tick."""
    if _WARM:
        return
    _WARM.append(True)
    R = np.zeros((1, WIDTH))
    R[:, LAG] = R[:, AMAX] = 1.0
    x, s3 = np.zeros((1, 6)), np.zeros((1, 3))
    b, f = np.zeros(1, dtype=bool), np.zeros(1)
    for vel in (False, True):
        loops(R, x, b, b.copy(), f.copy(), f.copy(), 0.004, vel, s3.copy(), s3.copy(), s3.copy(), b.copy())
    touchdown(x, b, f, 0.0)
    attitude(f, s3, f.copy(), f.copy())
    Plant(AxisModel(3, 0.4)).step(0.004, np.zeros(3))   # the plant's compiled step (sim.plants.Plant)
