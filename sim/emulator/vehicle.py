"""The emulated multicopter: a true body (an offline-simulator plant, 3 axes NED) flown by the
emulated autopilot's position/velocity/acceleration loops.

Loops, per tick (all in simulated time):

* every accepted setpoint acts ``dead_time_s`` after the autopilot received it;
* position target p* (with optional velocity feed-forward v_ff):
  ``v_ref = v_ff + pos_gain_1_s * (p* - p)``;
* velocity target: ``v_ref = v*``; v_ref is clipped to the speed limits;
* the velocity loop: ``a = (v_ref - v) / vel_lag_s (+ a_ff)``, i.e. a first-order velocity
  response with time constant ``vel_lag_s`` on a double integrator;
* acceleration-only axes: ``a = a*`` (open loop, as PX4 and ArduPilot follow them);
* a is clipped to ``max_accel_m_s2`` (horizontal norm and vertical separately).

With an airframe preset (:mod:`sim.airframes`) the velocity references drive the preset's own
velocity loop, body and drag in the wind instead of the first-order loop (the autopilot still
applies the dead time, the preset's).

Hold = position target at the current position, zero feed-forward. No integral action: a constant
disturbance d leaves a position offset d * vel_lag_s / pos_gain_1_s in hold. Gravity is perfectly
compensated; the ground is at z = 0 (down positive): on the ground the body does not move
horizontally and lifts off only when the loops ask to climb; disarmed in the air it falls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from daif_mav.sim.airframes import AirframePlant, airframe as airframe_by_name, substep_for
from daif_mav.sim.plants import Disturbance, make_plant
from daif_mav.sim.wind import CALM, Wind

GRAVITY_M_S2 = 9.80665


@dataclass
class VehicleParams:
    """Dynamics of the emulated aircraft; the companion can model the aircraft with them.

    Attributes:
        dead_time_s: delay from a setpoint's arrival at the autopilot to its effect.
        vel_lag_s: time constant of the first-order velocity loop.
        pos_gain_1_s: position-loop gain (1/s); v_ref = v_ff + gain * position error.
        max_speed_xy_m_s, max_speed_up_m_s, max_speed_down_m_s: velocity-reference limits.
        max_accel_m_s2: acceleration limit (horizontal norm; vertical separately).
        takeoff_alt_m: takeoff altitude above home when the command gives none (NaN).
        takeoff_speed_m_s, land_speed_m_s: climb rate of takeoff, descent rate of land.
        max_yaw_rate_rad_s: yaw slews towards its target at most this fast.
        disarm_after_land_s: auto-disarm this long after touchdown in LAND.
    """

    dead_time_s: float = 0.05
    vel_lag_s: float = 0.25
    pos_gain_1_s: float = 1.0
    max_speed_xy_m_s: float = 12.0
    max_speed_up_m_s: float = 3.0
    max_speed_down_m_s: float = 1.5
    max_accel_m_s2: float = 5.0
    takeoff_alt_m: float = 2.5
    takeoff_speed_m_s: float = 1.5
    land_speed_m_s: float = 0.7
    max_yaw_rate_rad_s: float = math.radians(90.0)
    disarm_after_land_s: float = 2.0

    @classmethod
    def px4(cls) -> "VehicleParams":
        """PX4 flavour: a faster loop than ArduPilot's (0.05 s dead time, 0.25 s lag; our
        choice, not a measurement), MPC_LAND_SPEED 0.7 m/s, MIS_TAKEOFF_ALT 2.5 m."""
        return cls()

    @classmethod
    def ardupilot(cls) -> "VehicleParams":
        """ArduPilot Copter GUIDED as measured in SITL: 0.28 s dead time, 0.4 s lag,
        2.5 m/s^2 acceleration limit, LAND_SPEED 0.5 m/s, WPNAV_SPEED 10 m/s."""
        return cls(dead_time_s=0.28, vel_lag_s=0.4, max_speed_xy_m_s=10.0,
                   max_speed_up_m_s=2.5, max_speed_down_m_s=1.5, max_accel_m_s2=2.5,
                   takeoff_speed_m_s=2.5, land_speed_m_s=0.5)

    @classmethod
    def for_flavour(cls, flavour: str) -> "VehicleParams":
        return cls.ardupilot() if flavour == "ardupilot" else cls.px4()

    def validate(self) -> None:
        for name, value in vars(self).items():
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"vehicle parameter {name} must be finite and >= 0, got {value}")
        for name in ("vel_lag_s", "pos_gain_1_s", "max_accel_m_s2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"vehicle parameter {name} must be > 0")


@dataclass
class Target:
    """What the loops track; NaN entries are unused. Positions/velocities NED (m, m/s)."""

    pos: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    vel: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    acc: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float | None = None
    yaw_rate: float | None = None
    climb_limit_m_s: float | None = None  # takeoff/land use their own vertical speed

    @classmethod
    def hold_at(cls, p: np.ndarray, yaw: float | None = None) -> "Target":
        return cls(pos=np.array(p, dtype=float), yaw=yaw)

    @property
    def has_position(self) -> bool:
        return bool(np.isfinite(self.pos).any())


PLANT_KINDS = ("double-integrator", "paper-uav", "velocity-loop")


class Vehicle:
    """True state + loops. ``step(t)`` advances to simulated time t.

    ``plant`` kinds: ``double-integrator`` (default: the loops' acceleration drives a point
    mass), ``paper-uav`` (the same plus the paper's slowly growing yaw-rate coupling of the
    horizontal axes, eq. 18), ``velocity-loop`` (the body is the offline first-order velocity
    plant with lag ``vel_lag_s``, fed v_ref directly: exact and linear, no acceleration limit).
    Disturbances, process noise (``process_noise`` q, m^2/s^3) act on the body. ``airframe``
    (a preset name) replaces the loops' physics by the preset's, in ``wind``; ``step_s`` is the
    caller's tick (the preset integrates in whole substeps of it).
    """

    def __init__(self, params: VehicleParams, plant: str = "double-integrator", *,
                 process_noise: float = 0.0, disturbances=(), seed: int = 0,
                 airframe: str | None = None, wind: Wind = CALM, step_s: float = 0.004):
        params.validate()
        self.params = params
        if plant not in PLANT_KINDS:
            raise ValueError(f"unknown plant {plant!r}; choose {', '.join(PLANT_KINDS)}")
        self.plant_kind = plant
        dist = [d if isinstance(d, Disturbance) else Disturbance(*d) for d in disturbances]
        kind = "velocity-loop" if plant == "velocity-loop" else plant
        self.airframe = None if airframe is None else airframe_by_name(airframe)
        if self.airframe is not None:
            self.plant_kind = "airframe"
            self.plant = AirframePlant(self.airframe, 3, wind=wind, seeds=[seed], disturbances=dist,
                                       dead_time_s=0.0, h_s=substep_for(step_s))
        else:
            if not wind.calm:
                raise ValueError("wind acts through an airframe's drag: choose an airframe")
            self.plant = make_plant(kind, 3, lag_s=params.vel_lag_s, process_noise=process_noise,
                                    disturbances=dist, seed=seed)
        self.t = 0.0
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.accel_cmd = np.zeros(3)
        self.target = Target.hold_at(np.zeros(3), 0.0)
        self.on_ground = True
        self.touchdown_t: float | None = None

    @property
    def position(self) -> np.ndarray:
        return self.plant.position

    @property
    def velocity(self) -> np.ndarray:
        return self.plant.velocity

    def set_steady_wind(self, air_ned) -> None:
        """The steady part of the wind from now on (an airframe's; the SITLs' wind parameters)."""
        self.plant.wind.steady[:] = np.asarray(air_ned, dtype=float)

    def hold_here(self) -> None:
        self.target = Target.hold_at(self.position.copy(), self.yaw)

    # -- the loops -------------------------------------------------------------------------
    def _references(self) -> tuple[np.ndarray, np.ndarray]:
        """(v_ref, a_cmd) for the current target; NaN in v_ref marks open-loop axes."""
        P = self.params
        tg = self.target
        p, v = self.position, self.velocity
        v_ref = np.zeros(3)
        a_ff = np.zeros(3)
        open_loop = np.zeros(3, dtype=bool)
        for i in range(3):
            pos, vel, acc = tg.pos[i], tg.vel[i], tg.acc[i]
            if pos == pos:  # finite position
                v_ref[i] = (vel if vel == vel else 0.0) + P.pos_gain_1_s * (pos - p[i])
            elif vel == vel:
                v_ref[i] = vel
            elif acc == acc:
                open_loop[i] = True
            if acc == acc:
                a_ff[i] = acc
        # speed limits
        h = math.hypot(v_ref[0], v_ref[1])
        if h > P.max_speed_xy_m_s:
            v_ref[:2] *= P.max_speed_xy_m_s / h
        up, down = P.max_speed_up_m_s, P.max_speed_down_m_s
        if tg.climb_limit_m_s is not None:
            up = down = tg.climb_limit_m_s
        v_ref[2] = min(max(v_ref[2], -up), down)
        a = np.where(open_loop, a_ff, (v_ref - v) / P.vel_lag_s + a_ff)
        self._a_ff, self._open_loop = a_ff, open_loop
        return np.where(open_loop, np.nan, v_ref), a

    def _clip_accel(self, a: np.ndarray) -> np.ndarray:
        amax = self.params.max_accel_m_s2
        h = math.hypot(a[0], a[1])
        if h > amax:
            a[:2] *= amax / h
        a[2] = min(max(a[2], -amax), amax)
        return a

    def step(self, t: float, armed: bool) -> None:
        """Advance to time t (ZOH of the loop output over the step)."""
        dt = t - self.t
        if dt <= 0:
            return
        v_ref, a = self._references()
        a = self._clip_accel(a)
        if not armed and not self.on_ground:
            a[:] = (0.0, 0.0, GRAVITY_M_S2)  # disarmed in the air: it falls
        elif self.on_ground and (not armed or a[2] >= 0.0):
            a[:] = 0.0  # resting on the ground
            self.plant.state[3:] = 0.0
        else:
            self.on_ground = False
        self.accel_cmd = a
        if self.airframe is not None:
            pl = self.plant
            if self.on_ground:
                pl.idle(dt)
            elif not armed:  # no thrust: gravity and drag
                pl.advance(dt, np.zeros(3), np.array([0.0, 0.0, GRAVITY_M_S2]), np.ones(3, dtype=bool))
            else:
                pl.advance(dt, np.nan_to_num(v_ref), self._a_ff, self._open_loop)
            self.accel_cmd = pl.thrust[0].copy()
        elif self.plant_kind == "velocity-loop":
            lag = self.params.vel_lag_s
            v = self.velocity
            u = np.where(np.isnan(v_ref) | (not armed), v + a * lag, v_ref)
            if self.on_ground:
                u = np.zeros(3)
        else:
            u = a
        if self.airframe is None:
            self.plant.step(dt, u)
        self._yaw_step(dt)
        st = self.plant.state
        if st[2] >= 0.0 and not self.on_ground:  # touchdown
            st[2] = 0.0
            st[3:] = 0.0
            self.on_ground = True
            self.touchdown_t = t
        elif self.on_ground:
            st[2] = 0.0
            st[3:] = 0.0
        self.t = t

    def _yaw_step(self, dt: float) -> None:
        tg = self.target
        r = self.params.max_yaw_rate_rad_s
        if tg.yaw is not None:
            err = math.remainder(tg.yaw - self.yaw, 2 * math.pi)
            rate = min(max(err / max(dt, 1e-9), -r), r)
        elif tg.yaw_rate is not None:
            rate = min(max(tg.yaw_rate, -r), r)
        else:
            rate = 0.0
        if self.on_ground:
            rate = 0.0
        self.yaw_rate = rate
        self.yaw = math.remainder(self.yaw + rate * dt, 2 * math.pi)

    def attitude(self) -> tuple[float, float]:
        """(roll, pitch) in rad that would produce the commanded horizontal acceleration."""
        an, ae = self.accel_cmd[0], self.accel_cmd[1]
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd, right = c * an + s * ae, -s * an + c * ae
        return math.atan2(right, GRAVITY_M_S2), -math.atan2(fwd, GRAVITY_M_S2)

    def body_to_ned(self, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * x - s * y, s * x + c * y
