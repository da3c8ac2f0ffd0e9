"""``daif+``: D-AIF whose generative model carries a slowly varying input disturbance as a hidden
cause (DEM-style unknown input), inferred by the same free-energy descent and fed to the eq. 10
predictor, and optionally with bounded, online-learned precisions.

Generative model (per step of length dt, k axes, state x = [p, v], disturbance d in m/s^2)::

    x_t ~ N(mu0 + G(dt) d, Pi_mu^-1)      mu0 = eq. 10 one-step prediction of the last belief
    d_t ~ N(d_{t-1}, Pi_d^-1)             random walk, Pi_d = 1 / (disturbance_rw * dt)
    y_t ~ N(C x_t, Pi_o^-1)

G(h) = [g2(h) I; g1(h) I] is the response of the model's p' = v, v' = -lam v + b u to a constant
acceleration over h (the gains of the exact propagation). The VFE (eq. 15 plus the hidden cause)

    F = 1/2 |x - mu0 - G d|^2_Pi_mu + 1/2 |y - C x|^2_Pi_o + 1/2 |d - d_prev|^2_Pi_d
        + 1/2 |u - a_bar|^2_Pi_a + const

is quadratic in z = [x, d]: F = 1/2 z^T H z - r^T z, so its gradient flow z' = -K (H z - r),
K = diag(kappa_x, kappa_d), is stepped exactly (z+ = z* + e^{-K H dt} (z - z*), z* = H^-1 r, the
joint version of eq. 16). The prediction over the horizon h = t_act - t_s adds the disturbance's
effect in closed form: x_pred = e^{A h} (x - z(t_s)) + z(t_act) + G(h) d (eq. 10 with the hidden
cause), which removes the ~ d * h bias that pure prediction has under a sustained disturbance.
With ``disturbance_feedforward`` the control prior also cancels the inferred disturbance:
a_bar = PI(psi) - d / b (eq. 13-14 on the predicted error psi(t + tau), plus the hidden cause's input).

Adaptive precisions, two kinds:

* ``adapt_disturbance`` (on): the hidden cause's precision Pi_d adapts. The velocity innovation
  y_v - (mu0_v + g1 d) has ~4/3 of the sensory variance at rest; its EWMA ratio to that value,
  raised to ``disturbance_adapt_power`` and bounded by ``disturbance_rw_max_factor``, inflates
  the random-walk variance while the disturbance moves: fast inference at an onset, a smooth
  estimate (little command noise) at rest. In the paper scenario it lowers the disturbance peak
  by 15-20 %, the RMS error by 5-10 % and the control energy by 15-65 % against the best fixed
  prior, so it is kept.
* ``adapt_precision`` (off): Pi_o and Pi_mu are re-estimated as inverse EWMA variances of their
  prediction errors, clipped to [configured / precision_bound, configured * precision_bound].
  It lowers the disturbance peak by ~20 % but multiplies the control energy by 2-5 (a larger
  fixed random-walk variance does better on both), so it stays off.

Delay inference (``infer_delay``, off; needs a uniform step): :class:`DelayBank` scores every
whole-step delay hypothesis by its sensory prediction error (free-energy model selection) and
the predictor uses the best one; the caller's delay is only the prior and the warm-up value.
With the paper's gains (k2 = 500: a ~500 rad/s velocity loop) a fixed assumed delay more than
~2 ms off the true one diverges; with inference daif+ stays bounded from -50 % to +100 %.
Use :func:`infer_delay_config` (it keeps d's fixed prior: see there why).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import kernels as kn
from .controllers import ControllerConfig, DAIFController
from .step_record import Internals, RecordInternals, RecordState, _view
from .delay_bank import DelayBank
from .models import AxisModel
from .plus_kernel import STATE_NAMES, flips_rows, flow_matrix, gate_rows, hessian, plus_step, state_layout


@dataclass(frozen=True)
class DAIFPlusConfig(ControllerConfig):
    """ControllerConfig plus the hidden cause's parameters (units in the names)."""

    disturbance_rw: float = 1.0e3         # random-walk density of d, (m/s^2)^2 per s (at rest)
    adapt_disturbance: bool = True        # inflate it while the innovations say d is moving
    disturbance_adapt_time_s: float = 0.02  # memory of the innovation-variance ratio
    disturbance_adapt_power: float = 2.0  # inflation = ratio ** power ...
    disturbance_rw_max_factor: float = 100.0  # ... bounded by this
    disturbance_adapt_rule: str = "variance"  # or "explained": see _ExplainedGate
    disturbance_bias_time_s: float = 0.3  # "explained": memory of the innovation's mean
    disturbance_bias_z: float = 2.0       # "explained": z-score of that mean where inflation starts
    disturbance_model_error: float = 0.5  # "explained": share of the model's own velocity change
                                          # that model error may account for
    disturbance_calm_time_s: float = 5.0  # "explained": memory of the calm innovation variance
    disturbance_rw_cap: float | None = None  # "explained": rw <= cap / (horizon + lag)^4, (m/s^2)^2 s^3
    disturbance_flips: int = 3            # "explained": sign flips of d in ...
    disturbance_flip_window_s: float = 4.0  # ... this long halve the axis' cap (an oscillation)
    kappa_d: float = 1.0e7                # d's learning rate (converges within a 1 ms step)
    disturbance_feedforward: bool = True  # control prior cancels the inferred disturbance
    max_disturbance: float | None = None  # clamp of |d| per axis (m/s^2); None: what max_command can cancel
    adapt_precision: bool = False         # learn Pi_o, Pi_mu online (bounded)
    adapt_time_s: float = 1.0             # EWMA time constant of the variance estimates
    precision_bound: float = 10.0         # learned precisions stay within [P/b, P*b]
    infer_delay: bool = False             # infer the command delay (the caller's is the prior)
    delay_max_s: float | None = None      # largest delay hypothesis; None: 2.5 x the first horizon
    delay_score_time_s: float = 0.05      # memory of the hypotheses' prediction-error scores
    delay_warmup_s: float = 0.1           # use the caller's delay until then
    delay_switch_margin: float = 0.05     # switch lag only if its score is this much lower
    delay_score_every: int = 1            # score the hypotheses every n-th step (cost / n)

    def __post_init__(self):
        super().__post_init__()
        for name in ("disturbance_rw", "kappa_d", "adapt_time_s", "delay_score_time_s",
                     "disturbance_adapt_time_s", "disturbance_adapt_power"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.disturbance_adapt_rule not in ("variance", "explained"):
            raise ValueError(f"disturbance_adapt_rule must be 'variance' or 'explained', "
                             f"got {self.disturbance_adapt_rule!r}")
        if not self.disturbance_rw_max_factor >= 1.0:
            raise ValueError(f"disturbance_rw_max_factor must be >= 1, got {self.disturbance_rw_max_factor!r}")
        if not self.precision_bound >= 1.0:
            raise ValueError(f"precision_bound must be >= 1, got {self.precision_bound!r}")


def infer_delay_config(**changes) -> DAIFPlusConfig:
    """daif+ that infers the delay. It keeps the fixed random-walk prior of d (4e3): with the
    adaptive one, a change of d it has not yet explained is credited to whichever past commands
    correlate with it, the delay bank locks onto a wrong lag after a disturbance ends and, at
    k2 = 500, a wrong lag is an oscillation (measured: control energy up to 500 x at 0.4 s)."""
    return DAIFPlusConfig(**{"infer_delay": True, "adapt_disturbance": False,
                             "disturbance_rw": 4.0e3, **changes})


def model_error_config(**changes) -> DAIFPlusConfig:
    """daif+ for a model that is not the aircraft (a companion flying a real autopilot): the
    "explained" rule on a slow base random walk (1e-4 (m/s^2)^2/s), inflated up to 1e6 x while
    the innovations carry an unexplained one-signed mean, within rw <= 20 / (horizon + lag)^4.
    Chosen on velocity loops with overshoot, integral action, jerk limits and drag that the
    model (dead time + first-order lag) does not contain, 0.1-0.5 s each way (README "daif+
    under model error")."""
    return DAIFPlusConfig(**{"adapt_disturbance": True, "disturbance_adapt_rule": "explained",
                             "disturbance_rw": 1.0e-4, "disturbance_adapt_power": 6.5,
                             "disturbance_rw_max_factor": 1.0e6, "disturbance_rw_cap": 20.0,
                             **changes})


def accel_gains(model: AxisModel, h) -> tuple:
    """(g2, g1): position and velocity response of the model to a unit acceleration over h."""
    _, g1, g2 = model.gains(h)
    return g2, g1


class PlusInternals(RecordInternals):
    """Internals plus the inferred disturbance (m/s^2 per axis), the precisions in use, the
    horizon and the random walk's inflation."""

    __slots__ = ("_ctrl",)

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name in Internals.__slots__ if not name.startswith("_")}
        for name in ("disturbance", "pi_obs", "pi_state", "horizon_s", "rw_factor"):
            out[name] = getattr(self, name)
        fe = self.free_energy
        out["free_energy"] = None if fe is None else fe.total
        return out

    def _scalar(self, name: str):
        col = self._O[:, self._lay[name]]
        return float(col[0]) if self._one else col.copy()

    @property
    def horizon_s(self):
        return None if self._O is None else self._scalar("horizon")

    @property
    def rw_factor(self):
        return None if self._O is None else self._scalar("rw_factor")

    @property
    def pi_obs(self):
        v = self._ctrl.pi_obs
        return None if self._O is None else v[0].copy() if self._one else v.copy()

    @property
    def pi_state(self):
        v = self._ctrl.pi_state
        return None if self._O is None else v[0].copy() if self._one else v.copy()

    @property
    def _pi_d(self):
        if self._O is None or not self._O[0, self._lay["has_pi_d"]]:
            return None
        return self._get("pi_d", self._lay["_k"])


