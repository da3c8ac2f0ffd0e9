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

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from .autopilot_shaper import ShapedPredictor, _scalar_time
from .kernels import expm_small as _expm_small
from .models import LTIModel, expm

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

    def command_gain(self) -> np.ndarray:
        """(k,) acceleration per m/s of velocity-setpoint offset as the loop first answers it
        (the shaper's gain through the feed-forward plus the velocity P): the feed-forward of a
        disturbance is -uncancelled / this."""
        return np.array([lp.ff * (lp.kpa_1_s if lp.shaped else 0.0) + lp.vel_p_1_s for lp in self.loops])

    def predictor(self, batch: int = 1, keep_s: float = 0.5) -> "ShapedPredictor":
        return ShapedPredictor(self, batch, keep_s)



#: daif+'s random walk of the disturbance on an autopilot model, (m/s^2)^2/s: a 2 m/s^2 gust
#: is inferred within ~0.2 s at 50 Hz while 0.02 m/s of telemetry noise moves d by ~0.1 m/s^2
AUTOPILOT_DISTURBANCE_RW = 20.0
