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

from . import loops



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
class VehicleBatch:
    """N aircraft stepped together: one :class:`sim.plants.Plant` with a batch row per aircraft
    and the loops of the module docstring vectorised over the rows (the fleet axis). Each row is
    seen through a :class:`Vehicle`; ``vehicles[i]``.

    Args:
        params: one :class:`VehicleParams` per aircraft (the velocity-loop plant needs one
            ``vel_lag_s`` for all).
        plant: one of :data:`PLANT_KINDS` for all.
        process_noise: q (m^2/s^3) of each body's white acceleration noise.
        disturbances: windows for every aircraft, or one sequence of them per aircraft.
        seeds: one noise seed per aircraft (an airframe's turbulence too).
        airframe: a preset name of :mod:`sim.airframes` for all (the batch axis of its
            :class:`AirframePlant` is the fleet axis): the loops' references drive the preset's
            velocity loop, body and drag instead of ``plant``.
        wind: a :class:`sim.wind.Wind` for all, or one per aircraft (needs ``airframe``).
        step_s: the caller's tick (an airframe integrates in whole substeps of it).
    """

    def __init__(self, params, plant: str = "double-integrator", *, process_noise: float = 0.0,
                 disturbances=(), seeds=None, airframe: str | None = None, wind=CALM,
                 step_s: float = 0.004):
        params = list(params)
        n = len(params)
        if n < 1:
            raise ValueError("a vehicle batch needs at least one vehicle")
        for p in params:
            p.validate()
        if plant not in PLANT_KINDS:
            raise ValueError(f"unknown plant {plant!r}; choose {', '.join(PLANT_KINDS)}")
        if plant == "velocity-loop" and len({p.vel_lag_s for p in params}) > 1:
            raise ValueError("the velocity-loop plant needs the same vel_lag_s for every vehicle")
        seeds = [0] * n if seeds is None else [int(s) for s in seeds]
        if len(seeds) != n:
            raise ValueError(f"seeds: one per vehicle ({n}), got {len(seeds)}")
        dist = list(disturbances)
        if dist and not isinstance(dist[0], (Disturbance, tuple)):  # one sequence per vehicle
            per_row = [[d if isinstance(d, Disturbance) else Disturbance(*d) for d in row]
                       for row in dist]
        else:
            per_row = [[d if isinstance(d, Disturbance) else Disturbance(*d) for d in dist]] * n
        winds = [wind] * n if isinstance(wind, Wind) else list(wind)
        if len(winds) != n:
            raise ValueError(f"wind: one for all or one per vehicle ({n}), got {len(winds)}")
        self.n = n
        self.params = params
        self.plant_kind = plant
        self.airframe = None if airframe is None else airframe_by_name(airframe)
        dist = per_row if n > 1 else per_row[0]
        if self.airframe is not None:
            self.plant_kind = "airframe"
            self.plant = AirframePlant(self.airframe, 3, wind=winds, seeds=seeds, disturbances=dist,
                                       batch=n, dead_time_s=0.0, h_s=substep_for(step_s))
        else:
            if not all(w.calm for w in winds):
                raise ValueError("wind acts through an airframe's drag: choose an airframe")
            self.plant = make_plant(plant, 3, lag_s=params[0].vel_lag_s,
                                    process_noise=process_noise, disturbances=dist,
                                    rngs=[np.random.default_rng(s) for s in seeds], batch=n)
        self.t = 0.0
        self.yaw = np.zeros(n)
        self.yaw_rate = np.zeros(n)
        self.accel_cmd = np.zeros((n, 3))
        self.on_ground = np.ones(n, dtype=bool)
        self.touchdown_t = np.full(n, np.nan)
        # per row, from its target (set_target): the loop terms that stay until it changes, and
        # the loop parameters (params_changed): views of one array (loops.ROW_COLUMNS)
        self.targets: list = [None] * n
        self._rows = R = np.zeros((n, loops.WIDTH))
        self._kp = R[:, loops.KP:loops.KP + 3]           # position gain on axes with a position target
        self._p_ref = R[:, loops.P_REF:loops.P_REF + 3]  # the position target (0 where none)
        self._v_ff = R[:, loops.V_FF:loops.V_FF + 3]     # velocity target / feed-forward (0 where none)
        self._a_ff = R[:, loops.A_FF:loops.A_FF + 3]     # acceleration feed-forward (0 where none)
        self._closed = R[:, loops.CLOSED:loops.CLOSED + 3]  # 0 on open-loop (acceleration-only) axes
        self._closed[:] = 1.0
        self._up, self._down = R[:, loops.UP], R[:, loops.DOWN]  # vertical speed limits
        self._yaw_t = R[:, loops.YAW_T]       # yaw target (rad), where _has_yaw
        self._has_yaw = R[:, loops.HAS_YAW]   # 1.0 where a yaw target
        self._rate_t = R[:, loops.RATE_T]     # yaw-rate target where no yaw target (else 0)
        self._open = [False] * n              # per row: has an open-loop axis
        self._attitude_t = None               # time of the (roll, pitch) arrays below
        self._roll = self._pitch = np.zeros(n)
        self._v_ref, self._u = np.zeros((n, 3)), np.zeros((n, 3))   # the step's scratch
        self._falling = np.zeros(n, dtype=bool)
        loops.warm()
        self.params_changed()
        self.vehicles = [Vehicle._view(self, i) for i in range(n)]
        for v in self.vehicles:
            v.target = Target.hold_at(np.zeros(3), 0.0)

    def params_changed(self) -> None:
        """Re-read the loop parameters (after a PARAM_SET changed one)."""
        def col(name):
            return np.array([getattr(p, name) for p in self.params], dtype=float)

        R = self._rows
        self._gain = R[:, loops.GAIN]
        self._gain[:] = col("pos_gain_1_s")
        R[:, loops.LAG] = col("vel_lag_s")
        self._lag = R[:, loops.LAG:loops.LAG + 1]
        R[:, loops.VMAX_XY] = col("max_speed_xy_m_s")
        R[:, loops.AMAX] = col("max_accel_m_s2")
        R[:, loops.YAW_RATE_MAX] = col("max_yaw_rate_rad_s")
        for i, tg in enumerate(self.targets):
            if tg is not None:
                self.set_target(i, tg)

    def set_target(self, i: int, tg: "Target") -> None:
        """Row i now tracks ``tg`` (NaN entries unused)."""
        self.targets[i] = tg
        pos, vel, acc = (np.asarray(a, dtype=float).tolist() for a in (tg.pos, tg.vel, tg.acc))
        gain = self._gain[i]
        # plain floats: a setpoint a vehicle at 50 Hz, three numbers each
        self._kp[i] = [gain if x == x else 0.0 for x in pos]
        self._p_ref[i] = [x if x == x else 0.0 for x in pos]
        self._v_ff[i] = [x if x == x else 0.0 for x in vel]
        self._a_ff[i] = [x if x == x else 0.0 for x in acc]
        closed = [not (a == a and p != p and v != v) for p, v, a in zip(pos, vel, acc)]
        was_open = self._open[i]
        self._open[i] = not all(closed)
        if self._open[i] or was_open:
            self._closed[i] = closed
        climb = tg.climb_limit_m_s
        self._up[i] = self.params[i].max_speed_up_m_s if climb is None else climb
        self._down[i] = self.params[i].max_speed_down_m_s if climb is None else climb
        self._has_yaw[i] = tg.yaw is not None
        self._yaw_t[i] = 0.0 if tg.yaw is None else tg.yaw
        self._rate_t[i] = tg.yaw_rate if tg.yaw is None and tg.yaw_rate is not None else 0.0

    # -- the loops -------------------------------------------------------------------------
    def step(self, t: float, armed) -> None:
        """Advance every aircraft to time t (ZOH of the loop output over the step); ``armed``
        one bool per aircraft. The loops are :func:`sim.emulator.loops.loops` (compiled)."""
        dt = t - self.t
        if dt <= 0:
            return
        armed = np.array(armed, dtype=bool)
        x = self.plant.states
        v_ref, a, u, falling = self._v_ref, np.empty((self.n, 3)), self._u, self._falling
        velocity_input = self.plant_kind == "velocity-loop"  # fed v_ref (open-loop axes: v + a lag)
        n_falling = loops.loops(self._rows, x, armed, self.on_ground, self.yaw, self.yaw_rate, dt,
                                velocity_input, v_ref, a, u, falling)
        self.accel_cmd = a
        if self.airframe is not None:  # the preset's loops on v_ref and a_ff; falling: no thrust
            open_loop = self._closed == 0
            a_ff = self._a_ff
            v = v_ref
            if n_falling:
                v = np.where(falling[:, None], 0.0, v_ref)
                a_ff = np.where(falling[:, None], a, a_ff)
                open_loop = open_loop | falling[:, None]
            self.plant.advance(dt, v, a_ff, open_loop, resting=self.on_ground.copy())
            self.accel_cmd = self.plant.thrust.copy()
        else:
            self.plant.step(dt, u[0] if self.n == 1 else u)
        loops.touchdown(self.plant.states, self.on_ground, self.touchdown_t, t)
        self.t = t

    def attitude(self) -> tuple[np.ndarray, np.ndarray]:
        """(roll, pitch) per row, rad, that would produce the commanded horizontal acceleration
        (computed for all rows at once, when first asked after a step)."""
        if self._attitude_t != self.t:
            self._roll, self._pitch = np.empty(self.n), np.empty(self.n)
            loops.attitude(self.yaw, self.accel_cmd, self._roll, self._pitch)
            self._attitude_t = self.t
        return self._roll, self._pitch


