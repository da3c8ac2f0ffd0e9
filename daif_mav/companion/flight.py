"""One control step of the companion, free of I/O: telemetry sample in, setpoint out.

The 3-D target built from a horizontal path and an altitude, the setpoint bounds, and the
flight metrics; the aircraft model behind each setpoint type and autopilot (``Profile``) is
:mod:`daif_mav.core.profiles`.
"""

from __future__ import annotations

import math

import numpy as np

from daif_mav.core import ControllerConfig, WaypointPath, make_controller
from daif_mav.core.autopilot import AutopilotModel
from daif_mav.core.feedforward import PathFeedforward
from daif_mav.core.profiles import Profile, profile_config
from daif_mav.core.registry import warm_up
from daif_mav.records import StepRecord


#: the phases of a vehicle's flight sequence (daemon.Vehicle); STANDBY: ``--serve`` between two
#: segments (waiting for the operator's hand-back, the link or the autopilot)
WAITING, PREPARING, TAKING_OFF, TRACKING, HOLDING, TAKEN_OVER, DONE, STANDBY = (
    "waiting", "preparing", "taking off", "tracking", "holding", "taken over", "done", "standby")

# SET_POSITION_TARGET_LOCAL_NED type masks (bits set = ignored)
MASK_VELOCITY = 0x0DC7      # vx, vy, vz
MASK_ACCELERATION = 0x0C3F  # afx, afy, afz
MASK_POS_VEL = 0x0DC0       # x, y, z + vx, vy, vz (the "onboard" yardstick)

MAX_ABS_POSITION_M = 10_000.0
MAX_ABS_VELOCITY_M_S = 100.0


def bound_setpoint(mask: int, values: np.ndarray, max_speed_m_s: float,
                   max_accel_m_s2: float) -> tuple[int, np.ndarray, str | None]:
    """What may leave for the autopilot: ``(mask, values, why)``, whatever a controller computed.

    A velocity (or the velocity part of position + velocity) is scaled to at most
    ``max_speed_m_s`` in norm, an acceleration to ``max_accel_m_s2``; a non-finite command or an
    absurd position becomes zero velocity (stop). ``why`` is None when nothing changed, else
    ``"clamped"`` or ``"non-finite"``: the daemon counts both. (:func:`bound_values` on floats.)
    """
    values = np.asarray(values, dtype=float)
    mask, out, why = bound_values(mask, values.tolist(), max_speed_m_s, max_accel_m_s2)
    return mask, (values if why is None else np.array(out)), why


_STOP = (0.0, 0.0, 0.0)


def bound_values(mask: int, values: list, max_speed_m_s: float,
                 max_accel_m_s2: float) -> tuple[int, list | tuple, str | None]:
    """:func:`bound_setpoint` on a list of Python floats (the daemon's hot path: no NumPy call
    between the controller and the socket). Returns ``(mask, values, why)``; ``values`` is the
    list given when ``why`` is None. The norm is ``sqrt(sum of squares)`` in float64, as NumPy's
    up to rounding (it may differ in the last bit; the float32 frame does not)."""
    isfinite = math.isfinite
    for v in values:
        if not isfinite(v):
            return MASK_VELOCITY, _STOP, "non-finite"
    if mask == MASK_ACCELERATION:
        limit, lo = max_accel_m_s2, 0
    elif mask == MASK_POS_VEL:
        if max(abs(values[0]), abs(values[1]), abs(values[2])) > MAX_ABS_POSITION_M:
            return MASK_VELOCITY, _STOP, "non-finite"
        limit, lo = max_speed_m_s, 3
    else:
        limit, lo = max_speed_m_s, 0
    a, b, c = values[lo], values[lo + 1], values[lo + 2]
    norm = math.sqrt(a * a + b * b + c * c)
    if norm <= limit:
        return mask, values, None
    scale = limit / norm
    while True:  # within the limit by this same norm, so bounding again changes nothing
        x, y, z = a * scale, b * scale, c * scale
        if math.sqrt(x * x + y * y + z * z) <= limit:
            break
        scale = math.nextafter(scale, 0.0)
    out = list(values)
    out[lo], out[lo + 1], out[lo + 2] = x, y, z
    return mask, out, "clamped"


