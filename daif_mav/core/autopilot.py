"""The autopilot the companion flies, as a generative model: its setpoint shaper, its own
position/velocity loops with their integral, the attitude lag, the body's drag and the
disturbance acting on the vehicle (the wind force its integral fights too).

Per axis (state ``[p, v, e, i, a, d]``; laid out for k axes as ``[p(k), v(k), e(k), i(k), a(k),
d(k)]`` so that the first 2k entries are the usual ``[p, v]`` the controllers track)::

    shaper (ArduCopter GUIDED, nonlinear):  a_s -> sqrt_controller(u - v_s) clipped to accel_max,
                                            at most jerk_max fast;  v_s' = a_s
    p' = v
    v' = a - c v + d                        (c: linear drag, d: the disturbance, m/s^2)
    e' = v_s - v                            (the autopilot's position target minus p)
    verr = v_s + P_pos e - v;   i' = verr
    a_des = ff a_s + P_vel verr + I_vel i + D_vel verr'
    a' = (a_des - a) / tau_att
    d' = 0                                  (daif+: a random walk, inferred)

ArduCopter integrates the shaped velocity into a position target and closes P_pos on it
(AC_PosControl); PX4 OFFBOARD velocity setpoints reach its velocity PID unshaped, with no
position loop (P_pos = 0, no shaper). Everything downstream of the shaper is linear, and the
shaper depends on the commands alone, so the eq. 10 prediction stays exact for the model: the
predictor runs a replica of the shaper on the commands in flight, on the autopilot's own loop
grid, and the shadow model (:mod:`daif_mav.core.predictor`) of the linear rest is driven by the
shaper's output. x(t1) = e^{A (t1 - t0)} (x(t0) - z(t0)) + z(t1) holds as before.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from .controllers import ControllerConfig, DAIFController, Target
from .free_energy import control_flow_step
from .models import LTIModel, expm

try:   # the shaper's tick loop compiled (cached on disk); plain Python where numba is missing
    from numba import njit
except ImportError:  # pragma: no cover
    def njit(**_):
        return lambda f: f

N_STATES = 6   # per axis: p, v, e, i, a, d
IP, IV, IE, II, IA, ID = range(N_STATES)   # where each state sits in an axis


@dataclass(frozen=True)
class AxisLoopParams:
    """One axis group (horizontal or vertical) of an autopilot's velocity path (units in names)."""

    vel_p_1_s: float                  # velocity-error gain (PSC_VELXY_P / MPC_XY_VEL_P_ACC)
    vel_i_1_s2: float                 # its integral gain (PSC_VELXY_I / MPC_XY_VEL_I_ACC)
    vel_d: float = 0.0                # its derivative gain (PSC_VELXY_D / MPC_XY_VEL_D_ACC)
    pos_p_1_s: float = 0.0            # P on the integrated shaped velocity (ArduCopter PSC_POSXY_P)
    ff: float = 1.0                   # feed-forward of the shaped acceleration
    tau_att_s: float = 0.06           # lag from the loop's acceleration to the achieved one
    drag_1_s: float = 0.2             # linear drag of the body in the air
    jerk_max_m_s3: float | None = None   # the setpoint shaper's jerk limit; None: no shaper
    accel_max_m_s2: float = 2.5       # the shaper's acceleration limit
    shaper_gain_1_s: float | None = None  # its velocity-error gain; None: jerk / accel (ArduCopter)

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value)) or value < 0:
                raise ValueError(f"{f.name} must be a finite number >= 0, got {value!r}")
        for name in ("tau_att_s", "accel_max_m_s2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.jerk_max_m_s3 is not None and not self.jerk_max_m_s3 > 0:
            raise ValueError(f"jerk_max_m_s3 must be > 0, got {self.jerk_max_m_s3!r}")

    @property
    def shaped(self) -> bool:
        return self.jerk_max_m_s3 is not None

    @property
    def kpa_1_s(self) -> float:
        """The shaper's velocity-error gain (ArduCopter: jerk_max / accel_max, a 0.5 s time
        constant at its defaults)."""
        if self.shaper_gain_1_s is not None:
            return self.shaper_gain_1_s
        return self.jerk_max_m_s3 / self.accel_max_m_s2

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (6, 6), B (6, 2)) of one axis, inputs [v_s, a_s] (the module docstring)."""
        c, pp, pv, iv, dv, ff = (self.drag_1_s, self.pos_p_1_s, self.vel_p_1_s, self.vel_i_1_s2,
                                 self.vel_d, self.ff)
        tau = self.tau_att_s
        A = np.zeros((N_STATES, N_STATES))
        Bm = np.zeros((N_STATES, 2))
        A[IP, IV] = 1.0
        A[IV, IV], A[IV, IA], A[IV, ID] = -c, 1.0, 1.0
        A[IE, IV], Bm[IE, 0] = -1.0, 1.0
        A[II, IV], A[II, IE], Bm[II, 0] = -1.0, pp, 1.0
        # a_des = ff a_s + pv verr + iv i + dv (a_s + pp (v_s - v) - (a - c v + d))
        A[IA, IV] = (-pv - dv * pp + dv * c) / tau
        A[IA, IE] = pv * pp / tau
        A[IA, II] = iv / tau
        A[IA, IA] = (-dv - 1.0) / tau
        A[IA, ID] = -dv / tau
        Bm[IA, 0] = (pv + dv * pp) / tau
        Bm[IA, 1] = (ff + dv) / tau
        return A, Bm


@dataclass(frozen=True)
class AutopilotParams:
    """The whole velocity path of one autopilot: horizontal and vertical loops, its dead time
    (from a setpoint's arrival to its first effect, the link's delay apart), its loop rate, and
    where each number came from (``source``: parameter name -> value read, for the record)."""

    autopilot: str
    horizontal: AxisLoopParams
    vertical: AxisLoopParams
    dead_time_s: float = 0.09
    loop_rate_hz: float = 400.0
    source: tuple = field(default=(), compare=False)

    def with_(self, **changes) -> "AutopilotParams":
        return replace(self, **changes)


# ArduCopter's defaults (AC_PosControl, Copter 4.x): PSC_POSXY_P 1, PSC_VELXY_P 2, I 1, D 0.5,
# PSC_JERK_XY 5 m/s^3, WPNAV_ACCEL 250 cm/s^2; vertical PSC_VELZ_P 5, PSC_ACCZ_* in its thrust loop
# (lumped in the lag), PSC_JERK_Z 5, PILOT_ACCEL_Z 250. Attitude lag, drag and dead time are
# not parameters: the values the `arducopter` emulator preset was fitted to on real SITL flights.
ARDUCOPTER_PARAMS = {"PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_VELXY_I": 1.0, "PSC_VELXY_D": 0.5,
                     "PSC_JERK_XY": 5.0, "WPNAV_ACCEL": 250.0, "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0,
                     "PSC_JERK_Z": 5.0, "PILOT_ACCEL_Z": 250.0, "ATC_INPUT_TC": 0.15}
# PX4's defaults (mc_pos_control): MPC_XY_VEL_P_ACC 1.8, I 0.4, D 0.2, MPC_Z_VEL_P_ACC 4, I 2,
# D 0, MPC_ACC_HOR_MAX 5 m/s^2, MPC_ACC_UP_MAX 4.
PX4_PARAMS = {"MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2,
              "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_Z_VEL_D_ACC": 0.0,
              "MPC_ACC_HOR_MAX": 5.0, "MPC_ACC_UP_MAX": 4.0}
#: what each autopilot's model reads over the parameter protocol
MODEL_PARAMS = {"ardupilot": tuple(ARDUCOPTER_PARAMS), "px4": tuple(PX4_PARAMS)}


def autopilot_params(autopilot: str, values: dict | None = None) -> AutopilotParams:
    """The model of ``autopilot`` ("ardupilot" or "px4") from its parameters: ``values`` (name ->
    number, as read) over the defaults; a missing name keeps its default."""
    if autopilot not in MODEL_PARAMS:
        raise ValueError(f"unknown autopilot {autopilot!r}; choose ardupilot or px4")
    base = ARDUCOPTER_PARAMS if autopilot == "ardupilot" else PX4_PARAMS
    v = dict(base)
    for name, value in (values or {}).items():
        if name in v and value is not None and math.isfinite(float(value)):
            v[name] = float(value)
    if autopilot == "ardupilot":
        # the attitude's lag: its input shaping's time constant as read, else the built-in 0.12 s
        tau_att = v["ATC_INPUT_TC"] if _read(values, "ATC_INPUT_TC") and v["ATC_INPUT_TC"] > 0 else 0.12
        h = AxisLoopParams(vel_p_1_s=v["PSC_VELXY_P"], vel_i_1_s2=v["PSC_VELXY_I"], vel_d=v["PSC_VELXY_D"],
                           pos_p_1_s=v["PSC_POSXY_P"], tau_att_s=tau_att, drag_1_s=0.21,
                           jerk_max_m_s3=v["PSC_JERK_XY"], accel_max_m_s2=v["WPNAV_ACCEL"] / 100.0)
        z = AxisLoopParams(vel_p_1_s=v["PSC_VELZ_P"], vel_i_1_s2=0.0, pos_p_1_s=v["PSC_POSZ_P"],
                           tau_att_s=0.12, drag_1_s=0.1, jerk_max_m_s3=v["PSC_JERK_Z"],
                           accel_max_m_s2=v["PILOT_ACCEL_Z"] / 100.0)
        return AutopilotParams("ardupilot", h, z, dead_time_s=0.09, loop_rate_hz=400.0,
                               source=tuple(sorted(v.items())))
    h = AxisLoopParams(vel_p_1_s=v["MPC_XY_VEL_P_ACC"], vel_i_1_s2=v["MPC_XY_VEL_I_ACC"],
                       vel_d=v["MPC_XY_VEL_D_ACC"], tau_att_s=0.07, drag_1_s=1.0,
                       accel_max_m_s2=v["MPC_ACC_HOR_MAX"])
    z = AxisLoopParams(vel_p_1_s=v["MPC_Z_VEL_P_ACC"], vel_i_1_s2=v["MPC_Z_VEL_I_ACC"],
                       vel_d=v["MPC_Z_VEL_D_ACC"], tau_att_s=0.02, drag_1_s=0.1,
                       accel_max_m_s2=v["MPC_ACC_UP_MAX"])
    return AutopilotParams("px4", h, z, dead_time_s=0.05, loop_rate_hz=250.0,
                           source=tuple(sorted(v.items())))


def _read(values: dict | None, name: str) -> bool:
    value = (values or {}).get(name)
    return value is not None and math.isfinite(float(value))


def _sqrt_controller(err: np.ndarray, p: float, lim: float, h: float) -> np.ndarray:
    """ArduCopter's sqrt_controller on error magnitudes (B, 1): linear within lim / p^2, then
    the square root of a constant-deceleration stop, never more than the error per step."""
    linear = lim / (p * p)
    out = np.where(err > linear, np.sqrt(2.0 * lim * np.maximum(err - 0.5 * linear, 0.0)), err * p)
    return np.minimum(out, err / h)


class AutopilotModel(LTIModel):
    """k axes (2: north, east; 3: NED) of :class:`AutopilotParams` as one LTI model of the
    linear part (inputs: the shaper's [v_s, a_s] per axis), with the interface the controllers
    use: ``n_axes``, ``input_kind`` ("velocity": the companion's command is the velocity
    setpoint), ``measure`` ("pv"), ``shift``/``free`` (eq. 10), and ``predictor(batch)``.
    """

    input_kind = "velocity"
    measure = "pv"

    def __init__(self, params: AutopilotParams, n_axes: int = 3):
        if n_axes not in (2, 3):
            raise ValueError(f"an autopilot model has 2 (north, east) or 3 (NED) axes, got {n_axes}")
        k = int(n_axes)
        self.params, self.n_axes, self.k = params, k, k
        self.loops = ([params.horizontal] * 2 + [params.vertical])[:k]   # one per axis
        self.h_s = 1.0 / params.loop_rate_hz
        groups = [(np.arange(min(2, k)), params.horizontal)] + ([(np.array([2]), params.vertical)] if k == 3 else [])
        n = N_STATES * k
        A = np.zeros((n, n))
        B = np.zeros((n, k))  # the linear part's matrices against (v_s) only, for LTIModel's checks
        for j, loop in enumerate(self.loops):
            Aj, Bj = loop.matrices()
            idx = np.arange(N_STATES) * k + j
            A[np.ix_(idx, idx)] = Aj
            B[idx, j] = Bj[:, 0]
        C = np.zeros((2 * k, n))
        C[np.arange(2 * k), np.arange(2 * k)] = 1.0
        super().__init__(A, B, C)
        self.lag_s = params.horizontal.tau_att_s      # what a gate takes as the loop's lag
        self.b = 1.0
        # per group: the axis matrices and their exact ZOH at the loop tick
        self._axis = []
        for axes, loop in groups:
            Aj, Bj = loop.matrices()
            blk = np.zeros((N_STATES + 2, N_STATES + 2))
            blk[:N_STATES, :N_STATES], blk[:N_STATES, N_STATES:] = Aj, Bj
            e = expm(blk * self.h_s)
            self._axis.append((axes, Aj, e[:N_STATES, :N_STATES], e[:N_STATES, N_STATES:], loop))
        self._free_memo: dict = {}
        kernel_groups = [(int(axes[0]), len(axes)) for axes, *_ in self._axis]
        loops = [loop for *_, loop in self._axis]
        self._kernel = (
            np.stack([self._axis[0 if j < 2 else 1][2] for j in range(k)]),
            np.stack([self._axis[0 if j < 2 else 1][3] for j in range(k)]),
            np.array(kernel_groups, dtype=np.int64),
            np.array([lp.kpa_1_s if lp.shaped else 0.0 for lp in loops]),
            np.array([lp.jerk_max_m_s3 or 0.0 for lp in loops]),
            np.array([lp.accel_max_m_s2 for lp in loops]),
            self.h_s)

    # -- per-axis views of the flat layout [p(k), v(k), e(k), i(k), a(k), d(k)] --------------------
    def axes_view(self, x: np.ndarray) -> np.ndarray:
        """(B, 6, k) view of flat states (B, 6k)."""
        return x.reshape(x.shape[0], N_STATES, self.k)

    def _free_matrices(self, dt: float) -> list:
        """e^{A_axis dt} per group, for dt on a 1 us grid (remembered: a flight asks for a few
        steps and horizons over and over; the grid keeps float noise from missing them)."""
        key = round(float(dt), 6)
        got = self._free_memo.get(key)
        if got is None:
            got = [_expm_small(Aj * key) for _, Aj, _, _, _ in self._axis]
            if len(self._free_memo) > 256:
                self._free_memo.pop(next(iter(self._free_memo)))
            self._free_memo[key] = got
        return got

    def free(self, x: np.ndarray, dt) -> np.ndarray:
        """e^{A dt} x for flat states (B, n) (or one (n,)); dt one float for every row."""
        one = x.ndim == 1
        X = self.axes_view(np.atleast_2d(x))
        out = np.empty_like(X)
        for (axes, *_), M in zip(self._axis, self._free_matrices(_scalar_time(dt))):
            out[:, :, axes] = np.einsum("ij,bja->bia", M, X[:, :, axes])
        out = out.reshape(X.shape[0], -1)
        return out[0] if one else out

    def shift(self, x: np.ndarray, z0: np.ndarray, z1: np.ndarray, dt) -> np.ndarray:
        """e^{A dt} (x - z0) + z1: eq. 10 with the predictor's shadow model."""
        return self.free(x - z0, dt) + z1

    def tick(self, z: np.ndarray, vs: np.ndarray, as_: np.ndarray) -> np.ndarray:
        """The linear part one loop tick on, inputs (v_s, a_s) (B, k) held over it: flat (B, n)."""
        Z = self.axes_view(z)
        out = np.empty_like(Z)
        for axes, _, Ad, Bd, _ in self._axis:
            u = np.stack((vs[:, axes], as_[:, axes]), axis=1)          # (B, 2, a)
            out[:, :, axes] = np.einsum("ij,bja->bia", Ad, Z[:, :, axes]) + np.einsum("ij,bja->bia", Bd, u)
        return out.reshape(z.shape)

    def shape(self, u: np.ndarray, vs: np.ndarray, as_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One tick of the setpoint shaper: (v_s, a_s) after it, for the command u (B, k).

        ArduCopter (``input_vel_accel_NE``/``_U``): the shaped velocity moves on by its
        acceleration, then the acceleration moves towards the sqrt controller's answer to the
        velocity error (horizontal: as a 2-D vector), limited to accel_max, at most jerk_max fast.
        An unshaped group (PX4) passes the command through: v_s = u, a_s = 0."""
        h = self.h_s
        vs = vs + as_ * h
        vs_out, as_out = vs.copy(), as_.copy()
        for axes, _, _, _, loop in self._axis:
            if not loop.shaped:
                vs_out[:, axes], as_out[:, axes] = u[:, axes], 0.0
                continue
            err = u[:, axes] - vs[:, axes]
            mag = np.sqrt(np.sum(err * err, axis=1, keepdims=True))
            corr = _sqrt_controller(mag, loop.kpa_1_s, loop.jerk_max_m_s3, h)
            acc = np.where(mag > 0, err * (corr / np.where(mag > 0, mag, 1.0)), 0.0)
            an = np.sqrt(np.sum(acc * acc, axis=1, keepdims=True))
            acc = np.where(an > loop.accel_max_m_s2, acc * (loop.accel_max_m_s2 / np.where(an > 0, an, 1.0)), acc)
            delta = acc - as_[:, axes]
            dn = np.sqrt(np.sum(delta * delta, axis=1, keepdims=True))
            jmax = loop.jerk_max_m_s3 * h
            delta = np.where(dn > jmax, delta * (jmax / np.where(dn > 0, dn, 1.0)), delta)
            as_out[:, axes] = as_[:, axes] + delta
        return vs_out, as_out

    def uncancelled(self, x: np.ndarray) -> np.ndarray:
        """The disturbance the autopilot has not yet taken out itself (B, k), m/s^2: d plus what
        its integrating terms (I_vel i + P_vel P_pos e) push beyond the drag of its own motion
        (zero once its integral has settled on a steady d, at any speed)."""
        X = self.axes_view(x)
        out = X[:, ID, :].copy()
        for j, loop in enumerate(self.loops):
            out[:, j] += (loop.vel_i_1_s2 * X[:, II, j] + loop.vel_p_1_s * loop.pos_p_1_s * X[:, IE, j]
                          - loop.drag_1_s * X[:, IV, j])
        return out

    def steady(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x with the loops as in steady flight at its velocity: the achieved acceleration and
        the integral holding the drag, no position-target error, no disturbance; the command
        that holds it there, (B, k)): where a flight's belief and shaper replica begin."""
        x = np.array(x, dtype=float)
        X = self.axes_view(x)
        v = X[:, IV, :].copy()
        X[:, IE:, :] = 0.0
        for j, loop in enumerate(self.loops):
            X[:, IA, j] = loop.drag_1_s * v[:, j]
            if loop.vel_i_1_s2 > 0:
                X[:, II, j] = loop.drag_1_s * v[:, j] / loop.vel_i_1_s2
        return x, v

    def warm_up(self) -> None:
        """Run the compiled kernels once (loaded from numba's disk cache, or compiled on the very
        first run): before a flight, never on its first telemetry sample."""
        _expm_small(np.eye(2))
        pred = self.predictor(1)
        pred.reset(0.0)
        pred._shadow(2 * self.h_s)

    def command_gain(self) -> np.ndarray:
        """(k,) acceleration per m/s of velocity-setpoint offset as the loop first answers it
        (the shaper's gain through the feed-forward plus the velocity P): the feed-forward of a
        disturbance is -uncancelled / this."""
        return np.array([lp.ff * (lp.kpa_1_s if lp.shaped else 0.0) + lp.vel_p_1_s for lp in self.loops])

    def predictor(self, batch: int = 1, keep_s: float = 0.5) -> "ShapedPredictor":
        return ShapedPredictor(self, batch, keep_s)


def _scalar_time(t) -> float:
    """One time for every row: the autopilot model steps all rows on one grid."""
    if isinstance(t, np.ndarray):
        t0 = float(t.flat[0])
        if t.size > 1 and not np.all(t == t0):
            raise ValueError("the autopilot model steps every row of a batch on one time grid: "
                             "give all rows the same times")
        return t0
    return float(t)


class ShapedPredictor:
    """The eq. 10 predictor of an :class:`AutopilotModel`: the commands in flight, a replica of
    the autopilot's shaper run on them at its loop tick, and the shadow model z of the linear
    part driven by the shaper's output (z = 0 and the shaper at rest on ``reset``).

    The interface the controllers use (:class:`daif_mav.core.predictor.DelayPredictor`'s):
    ``reset``, ``clear``, ``start``, ``_shadow(t)``, ``_push(t_act, u, z_act)``,
    ``forget_before(t)``. The shadow is kept at every tick up to the newest instant asked
    for; a command that acts before that instant (the delay estimate shrank) rewinds it.
    Between ticks z is interpolated linearly (its error is second order in the 2.5 ms tick).
    Each tick uses the command acting at its start, as the autopilot reads its latest setpoint
    once per loop.
    """

    def __init__(self, model: AutopilotModel, batch: int = 1, keep_s: float = 0.5):
        self.model, self.B, self.keep_s = model, int(batch), float(keep_s)
        self.clear()

    def clear(self) -> None:
        B, k, n = self.B, self.model.k, self.model.n
        self._t0 = math.inf        # time of tick 0
        self._cmds: list[tuple[float, np.ndarray]] = []   # (t_act, u (B, k)), oldest first
        self._acts: list[float] = []                      # their t_act, for a bisection
        cap = 512
        self._Z, self._VS, self._AS = np.zeros((cap, B, n)), np.zeros((cap, B, k)), np.zeros((cap, B, k))
        self._count = 0            # ticks held: 0 .. count - 1

    @property
    def start(self) -> float:
        return self._t0

    def __len__(self) -> int:
        return len(self._cmds)

    def reset(self, t, u: np.ndarray | None = None) -> None:
        """Forget everything; the shaper rests at velocity ``u`` (default zero) from t on."""
        self.clear()
        t = _scalar_time(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        B, k = self.B, self.model.k
        u = np.zeros((B, k)) if u is None else np.broadcast_to(np.asarray(u, dtype=float), (B, k)).copy()
        self._t0 = t
        self._cmds, self._acts = [(t, u)], [t]
        self._VS[0] = u
        self._count = 1

    def _tick_of(self, t: float) -> int:
        """The first tick at or after t."""
        return int(math.ceil((t - self._t0) / self.model.h_s - 1e-9))

    def _extend(self, t: float) -> None:
        """Ticks up to the first one at or after t, each with the command acting at its start."""
        need = self._tick_of(t)
        if need < self._count:
            return
        if need + 1 > len(self._Z):
            self._grow(need + 1)
        cmds, acts = self._cmds, self._acts
        h, t0 = self.model.h_s, self._t0
        i = self._count - 1                       # the last tick held: step on from it
        while i < need:
            # the command acting at tick i's start: the last whose first tick is at or before i
            j = bisect.bisect_right(acts, t0 + (i + 1e-9) * h) - 1
            stop = need if j + 1 >= len(cmds) else min(need, max(self._tick_of(acts[j + 1]), i + 1))
            _run_ticks(self._Z, self._VS, self._AS, i, stop - i, cmds[j][1], *self.model._kernel)
            i = stop
        self._count = need + 1

    def _grow(self, size: int) -> None:
        cap = max(size, 2 * len(self._Z))
        for name in ("_Z", "_VS", "_AS"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:])
            new[:self._count] = old[:self._count]
            setattr(self, name, new)

    def _shadow(self, t) -> np.ndarray:
        """z(t) (B, n)."""
        t = _scalar_time(t)
        if self._count == 0:
            raise ValueError("no commands: call reset() or push() first")
        if t < self._t0 - 1e-9:
            raise ValueError(f"time {t:.6f} s is older than the command history (starts at {self._t0:.6f} s)")
        self._extend(t)
        x = (t - self._t0) / self.model.h_s
        i = min(int(math.floor(x)), self._count - 2)
        if i < 0:
            return self._Z[0].copy()
        f = x - i
        Z = self._Z
        return Z[i] + f * (Z[i + 1] - Z[i])

    def shadow(self, t) -> np.ndarray:
        z = self._shadow(t)
        return z[0] if self.B == 1 and np.ndim(t) == 0 else z

    def shaper(self, t) -> tuple[np.ndarray, np.ndarray]:
        """The shaper replica's (v_s, a_s) (B, k) at the last tick at or before t."""
        t = _scalar_time(t)
        self._extend(t)
        i = max(0, min(int(math.floor((t - self._t0) / self.model.h_s + 1e-9)), self._count - 1))
        return self._VS[i].copy(), self._AS[i].copy()

    def _push(self, t_act, u: np.ndarray, z_act: np.ndarray | None = None) -> None:
        """Command u acts from t_act on (the first tick at or after it)."""
        t_act = _scalar_time(t_act)
        u = np.broadcast_to(np.asarray(u, dtype=float), (self.B, self.model.k)).copy()
        if self._count == 0:
            self.reset(t_act, None)
        while len(self._cmds) > 1 and self._cmds[-1][0] >= t_act:
            self._cmds.pop()          # overtaken: never acts
            self._acts.pop()
        self._cmds.append((t_act, u))
        self._acts.append(t_act)
        # ticks whose inputs came after t_act's tick were computed with an older command: rewind
        self._count = min(self._count, max(self._tick_of(t_act), 0) + 1)

    push = _push

    def forget_before(self, t) -> None:
        """Ticks and commands older than t - keep_s go (tick 0 moves on)."""
        t = _scalar_time(t) - self.keep_s
        drop = int(math.floor((t - self._t0) / self.model.h_s))
        if drop > 256 and drop < self._count - 1:
            n = self._count - drop
            for buf in (self._Z, self._VS, self._AS):
                buf[:n] = buf[drop:self._count].copy()
            self._count = n
            self._t0 += drop * self.model.h_s
        while len(self._cmds) > 1 and self._cmds[1][0] <= self._t0:
            self._cmds.pop(0)
            self._acts.pop(0)

    def predict(self, x0: np.ndarray, t0, t1) -> np.ndarray:
        """x(t1) from x(t0) and the commands in flight (eq. 10)."""
        x0 = np.atleast_2d(np.asarray(x0, dtype=float))
        out = self.model.shift(x0, self._shadow(t0), self._shadow(t1), _scalar_time(t1) - _scalar_time(t0))
        return out[0] if self.B == 1 and np.ndim(t0) == 0 else out


@njit(cache=True)
def _expm_small(M):   # pragma: no cover (compiled)
    """e^M of a small matrix by scaling and squaring a Taylor series, in plain loops (no BLAS
    call: a multithreaded BLAS on a busy machine takes milliseconds for a 6 x 6 product). The
    series is summed until its terms fall below 1e-17 of the sum: exact to rounding."""
    n = M.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(M[i, j])
        norm = max(norm, row)
    s = 0
    while norm > 0.5:
        norm *= 0.5
        s += 1
    X = M * (0.5 ** s)
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 30):
        term = _matmul(term, X) / k
        E += term
        if np.max(np.abs(term)) < 1e-17 * np.max(np.abs(E)):
            break
    for _ in range(s):
        E = _matmul(E, E)
    return E


@njit(cache=True)
def _matmul(a, b):   # pragma: no cover (compiled)
    """a @ b in plain loops (see :func:`_expm_small`)."""
    n, m, p = a.shape[0], a.shape[1], b.shape[1]
    out = np.zeros((n, p))
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for r in range(m):
                acc += a[i, r] * b[r, j]
            out[i, j] = acc
    return out


@njit(cache=True)
def _run_ticks(Z, VS, AS, i0, n, u, Ad, Bd, groups, kpa, jerk, amax, h):   # pragma: no cover (compiled)
    """n ticks on from tick i0 under the command u (B, k): the linear part (exact ZOH, Ad (k, 6,
    6), Bd (k, 6, 2) per axis) on the shaper's output held over the tick, then the shaper
    (``AutopilotModel.shape``'s rule) per group of axes ``groups`` (G, 2: first axis, count;
    ``kpa[g] <= 0``: unshaped, the command passes through)."""
    B, k = u.shape[0], u.shape[1]
    for step in range(n):
        i = i0 + step
        for b in range(B):
            for j in range(k):
                for r in range(6):
                    acc = Bd[j, r, 0] * VS[i, b, j] + Bd[j, r, 1] * AS[i, b, j]
                    for c in range(6):
                        acc += Ad[j, r, c] * Z[i, b, c * k + j]
                    Z[i + 1, b, r * k + j] = acc
            for g in range(groups.shape[0]):
                a0, cnt = groups[g, 0], groups[g, 1]
                if kpa[g] <= 0.0:
                    for j in range(a0, a0 + cnt):
                        VS[i + 1, b, j] = u[b, j]
                        AS[i + 1, b, j] = 0.0
                    continue
                mag = 0.0
                for j in range(a0, a0 + cnt):
                    VS[i + 1, b, j] = VS[i, b, j] + AS[i, b, j] * h
                    e = u[b, j] - VS[i + 1, b, j]
                    mag += e * e
                mag = math.sqrt(mag)
                p, lim = kpa[g], jerk[g]
                linear = lim / (p * p)
                if mag > linear:
                    corr = math.sqrt(2.0 * lim * (mag - 0.5 * linear))
                else:
                    corr = mag * p
                corr = min(corr, mag / h)
                scale = corr / mag if mag > 0.0 else 0.0
                if corr > amax[g]:
                    scale *= amax[g] / corr
                dn = 0.0
                for j in range(a0, a0 + cnt):
                    d = (u[b, j] - VS[i + 1, b, j]) * scale - AS[i, b, j]
                    dn += d * d
                dn = math.sqrt(dn)
                js = 1.0
                if dn > lim * h:
                    js = lim * h / dn
                for j in range(a0, a0 + cnt):
                    d = (u[b, j] - VS[i + 1, b, j]) * scale - AS[i, b, j]
                    AS[i + 1, b, j] = AS[i, b, j] + d * js


class AutopilotDAIFPlusController(DAIFController):
    """``daif+`` on an :class:`AutopilotModel`: the disturbance is the model's own state d, a
    random walk (``disturbance_rw``, (m/s^2)^2/s) inferred with the belief by the same free
    energy: F = 1/2 |x - mu0 - G delta|^2_Pi_mu + 1/2 |y - C x|^2_Pi_o + 1/2 |delta|^2_Pi_d
    (+ the control term of eq. 15), delta the step's change of d and G its response over the
    step (the d column of e^{A dt}); quadratic, so its optimum is solved exactly per axis (eq. 16
    with the hidden cause). The prediction over the horizon carries d through the autopilot's
    own loops, and the feed-forward cancels only what the autopilot has not yet taken out itself
    (:meth:`AutopilotModel.uncancelled`), so it and the autopilot's integral never add up."""

    name = "daif+"

    def __init__(self, model: AutopilotModel, config: ControllerConfig | None = None,
                 keep_s: float = 0.1, batch: int = 1):
        from .daif_plus import DAIFPlusConfig
        if config is None:
            config = DAIFPlusConfig(disturbance_rw=AUTOPILOT_DISTURBANCE_RW)
        elif not isinstance(config, DAIFPlusConfig):
            config = DAIFPlusConfig(**{f: getattr(config, f) for f in config.__dataclass_fields__})
        if not isinstance(model, AutopilotModel):
            raise ValueError("AutopilotDAIFPlusController needs an AutopilotModel")
        super().__init__(model, config, keep_s, batch)
        self._solve_memo: dict = {}

    def _new_internals(self):
        from .daif_plus import PlusInternals
        return PlusInternals()

    def reset(self) -> None:
        super().reset()
        self.d = np.zeros((self.B, self.model.k))

    def _solver(self, dt: float):
        """(G (k-groups of (6,)), H^-1 per group (7, 7), Pi_d) for a step dt (memoised on the
        model's 1 us grid)."""
        dt = round(float(dt), 6)
        got = self._solve_memo.get(dt)
        if got is not None:
            return got
        model, prec, cfg = self.model, self.prec, self.config
        k = model.k
        pi_d = 1.0 / (cfg.disturbance_rw * dt)
        out = []
        for (axes, _, _, _, _), M in zip(model._axis, model._free_matrices(dt)):
            j = int(axes[0])
            idx = np.arange(N_STATES) * k + j
            ps = prec.state[idx]
            po = np.zeros(N_STATES)
            po[[IP, IV]] = prec.obs[[j, k + j]]
            G = M[:, ID]
            H = np.zeros((N_STATES + 1, N_STATES + 1))
            H[:N_STATES, :N_STATES] = np.diag(ps + po)
            H[:N_STATES, N_STATES] = H[N_STATES, :N_STATES] = -ps * G
            H[N_STATES, N_STATES] = float(G @ (ps * G)) + pi_d
            out.append((axes, G, np.linalg.inv(H), ps, po))
        got = (out, pi_d)
        if len(self._solve_memo) > 256:
            self._solve_memo.pop(next(iter(self._solve_memo)))
        self._solve_memo[dt] = got
        return got

    def _joint(self, mu0: np.ndarray, y: np.ndarray, dt: float):
        """(x, mu_hat, delta): the joint optimum of the belief and the disturbance's change."""
        model = self.model
        k = model.k
        groups, pi_d = self._solver(dt)
        M0 = model.axes_view(mu0)
        Y = y.reshape(y.shape[0], 2, k)
        X = np.empty_like(M0)
        delta = np.zeros((y.shape[0], k))
        for axes, G, H_inv, ps, po in groups:
            m = M0[:, :, axes]                                   # (B, 6, a)
            r = ps[None, :, None] * m
            r[:, IP:IV + 1, :] += po[None, IP:IV + 1, None] * Y[:, :, axes]
            r_d = -np.einsum("i,bia->ba", ps * G, m)             # (B, a)
            rr = np.concatenate((r, r_d[:, None, :]), axis=1)    # (B, 7, a)
            z = np.einsum("ij,bja->bia", H_inv, rr)
            X[:, :, axes] = z[:, :N_STATES, :]
            delta[:, axes] = z[:, N_STATES, :]
        x = X.reshape(mu0.shape)
        mu_hat = mu0.copy()
        MH = model.axes_view(mu_hat)
        for axes, G, *_ in groups:
            MH[:, :, axes] += G[None, :, None] * delta[:, None, axes]
        return x, mu_hat, delta, pi_d

    def _step(self, t_s, y, t_act, target: Target) -> np.ndarray:
        pred, model, cfg = self.predictor, self.model, self.config
        k = model.k
        delta, pi_d = np.zeros((self.B, k)), None
        if self.t_prev is None:
            x, dt = self._start(t_s, y), 0.0
            z_s = pred._shadow(t_s)
            mu_hat = x
        else:
            dt = _scalar_time(t_s) - _scalar_time(self.t_prev)
            z_s = pred._shadow(t_s)
            mu0 = model.shift(self.belief, self._z_prev, z_s, dt)           # eq. 10, one step
            x, mu_hat, delta, pi_d = self._joint(mu0, y, dt)                 # eq. 16 + hidden cause
        z_act = pred._shadow(t_act)
        h = _scalar_time(t_act) - _scalar_time(t_s)
        x_pred = model.shift(x, z_s, z_act, h)                              # eq. 10 over the horizon
        x_tgt = target(t_act)
        psi = x_pred[:, :2 * k] - x_tgt
        offset = (-model.uncancelled(x_pred) / model.command_gain()
                  if cfg.disturbance_feedforward else None)
        a_bar = self.law(psi, x_tgt, dt, offset)                            # eq. 13-14
        u = a_bar if self.u is None else control_flow_step(self.u, a_bar, self.control_rate, dt)  # eq. 15
        pred._push(t_act, u, z_act)
        pred.forget_before(t_s)
        self.belief, self.u, self.t_prev, self._z_prev = x, u, t_s, z_s
        self.d = model.axes_view(x)[:, ID, :].copy()
        self._record(t_s, y, t_act, x, mu_hat, x_pred[:, :2 * k], x_tgt, psi, u, self._free_energy)
        it, one = self.internals, self._single
        it.a_bar, it.disturbance = (a_bar[0], self.d[0]) if one else (a_bar, self.d)
        it.pi_obs, it.pi_state = self.prec.obs, self.prec.state
        it.horizon_s, it.rw_factor = h, 1.0
        it._d_prev, it._pi_d = (np.zeros(k), None) if pi_d is None else (
            (self.d - delta)[0] if one else self.d - delta, pi_d)
        return u


#: daif+'s random walk of the disturbance on an autopilot model, (m/s^2)^2/s: a 2 m/s^2 gust
#: is inferred within ~0.2 s at 50 Hz while 0.02 m/s of telemetry noise moves d by ~0.1 m/s^2
AUTOPILOT_DISTURBANCE_RW = 20.0


def predict_velocity(params: AutopilotParams, t_cmd_s: np.ndarray, v_cmd: np.ndarray, t_s: np.ndarray,
                     v0: np.ndarray | None = None) -> np.ndarray:
    """The horizontal velocity (len(t_s), 2) the model of ``params`` flies for the velocity
    setpoints ``v_cmd`` (m, 2), each acting from its arrival ``t_cmd_s`` plus the autopilot's
    dead time, from steady flight at ``v0`` (its integral holding the drag) at the first instant:
    how :func:`daif_mav.companion.identify` judges the parameter model by what it predicts."""
    t_cmd_s, t_s = np.asarray(t_cmd_s, dtype=float), np.asarray(t_s, dtype=float)
    v_cmd = np.asarray(v_cmd, dtype=float).reshape(-1, 2)
    v0 = np.zeros(2) if v0 is None else np.asarray(v0, dtype=float)
    model = AutopilotModel(params, 2)
    pred = model.predictor(1, keep_s=math.inf)
    t0 = float(min(t_s[0], t_cmd_s[0] + params.dead_time_s))
    pred.reset(t0, v0[None])
    for t, u in zip(t_cmd_s + params.dead_time_s, v_cmd):
        if t > t0:
            pred._push(t, u[None])
    x0 = np.zeros((1, model.n))
    model.axes_view(x0)[0, IV] = v0
    x0, _ = model.steady(x0)
    z0 = pred._shadow(t0)
    return np.array([model.shift(x0, z0, pred._shadow(t), t - t0)[0, 2:4] for t in t_s])