class Vehicle:
    """One aircraft: true state + loops. ``step(t)`` advances to simulated time t.

    ``plant`` kinds: ``double-integrator`` (default: the loops' acceleration drives a point
    mass), ``paper-uav`` (the same plus the paper's slowly growing yaw-rate coupling of the
    horizontal axes, eq. 18), ``velocity-loop`` (the body is the offline first-order velocity
    plant with lag ``vel_lag_s``, fed v_ref directly: exact and linear, no acceleration limit).
    Disturbances, process noise (``process_noise`` q, m^2/s^3) act on the body. ``airframe``
    (a preset name) replaces the loops' physics by the preset's, in ``wind``; ``step_s`` is the
    caller's tick (the preset integrates in whole substeps of it).

    A Vehicle is a row of a :class:`VehicleBatch` (its own batch of one when built directly);
    a fleet's rows are stepped together by ``VehicleBatch.step``.
    """

    def __init__(self, params: VehicleParams, plant: str = "double-integrator", *,
                 process_noise: float = 0.0, disturbances=(), seed: int = 0,
                 airframe: str | None = None, wind: Wind = CALM, step_s: float = 0.004):
        batch = VehicleBatch([params], plant, process_noise=process_noise,
                             disturbances=list(disturbances), seeds=[seed], airframe=airframe,
                             wind=wind, step_s=step_s)
        self._b, self.i = batch, 0
        batch.vehicles[0] = self

    @classmethod
    def _view(cls, batch: VehicleBatch, i: int) -> "Vehicle":
        v = cls.__new__(cls)
        v._b, v.i = batch, i
        return v

    # -- the row's state ---------------------------------------------------------------------
    params = property(lambda self: self._b.params[self.i])
    plant = property(lambda self: self._b.plant)
    plant_kind = property(lambda self: self._b.plant_kind)
    airframe = property(lambda self: self._b.airframe)
    t = property(lambda self: self._b.t)
    accel_cmd = property(lambda self: self._b.accel_cmd[self.i])
    yaw_rate = property(lambda self: float(self._b.yaw_rate[self.i]))

    @property
    def position(self) -> np.ndarray:
        return self._b.plant.states[self.i, :3]

    @property
    def velocity(self) -> np.ndarray:
        return self._b.plant.states[self.i, 3:]

    @property
    def yaw(self) -> float:
        return float(self._b.yaw[self.i])

    @yaw.setter
    def yaw(self, value: float) -> None:
        self._b.yaw[self.i] = value
        self._b._attitude_t = None

    @property
    def on_ground(self) -> bool:
        return bool(self._b.on_ground[self.i])

    @on_ground.setter
    def on_ground(self, value: bool) -> None:
        self._b.on_ground[self.i] = value

    @property
    def touchdown_t(self) -> float | None:
        t = self._b.touchdown_t[self.i]
        return None if t != t else float(t)

    @touchdown_t.setter
    def touchdown_t(self, value: float | None) -> None:
        self._b.touchdown_t[self.i] = np.nan if value is None else value

    @property
    def target(self) -> Target:
        return self._b.targets[self.i]

    @target.setter
    def target(self, tg: Target) -> None:
        self._b.set_target(self.i, tg)

    def params_changed(self) -> None:
        """Call after changing ``params`` (a PARAM_SET)."""
        self._b.params_changed()

    def set_steady_wind(self, air_ned) -> None:
        """The steady part of the wind from now on (an airframe's; the SITLs' wind parameters)."""
        self._b.plant.wind.steady[self.i] = np.asarray(air_ned, dtype=float)

    def hold_here(self) -> None:
        self.target = Target.hold_at(self.position.copy(), self.yaw)

    def step(self, t: float, armed: bool) -> None:
        """Advance to time t (a vehicle of its own; a fleet steps its batch)."""
        if self._b.n != 1:
            raise RuntimeError("a vehicle of a fleet is stepped by its VehicleBatch")
        self._b.step(t, (armed,))

    def attitude(self) -> tuple[float, float]:
        """(roll, pitch) in rad that would produce the commanded horizontal acceleration."""
        roll, pitch = self._b.attitude()
        return float(roll[self.i]), float(pitch[self.i])

    def body_to_ned(self, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return c * x - s * y, s * x + c * y
