"""Airframe presets: vehicles that are not the companion's model.

The companion models an autopilot's velocity loop as dead time + a first-order lag
(:data:`daif_mav.companion.flight.PROFILES`). A real one is not that: it shapes the setpoint with
jerk and acceleration limits, closes a PI velocity loop through an attitude loop with its own lag
and tilt-rate limit (second order, with overshoot), flies through air with drag (so wind acts
through the air-relative velocity), and its vertical axis (thrust) differs from the horizontal
ones (tilt). An :class:`AirframePlant` is that, for one vehicle or a batch of B (the same
interface as :class:`sim.plants.Plant`: ``command(u, t)``, ``step(dt)``, ``state``); the
emulator's vehicle and the offline closed loop fly the same presets (:data:`AIRFRAMES`).

Per axis group (horizontal: north, east; vertical: down), every ``h`` (<= 4 ms) of simulated time:

1. setpoint shaper: a_ref = clip(v_ref - v_s, +-a_max) / tau_shape; the shaped acceleration a_s
   moves towards a_ref at most j_max (jerk limit), v_s' = a_s;
2. velocity loop: a_des = ff a_s + kp (v_s - v) + ki int(v_s - v) (integral bounded by the
   loop's limit), clipped to it (``max_loop_accel_m_s2``, by default the shaper's a_max;
   horizontal: in norm, and to the tilt limit);
3. horizontal: the tilt theta = atan(a_des / g) per axis follows a first-order lag tau_att at most
   tilt_rate_max fast, thrust gives g tan(theta); vertical: the thrust acceleration follows
   a_des with the lag tau_att;
4. body: v' = thrust - (drag_lin + drag_quad |v_air|) v_air + external, v_air = v - wind.

Each preset documents its nominal dead time (:attr:`Airframe.dead_time_s`) and its dominant time
constant (:meth:`Airframe.dominant_time_constant_s`: from the end of the dead time to 63 % of a
1 m/s step's final value, noise-free, computed from the preset itself).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from daif_mav.core.autopilot import ARDUCOPTER_PARAMS, PX4_PARAMS
from daif_mav.core.models import check_dt, check_finite
from daif_mav.core.predictor import CommandLine

from .plants import DisturbanceWindows, StateView
from .wind import CALM, Wind, WindField

GRAVITY_M_S2 = 9.80665
H_MAX_S = 0.004   # integration substep (the emulator's 250 Hz tick)


def substep_for(step_s: float) -> float:
    """The substep for a caller stepping every ``step_s``: step_s / n, at most :data:`H_MAX_S`."""
    return step_s / max(1, math.ceil(step_s / H_MAX_S - 1e-9))


@dataclass(frozen=True)
class AxisLoop:
    """One axis group's velocity loop and body (see the module docstring)."""

    kp_1_s: float            # velocity-error gain
    ki_1_s2: float           # velocity-error integral gain
    tau_att_s: float         # attitude (horizontal) / thrust (vertical) lag
    tau_shape_s: float       # setpoint shaper time constant
    max_accel_m_s2: float
    max_jerk_m_s3: float
    drag_lin_1_s: float      # linear drag (rotor drag), 1/s
    drag_quad_1_m: float = 0.0   # quadratic (body) drag, 1/m
    ff: float = 1.0          # feed-forward of the shaped acceleration
    #: the loop output's limit (the shaper's is ``max_accel_m_s2``); None: the same. ArduCopter
    #: limits only its setpoint shaper to WPNAV_ACCEL and its loop's output to the lean angle
    #: (AC_PosControl: the shaper's accel_max, then the total limited by angle_max), so in a
    #: steady wind it keeps authority beyond what the drag takes. The horizontal one is never
    #: above the tilt limit.
    max_loop_accel_m_s2: float | None = None

    @property
    def loop_accel_m_s2(self) -> float:
        return self.max_accel_m_s2 if self.max_loop_accel_m_s2 is None else self.max_loop_accel_m_s2


