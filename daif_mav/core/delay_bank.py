"""Inference of daif+'s command delay (``infer_delay``) by free-energy model selection over
whole-step lags: :class:`DelayBank` gives the compiled step (:mod:`daif_mav.core.plus_kernel`)
the shadows and the horizon of the best hypothesis."""

from __future__ import annotations

import math

import numpy as np

from .models import AxisModel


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

    def __init__(self, model: AxisModel, pi_obs_v: np.ndarray, dt: float, h0, cfg):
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

