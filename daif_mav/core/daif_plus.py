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
from scipy.linalg import expm

from .controllers import ControllerConfig, DAIFController, Internals, Target
from .free_energy import FreeEnergyTerms, control_flow_step, gaussian_term
from .models import AxisModel


@dataclass(frozen=True)
class DAIFPlusConfig(ControllerConfig):
    """ControllerConfig plus the hidden cause's parameters (units in the names)."""

    disturbance_rw: float = 1.0e3         # random-walk density of d, (m/s^2)^2 per s (at rest)
    adapt_disturbance: bool = True        # inflate it while the innovations say d is moving
    disturbance_adapt_time_s: float = 0.02  # memory of the innovation-variance ratio
    disturbance_adapt_power: float = 2.0  # inflation = ratio ** power ...
    disturbance_rw_max_factor: float = 100.0  # ... bounded by this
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


def accel_gains(model: AxisModel, h: float) -> tuple[float, float]:
    """(g2, g1): position and velocity response of the model to a unit acceleration over h."""
    _, g1, g2 = model._gains(h)
    return g2, g1


class PlusInternals(Internals):
    """Internals plus the inferred disturbance (m/s^2 per axis) and the precisions in use."""

    __slots__ = ("disturbance", "pi_obs", "pi_state", "horizon_s", "rw_factor")

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name in Internals.__slots__ if not name.startswith("_")}
        for name in PlusInternals.__slots__:
            out[name] = getattr(self, name)
        fe = self.free_energy
        out["free_energy"] = None if fe is None else fe.total
        return out