class Target3D:
    """The target state [n, e, d, vn, ve, vd] from a horizontal path flown at an altitude."""

    def __init__(self, path: WaypointPath, altitude_m: float, t0_s: float = 0.0,
                 feedforward: PathFeedforward | None = None):
        #: the velocity part is the command that flies the model along the path, where it has one
        self.feedforward = feedforward
        self.path = path
        self.altitude_m = altitude_m
        self.t0_s = t0_s

    @property
    def path(self) -> WaypointPath:
        return self._path

    @path.setter
    def path(self, path) -> None:
        """A new path (the flight's, an approach, a rejoin): its feed-forward computed now, not
        in the control step that first asks for it."""
        self._path = path
        if self.feedforward is not None:
            self.feedforward.prepare(path)

    def __call__(self, t: float) -> np.ndarray:
        path = self._path
        s = path.state(t - self.t0_s)
        k = path.n_axes
        if self.feedforward is not None:
            u = self.feedforward.command(path, t - self.t0_s)
            if u is not None:
                s = s.copy()
                s[k:] = u
        if k == 3:
            return s
        return np.array([s[0], s[1], -self.altitude_m, s[2], s[3], 0.0])


def validate_sample(pos, vel) -> str | None:
    """Why a LOCAL_POSITION_NED sample must be rejected (None when it is fine)."""
    isfinite = math.isfinite
    for v in pos:
        if not isfinite(v):
            return "non-finite value"
    for v in vel:
        if not isfinite(v):
            return "non-finite value"
    if max(map(abs, pos)) > MAX_ABS_POSITION_M:
        return "position out of range"
    if max(map(abs, vel)) > MAX_ABS_VELOCITY_M_S:
        return "velocity out of range"
    return None


class RunningStats:
    """Count, mean, RMS, max |x| and the last value of a series, in constant memory (a
    companion may fly for hours). ``append`` like a list; true when not empty; ``[-1]`` is the
    last value."""

    def __init__(self):
        self.n, self._sum, self._sumsq, self.max_abs, self.last = 0, 0.0, 0.0, 0.0, None

    def append(self, x: float) -> None:
        x = float(x)
        self.n += 1
        self._sum += x
        self._sumsq += x * x
        self.max_abs = max(self.max_abs, abs(x))
        self.last = x

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> float:
        if i != -1 or not self.n:
            raise IndexError("RunningStats keeps only the last value")
        return self.last

    def merge(self, other: "RunningStats") -> None:
        """Pool ``other``'s series into this one (exact: counts, sums, max |x|; its last value)."""
        if not other.n:
            return
        self.n += other.n
        self._sum += other._sum
        self._sumsq += other._sumsq
        self.max_abs = max(self.max_abs, other.max_abs)
        self.last = other.last

    @property
    def mean(self) -> float | None:
        return self._sum / self.n if self.n else None

    @property
    def rms(self) -> float | None:
        return math.sqrt(self._sumsq / self.n) if self.n else None


class Reservoir:
    """A uniform random sample of at most ``size`` values of a series (seeded: reproducible),
    for percentiles in constant memory; exact while fewer than ``size`` values came."""

    def __init__(self, size: int = 20000, seed: int = 0):
        self.size, self.n, self.values = size, 0, []
        self._rng = np.random.default_rng(seed)

    def append(self, x: float) -> None:
        self.n += 1
        if len(self.values) < self.size:
            self.values.append(float(x))
        else:
            j = int(self._rng.integers(self.n))
            if j < self.size:
                self.values[j] = float(x)

    def __len__(self) -> int:
        return self.n


