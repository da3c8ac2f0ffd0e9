"""``daif+`` on an autopilot model (:class:`daif_mav.core.autopilot.AutopilotModel`): the
disturbance is the model's own state d; and the model's velocity prediction for a setpoint
sequence (what ``daif-mav identify`` judges a parameter model by)."""

from __future__ import annotations

import math

import numpy as np

from .autopilot import AUTOPILOT_DISTURBANCE_RW, ID, IP, IV, N_STATES, AutopilotModel, AutopilotParams
from .autopilot_shaper import _scalar_time
from .daif_plus import DAIFPlusConfig
from .controllers import ControllerConfig, DAIFController, Internals, Target
from .free_energy import control_flow_step


class AutopilotInternals(Internals):
    """Internals plus the inferred disturbance (m/s^2 per axis) and the precisions in use."""

    __slots__ = ("disturbance", "pi_obs", "pi_state", "horizon_s", "rw_factor", "_d_prev", "_pi_d")

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name in Internals.__slots__ if not name.startswith("_")}
        for name in AutopilotInternals.__slots__:
            if not name.startswith("_"):
                out[name] = getattr(self, name)
        fe = self.free_energy
        out["free_energy"] = None if fe is None else fe.total
        return out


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
        if config is None:
            config = DAIFPlusConfig(disturbance_rw=AUTOPILOT_DISTURBANCE_RW)
        elif not isinstance(config, DAIFPlusConfig):
            config = DAIFPlusConfig(**{f: getattr(config, f) for f in config.__dataclass_fields__})
        if not isinstance(model, AutopilotModel):
            raise ValueError("AutopilotDAIFPlusController needs an AutopilotModel")
        super().__init__(model, config, keep_s, batch)
        self._solve_memo: dict = {}

    def _new_internals(self):
        return AutopilotInternals()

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