class DAIFPlusController(DAIFController):
    """D-AIF with the input disturbance as a hidden cause (see the module docstring)."""

    name = "daif+"

    def __init__(self, model: AxisModel, config: ControllerConfig | None = None, keep_s: float = 2.0):
        if config is None:
            config = DAIFPlusConfig()
        elif not isinstance(config, DAIFPlusConfig):
            config = DAIFPlusConfig(**{f: getattr(config, f) for f in config.__dataclass_fields__})
        super().__init__(model, config, keep_s)
        if self.config.infer_delay and model.measure != "pv":
            raise ValueError("infer_delay needs velocity measurements (measure='pv')")

    def _setup(self) -> None:
        super()._setup()
        cfg, model = self.config, self.model
        # |d| per axis: as configured, else no more than the command limit can cancel
        self.max_disturbance = (cfg.max_disturbance if cfg.max_disturbance is not None
                                else None if cfg.max_command is None else cfg.max_command * abs(model.b))
        it = PlusInternals()
        it._C = model.C
        self.internals = it
        self._cache_h: tuple[float, np.ndarray] | None = None

    def reset(self) -> None:
        super().reset()
        k = self.model.n_axes
        self.d = np.zeros(k)
        self.rw_ratio = 1.0      # EWMA of innovation variance / its nominal value
        self.rw_factor = 1.0
        self.pi_state = self.prec.state.copy()
        self.pi_obs = self.prec.obs.copy()
        self._var_state = 1.0 / self.pi_state
        self._var_obs = 1.0 / self.pi_obs
        self._cache_dt = None
        self.bank: DelayBank | None = None
        self._u0 = None

    # -- the joint quadratic F(x, d) = 1/2 z^T H z - r^T z ------------------------------------
    def _G(self, h: float) -> np.ndarray:
        k = self.model.n_axes
        g2, g1 = accel_gains(self.model, h)
        return np.vstack([g2 * np.eye(k), g1 * np.eye(k)])

    def _hessian(self, dt: float, pi_state: np.ndarray, pi_obs: np.ndarray, rw_factor: float = 1.0):
        """(G, H, H^-1, e^{-K H dt}, Pi_d) for a step dt and the given precisions."""
        n, k, C = self.model.n, self.model.n_axes, self.model.C
        cfg = self.config
        G = self._G(dt)
        pi_d = 1.0 / (cfg.disturbance_rw * rw_factor * dt)
        H = np.zeros((n + k, n + k))
        H[:n, :n] = np.diag(pi_state) + (C.T * pi_obs) @ C
        H[:n, n:] = -(pi_state[:, None] * G)
        H[n:, :n] = H[:n, n:].T
        H[n:, n:] = G.T @ (pi_state[:, None] * G) + pi_d * np.eye(k)
        H_inv = np.linalg.inv(H)
        K = np.concatenate([np.full(n, cfg.kappa_x), np.full(k, cfg.kappa_d)])
        E = None
        if not cfg.closed_form:
            # eigenvalues of K H = those of K^1/2 H K^1/2; all above 36 / dt: e^{-K H dt} < 1e-15
            sk = np.sqrt(K)
            if np.linalg.eigvalsh(sk[:, None] * H * sk[None, :]).min() * dt < 36.0:
                E = expm(-(K[:, None] * H) * dt)
                if np.max(np.abs(E)) < 1e-15:
                    E = None  # converged within the step: the flow lands on z*
        return G, H, H_inv, E, pi_d

    def _step_matrices(self, dt: float):
        if self.config.adapt_precision or self.rw_factor != 1.0:
            return self._hessian(dt, self.pi_state, self.pi_obs, self.rw_factor)
        # steps of "the same" dt differ in the last bits (t_s - t_prev): 1e-9 relative is equal
        if self._cache_dt is None or abs(dt - self._cache_dt) > 1e-9 * self._cache_dt:
            self._cache = self._hessian(dt, self.pi_state, self.pi_obs)
            self._cache_dt = dt
        return self._cache

    def _horizon_G(self, h: float) -> np.ndarray:
        if self._cache_h is None or abs(self._cache_h[0] - h) > 1e-12 * max(h, 1e-3):
            self._cache_h = (h, self._G(h))
        return self._cache_h[1]

    def _adapt_disturbance(self, y: np.ndarray, mu0: np.ndarray, d_prev: np.ndarray, dt: float) -> None:
        """Adaptive precision of the hidden cause: the velocity innovation y_v - (mu0_v + g1 d)
        has variance ~ 4/3 of the sensory one at rest (a 50/50 belief); while it runs higher the
        disturbance is moving, so its random-walk variance is inflated by ratio**power (bounded):
        fast inference when d jumps, a smooth estimate (little command noise) when it does not."""
        cfg, k = self.config, self.model.n_axes
        _, g1 = accel_gains(self.model, dt)
        nu = y[k:] - mu0[k:] - g1 * d_prev
        nominal = (4.0 / 3.0) * float(np.mean(1.0 / self.pi_obs[k:]))
        w = 1.0 - math.exp(-dt / cfg.disturbance_adapt_time_s)
        self.rw_ratio += w * (float(np.sum(nu * nu)) / (k * nominal) - self.rw_ratio)
        self.rw_factor = min(max(self.rw_ratio, 1.0) ** cfg.disturbance_adapt_power,
                             cfg.disturbance_rw_max_factor)

    def _adapt(self, eps_state: np.ndarray, eps_obs: np.ndarray, dt: float) -> None:
        """EWMA variances of the prediction errors -> bounded precisions."""
        cfg = self.config
        w = 1.0 - math.exp(-dt / cfg.adapt_time_s)
        self._var_state += w * (eps_state * eps_state - self._var_state)
        self._var_obs += w * (eps_obs * eps_obs - self._var_obs)
        b = cfg.precision_bound
        self.pi_state = np.clip(1.0 / np.maximum(self._var_state, 1e-300),
                                self.prec.state / b, self.prec.state * b)
        self.pi_obs = np.clip(1.0 / np.maximum(self._var_obs, 1e-300),
                              self.prec.obs / b, self.prec.obs * b)

    def step(self, t_s: float, y, t_act: float, target: Target) -> np.ndarray:
        y = self._check(t_s, y, t_act)
        pred, model, cfg = self.predictor, self.model, self.config
        n, C = model.n, model.C
        d_prev = self.d
        infer = cfg.infer_delay
        h = t_act - t_s
        if self.t_prev is None:
            if infer:
                z_s = np.zeros(n)
                self._h0 = h
            else:
                if pred.start > t_s:
                    pred.reset(t_s)
                z_s = pred.shadow(t_s)
            x, dt = self._C_pinv @ y, 0.0
            mu_hat = x
            d = d_prev
            pi_d = None
        else:
            dt = t_s - self.t_prev
            if infer:  # delay hypotheses scored on this measurement, then the shadow under the best
                bank = self.bank
                if bank is None:
                    bank = self.bank = DelayBank(model, self.prec.obs[model.n_axes:], dt, self._h0, cfg)
                    bank.U[0] = self._u0
                bank.advance(dt, y, self._y_prev, d_prev)
                z_s, z_prev = bank.z_s, bank.z_prev
                h = bank.horizon_s
            else:
                z_s = pred.shadow(t_s)
                z_prev = self._z_prev
            mu0 = model.shift(self.belief, z_prev, z_s, dt)                # eq. 10, one step
            if dt > 0.0 and cfg.adapt_disturbance and model.measure == "pv":
                self._adapt_disturbance(y, mu0, d_prev, dt)
            if dt > 0.0:
                G, H, H_inv, E, pi_d = self._step_matrices(dt)
                ps, po = self.pi_state, self.pi_obs
                r = np.concatenate([ps * mu0 + C.T @ (po * y), -G.T @ (ps * mu0) + pi_d * d_prev])
                z_star = H_inv @ r                                          # joint eq. 16
                if E is None:
                    z = z_star
                else:                                                       # exact flow step
                    z = z_star + E @ (np.concatenate([self.belief, d_prev]) - z_star)
                x, d = z[:n], z[n:]
                if self.max_disturbance is not None:
                    d = np.clip(d, -self.max_disturbance, self.max_disturbance)
                mu_hat = mu0 + G @ d
            else:
                x, d, mu_hat, pi_d = self.belief, d_prev, mu0, None
        if cfg.adapt_precision and dt > 0.0:
            self._adapt(x - mu_hat, y - C @ x, dt)
        if infer:
            t_act = t_s + h
            z_act = self.bank.z_act if self.bank is not None else np.zeros(n)
        else:
            z_act = pred.shadow(t_act)
        x_pred = model.shift(x, z_s, z_act, h) + self._horizon_G(h) @ d     # eq. 10 + hidden cause
        x_tgt = target(t_act)
        psi = x_pred - x_tgt        # psi(t + tau): the error predicted at t_act (eq. 12's Phi is e^{-A tau} psi)
        offset = -d / model.b if cfg.disturbance_feedforward else None      # inside the clamp
        a_bar = self.law(psi, x_tgt, dt, offset)                            # eq. 13-14 on psi
        if self.u is None:
            u = a_bar
        else:
            u = control_flow_step(self.u, a_bar, self.control_rate, dt)     # eq. 15
        if infer:
            if self.bank is None:
                self._u0 = u.copy()
            else:
                self.bank.push(u)
        else:
            pred.push(t_act, u, z_act)
            pred.forget_before(t_s)
        self.belief, self.u, self.t_prev, self._z_prev, self.d = x, u, t_s, z_s, d
        self._y_prev = y
        ps, po, pa = self.pi_state, self.pi_obs, self.prec.control

        def fe() -> FreeEnergyTerms:
            state = gaussian_term(x - mu_hat, ps)
            if pi_d is not None:
                state += gaussian_term(d - d_prev, np.full(d.size, pi_d))
            return FreeEnergyTerms(state, gaussian_term(y - C @ x, po), gaussian_term(u - a_bar, pa))

        self._record(t_s, y, t_act, x, mu_hat, x_pred, x_tgt, psi, u, fe)
        it = self.internals
        it.a_bar, it.disturbance, it.pi_obs, it.pi_state = a_bar, d, po, ps
        it.horizon_s = h
        it.rw_factor = self.rw_factor
        return u