for _name, _width in (("disturbance", "k"), ("_d_prev", "k")):
    setattr(PlusInternals, _name, _view(_name.lstrip("_"), _width))


class DAIFPlusController(DAIFController):
    """D-AIF with the input disturbance as a hidden cause (see the module docstring); its step is
    the compiled :func:`daif_mav.core.plus_kernel.plus_step`."""

    name = "daif+"
    d = RecordState("disturbance", "k", zero=True)

    def __init__(self, model: AxisModel, config: ControllerConfig | None = None, keep_s: float = 0.1,
                 batch: int = 1):
        if config is None:
            config = DAIFPlusConfig()
        elif not isinstance(config, DAIFPlusConfig):
            config = DAIFPlusConfig(**{f: getattr(config, f) for f in config.__dataclass_fields__})
        if config.infer_delay and model.measure != "pv":
            raise ValueError("infer_delay needs velocity measurements (measure='pv')")
        super().__init__(model, config, keep_s, batch)

    def _new_internals(self) -> Internals:
        it = PlusInternals()
        it._ctrl = self
        return it

    def _setup(self) -> None:
        cfg, model = self.config, self.model
        # |d| per axis: as configured, else no more than the command limit can cancel
        self.max_disturbance = (cfg.max_disturbance if cfg.max_disturbance is not None
                                else None if cfg.max_command is None else cfg.max_command * abs(model.b))
        super()._setup()
        n, k, p = model.n, model.n_axes, model.p
        F = max(int(cfg.disturbance_flips), 1)
        self._glay = dict(zip(STATE_NAMES, state_layout(n, k, p, F)))
        self._G = np.zeros((self.B, self._glay["width"]))
        self.law.integral = self._view("integral", k)
        self._lay["width"] = self._lay["width_plus"]
        self._O_shape = (self.B, self._lay["width"])
        self._kernel, self._blank, self._S = plus_step, np.zeros, self._G

    def _parameters(self, rate: np.ndarray) -> np.ndarray:
        P = super()._parameters(rate)
        cfg = self.config
        values = {kn.KAPPA_D: cfg.kappa_d, kn.RW: cfg.disturbance_rw, kn.ADAPT_D: cfg.adapt_disturbance,
                  kn.RULE: cfg.disturbance_adapt_rule == "explained", kn.D_TIME: cfg.disturbance_adapt_time_s,
                  kn.POWER: cfg.disturbance_adapt_power, kn.MAX_F: cfg.disturbance_rw_max_factor,
                  kn.BIAS_T: cfg.disturbance_bias_time_s, kn.BIAS_Z: cfg.disturbance_bias_z,
                  kn.MODEL_ERR: cfg.disturbance_model_error, kn.CALM_T: cfg.disturbance_calm_time_s,
                  kn.RW_CAP: math.nan if cfg.disturbance_rw_cap is None else cfg.disturbance_rw_cap,
                  kn.FLIPS: cfg.disturbance_flips, kn.FLIP_WIN: cfg.disturbance_flip_window_s,
                  kn.D_FF: cfg.disturbance_feedforward,
                  kn.MAX_D: math.inf if self.max_disturbance is None else self.max_disturbance,
                  kn.ADAPT_P: cfg.adapt_precision, kn.ADAPT_T: cfg.adapt_time_s, kn.P_BOUND: cfg.precision_bound,
                  kn.GIVEN: cfg.infer_delay}
        for i, v in values.items():
            P[i] = float(v)
        return P

    def _view(self, name: str, width: int | None = None) -> np.ndarray:
        """A view of the per-row state G: (B, width) columns, (B,) for a single one."""
        a = self._glay[name]
        return self._G[:, a] if width is None else self._G[:, a:a + width]

    @property
    def pi_state(self) -> np.ndarray:
        return self._view("pi_state", self.model.n)

    @property
    def pi_obs(self) -> np.ndarray:
        return self._view("pi_obs", self.model.p)

    @property
    def rw_axes(self) -> np.ndarray:
        return self._view("rw_axes", self.model.n_axes)

    @property
    def rw_factor(self) -> np.ndarray:
        return self._view("rw_factor")

    def _flow_matrix(self, dt: float, row: int = 0) -> np.ndarray | None:
        """e^{-K H dt} of the joint flow at the precisions in use (row ``row``), or None when the
        step lands on the joint optimum (:func:`daif_mav.core.plus_kernel.flow_matrix`)."""
        E, needed = flow_matrix(self._P, self._G, row, self._pi_d(dt, row), float(dt), self.model.p)
        return E if needed else None

    def _hessian(self, dt: float, row: int = 0) -> np.ndarray:
        """H of F(x, d) for a step dt at the precisions in use (row ``row``)."""
        return hessian(self._P, self._G, row, self._pi_d(dt, row), float(dt), self.model.p)

    def _pi_d(self, dt: float, row: int) -> np.ndarray:
        return 1.0 / (self.config.disturbance_rw * self.rw_axes[row] * dt)

    def reset(self) -> None:
        super().reset()
        k = self.model.n_axes
        G, view = self._G, self._view
        G[:] = 0.0
        view("ratio")[:] = 1.0
        view("rw_axes", k)[:] = 1.0
        view("rw_factor")[:] = 1.0
        self.pi_state[:], self.pi_obs[:] = self.prec.state, self.prec.obs
        view("var_state", self.model.n)[:] = 1.0 / self.pi_state
        view("var_obs", self.model.p)[:] = 1.0 / self.pi_obs
        if self.model.measure == "pv":
            view("nominal_nu")[:] = (4.0 / 3.0) * np.mean(1.0 / self.pi_obs[:, k:], axis=1)
            view("var", k)[:] = (4.0 / 3.0) / self.pi_obs[:, k:]
        view("cap_scale", k)[:] = 1.0
        self._gate = (_ExplainedGate(self) if self.config.disturbance_adapt_rule == "explained"
                      else _VarianceGate(self))
        self._delays = _InferredDelay(self) if self.config.infer_delay else None

    def _pre_step(self, t_s, y, t_act, first):
        return t_act if self._delays is None else self._delays.before(t_s, y, t_act, first)

    def _post_step(self, O) -> None:
        if self._delays is not None:
            self._delays.after(O)