class FlightMetrics:
    """Accumulates what `--metrics` reports, from ``settle_s`` after tracking starts, in
    constant memory: running sums, and a reservoir sample for the latency percentiles."""

    def __init__(self, settle_s: float):
        self.settle_s = settle_s
        self.cross, self.along, self.spe, self.fe = (RunningStats() for _ in range(4))
        self.latency_ms = Reservoir()
        self.received = self.rejected = self.setpoints = 0
        self.saturations = 0
        self.setpoints_clamped = self.setpoints_nonfinite = 0
        self.operator_takeover: dict | None = None
        self.t_first = self.t_last = None
        self.delay_s = Reservoir()  # the predictor's horizon, every step
        self.last_delay_s = None
        self.tracking_samples = 0    # fresh samples while tracking (each should get a setpoint)
        self.control_setpoints = 0   # setpoints the control steps sent for them
        self.frames_lost = 0         # gaps in the autopilot's MAVLink sequence numbers
        self.window_latency_max_ms = 0.0  # largest loop latency since the status line took it
        self.autopilot_model: dict | None = None  # what the model-based controllers predict with
        self.link_envelope = None    # the control step's LinkFallback (its document at the end)
        self.pooled_s = 0.0          # flight time of the segments absorbed (--serve's whole run)

    #: the counts a segment adds to a whole run (:meth:`absorb`)
    COUNTS = ("received", "rejected", "setpoints", "saturations", "setpoints_clamped", "setpoints_nonfinite",
              "tracking_samples", "control_setpoints", "frames_lost")

    @property
    def flown_s(self) -> float:
        return self.pooled_s + ((self.t_last - self.t_first) if self.t_first is not None else 0.0)

    def absorb(self, seg: "FlightMetrics") -> None:
        """Pool a segment's figures into these (``--serve``: the whole run's document): the
        running statistics exactly, the counts and flight time summed, the reservoirs' values
        appended (exact while fewer than their size), the last takeover and the model kept."""
        for mine, theirs in ((self.cross, seg.cross), (self.along, seg.along), (self.spe, seg.spe), (self.fe, seg.fe)):
            mine.merge(theirs)
        for mine, theirs in ((self.latency_ms, seg.latency_ms), (self.delay_s, seg.delay_s)):
            for x in theirs.values:
                mine.append(x)
        for name in self.COUNTS:
            setattr(self, name, getattr(self, name) + getattr(seg, name))
        self.pooled_s += seg.flown_s
        self.last_delay_s = seg.last_delay_s if seg.last_delay_s is not None else self.last_delay_s
        self.operator_takeover = seg.operator_takeover or self.operator_takeover
        self.autopilot_model = seg.autopilot_model or self.autopilot_model

    def add(self, rec: StepRecord, t_track: float) -> None:
        if self.t_first is None:  # flight time, not the autopilot's clock (which a reboot restarts)
            self.t_first = t_track
        self.t_last = t_track
        if rec.delay_estimate_s is not None:
            self.delay_s.append(rec.delay_estimate_s)
            self.last_delay_s = rec.delay_estimate_s
        self.saturations += int(rec.saturated)
        if t_track < self.settle_s:
            return
        self.cross.append(rec.cross_track_m)
        self.along.append(rec.along_track_m)
        if rec.spe is not None:
            self.spe.append(rec.spe)
        if rec.free_energy is not None:
            self.fe.append(rec.free_energy)

    @property
    def delay_estimate_s(self) -> float | None:
        """The median predictor horizon so far (telemetry age + uplink + modelled dead time)."""
        return float(np.median(self.delay_s.values)) if self.delay_s else None

    def document(self, controller: str) -> dict:
        def rms(v):
            return v.rms

        lat = np.array(self.latency_ms.values) if self.latency_ms else None
        return {
            "controller": controller,
            "duration_s": self.flown_s,
            "delay_estimate_s": self.delay_estimate_s,  # median horizon of the flight
            "rms_cross_track_m": rms(self.cross),
            "max_cross_track_m": self.cross.max_abs if self.cross else None,
            "rms_along_track_m": rms(self.along),
            "rms_spe": rms(self.spe),
            "mean_free_energy": self.fe.mean,
            "telemetry_received": self.received,
            "telemetry_rejected": self.rejected,
            "setpoints_sent": self.setpoints,
            "saturations": self.saturations,
            "setpoints_clamped": self.setpoints_clamped,
            "setpoints_nonfinite": self.setpoints_nonfinite,
            "operator_takeover": self.operator_takeover,
            "loop_latency_ms_p50": float(np.percentile(lat, 50)) if lat is not None else None,
            "loop_latency_ms_p99": float(np.percentile(lat, 99)) if lat is not None else None,
            "setpoints_per_sample": (self.control_setpoints / self.tracking_samples
                                     if self.tracking_samples else None),
            "frames_lost": self.frames_lost,
            "autopilot_model": self.autopilot_model,
            "link_envelope": self.link_envelope.document() if self.link_envelope is not None else None,
        }


