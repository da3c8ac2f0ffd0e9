"""Airframe presets: vehicles flown by an autopilot's own loops, defined by its parameters.

A preset is an autopilot family ("ardupilot" or "px4"), that autopilot's parameters (what the
emulator answers over the parameter protocol, and what the companion builds its model from:
:func:`daif_mav.core.autopilot.autopilot_params`) and a :class:`Body`: what no parameter gives
(dead time, drag, the attitude's dynamics beyond the autopilot's first-order response, the
tilt-rate limit). An :class:`AirframePlant` flies that structure, for one vehicle or a batch of B
(the interface of :class:`sim.plants.Plant`: ``command(u, t)``, ``step(dt)``, ``state``); the
emulator's vehicle and the offline closed loop fly the same presets (:data:`AIRFRAMES`).

Per axis group (horizontal: north, east, as a 2-D vector; vertical: down), every ``h`` (<= 4 ms):

1. setpoint shaper: the core's (:meth:`daif_mav.core.autopilot.AutopilotModel.shape`:
   ArduCopter's jerk- and acceleration-limited sqrt controller, PSC_JERK_XY / WPNAV_ACCEL;
   PX4 OFFBOARD passes the setpoint through), giving v_s and a_s;
2. the autopilot's loops, as the model has them: the position target error e' = v_s - v
   (PSC_POSXY_P on it; PX4: none), verr = v_s + P_pos e - v, a_des = ff a_s + P verr + I int(verr)
   + D verr' (PSC_VELXY_P/I/D, MPC_XY_VEL_P/I/D_ACC); the integral bounded by its limit
   (PSC_VELXY_IMAX; otherwise the loop's), a_des clipped to the lean angle's acceleration
   (ANGLE_MAX, MPC_TILTMAX_AIR; horizontal in norm) and, vertically, to the shaper's limit;
3. horizontal: the attitude target theta_t (theta = atan(a_des / g) per axis) follows with the
   model's lag tau_att (ArduCopter: ATC_INPUT_TC) at most the tilt rate fast, the tilt follows
   it with the body's ``attitude_lag_s``, thrust gives g tan(theta); vertical: the thrust
   acceleration likewise, with the model's lag then the body's ``thrust_lag_s``;
4. body: v' = thrust - (drag_lin + drag_quad |v_air|) v_air + external, v_air = v - wind.

What the companion's model lacks is what a real vehicle adds: the dead time, quadratic drag,
the lean-angle, tilt-rate and integrator limits, wind acting through the air-relative velocity,
and the second stage of the attitude.

Each preset documents its dead time (:attr:`Airframe.dead_time_s`) and its dominant time
constant (:meth:`Airframe.dominant_time_constant_s`: from the end of the dead time to 63 % of a
1 m/s step's final value, noise-free, computed from the preset itself).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from daif_mav.core.autopilot import (ARDUCOPTER_PARAMS, PX4_PARAMS, AutopilotModel, AutopilotParams,
                                     autopilot_params)
from daif_mav.core.models import check_dt, check_finite
from daif_mav.core.predictor import CommandLine

from .plants import DisturbanceWindows, StateView
from .wind import CALM, Wind, WindField

GRAVITY_M_S2 = 9.80665
H_MAX_S = 0.004   # integration substep (the emulator's 250 Hz tick)

#: the limits the plant reads beyond the model's parameters, with the family's defaults:
#: ArduCopter's lean angle (centidegrees) and velocity-integrator limit (cm/s^2), PX4's tilt (deg)
ARDUPILOT_LIMITS = {"ANGLE_MAX": 3000.0, "PSC_VELXY_IMAX": 1000.0}
PX4_LIMITS = {"MPC_TILTMAX_AIR": 45.0}


def substep_for(step_s: float) -> float:
    """The substep for a caller stepping every ``step_s``: step_s / n, at most :data:`H_MAX_S`."""
    return step_s / max(1, math.ceil(step_s / H_MAX_S - 1e-9))


@dataclass(frozen=True)
class Body:
    """What no autopilot parameter gives: the vehicle's dead time (a setpoint's arrival to its
    first effect), drag, the attitude's (and thrust's) lag behind the autopilot's first-order
    response, and its tilt-rate limit."""

    dead_time_s: float
    drag_lin_1_s: float               # horizontal linear (rotor) drag, 1/s
    drag_quad_1_m: float = 0.0        # horizontal quadratic (body) drag, 1/m
    drag_z_1_s: float = 0.1           # vertical linear drag, 1/s
    attitude_lag_s: float = 0.0       # the tilt behind the attitude target
    thrust_lag_s: float = 0.0         # the vertical thrust behind its target
    max_tilt_rate_rad_s: float = math.radians(120.0)


@dataclass(frozen=True)
class Airframe:
    """A preset: an autopilot family, its parameters (name, value) and a :class:`Body`; the
    companion is told the family (as a HEARTBEAT would) and reads the parameters, never the body."""

    name: str
    autopilot: str                   # "px4" or "ardupilot"
    description: str
    params: tuple[tuple[str, float], ...]
    body: Body

    def parameters(self) -> dict[str, float]:
        """Its autopilot's parameters, as that family names them (what the emulator answers and
        the companion's autopilot model reads)."""
        return dict(self.params)

    def with_params(self, **changes) -> "Airframe":
        """The same preset with some of its parameters changed."""
        return replace(self, params=_params(self.parameters(), changes))

    @functools.cached_property
    def loops(self) -> AutopilotParams:
        """The autopilot's loops as its parameters define them (the model the companion builds)."""
        return autopilot_params(self.autopilot, self.parameters())

    @property
    def dead_time_s(self) -> float:
        return self.body.dead_time_s

    @property
    def max_tilt_rad(self) -> float:
        """The lean-angle limit (ANGLE_MAX, MPC_TILTMAX_AIR)."""
        p = self.parameters()
        return math.radians(p["ANGLE_MAX"] / 100.0 if self.autopilot == "ardupilot" else p["MPC_TILTMAX_AIR"])

    @property
    def max_tilt_rate_rad_s(self) -> float:
        return self.body.max_tilt_rate_rad_s

    @property
    def integrator_limit_m_s2(self) -> float | None:
        """What the horizontal velocity integral may contribute (PSC_VELXY_IMAX); None: the loop's limit."""
        return self.parameters()["PSC_VELXY_IMAX"] / 100.0 if self.autopilot == "ardupilot" else None

    @property
    def loop_accel_m_s2(self) -> float:
        """The horizontal loop output's limit: the lean angle's acceleration. ArduCopter limits
        its setpoint shaper to WPNAV_ACCEL but its loop's output only to the lean angle
        (AC_PosControl), so in a steady wind it keeps authority beyond what the drag takes."""
        return GRAVITY_M_S2 * math.tan(self.max_tilt_rad)

    def correction_jerk_m_s3(self) -> float:
        """The fastest the horizontal acceleration can change in answer to a new command: the
        shaper's jerk limit, and twice the tilt rate's g theta' / cos^2 theta_max (a change
        against a tilt already moving at its limit the other way)."""
        tilt = 2.0 * GRAVITY_M_S2 * self.max_tilt_rate_rad_s / math.cos(self.max_tilt_rad) ** 2
        h = self.loops.horizontal
        return min(h.jerk_max_m_s3, tilt) if h.shaped else tilt

    def step_response(self, step_m_s: float = 1.0, axis: int = 0, duration_s: float = 8.0,
                      wind: Wind = CALM, h_s: float = H_MAX_S) -> tuple[np.ndarray, np.ndarray]:
        """(t, velocity on ``axis``) of a noise-free step of the velocity setpoint at t = 0."""
        plant = AirframePlant(self, n_axes=3, wind=wind, h_s=h_s)
        u = np.zeros(3)
        u[axis] = step_m_s
        plant.command(u, 0.0)
        n = int(round(duration_s / h_s))
        t, v = np.zeros(n + 1), np.zeros(n + 1)
        for i in range(n):
            plant.step(h_s)
            t[i + 1], v[i + 1] = plant.t, plant.velocity[axis]
        return t, v

    def dominant_time_constant_s(self, axis: str = "horizontal") -> float:
        """From the end of the dead time to 63 % of a 1 m/s step's final value (noise-free; the
        final value is the setpoint, which the loop's integral reaches)."""
        return _tau63(self, axis)

    def figures(self, axis: str = "horizontal") -> dict:
        """Dead time, dominant time constant, overshoot and settling of a 1 m/s step."""
        return _figures(self, axis)