class _VarianceGate:
    """The "variance" rule: the velocity innovation y_v - (mu0_v + g1 d) has variance ~ 4/3 of
    the sensory one at rest (a 50/50 belief); while it runs higher the disturbance is moving, so
    its random-walk variance is inflated by ratio**power (bounded), one factor per row: fast
    inference when d jumps, a smooth estimate (little command noise) when it does not. The
    arithmetic is the kernel's (:func:`daif_mav.core.plus_kernel.variance_gate`)."""

    def __init__(self, ctrl: "DAIFPlusController"):
        self.ctrl = ctrl
        self.ratio = ctrl._view("ratio")    # EWMA of innovation variance / its nominal value

    def factors(self, y, mu0, d_prev, dt) -> np.ndarray:
        ctrl = self.ctrl
        B = ctrl.B
        f = lambda a: np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), (B,) + np.shape(a)[-1:]))
        bel = ctrl.belief if ctrl.belief is not None else mu0
        t_prev = ctrl.t_prev if ctrl.t_prev is not None else 0.0
        return gate_rows(ctrl._P, ctrl._G, f(y), f(mu0), f(bel), f(d_prev),
                         np.ascontiguousarray(np.broadcast_to(np.asarray(dt, dtype=float), (B,))),
                         np.ascontiguousarray(np.broadcast_to(np.asarray(t_prev, dtype=float), (B,))))


