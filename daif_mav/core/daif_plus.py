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

from .controllers import ControllerConfig, DAIFController, Internals, Target, _col
from .free_energy import FreeEnergyTerms, control_flow_step, gaussian_term, log_det_term
from .models import AxisModel, all_true, any_true, expm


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


def _times_G(gains: tuple, d: np.ndarray) -> np.ndarray:
    """G(h) d = [g2 d, g1 d] per row (``gains`` = ``accel_gains(model, h)``): the state
    response to the accelerations d over h."""
    g2, g1 = gains
    return np.concatenate((g2 * d, g1 * d), axis=-1)


def _per_axis(g2, g1, k: int) -> np.ndarray:
    """[g2 (k times), g1 (k times)]: (B, 2k) from (B, 1) columns, one (2k,) row from floats."""
    if isinstance(g2, np.ndarray):
        return np.concatenate((g2, g1), axis=1).repeat(k, axis=1)
    return np.repeat([g2, g1], k)


def _matvec(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M v per row: M (N, N) shared by the rows or (B, N, N) one per row; v (B, N). Elementwise
    with a per-row sum (no BLAS kernel chosen by the batch size): a row's bits do not depend on
    its batch."""
    return np.sum(M * v[:, None, :], axis=-1)


def _exp(x):
    return np.exp(x) if isinstance(x, np.ndarray) else math.exp(x)


class PlusInternals(Internals):
    """Internals plus the inferred disturbance (m/s^2 per axis) and the precisions in use."""

    __slots__ = ("disturbance", "pi_obs", "pi_state", "horizon_s", "rw_factor", "_d_prev", "_pi_d")

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name in Internals.__slots__ if not name.startswith("_")}
        for name in PlusInternals.__slots__:
            if not name.startswith("_"):
                out[name] = getattr(self, name)
        fe = self.free_energy
        out["free_energy"] = None if fe is None else fe.total
        return out


class DAIFPlusController(DAIFController):
    """D-AIF with the input disturbance as a hidden cause (see the module docstring)."""

    name = "daif+"

    def __init__(self, model: AxisModel, config: ControllerConfig | None = None, keep_s: float = 0.1,
                 batch: int = 1):
        if config is None:
            config = DAIFPlusConfig()
        elif not isinstance(config, DAIFPlusConfig):
            config = DAIFPlusConfig(**{f: getattr(config, f) for f in config.__dataclass_fields__})
        super().__init__(model, config, keep_s, batch)
        if self.config.infer_delay and model.measure != "pv":
            raise ValueError("infer_delay needs velocity measurements (measure='pv')")

    def _new_internals(self) -> Internals:
        return PlusInternals()

    def _setup(self) -> None:
        super()._setup()
        cfg, model = self.config, self.model
        # |d| per axis: as configured, else no more than the command limit can cancel
        self.max_disturbance = (cfg.max_disturbance if cfg.max_disturbance is not None
                                else None if cfg.max_command is None else cfg.max_command * abs(model.b))
        self._K = np.concatenate([np.full(model.n, cfg.kappa_x), np.full(model.n_axes, cfg.kappa_d)])

    def reset(self) -> None:
        super().reset()
        B, k = self.B, self.model.n_axes
        self.d = np.zeros((B, k))
        self.rw_axes = np.ones((B, k))  # the hidden cause's random-walk inflation, per axis
        self.rw_factor = np.ones(B)     # its largest axis (what internals report)
        self.pi_state = np.tile(self.prec.state, (B, 1))
        self.pi_obs = np.tile(self.prec.obs, (B, 1))
        self._var_state = 1.0 / self.pi_state
        self._var_obs = 1.0 / self.pi_obs
        self._set_nominal_nu()
        self._gate = (_ExplainedGate(self) if self.config.disturbance_adapt_rule == "explained"
                      else _VarianceGate(self))
        self._delays = _InferredDelay(self) if self.config.infer_delay else _CallerDelay(self)
        self._gains_memo = ((None, None), (None, None))
        self._log_dets = ()

    def _accel_gains(self, h) -> tuple:
        """``accel_gains(model, h)``, computed once per step and horizon: a step asks for the
        gains of its dt three times. Remembered by identity for the last two arrays (or floats)
        asked for; the arrays are the step's own (dt, the horizon), never changed in place."""
        for key, gains in self._gains_memo:
            if key is h:
                return gains
        gains = accel_gains(self.model, h)
        self._gains_memo = ((h, gains), self._gains_memo[0])
        return gains

    # -- the joint quadratic F(x, d) = 1/2 z^T H z - r^T z ------------------------------------
    def _G(self, h) -> np.ndarray:
        """G(h) (n, k) for a float h, one per row (B, n, k) for per-row steps h (B,)."""
        k = self.model.n_axes
        g2, g1 = accel_gains(self.model, h)
        if isinstance(h, np.ndarray):
            return np.concatenate((g2[:, :, None] * np.eye(k), g1[:, :, None] * np.eye(k)), axis=1)
        return np.vstack([g2 * np.eye(k), g1 * np.eye(k)])

    def _hessian(self, dt, pi_state: np.ndarray, pi_obs: np.ndarray, rw_factor=1.0):
        """(G, H, H^-1, e^{-K H dt} or None, Pi_d) for a step dt and the given precisions: one H
        for precisions (n,), (p,) and a float factor, one per row for (B, n), (B, p), (B,) or
        per axis (B, k); ``dt`` a float, or (B,) per-row steps with per-row precisions."""
        n, k, C = self.model.n, self.model.n_axes, self.model.C
        cfg = self.config
        G = self._G(dt)
        g2, g1 = accel_gains(self.model, dt)
        pi_d = 1.0 / (cfg.disturbance_rw * rw_factor * _col(dt))
        rows = pi_state.shape[:-1]
        H = np.zeros(rows + (n + k, n + k))
        H[..., :n, :n] = pi_state[..., :, None] * np.eye(n) + (C.T * pi_obs[..., None, :]) @ C  # C is 0/1
        H[..., :n, n:] = -(pi_state[..., :, None] * G)
        H[..., n:, :n] = np.swapaxes(H[..., :n, n:], -1, -2)
        # G^T Pi_mu G + Pi_d, diagonal: g2^2 pi_p + g1^2 pi_v + pi_d per axis
        pi_d = np.asarray(pi_d)
        h_dd = g2 * g2 * pi_state[..., :k] + g1 * g1 * pi_state[..., k:] + (pi_d if pi_d.ndim == 2 else pi_d[..., None])
        H[..., n:, n:] = h_dd[..., :, None] * np.eye(k)
        H_inv = np.linalg.inv(H)
        K = self._K
        E = None
        if not cfg.closed_form:
            # eigenvalues of K H = those of K^1/2 H K^1/2; all above 36 / dt: e^{-K H dt} < 1e-15,
            # the flow lands on z* within the step (decided per row: a row's bits do not depend
            # on its batch)
            sk = np.sqrt(K)
            slow = np.linalg.eigvalsh(sk[:, None] * H * sk[None, :]).min(axis=-1) * dt < 36.0
            if np.any(slow):
                E = expm(-(K[:, None] * H) * (dt[:, None, None] if isinstance(dt, np.ndarray) else dt))
                slow = slow & (np.abs(E).max(axis=(-2, -1)) >= 1e-15)
                if not np.any(slow):
                    E = None
                elif E.ndim == 3:
                    E[~slow] = 0.0
        return G, H, H_inv, E, pi_d

    def _joint_optimum(self, mu0: np.ndarray, y: np.ndarray, d_prev: np.ndarray, dt, pi_d):
        """z* = H^-1 r, the joint (x, d) optimum (eq. 16 with the hidden cause), per row.

        H decouples by axis into 3x3 blocks over (p_a, v_a, d_a): the precisions are diagonal,
        C holds positions (and velocities), and G = [g2 I; g1 I]. Each block is solved by its
        Schur complement on d, elementwise: no matrix inverse, the same for one flight or a
        batch."""
        k, ps, po = self.model.n_axes, self.pi_state, self.pi_obs
        # the p and v entries side by side, (B, 2k): the same elementwise operations as per half
        G = _per_axis(*self._accel_gains(dt), k)          # [g2 .. g2, g1 .. g1]
        if self.model.measure == "pv":
            S, R = ps + po, ps * mu0 + po * y             # the (p, p), (v, v) entries; r0, r1
        else:                                             # positions only: no sensory term on v
            po_p = po[:, :k]
            S = np.concatenate((ps[:, :k] + po_p, ps[:, k:] + 0.0), axis=1)
            R = np.concatenate((ps[:, :k] * mu0[:, :k] + po_p * y, ps[:, k:] * mu0[:, k:] + 0.0), axis=1)
        c = -ps * G                                       # the (p, d) and (v, d) entries c1, c2
        cm, gg = c * mu0, G * G * ps
        r2 = (cm[:, :k] + cm[:, k:]) + pi_d * d_prev
        D = gg[:, :k] + gg[:, k:] + pi_d                  # the (d, d) entry
        q, qq = c * R / S, c * c / S
        d = (r2 - q[:, :k] - q[:, k:]) / (D - qq[:, :k] - qq[:, k:])   # Schur complement on d
        x = (R - c * np.concatenate((d, d), axis=1)) / S
        # Gershgorin's bound on the smallest eigenvalue of K^1/2 H K^1/2, per row: above 36 / dt
        # the flow's e^{-K H dt} is below 1e-15 and lands on z* within the step
        kx, kd = self.config.kappa_x, self.config.kappa_d
        s = math.sqrt(kx * kd)
        a = np.abs(c)
        row_min = np.minimum.reduce   # ndarray.min's reduction, without its wrapper
        low = np.minimum(row_min(kx * S - s * a, axis=1), row_min(kd * D - s * (a[:, :k] + a[:, k:]), axis=1))
        return x, d, low * dt < 36.0

    def _adapt(self, eps_state: np.ndarray, eps_obs: np.ndarray, dt: float) -> None:
        """EWMA variances of the prediction errors -> bounded precisions."""
        cfg = self.config
        w = 1.0 - _exp(-dt / cfg.adapt_time_s)
        w = w[:, None] if isinstance(w, np.ndarray) else w
        self._var_state += w * (eps_state * eps_state - self._var_state)
        self._var_obs += w * (eps_obs * eps_obs - self._var_obs)
        b = cfg.precision_bound
        self.pi_state = np.clip(1.0 / np.maximum(self._var_state, 1e-300),
                                self.prec.state / b, self.prec.state * b)
        self.pi_obs = np.clip(1.0 / np.maximum(self._var_obs, 1e-300),
                              self.prec.obs / b, self.prec.obs * b)
        self._set_nominal_nu()

    def _set_nominal_nu(self) -> None:
        """The velocity innovation's variance at rest, 4/3 of the sensory one (B,): it changes
        only with ``pi_obs``, so it is kept rather than recomputed every step."""
        k = self.model.n_axes
        self._nominal_nu = ((4.0 / 3.0) * np.mean(1.0 / self.pi_obs[:, k:], axis=1)
                            if self.model.measure == "pv" else None)

    def _belief(self, mu0: np.ndarray, y: np.ndarray, d_prev: np.ndarray, dt):
        """(x, d, the state prior mu0 + G d, Pi_d): the joint belief over state and hidden cause
        after a step dt from the one-step prediction mu0 (eq. 15-16 with the hidden cause)."""
        cfg, model = self.config, self.model
        if not (dt > 0.0 if not isinstance(dt, np.ndarray) else all_true(dt > 0.0)):
            return self.belief, d_prev, mu0, None
        if cfg.adapt_disturbance and model.measure == "pv":
            self.rw_axes = self._gate.factors(y, mu0, d_prev, dt)
            self.rw_factor = self.rw_axes.max(axis=1)
        pi_d = 1.0 / (cfg.disturbance_rw * self.rw_axes * _col(dt))      # (B, k)
        x, d, slow = self._joint_optimum(mu0, y, d_prev, dt, pi_d)
        if not cfg.closed_form and any_true(slow):                          # exact flow step
            # one step for the batch, or each row's own (rows on their own clocks)
            same = not isinstance(dt, np.ndarray) or all_true(dt == dt[0])
            E = self._hessian(float(np.ravel(dt)[0]) if same else dt, self.pi_state, self.pi_obs, self.rw_axes)[3]
            if E is not None:
                z_star = np.concatenate([x, d], axis=1)
                z = z_star + _matvec(E, np.concatenate([self.belief, d_prev], axis=1) - z_star)
                x, d = z[:, :model.n], z[:, model.n:]
        if self.max_disturbance is not None:
            d = np.clip(d, -self.max_disturbance, self.max_disturbance)
        mu_hat = mu0 + _times_G(self._accel_gains(dt), d)
        if cfg.adapt_precision:
            self._adapt(x - mu_hat, y - x @ model.C.T, dt)
        return x, d, mu_hat, pi_d

    def _step(self, t_s, y, t_act, target: Target) -> np.ndarray:
        model, cfg, delays = self.model, self.config, self._delays
        d_prev = self.d
        h = t_act - t_s
        self._gate.horizon_s = _col(h)
        pi_d = None
        if self.t_prev is None:
            z_s = delays.first(t_s, h)
            x, dt = y @ self._C_pinv_T, 0.0
            mu_hat, d = x, d_prev
        else:
            dt = t_s - self.t_prev
            z_s, z_prev, h = delays.sample(t_s, y, self._y_prev, dt, d_prev, h)
            mu0 = model.shift(self.belief, z_prev, z_s, dt)                # eq. 10, one step
            x, d, mu_hat, pi_d = self._belief(mu0, y, d_prev, dt)
        t_act, z_act = delays.act(t_s, t_act, h)
        x_pred = model.shift(x, z_s, z_act, h) + _times_G(self._accel_gains(h), d)  # eq. 10 + hidden cause
        x_tgt = target(t_act)
        psi = x_pred - x_tgt        # psi(t + tau): the error predicted at t_act
        offset = -d / model.b if cfg.disturbance_feedforward else None      # inside the clamp
        a_bar = self.law(self._error(psi, h), x_tgt, dt, offset)            # eq. 13-14
        u = a_bar if self.u is None else control_flow_step(self.u, a_bar, self.control_rate, dt)  # eq. 15
        delays.push(t_s, t_act, u, z_act)
        self.belief, self.u, self.t_prev, self._z_prev, self.d = x, u, t_s, z_s, d
        self._y_prev = y
        self._record(t_s, y, t_act, x, mu_hat, x_pred, x_tgt, psi, u, self._free_energy)
        it, one = self.internals, self._single
        it.a_bar, it.disturbance = (a_bar[0], d[0]) if one else (a_bar, d)
        it.pi_obs, it.pi_state = (self.pi_obs[0], self.pi_state[0]) if one else (self.pi_obs, self.pi_state)
        it.horizon_s = float(np.ravel(h)[0]) if one else h
        it.rw_factor = float(self.rw_factor[0]) if one else self.rw_factor
        it._d_prev = d_prev[0] if one else d_prev
        it._pi_d = None if pi_d is None else (pi_d[0] if one else pi_d)
        return u

    def _free_energy(self, it: PlusInternals) -> FreeEnergyTerms:
        state = gaussian_term(it.belief - it.prior, it.pi_state, self._log_det(it.pi_state))
        if it._pi_d is not None:
            d = it.disturbance
            state = state + gaussian_term(d - it._d_prev, np.broadcast_to(it._pi_d, d.shape))
        eps_o, eps_a = it.y - it.belief @ self.model.C.T, it.command - it.a_bar
        return FreeEnergyTerms(state, gaussian_term(eps_o, it.pi_obs, self._log_det(it.pi_obs)),
                               gaussian_term(eps_a, self.prec.control, self.prec.log_det("control", eps_a.shape)))

    def _log_det(self, precision: np.ndarray):
        """``log_det_term`` of the controller's own pi_state or pi_obs, remembered by identity for
        the last two asked for (they are replaced, never changed in place, when they adapt)."""
        for held, value in self._log_dets:
            if held is precision:
                return value
        value = log_det_term(precision, precision.shape)
        self._log_dets = (self._log_dets + ((precision, value),))[-2:]
        return value


class _VarianceGate:
    """The "variance" rule: the velocity innovation y_v - (mu0_v + g1 d) has variance ~ 4/3 of
    the sensory one at rest (a 50/50 belief); while it runs higher the disturbance is moving, so
    its random-walk variance is inflated by ratio**power (bounded), one factor per row: fast
    inference when d jumps, a smooth estimate (little command noise) when it does not."""

    def __init__(self, ctrl: "DAIFPlusController"):
        self.ctrl = ctrl
        self.ratio = np.ones(ctrl.B)    # EWMA of innovation variance / its nominal value

    def factors(self, y, mu0, d_prev, dt) -> np.ndarray:
        ctrl = self.ctrl
        cfg, k = ctrl.config, ctrl.model.n_axes
        _, g1 = ctrl._accel_gains(dt)
        nu = y[:, k:] - mu0[:, k:] - g1 * d_prev
        w = 1.0 - _exp(-dt / cfg.disturbance_adapt_time_s)
        energy = np.add.reduce(nu * nu, axis=1)   # np.sum's reduction, without its wrapper
        self.ratio = self.ratio + w * (energy / (k * ctrl._nominal_nu) - self.ratio)
        f = np.minimum(np.maximum(self.ratio, 1.0) ** cfg.disturbance_adapt_power,
                       cfg.disturbance_rw_max_factor)
        return np.repeat(f[:, None], k, axis=1)


class _ExplainedGate:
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
    d (beyond 3 sd of its calm wander) within ``disturbance_flip_window_s`` are an oscillation the model error drives: the axis'
    cap is quartered each time, down to the base random walk (plain daif behaviour).
    """

    def __init__(self, ctrl: "DAIFPlusController"):
        B, k = ctrl.B, ctrl.model.n_axes
        self.ctrl = ctrl
        self.mean = np.zeros((B, k))
        self.var = (4.0 / 3.0) / ctrl.pi_obs[:, k:]        # the calm innovation variance (learned)
        self.dv = np.zeros((B, k))
        self.d_var = np.zeros((B, k))                     # d's calm wander (learned)
        self.cap_scale = np.ones((B, k))
        self.sign = np.zeros((B, k))
        self.flips: list[list[float]] = [[] for _ in range(B * k)]
        self.horizon_s = np.zeros((B, 1))

    def factors(self, y, mu0, d_prev, dt) -> np.ndarray:
        ctrl = self.ctrl
        cfg, k = ctrl.config, ctrl.model.n_axes
        _, g1 = ctrl._accel_gains(dt)
        nu = y[:, k:] - mu0[:, k:] - g1 * d_prev
        dt_col = _col(dt)
        wb = 1.0 - _exp(-dt_col / cfg.disturbance_bias_time_s)
        self.mean = self.mean + wb * (nu - self.mean)
        self.dv = self.dv + wb * (np.abs(mu0[:, k:] - ctrl.belief[:, k:]) - self.dv)
        explained = cfg.disturbance_model_error * self.dv
        z = np.abs(self.mean) / np.sqrt(self.var * wb / (2.0 - wb) + explained * explained)
        calm = z < cfg.disturbance_bias_z
        wv = 1.0 - _exp(-dt_col / cfg.disturbance_calm_time_s)
        self.var = np.where(calm, self.var + wv * (nu * nu - self.var), self.var)
        f = np.minimum(np.maximum(z / cfg.disturbance_bias_z, 1.0) ** cfg.disturbance_adapt_power,
                       cfg.disturbance_rw_max_factor)
        if cfg.disturbance_rw_cap is not None:
            loop_s = np.maximum(self.horizon_s + ctrl.model.lag_s, 1e-3)
            cap = cfg.disturbance_rw_cap / loop_s ** 4 / cfg.disturbance_rw * self.cap_scale
            f = np.minimum(f, np.maximum(cap, 1.0))
        self.d_var = np.where(calm, self.d_var + wv * (d_prev * d_prev - self.d_var), self.d_var)
        self._watch_flips(d_prev, ctrl.t_prev)
        return f

    def _watch_flips(self, d: np.ndarray, t: float) -> None:
        """Quarter an axis' cap when its significant d flips sign too often (an oscillation)."""
        cfg = self.ctrl.config
        significant = d * d > 9.0 * self.d_var + 1e-6      # beyond 3 sd of its calm wander
        s = np.where(significant, np.sign(d), 0.0)
        flipped = (s != 0.0) & (self.sign != 0.0) & (s != self.sign)
        self.sign = np.where(s != 0.0, s, self.sign)
        k, t = d.shape[1], np.broadcast_to(np.asarray(t, dtype=float), (d.shape[0],))
        for r, a in zip(*np.nonzero(flipped)):
            times = self.flips[r * k + a]
            times.append(float(t[r]))
            while times[0] < t[r] - cfg.disturbance_flip_window_s:
                times.pop(0)
            if len(times) >= cfg.disturbance_flips:
                self.cap_scale[r, a] *= 0.25
                times.clear()



class _CallerDelay:
    """The shadows of eq. 10 over the caller's horizon, from the controller's predictor."""

    def __init__(self, ctrl: "DAIFPlusController"):
        self.ctrl, self.pred = ctrl, ctrl.predictor

    def first(self, t_s, h) -> np.ndarray:
        if self.pred.start > np.min(t_s):
            self.pred.reset(t_s)
        return self.pred._shadow(t_s)

    def sample(self, t_s, y, y_prev, dt, d_prev, h):
        """(z(t_s), z(t_prev), the horizon)."""
        return self.pred._shadow(t_s), self.ctrl._z_prev, h

    def act(self, t_s, t_act, h):
        return t_act, self.pred._shadow(t_act)

    def push(self, t_s, t_act, u, z_act) -> None:
        self.pred._push(t_act, u, z_act)
        self.pred.forget_before(t_s)


class _InferredDelay:
    """The shadows under the delay the :class:`DelayBank` infers (the caller's is the prior)."""

    def __init__(self, ctrl: "DAIFPlusController"):
        self.ctrl, self.bank, self._h0, self._u0 = ctrl, None, None, None

    def first(self, t_s, h) -> np.ndarray:
        self._h0 = h
        return np.zeros((self.ctrl.B, self.ctrl.model.n))

    def sample(self, t_s, y, y_prev, dt, d_prev, h):
        ctrl = self.ctrl
        if self.bank is None:  # sized from the first step
            self.bank = DelayBank(ctrl.model, ctrl.prec.obs[ctrl.model.n_axes:], float(np.ravel(dt)[0]),
                                  np.broadcast_to(np.asarray(self._h0, dtype=float), (ctrl.B,)), ctrl.config)
            self.bank.U[0] = self._u0
        self.bank.advance(dt, y, y_prev, d_prev)
        h = self.bank.horizon_s
        return self.bank.z_s, self.bank.z_prev, float(h[0]) if ctrl._single else h

    def act(self, t_s, t_act, h):
        z_act = self.bank.z_act if self.bank is not None else np.zeros((self.ctrl.B, self.ctrl.model.n))
        return t_s + h, z_act

    def push(self, t_s, t_act, u, z_act) -> None:
        if self.bank is None:
            self._u0 = u.copy()
        else:
            self.bank.push(u)


class DelayBank:
    """Inference of the command delay by free-energy model selection over whole-step lags, for
    each row of a batch.

    Hypothesis m says the command issued m steps ago acts now. Each hypothesis' one-step
    velocity prediction from the last measurement, e^{-lam dt} y_v + g1 (b u_{i-1-m} + d), is
    scored by its precision-weighted squared sensory error (its free energy up to constants),
    averaged with memory ``delay_score_time_s``; the lowest score is the delay (after
    ``delay_warmup_s``). The command noise the loop always carries is the excitation that tells
    the lags apart. The base is the measurement, not the belief, and m >= 1: a command computed
    from the noise the base carries would otherwise "explain" it (the closed-loop bias that made
    lag 0 win one step in eight with a belief base). The shadow
    model of eq. 10 is kept as the sequence z_j at the commands' activations (it does not depend
    on the delay), so changing the hypothesis needs no rebuild. Needs a uniform step.
    """

    def __init__(self, model: AxisModel, pi_obs_v: np.ndarray, dt: float, h0, cfg: DAIFPlusConfig):
        self.model, self.dt = model, float(dt)
        self.k, self.n = model.n_axes, model.n
        h0 = np.atleast_1d(np.asarray(h0, dtype=float))
        self.B = B = len(h0)
        lag_max = (np.full(B, cfg.delay_max_s) if cfg.delay_max_s is not None
                   else np.maximum(2.5 * h0, 0.05))
        M_r = np.maximum(2, np.ceil(lag_max / dt).astype(np.int64) + 1)   # hypotheses per row
        self.M = M = int(M_r.max())
        self.L = M + 2
        self.U = np.zeros((self.L, B, self.k))
        self.Z = np.zeros((self.L, B, self.n))
        self.S = np.zeros((M, B))
        self.lags = np.arange(M)
        self.pen = np.where((self.lags[:, None] >= 1) & (self.lags[:, None] < M_r[None, :]), 0.0, np.inf)
        self.i = 0
        self.lag = np.minimum(np.maximum(np.round(h0 / dt), 1), M_r - 1).astype(np.int64)
        self.every = max(1, int(cfg.delay_score_every))
        self.lam = math.exp(-self.every * dt / cfg.delay_score_time_s)
        self.keep = 1.0 - cfg.delay_switch_margin
        self.warmup_steps = int(math.ceil(cfg.delay_warmup_s / dt))
        self.pi_v = pi_obs_v
        self.e, self.g1, _ = model.gains(self.dt)
        self._rows = np.arange(B)
        self.z_s = self.z_prev = self.z_act = np.zeros((B, self.n))

    @property
    def horizon_s(self) -> np.ndarray:
        return self.lag * self.dt

    def _z(self, j: np.ndarray) -> np.ndarray:
        return np.where((j >= 0)[:, None], self.Z[j % self.L, self._rows], 0.0)

    def advance(self, dt, y: np.ndarray, y_prev: np.ndarray, d: np.ndarray) -> None:
        if (np.abs(dt - self.dt) > 1e-6 + 1e-3 * self.dt).any():
            raise ValueError(f"infer_delay needs a uniform step: got {dt} s after {self.dt} s")
        i = self.i = self.i + 1
        L, k, b = self.L, self.k, self.model.b
        self.Z[i % L] = self.model.propagate(self.Z[(i - 1) % L], self.U[(i - 1) % L], self.dt)
        scored = i % self.every == 0
        if scored:
            lagged = self.U[(i - 1 - self.lags) % L]                  # (M, B, k)
            base = y[:, k:] - self.e * y_prev[:, k:] - self.g1 * d     # the m-independent part
            eps = base - (self.g1 * b) * lagged
            self.S = self.lam * self.S + (1.0 - self.lam) * np.sum(eps * eps * self.pi_v, axis=-1)
        if i >= self.warmup_steps and scored:
            best = np.argmin(self.S + self.pen, axis=0)
            S_best, S_lag = self.S[best, self._rows], self.S[self.lag, self._rows]
            self.lag = np.where(S_best < self.keep * S_lag, best, self.lag)  # hysteresis against brief flips
        self.z_s, self.z_prev, self.z_act = self._z(i - self.lag), self._z(i - 1 - self.lag), self.Z[i % L]

    def push(self, u: np.ndarray) -> None:
        self.U[self.i % self.L] = u