@functools.lru_cache(maxsize=64)
def _figures(af: Airframe, axis: str) -> dict:
    # the final value is the setpoint: every preset's velocity loop has integral action
    t, v = af.step_response(1.0, 0 if axis == "horizontal" else 2, duration_s=30.0)
    frac = v
    i63 = int(np.argmax(frac >= 1.0 - math.exp(-1.0)))
    f0, f1 = frac[i63 - 1], frac[i63]
    t63 = t[i63 - 1] + (1.0 - math.exp(-1.0) - f0) / (f1 - f0) * (t[i63] - t[i63 - 1])
    out = np.nonzero(np.abs(frac - 1.0) > 0.05)[0]
    return {"dead_time_s": af.dead_time_s, "tau63_s": float(t63 - af.dead_time_s),
            "overshoot_pct": max(0.0, float(frac.max()) - 1.0) * 100.0,
            "settling_5pct_s": float(t[out[-1] + 1]) if len(out) else 0.0}


def _tau63(af: Airframe, axis: str) -> float:
    return _figures(af, axis)["tau63_s"]


class AirframePlant(StateView):
    """A batch of B vehicles of one preset (k = 2: north, east; k = 3: plus down), input the
    velocity setpoint (after ``dead_time_s``), in wind (one :class:`Wind` for all or one per row;
    ``seeds`` seed their turbulence) and external acceleration windows
    (:class:`sim.plants.Disturbance`, as :class:`sim.plants.Plant`).

    ``step(dt)`` integrates in fixed substeps of at most ``h_s``, each with the setpoint active
    at its start: every row on the same time grid, elementwise, so a row's bits do not depend on
    the batch. The emulator drives :meth:`advance` directly with its references (its autopilot
    applies the dead time)."""

    input_kind = "velocity"

    def __init__(self, airframe: Airframe, n_axes: int = 2, x0=None, *, t0: float = 0.0,
                 wind=CALM, seeds=None, disturbances=(), batch: int = 1, h_s: float = H_MAX_S,
                 dead_time_s: float | None = None):
        if n_axes not in (2, 3):
            raise ValueError(f"an airframe has 2 (north, east) or 3 (NED) axes, got {n_axes}")
        self.airframe = airframe
        self.n_axes, self.B, k = n_axes, int(batch), n_axes
        self.h = check_dt("h_s", h_s)
        x = np.zeros((self.B, 2 * k)) if x0 is None else np.array(np.broadcast_to(np.asarray(x0, dtype=float), (self.B, 2 * k)))
        self._x = x
        self.t = check_finite("t0", t0)
        self.dead_time_s = airframe.dead_time_s if dead_time_s is None else check_dt("dead_time_s", dead_time_s)
        self.wind = WindField(wind, self.h, self.B, seeds)
        self.air = self.wind.now()
        loops, body = airframe.loops, airframe.body
        # the core's shaper, ticking at the substep
        self._shaper = AutopilotModel(loops.with_(loop_rate_hz=1.0 / self.h), k)
        lo = self._shaper.loops
        col = lambda name: np.array([getattr(a, name) for a in lo])  # noqa: E731
        self.pos_p, self.kp, self.ki, self.kd, self.ff = (col(n) for n in ("pos_p_1_s", "vel_p_1_s", "vel_i_1_s2", "vel_d", "ff"))
        self.att_gain = 1.0 - np.exp(-self.h / col("tau_att_s"))
        second = np.array([body.attitude_lag_s] * 2 + [body.thrust_lag_s])[:k]
        self.lag2_gain = np.where(second > 0, 1.0 - np.exp(-self.h / np.maximum(second, 1e-12)), 1.0)
        self.drag_lin = np.array([body.drag_lin_1_s] * 2 + [body.drag_z_1_s])[:k]
        self.drag_quad = np.array([body.drag_quad_1_m] * 2 + [0.0])[:k]
        self.loop_h = airframe.loop_accel_m_s2                       # the loops' outputs
        self.loop_z = loops.vertical.accel_max_m_s2
        self.tilt_rate_h = airframe.max_tilt_rate_rad_s * self.h
        imax = airframe.integrator_limit_m_s2
        lim = np.array([self.loop_h if imax is None else imax] * 2 + [self.loop_z])[:k]
        self.ilim = np.where(self.ki > 0, lim / np.maximum(self.ki, 1e-12), 0.0)
        self.max_tilt = airframe.max_tilt_rad
        self.rest()
        self._inputs = CommandLine(k, self.B)
        self._inputs.reset(self.t)
        self._windows = DisturbanceWindows(disturbances, self.B, k)
        self._last_input = np.zeros((self.B, k))

    def rest(self, rows: np.ndarray | None = None) -> None:
        """Loops at rest (on the ground): shaper, position target, integrator, attitude and
        thrust zeroed (of the ``rows`` (B,) bool mask only, if given)."""
        B, k = self.B, self.n_axes
        if rows is not None:
            self.v_s[rows] = self._x[rows, k:]
            for a in (self.a_s, self.e, self.integ, self.tilt_t, self.tilt, self.thrust_t, self.thrust, self.acc):
                a[rows] = 0.0
            return
        self.v_s = self._x[:, k:].copy()
        self.a_s = np.zeros((B, k))
        self.e = np.zeros((B, k))        # the position target minus the position
        self.integ = np.zeros((B, k))
        self.tilt_t = np.zeros((B, 2))   # the attitude target (tilt per horizontal axis)
        self.tilt = np.zeros((B, 2))
        self.thrust_t = np.zeros((B, k - 2))   # the vertical thrust's target (above hover)
        self.thrust = np.zeros((B, k))   # the acceleration the rotors give (vertical: above hover)
        self.acc = np.zeros((B, k))      # the body's acceleration (the D term's v')

    # -- Plant's interface (and StateView's state, position, velocity, last_input) ----------
    def air_velocity(self) -> np.ndarray:
        """The wind (the air's velocity) now, (B, 3) or (3,)."""
        return self.air[0] if self.B == 1 else self.air

    def command(self, u, t=None) -> None:
        """Accept a velocity setpoint (k,) or (B, k) at time t (default now); it acts after
        the dead time."""
        t = self.t if t is None else t
        self._inputs._push(t + self.dead_time_s, np.broadcast_to(np.asarray(u, dtype=float), (self.B, self.n_axes)))
        self._inputs.forget_before(self.t)

    def step(self, dt: float, u=None) -> np.ndarray:
        """Advance dt seconds (``u``, if given, is accepted now)."""
        dt = check_dt("dt", dt)
        if u is not None:
            self.command(u)
        n = self._substeps(dt)
        for i in range(n):
            t = self.t + i * self.h
            u_act = self._inputs.command_at(np.full(self.B, t) if self.B > 1 else t)
            self._last_input = u_act
            self._substep(u_act, None, None, t)
        self.t += dt
        return self.state

    def _substeps(self, dt: float) -> int:
        n = int(round(dt / self.h))
        if abs(n * self.h - dt) > 1e-9 * max(1.0, dt):
            raise ValueError(f"an airframe steps in multiples of its substep {self.h:g} s, got {dt:g} s")
        return n

    # -- the emulator's entry ----------------------------------------------------------------
    def advance(self, dt: float, v_ref: np.ndarray, a_ff: np.ndarray | None = None,
                open_loop: np.ndarray | None = None, resting: np.ndarray | None = None) -> None:
        """Advance dt with references given directly ((k,) arrays for every row, or (B, k)):
        velocity ``v_ref``, acceleration feed-forward ``a_ff``; ``open_loop`` axes (bool, same
        shapes) follow ``a_ff`` alone (no velocity loop), as autopilots follow acceleration-only
        setpoints; ``resting`` rows ((B,) bool) stay as :meth:`idle` leaves them (on the ground)."""
        if resting is not None and resting.all():
            self.idle(dt)
            return
        if resting is not None and not resting.any():
            resting = None
        v_ref = np.asarray(v_ref, dtype=float).reshape(-1, self.n_axes)
        a_ff = None if a_ff is None else np.asarray(a_ff, dtype=float).reshape(-1, self.n_axes)
        open_loop = None if open_loop is None else np.asarray(open_loop, dtype=bool).reshape(-1, self.n_axes)
        for i in range(self._substeps(dt)):
            if resting is not None:
                still = self._x[resting]
            self._substep(v_ref, a_ff, open_loop, self.t + i * self.h)
            if resting is not None:
                self._x[resting] = still
                self.rest(resting)
        self.t += dt

    def idle(self, dt: float) -> None:
        """Advance dt at rest (on the ground): loops zeroed, the wind goes on."""
        self.rest()
        for _ in range(self._substeps(dt)):
            self.air = self.wind.advance()
        self.t += dt

    # -- one substep -------------------------------------------------------------------------
    def _substep(self, v_ref, a_ff, open_loop, t: float) -> None:
        h = self.h
        k = self.n_axes
        x = self._x
        p, v = x[:, :k], x[:, k:]
        # 1. the autopilot's setpoint shaper
        self.v_s, self.a_s = self._shaper.shape(np.asarray(v_ref, dtype=float), self.v_s, self.a_s)
        # 2. its position and velocity loops (the model's, module docstring)
        self.e = self.e + (self.v_s - v) * h
        verr = self.v_s + self.pos_p * self.e - v
        self.integ = np.minimum(np.maximum(self.integ + verr * h, -self.ilim), self.ilim)
        dverr = self.a_s + self.pos_p * (self.v_s - v) - self.acc
        a_des = self.ff * self.a_s + self.kp * verr + self.ki * self.integ + self.kd * dverr
        if a_ff is not None:
            a_des = a_des + np.nan_to_num(a_ff)
        if open_loop is not None and open_loop.any():
            a_des = np.where(open_loop, np.nan_to_num(a_ff), a_des)
            self.v_s = np.where(open_loop, v, self.v_s)
            for a in (self.a_s, self.e, self.integ):
                a[...] = np.where(open_loop, 0.0, a)
        a_des = _clip_h(a_des, self.loop_h, self.loop_z, k)
        # 3. attitude (tilt per horizontal axis): the target's lag and rate limit, then the tilt's;
        #    vertical: the thrust's two lags
        g = self.att_gain
        rate = self.tilt_rate_h
        tilt_t = self.tilt_t
        d = np.minimum(np.maximum((np.arctan(a_des[:, :2] * (1.0 / GRAVITY_M_S2)) - tilt_t) * g[:2], -rate), rate)
        self.tilt_t = tilt_t = np.minimum(np.maximum(tilt_t + d, -self.max_tilt), self.max_tilt)
        self.tilt = self.tilt + (tilt_t - self.tilt) * self.lag2_gain[:2]
        thrust = GRAVITY_M_S2 * np.tan(self.tilt)
        if k == 3:
            self.thrust_t = self.thrust_t + (a_des[:, 2:] - self.thrust_t) * g[2:]
            thrust = np.concatenate((thrust, self.thrust[:, 2:] + (self.thrust_t - self.thrust[:, 2:]) * self.lag2_gain[2:]), axis=1)
        self.thrust = thrust
        # 4. body in the air
        air = self.air[:, :k]
        v_air = v - air
        speed = np.sqrt(v_air[:, :1] * v_air[:, :1] + v_air[:, 1:2] * v_air[:, 1:2])
        acc = thrust - (self.drag_lin + self.drag_quad * speed) * v_air
        ext = self._windows.at(t)
        if ext is not None:
            acc = acc + ext
        x[:, :k] = p + v * h + 0.5 * acc * (h * h)
        x[:, k:] = v + acc * h
        self.acc = acc
        self.air = self.wind.advance()