class FlightLoop:
    """Controller + target + limits: ``step`` maps one telemetry sample to one setpoint.

    Times are autopilot seconds (the samples' own time_boot_ms), so the loop is right whatever
    the autopilot's clock rate (an emulator running faster than real time included).
    """

    def __init__(self, controller: str, profile: Profile, path: WaypointPath, altitude_m: float,
                 max_speed_m_s: float, max_accel_m_s2: float, config: ControllerConfig | None = None):
        self.name = controller
        self.profile = profile
        self.kind = profile.setpoint if controller != "onboard" else "position"
        limit = max_speed_m_s if profile.setpoint == "velocity" else max_accel_m_s2
        self.config = profile_config(controller, profile, limit, config)
        ap = profile.autopilot if profile.flies_autopilot(controller) else None
        self.model = profile.model() if ap is None else AutopilotModel(ap, 3)
        #: what the horizon adds beyond the link (the autopilot's own latency), and the lag the
        #: separation watch brakes with
        self.dead_time_s = profile.dead_time_s if ap is None else ap.dead_time_s
        self.lag_s = profile.lag_s
        self.ctrl = None if controller == "onboard" else make_controller(controller, self.model, self.config)
        if self.ctrl is not None:
            warm_up(controller, self.model, self.config)   # its kernels now, not on a sample in flight
        ff = None
        if self.ctrl is not None and self.kind == "velocity":
            ff = PathFeedforward(self.model, 3)
            ff = ff if ff.active else None
        self.target = Target3D(path, altitude_m, feedforward=ff)
        self.path = path
        self.max_speed_m_s = max_speed_m_s

    def begin(self, t0_s: float) -> None:
        """Tracking starts now: the target point leaves the path's start."""
        self.target.t0_s = t0_s
        self.reset()

    def shift_time(self, jump_s: float) -> None:
        """The autopilot's clock jumped by ``jump_s`` (a reboot): the target carries on."""
        self.target.t0_s += jump_s

    def reset(self) -> None:
        if self.ctrl is not None:
            self.ctrl.reset()

    def command(self, t_s: float, pos, vel, t_act: float) -> np.ndarray:
        """The setpoint for a sample taken at ``t_s`` that will act at ``t_act`` (incl. dead
        time). Only the control step: the bookkeeping is in :meth:`record`, after sending."""
        return self.command_state(t_s, np.concatenate((pos, vel)), t_act)

    def command_state(self, t_s: float, y: np.ndarray, t_act: float) -> np.ndarray:
        """:meth:`command` for the measured state ``y = [pos, vel]`` (a float array, not copied:
        the caller does not modify it afterwards)."""
        self._y = y
        self._t_s = t_s
        if self.ctrl is None:  # the autopilot's own controller tracks the target point
            self._cmd = self.target(t_s)
        else:
            self._cmd = self.ctrl.step(t_s, self._y, t_act, self.target)
        return self._cmd

    def record(self) -> StepRecord:
        """What the last :meth:`command` saw and did, with its tracking errors."""
        y, t_s, cmd = self._y, self._t_s, self._cmd
        cross = self.path.cross_track(y[:2])
        along = self.path.along_track(y[:2], t_s - self.target.t0_s)
        if self.ctrl is None:
            return StepRecord(t_s, self.name, y, cmd, cmd[:3], "position", cross, along)
        it = self.ctrl.internals
        rec = StepRecord(t_s, self.name, y, it.target, cmd, self.kind, cross, along,
                         belief=None if it.belief is None else it.belief[:6], predicted=it.predicted, saturated=bool(it.saturated),
                         delay_estimate_s=it.t_act - t_s)
        fe = it.free_energy
        if fe is not None:
            rec.free_energy = fe.total
            rec.free_energy_state, rec.free_energy_sensory, rec.free_energy_control = fe.state, fe.sensory, fe.control
            e = np.asarray(it.eps_obs, dtype=float).ravel(order="K")  # np.linalg.norm's sum, without its dispatch
            rec.spe = math.sqrt(e.dot(e))
        return rec