@dataclass(frozen=True)
class Airframe:
    """A preset: dead time, horizontal and vertical loops, tilt limits, and which autopilot
    family flies it (the companion is told that, as a HEARTBEAT would, never the preset)."""

    name: str
    autopilot: str                   # "px4" or "ardupilot"
    description: str
    dead_time_s: float
    horizontal: AxisLoop
    vertical: AxisLoop
    max_tilt_rad: float = math.radians(35.0)
    max_tilt_rate_rad_s: float = math.radians(120.0)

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

    def parameters(self) -> dict[str, float]:
        """The parameters that define its response, as its autopilot family names them (what the
        emulator answers and the companion's autopilot model reads): the family's defaults, with
        the setpoint shaper's limits of this preset."""
        if self.autopilot == "ardupilot":
            return {**ARDUCOPTER_PARAMS, "PSC_JERK_XY": self.horizontal.max_jerk_m_s3,
                    "WPNAV_ACCEL": self.horizontal.max_accel_m_s2 * 100.0,
                    "PSC_JERK_Z": self.vertical.max_jerk_m_s3, "PILOT_ACCEL_Z": self.vertical.max_accel_m_s2 * 100.0}
        return {**PX4_PARAMS, "MPC_ACC_HOR_MAX": self.horizontal.max_accel_m_s2}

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
        lo = [airframe.horizontal] * 2 + [airframe.vertical]
        col = lambda name: np.array([getattr(a, name) for a in lo[:k]])  # noqa: E731
        self.kp, self.ki, self.ff = col("kp_1_s"), col("ki_1_s2"), col("ff")
        self.tau_shape = col("tau_shape_s")
        self.att_gain = 1.0 - np.exp(-self.h / col("tau_att_s"))
        self.jerk_h = col("max_jerk_m_s3") * self.h
        self.drag_lin, self.drag_quad = col("drag_lin_1_s"), col("drag_quad_1_m")
        tilt_accel = GRAVITY_M_S2 * math.tan(airframe.max_tilt_rad)
        self.amax_h = min(airframe.horizontal.max_accel_m_s2, tilt_accel)        # the shapers'
        self.amax_z = airframe.vertical.max_accel_m_s2
        self.loop_h = min(airframe.horizontal.loop_accel_m_s2, tilt_accel)       # the loops' outputs
        self.loop_z = airframe.vertical.loop_accel_m_s2
        self.tilt_rate_h = airframe.max_tilt_rate_rad_s * self.h
        self.ilim = np.array([self.loop_h] * 2 + [self.loop_z])[:k] / np.maximum(self.ki, 1e-12)
        self.max_tilt = airframe.max_tilt_rad
        self.rest()
        self._inputs = CommandLine(k, self.B)
        self._inputs.reset(self.t)
        self._windows = DisturbanceWindows(disturbances, self.B, k)
        self._last_input = np.zeros((self.B, k))

    def rest(self, rows: np.ndarray | None = None) -> None:
        """Loops at rest (on the ground): shaper, integrator, tilt and thrust zeroed (of the
        ``rows`` (B,) bool mask only, if given)."""
        B, k = self.B, self.n_axes
        if rows is not None:
            self.v_s[rows] = self._x[rows, k:]
            for a in (self.a_s, self.integ, self.tilt, self.thrust):
                a[rows] = 0.0
            return
        self.v_s = self._x[:, k:].copy()
        self.a_s = np.zeros((B, k))
        self.integ = np.zeros((B, k))
        self.tilt = np.zeros((B, 2))
        self.thrust = np.zeros((B, k))   # the acceleration the rotors give (vertical: above hover)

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
        # 1. shaper: jerk- and acceleration-limited setpoint
        a_ref = _clip_h((v_ref - self.v_s) / self.tau_shape, self.amax_h, self.amax_z, k)
        jerk = self.jerk_h
        self.a_s = self.a_s + np.minimum(np.maximum(a_ref - self.a_s, -jerk), jerk)
        self.v_s = self.v_s + self.a_s * h
        # 2. PI velocity loop with the shaped acceleration as feed-forward
        e = self.v_s - v
        self.integ = np.minimum(np.maximum(self.integ + e * h, -self.ilim), self.ilim)
        a_des = self.ff * self.a_s + self.kp * e + self.ki * self.integ
        if a_ff is not None:
            a_des = a_des + np.nan_to_num(a_ff)
        if open_loop is not None and open_loop.any():
            a_des = np.where(open_loop, np.nan_to_num(a_ff), a_des)
            self.v_s = np.where(open_loop, v, self.v_s)
            self.integ = np.where(open_loop, 0.0, self.integ)
        a_des = _clip_h(a_des, self.loop_h, self.loop_z, k)
        # 3. attitude (tilt per horizontal axis) and thrust lags
        tilt_des = np.arctan(a_des[:, :2] * (1.0 / GRAVITY_M_S2))
        rate = self.tilt_rate_h
        d = np.minimum(np.maximum((tilt_des - self.tilt) * self.att_gain[:2], -rate), rate)
        self.tilt = np.minimum(np.maximum(self.tilt + d, -self.max_tilt), self.max_tilt)
        thrust = GRAVITY_M_S2 * np.tan(self.tilt)
        if k == 3:
            tz = self.thrust[:, 2:] + (a_des[:, 2:] - self.thrust[:, 2:]) * self.att_gain[2:]
            thrust = np.concatenate((thrust, tz), axis=1)
        self.thrust = thrust
        # 4. body in the air
        air = self.air[:, :k]
        v_air = v - air
        speed = np.sqrt(np.sum(v_air * v_air, axis=1, keepdims=True))
        acc = thrust - (self.drag_lin + self.drag_quad * speed) * v_air
        ext = self._windows.at(t)
        if ext is not None:
            acc = acc + ext
        x[:, :k] = p + v * h + 0.5 * acc * (h * h)
        x[:, k:] = v + acc * h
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