class _ExplainedGate(_VarianceGate):
    """The "explained" rule, for a model that is not the aircraft: the hidden cause may move
    fast only while the innovations say something the model cannot explain.

    Per axis, the velocity innovation nu = y_v - (mu0_v + g1 d) is averaged over
    ``disturbance_bias_time_s``. Sensor noise and model error both make it nonzero; a gust makes
    it large, one-signed and unrelated to what the model itself predicted. So its mean is scored
    against what those two can explain: z = |mean nu| / sqrt(sd_noise^2 + (e |dv|)^2), with
    sd_noise from the calm innovation variance (learned while z is small) and dv the model's own
    velocity change over the step (mean |mu0_v - x_v|, e = ``disturbance_model_error``): a
    command in flight whose response the model gets wrong explains its innovation away, an
    onset while the commands are steady does not. Above ``disturbance_bias_z`` the random walk
    is inflated by (z / z0) ** power, at most ``disturbance_rw_max_factor`` and at most
    ``disturbance_rw_cap / (horizon + lag)^4`` in absolute terms (a longer loop must infer more
    slowly to stay stable under model error). ``disturbance_flips`` sign flips of a significant
    d (beyond 3 sd of its calm wander) within ``disturbance_flip_window_s`` are an oscillation the
    model error drives: the axis' cap is quartered each time, down to the base random walk
    (plain daif behaviour). The arithmetic is the kernel's
    (:func:`daif_mav.core.plus_kernel.explained_gate`).
    """

    def __init__(self, ctrl: "DAIFPlusController"):
        super().__init__(ctrl)
        k = ctrl.model.n_axes
        for name in ("mean", "var", "dv", "d_var", "cap_scale", "sign"):
            setattr(self, name, ctrl._view(name, k))

    @property
    def horizon_s(self) -> np.ndarray:
        """The horizon the cap is taken at, per row (each step writes it)."""
        return self.ctrl._view("horizon")

    @horizon_s.setter
    def horizon_s(self, value) -> None:
        self.ctrl._view("horizon")[:] = np.ravel(value)

    @property
    def flips(self) -> list[list[float]]:
        """Per row and axis (flat, row-major), the recent flip times."""
        ctrl, k = self.ctrl, self.ctrl.model.n_axes
        F = max(int(ctrl.config.disturbance_flips), 1)
        counts, times = ctrl._view("flip_count", k), ctrl._view("flip_times", k * F)
        return [times[r, a * F:a * F + int(counts[r, a])].tolist() for r in range(ctrl.B) for a in range(k)]

    def _watch_flips(self, d: np.ndarray, t) -> None:
        """Quarter an axis' cap when its significant d flips sign too often (an oscillation)."""
        ctrl = self.ctrl
        flips_rows(ctrl._P, ctrl._G, np.ascontiguousarray(d, dtype=float),
                   np.ascontiguousarray(np.broadcast_to(np.asarray(t, dtype=float), (ctrl.B,))))