def _clip_h(a: np.ndarray, amax_h: float, amax_z: float, k: int) -> np.ndarray:
    """Horizontal part clipped to amax_h in norm, vertical to +-amax_z."""
    n = np.sqrt(a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1])
    if not (n > amax_h).any():
        out = a.copy()
    else:
        out = a * np.where(n > amax_h, amax_h / np.maximum(n, amax_h), 1.0)[:, None]
    if k == 3:
        out[:, 2] = np.minimum(np.maximum(out[:, 2], -amax_z), amax_z)
    return out


AIRFRAMES: dict[str, Airframe] = {}


def _register(af: Airframe) -> Airframe:
    AIRFRAMES[af.name] = af
    return af


def airframe(name: str) -> Airframe:
    """A preset by name (ValueError naming the choices otherwise)."""
    try:
        return AIRFRAMES[name]
    except KeyError:
        raise ValueError(f"unknown airframe {name!r}; choose one of {', '.join(AIRFRAMES)}") from None


def trim(plant: AirframePlant, velocity) -> None:
    """Put every row in steady flight at ``velocity`` (k,) or (B, k) in the current wind: the
    shaper at it, the integral (without one: the position target's error) holding the drag,
    attitude and thrust to match."""
    k = plant.n_axes
    v = np.broadcast_to(np.asarray(velocity, dtype=float), (plant.B, k)).copy()
    plant._x[:, k:] = v
    v_air = v - plant.air[:, :k]
    speed = np.sqrt(np.sum(v_air[:, :2] * v_air[:, :2], axis=1, keepdims=True))
    thrust = (plant.drag_lin + plant.drag_quad * speed) * v_air
    plant.rest()
    plant.v_s = v.copy()
    held = plant.ki > 0
    plant.integ = np.where(held, thrust / np.maximum(plant.ki, 1e-12), 0.0)
    plant.e = np.where(held, 0.0, thrust / np.maximum(plant.kp * plant.pos_p, 1e-12))
    plant.tilt = np.arctan(thrust[:, :2] / GRAVITY_M_S2)
    plant.tilt_t, plant.thrust_t, plant.thrust = plant.tilt.copy(), thrust[:, 2:].copy(), thrust
    plant._inputs.reset(plant.t, v)