# -- the presets ---------------------------------------------------------------------------------
# The horizontal drag sets what a wind does: at 1/s... 0.3/s a 6 m/s wind pushes 1.8 ... 0.9 m/s^2,
# which the velocity loop's integral must take over (ArduCopter SITL's 6 m/s side wind: 0.4-0.5 m
# off a 1 m/s line).

def _preset(name, autopilot, description, dead_time_s, horizontal, vertical, **kw) -> Airframe:
    return Airframe(name, autopilot, description, dead_time_s, horizontal, vertical, **kw)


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


def _trim_thrust(airframe: Airframe, v_air: np.ndarray, k: int) -> np.ndarray:
    """The thrust acceleration (B, k) that holds a steady air-relative velocity."""
    lo = [airframe.horizontal] * 2 + [airframe.vertical]
    lin = np.array([a.drag_lin_1_s for a in lo[:k]])
    quad = np.array([a.drag_quad_1_m for a in lo[:k]])
    speed = np.sqrt(np.sum(v_air * v_air, axis=1, keepdims=True))
    return (lin + quad * speed) * v_air


def trim(plant: AirframePlant, velocity) -> None:
    """Put every row in steady flight at ``velocity`` (k,) or (B, k) in the current wind: the
    shaper at it, the integrator holding the drag, tilt and thrust to match."""
    k = plant.n_axes
    v = np.broadcast_to(np.asarray(velocity, dtype=float), (plant.B, k)).copy()
    plant._x[:, k:] = v
    thrust = _trim_thrust(plant.airframe, v - plant.air[:, :k], k)
    plant.rest()
    plant.v_s = v.copy()
    plant.integ = thrust / np.maximum(plant.ki, 1e-12)
    plant.tilt = np.arctan(thrust[:, :2] / GRAVITY_M_S2)
    plant.thrust = thrust
    plant._inputs.reset(plant.t, v)


_register(Airframe(
    "arducopter", "ardupilot",
    "ArduCopter 4.7-dev SITL (--model +, default copter params) in GUIDED, fitted "
    "(tools/fit_airframe.py --replay) to what tools/step_response.py --wind 6,135 measured on it "
    "and to six companion flights through its 6 m/s side step at 150 ms each way (ppd, daif+ and "
    "variants), their setpoints replayed at the autopilot: RMS residual 0.037 m/s on the velocity "
    "steps (SITL 1 m/s steps: 5 % at 0.22 s, 63 % at 0.72 s, 10-90 % in 0.93 s, no overshoot), "
    "0.076 m/s on the wind step at zero velocity (SITL: 0.66-0.79 m/s peak ground speed 0.62 s "
    "after the step) and 0.040 m on the flights' cross-track over the 3 s after the step. A slow "
    "setpoint shaper (jerk 5 m/s^3, 2.5 m/s^2: PSC_JERK_XY, WPNAV_ACCEL) in front of a lightly "
    "damped PI loop whose output only the 30 deg lean angle limits (AC_PosControl), so in the "
    "wind it keeps authority beyond the drag's share: with the shaper's 2.5 m/s^2 as the loop's "
    "limit too, the flights' replay was off by 0.60 m RMS.",
    dead_time_s=0.093,
    horizontal=AxisLoop(kp_1_s=1.1645, ki_1_s2=3.3681, tau_att_s=0.0569, tau_shape_s=0.3618, max_accel_m_s2=2.5,
                        max_jerk_m_s3=5.0, drag_lin_1_s=0.2117, drag_quad_1_m=0.0216, ff=0.9605,
                        max_loop_accel_m_s2=GRAVITY_M_S2 * math.tan(math.radians(30.0))),
    vertical=AxisLoop(kp_1_s=0.809, ki_1_s2=2.516, tau_att_s=0.115, tau_shape_s=0.326, max_accel_m_s2=2.5,
                      max_jerk_m_s3=5.0, drag_lin_1_s=0.1),
    max_tilt_rad=math.radians(30.0), max_tilt_rate_rad_s=math.radians(90.0)))