class _InferredDelay:
    """The shadows under the delay the :class:`DelayBank` infers (the caller's is the prior),
    written into the kernel's given columns before each step."""

    def __init__(self, ctrl: "DAIFPlusController"):
        self.ctrl, self.bank, self._u0 = ctrl, None, None

    def before(self, t_s, y, t_act, first):
        """Write z_s, z_prev, z_act and the horizon; the instant the command acts."""
        ctrl = self.ctrl
        n = ctrl.model.n
        view = ctrl._view
        h = t_act - t_s
        if first:
            for name in ("z_s", "z_prev", "z_act"):
                view(name, n)[:] = 0.0
        else:
            if self.bank is None:  # sized from the first step
                dt = t_s - ctrl.t_prev
                h0 = ctrl._O[:, ctrl._lay["horizon"]]
                self.bank = DelayBank(ctrl.model, ctrl.prec.obs[ctrl.model.n_axes:], float(np.ravel(dt)[0]),
                                      h0.copy(), ctrl.config)
                self.bank.U[0] = self._u0
            it = ctrl._lay
            y_prev = ctrl._O[:, it["y"]:it["y"] + ctrl.model.p]
            bank = self.bank
            bank.advance(t_s - ctrl.t_prev, y, y_prev, ctrl.d)
            view("z_s", n)[:], view("z_prev", n)[:], view("z_act", n)[:] = bank.z_s, bank.z_prev, bank.z_act
            h = bank.horizon_s
            h = float(h[0]) if ctrl._single else h
        view("h")[:] = h
        return t_s + h

    def after(self, O) -> None:
        ctrl = self.ctrl
        u = O[:, ctrl._lay["command"]:ctrl._lay["command"] + ctrl.model.m]
        if self.bank is None:
            self._u0 = u.copy()
        else:
            self.bank.push(u)