# -- the presets ---------------------------------------------------------------------------------

def ardupilot(**changes) -> tuple[tuple[str, float], ...]:
    """An ArduCopter parameter set: its defaults (the model's, :data:`ARDUPILOT_LIMITS`) with ``changes``."""
    return _params({**ARDUCOPTER_PARAMS, **ARDUPILOT_LIMITS}, changes)


def px4(**changes) -> tuple[tuple[str, float], ...]:
    """A PX4 parameter set: its defaults (the model's, :data:`PX4_LIMITS`) with ``changes``."""
    return _params({**PX4_PARAMS, **PX4_LIMITS}, changes)


def _params(base: dict, changes: dict) -> tuple[tuple[str, float], ...]:
    unknown = set(changes) - set(base)
    if unknown:
        raise ValueError(f"not a parameter of this family: {', '.join(sorted(unknown))}")
    return tuple(sorted({**base, **{n: float(x) for n, x in changes.items()}}.items()))


_register(Airframe(
    "arducopter", "ardupilot",
    "ArduCopter 4.7-dev SITL (--model +, default copter params) in GUIDED: ArduCopter's default "
    "parameters (PSC_POSXY_P 1, PSC_VELXY_P/I/D 2/1/0.5, IMAX 10 m/s^2, PSC_JERK_XY 5 m/s^3, "
    "WPNAV_ACCEL 2.5 m/s^2, ANGLE_MAX 30 deg, ATC_INPUT_TC 0.15 s) and a body fitted by least squares "
    "to ten companion flights on it (/work/flights/g150b: daif+, daif, ppd, smith and a held "
    "setpoint, two each, 150 ms each way, a 6 m/s step from 90 deg across the 45 deg line), their "
    "setpoints replayed at the autopilot (daif_mav.calibration.replay): dead time 0.041 s, linear drag "
    "0.384 1/s (no quadratic term found), the tilt 0.081 s behind the attitude target. RMS "
    "cross-track residual over the 3 s after the step 0.0098 m (0.005-0.014 m per flight; the "
    "preset fitted before in its own structure: 0.045 m); flights not used in the fit (50 and 300 "
    "ms each way) 0.005-0.016 m. Its 1 m/s step: 5 % at 0.30 s, 63 % at 0.78 s, 10-90 % in 0.88 s, "
    "2.5 % overshoot (SITL: 0.22 s, 0.72 s, 0.93 s, 0.3 %); a 6 m/s wind step at zero velocity "
    "peaks at 0.62 m/s 0.63 s after it (SITL: 0.66-0.79 m/s at 0.62 s). The vertical loop (PSC_POSZ_P "
    "1, PSC_VELZ_P 5, no integral: ArduCopter's thrust loop is the lag) does not overshoot (SITL: "
    "8.65 %).",
    ardupilot(),
    Body(dead_time_s=0.041, drag_lin_1_s=0.384, drag_quad_1_m=0.0, drag_z_1_s=0.1, attitude_lag_s=0.081,
         thrust_lag_s=0.05, max_tilt_rate_rad_s=math.radians(90.0))))