_register(Airframe(
    "px4-sih", "px4",
    "PX4 SIH quadrotor (airframe 10040) in OFFBOARD, fitted (tools/fit_airframe.py) to what "
    "tools/step_response.py --wind 6,135 measured on it: loop gains, attitude lag and drag to its "
    "response to a 6 m/s wind step at zero velocity (RMS residual 0.054 m/s over the 8 s up to an "
    "estimate jump; SITL: 2.07 m/s peak ground speed at 0.97 s, still drifting 0.5 m/s after 8 s), "
    "which land on PX4's default gains (MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4) and SIH's drag "
    "(SIH_KDV 1 on 1 kg); then dead time, shaper and feed-forward to its velocity steps (0.22 "
    "m/s: SIH's velocity estimate is noisy; SITL 1 m/s steps reach 63 % at ~0.75 s, first settle "
    "5-15 % short and creep up for seconds); the vertical loop to its down steps (0.061 m/s; 63 % "
    "at ~0.22-0.26 s). Tilt up to MPC_TILTMAX_AIR 45 deg.",
    dead_time_s=0.05,
    horizontal=AxisLoop(kp_1_s=1.717, ki_1_s2=0.409, tau_att_s=0.068, tau_shape_s=0.184, max_accel_m_s2=9.0,
                        max_jerk_m_s3=8.0, drag_lin_1_s=1.057, drag_quad_1_m=0.0015, ff=0.756),
    vertical=AxisLoop(kp_1_s=2.57, ki_1_s2=2.82, tau_att_s=0.01, tau_shape_s=0.171, max_accel_m_s2=4.0,
                      max_jerk_m_s3=60.0, drag_lin_1_s=0.38),
    max_tilt_rad=math.radians(45.0), max_tilt_rate_rad_s=math.radians(220.0)))

_register(Airframe(
    "heavy-lift", "ardupilot",
    "Synthetic: a sluggish heavy-lift octocopter: long dead time, soft attitude loop, low "
    "acceleration and jerk limits, large drag area, slow thrust response.",
    dead_time_s=0.12,
    horizontal=AxisLoop(kp_1_s=1.0, ki_1_s2=0.3, tau_att_s=0.3, tau_shape_s=0.5, max_accel_m_s2=2.0,
                        max_jerk_m_s3=2.0, drag_lin_1_s=0.2, drag_quad_1_m=0.015),
    vertical=AxisLoop(kp_1_s=1.5, ki_1_s2=0.5, tau_att_s=0.4, tau_shape_s=0.6, max_accel_m_s2=1.2,
                      max_jerk_m_s3=2.0, drag_lin_1_s=0.2),
    max_tilt_rad=math.radians(20.0), max_tilt_rate_rad_s=math.radians(30.0)))

_register(Airframe(
    "racer", "px4",
    "Synthetic: a twitchy 5-inch racer on a stiff, underdamped velocity loop: short dead time, "
    "~25 % overshoot, high acceleration and jerk limits, fast tilt, little drag.",
    dead_time_s=0.02,
    horizontal=AxisLoop(kp_1_s=6.0, ki_1_s2=6.0, tau_att_s=0.08, tau_shape_s=0.03, max_accel_m_s2=12.0,
                        max_jerk_m_s3=150.0, drag_lin_1_s=0.15, drag_quad_1_m=0.01),
    vertical=AxisLoop(kp_1_s=8.0, ki_1_s2=4.0, tau_att_s=0.04, tau_shape_s=0.03, max_accel_m_s2=10.0,
                      max_jerk_m_s3=150.0, drag_lin_1_s=0.05),
    max_tilt_rad=math.radians(60.0), max_tilt_rate_rad_s=math.radians(600.0)))