class DelayBank:
    """Inference of the command delay by free-energy model selection over whole-step lags.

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

    def __init__(self, model: AxisModel, pi_obs_v: np.ndarray, dt: float, h0: float, cfg: DAIFPlusConfig):
        self.model, self.dt = model, float(dt)
        self.k, self.n = model.n_axes, model.n
        lag_max = cfg.delay_max_s if cfg.delay_max_s is not None else max(2.5 * h0, 0.05)
        self.M = max(2, int(math.ceil(lag_max / dt)) + 1)
        self.L = self.M + 2
        self.U = np.zeros((self.L, self.k))
        self.Z = np.zeros((self.L, self.n))
        self.S = np.zeros(self.M)
        self.lags = np.arange(self.M)
        self.pen = np.zeros(self.M)
        self.pen[0] = np.inf
        self.i = 0
        self.lag = int(min(max(round(h0 / dt), 1), self.M - 1))
        self.every = max(1, int(cfg.delay_score_every))
        self.lam = math.exp(-self.every * dt / cfg.delay_score_time_s)
        self.keep = 1.0 - cfg.delay_switch_margin
        self.warmup_steps = int(math.ceil(cfg.delay_warmup_s / dt))
        self.pi_v = pi_obs_v
        self.e, self.g1, _ = model._gains(dt)
        self.z_s = self.z_prev = self.z_act = np.zeros(self.n)

    @property
    def horizon_s(self) -> float:
        return self.lag * self.dt

    def _z(self, j: int) -> np.ndarray:
        return self.Z[j % self.L] if j >= 0 else np.zeros(self.n)

    def advance(self, dt: float, y: np.ndarray, y_prev: np.ndarray, d: np.ndarray) -> None:
        if abs(dt - self.dt) > 1e-6 + 1e-3 * self.dt:
            raise ValueError(f"infer_delay needs a uniform step: got {dt} s after {self.dt} s")
        i = self.i = self.i + 1
        L, k, b = self.L, self.k, self.model.b
        self.Z[i % L] = self.model.propagate(self.Z[(i - 1) % L], self.U[(i - 1) % L], self.dt)
        if i % self.every == 0:
            lagged = self.U[(i - 1 - self.lags) % L]                  # (M, k)
            base = y[k:] - self.e * y_prev[k:] - self.g1 * d           # the m-independent part
            eps = base - (self.g1 * b) * lagged
            self.S = self.lam * self.S + (1.0 - self.lam) * np.sum(eps * eps * self.pi_v, axis=1)
        if i >= self.warmup_steps and i % self.every == 0:
            best = int(np.argmin(self.S + self.pen))
            if self.S[best] < self.keep * self.S[self.lag]:  # hysteresis against brief flips
                self.lag = best
        self.z_s, self.z_prev, self.z_act = self._z(i - self.lag), self._z(i - 1 - self.lag), self.Z[i % L]

    def push(self, u: np.ndarray) -> None:
        self.U[self.i % self.L] = u