_register(Airframe(
    "px4-sih", "px4",
    "PX4 SIH quadrotor (airframe 10040) in OFFBOARD: PX4's default parameters (MPC_XY_VEL_P/I/D_ACC "
    "1.8/0.4/0.2, no setpoint shaping in OFFBOARD, MPC_TILTMAX_AIR 45 deg; vertical MPC_Z_VEL_P/I_ACC "
    "4/2) on SIH's body (SIH_KDV 1 on 1 kg: drag 1.057 1/s, as fitted before to its response to a "
    "6 m/s wind step at zero velocity, python -m daif_mav.calibration.steps --wind 6,135), dead time 0.05 s. "
    "Against the preset fitted before in its own structure (which matched SITL's wind step to 0.054 "
    "m/s and its noisy velocity steps to 0.22 m/s): RMS 0.037 m/s over a 1 m/s step's 15 s, 0.058 "
    "m/s over the wind step's 8 s (peak 1.99 m/s at 1.2 s; SITL: 2.07 m/s at 0.97 s). Without a "
    "feed-forward its step rises slower at first (63 % at 1.05 s; SITL ~0.75 s, the earlier preset "
    "0.64 s) and then creeps up on the integral as SITL's does (0.77 m/s at 3 s).",
    px4(),
    Body(dead_time_s=0.05, drag_lin_1_s=1.057, drag_quad_1_m=0.0015, drag_z_1_s=0.38, attitude_lag_s=0.0,
         thrust_lag_s=0.0, max_tilt_rate_rad_s=math.radians(220.0))))

_register(Airframe(
    "heavy-lift", "ardupilot",
    "Synthetic: a sluggish heavy-lift octocopter on ArduCopter: long dead time (0.12 s), soft "
    "attitude (ATC_INPUT_TC 0.3 s, the tilt 0.05 s behind it, 45 deg/s), softer loops (PSC_VELXY_P/I/D "
    "1.2/0.5/0.2, PSC_POSXY_P 0.8), low jerk and acceleration limits (2 m/s^3, 2 m/s^2), a 20 deg lean "
    "angle, large drag area, slow thrust response: 63 % of a 1 m/s step 1.29 s after the dead time, "
    "2 % overshoot.",
    ardupilot(PSC_JERK_XY=2.0, WPNAV_ACCEL=200.0, PSC_POSXY_P=0.8, PSC_VELXY_P=1.2, PSC_VELXY_I=0.5,
              PSC_VELXY_D=0.2, ANGLE_MAX=2000.0, ATC_INPUT_TC=0.3, PSC_POSZ_P=1.0, PSC_VELZ_P=3.0,
              PSC_JERK_Z=2.0, PILOT_ACCEL_Z=120.0),
    Body(dead_time_s=0.12, drag_lin_1_s=0.2, drag_quad_1_m=0.015, drag_z_1_s=0.2, attitude_lag_s=0.05,
         thrust_lag_s=0.25, max_tilt_rate_rad_s=math.radians(45.0))))

_register(Airframe(
    "racer", "px4",
    "Synthetic: a twitchy 5-inch racer on PX4 with a stiff, underdamped velocity loop "
    "(MPC_XY_VEL_P/I/D_ACC 8/3/0): short dead time (0.02 s), a 60 deg tilt at 600 deg/s, little drag: "
    "63 % of a 1 m/s step 0.18 s after the dead time, 14 % overshoot, within 5 % from 0.61 s.",
    px4(MPC_XY_VEL_P_ACC=8.0, MPC_XY_VEL_I_ACC=3.0, MPC_XY_VEL_D_ACC=0.0, MPC_ACC_HOR_MAX=12.0,
        MPC_TILTMAX_AIR=60.0, MPC_Z_VEL_P_ACC=8.0, MPC_Z_VEL_I_ACC=4.0, MPC_ACC_UP_MAX=10.0),
    Body(dead_time_s=0.02, drag_lin_1_s=0.15, drag_quad_1_m=0.01, drag_z_1_s=0.05, attitude_lag_s=0.02,
         thrust_lag_s=0.0, max_tilt_rate_rad_s=math.radians(600.0))))
