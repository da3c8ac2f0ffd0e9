"""Variational free energy of AIFC (section III) and D-AIF (eq. 15), their gradients, the
closed-form state optimum (eq. 16) and exact steps of the gradient flows.

All precisions are diagonal (inverse variances, one per component), as in the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LOG_2PI = math.log(2.0 * math.pi)


def _vector(name: str, value, size: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (size,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")
    return arr


@dataclass(frozen=True)
class Precisions:
    """Diagonal precisions Sigma^-1 of the state prior (mu), the senses (o) and the control (a)."""

    state: np.ndarray
    obs: np.ndarray
    control: np.ndarray

    def log_det(self, name: str, shape: tuple):
        """``log_det_term`` of the precision ``name`` ("state", "obs", "control") for errors of
        ``shape``, computed once per shape (the precisions of a controller do not change)."""
        memo = self.__dict__.setdefault("_log_dets", {})
        key = (name, shape)
        if key not in memo:
            memo[key] = log_det_term(getattr(self, name), shape)
        return memo[key]

    @classmethod
    def from_variances(cls, n: int, p: int, m: int, state_var=1e-3, obs_var=1e-3, control_var=1e-3):
        return cls(1.0 / _vector("state_var", state_var, n), 1.0 / _vector("obs_var", obs_var, p),
                   1.0 / _vector("control_var", control_var, m))


def log_det_term(precision: np.ndarray, shape: tuple):
    """ln|Pi| of a diagonal precision as :func:`gaussian_term` computes it for errors of
    ``shape``: a float for (d,), one per row (B,) for (B, d). A caller whose precision does not
    change computes it once (:meth:`Precisions.log_det`): the same expression, the same bits."""
    if len(shape) == 1:
        return float(np.sum(np.log(precision)))
    return np.sum(np.log(np.broadcast_to(precision, shape)), axis=-1)


def gaussian_term(eps: np.ndarray, precision: np.ndarray, log_det=None):
    """One term of the VFE: 1/2 (eps^T Pi eps - ln|Pi| + d ln 2 pi); a float for one error
    vector (d,), an array (B,) for a batch (B, d) (``precision`` (d,) or (B, d)). ``log_det``:
    ``log_det_term(precision, eps.shape)`` if the caller has it."""
    if log_det is None:
        log_det = log_det_term(precision, eps.shape)
    if eps.ndim == 1:
        return 0.5 * (float(eps @ (precision * eps)) - log_det + eps.size * LOG_2PI)
    precision = np.broadcast_to(precision, eps.shape)
    return 0.5 * (np.sum(eps * eps * precision, axis=-1) - log_det + eps.shape[-1] * LOG_2PI)


@dataclass(frozen=True)
class FreeEnergyTerms:
    """The VFE and its terms (state prior, senses, control; ``control`` is 0 for AIFC)."""

    state: float
    sensory: float
    control: float

    @property
    def total(self) -> float:
        return self.state + self.sensory + self.control


def daif_free_energy(x, mu_hat, y, C, u, a_bar, prec: Precisions) -> FreeEnergyTerms:
    """D-AIF's VFE (eq. 15): eps_mu = x - mu_hat, eps_o = y - C x, eps_a = u - a_bar."""
    return FreeEnergyTerms(_term(x - mu_hat, prec, "state"), _term(y - x @ C.T, prec, "obs"),
                           _term(u - a_bar, prec, "control"))


def _term(eps: np.ndarray, prec: Precisions, name: str):
    """gaussian_term of eps under one of ``prec``'s precisions (its ln|Pi| computed once)."""
    return gaussian_term(eps, getattr(prec, name), prec.log_det(name, eps.shape))


def daif_gradients(x, mu_hat, y, C, u, a_bar, prec: Precisions) -> tuple[np.ndarray, np.ndarray]:
    """(dF/dx, dF/du) of eq. 15: Pi_mu (x - mu_hat) - C^T Pi_o (y - C x) and Pi_a (u - a_bar)."""
    return (prec.state * (x - mu_hat) - C.T @ (prec.obs * (y - C @ x)),
            prec.control * (u - a_bar))


def aifc_free_energy(x, x_target, y, C, prec: Precisions) -> FreeEnergyTerms:
    """AIFC's VFE at the equilibrium eq. 7 solves for (section III): the target is the state
    prior's mean, eps_mu = x - x_target; the model-based prediction error of eq. 4
    (x' - A x - B u) is not in it."""
    return FreeEnergyTerms(_term(x - x_target, prec, "state"), _term(y - x @ C.T, prec, "obs"), 0.0)


def aifc_gradient(x, x_target, y, C, prec: Precisions) -> np.ndarray:
    """dF/dx of AIFC: Pi_mu (x - x_target) - C^T Pi_o (y - C x)."""
    return prec.state * (x - x_target) - C.T @ (prec.obs * (y - C @ x))


class BeliefFlow:
    """Exact steps of the perception flow x' = -kappa dF/dx for F = 1/2 |x - m|^2_{Pi_mu} + 1/2 |y - Cx|^2_{Pi_o}.

    The flow is linear: x' = -kappa (P x - r), P = Pi_mu + C^T Pi_o C, r = Pi_mu m + C^T Pi_o y,
    so x(t + dt) = x* + e^{-kappa P dt} (x - x*) with x* = P^-1 r, the closed form of eq. 16
    (eq. 7 for AIFC, where m is the target). Explicit Euler would need dt < 2 / (kappa |P|),
    i.e. 10 us at the paper's kappa = 100 and precisions 1/0.001; this step is exact at any dt.
    """

    def __init__(self, C: np.ndarray, pi_state: np.ndarray, pi_obs: np.ndarray, kappa: float):
        if not (math.isfinite(kappa) and kappa > 0):
            raise ValueError(f"kappa must be positive and finite, got {kappa}")
        self.kappa = float(kappa)
        self.pi_state = pi_state
        self.CT_pi = C.T * pi_obs  # C^T Pi_o
        P = np.diag(pi_state) + self.CT_pi @ C
        self.diagonal = bool(np.allclose(P, np.diag(np.diag(P))))
        if self.diagonal:
            self.p_diag = np.diag(P).copy()
            self.w_prior = pi_state / self.p_diag          # x* = w_prior m + W_obs y
            self.W_obs = self.CT_pi / self.p_diag[:, None]
            uniform = np.all(self.p_diag == self.p_diag[0])
            self.p_scalar = float(self.p_diag[0]) if uniform else None
        else:
            self.eigval, self.eigvec = np.linalg.eigh(P)
        self.P_inv = np.linalg.inv(P)

    # m, y and x are one vector or a batch (B, .); dt a float or one per row (B,).
    def optimum(self, m: np.ndarray, y: np.ndarray) -> np.ndarray:
        """x* = (Pi_mu + C^T Pi_o C)^-1 (Pi_mu m + C^T Pi_o y): eq. 16 (eq. 7 for AIFC)."""
        if self.diagonal:
            return self.w_prior * m + y @ self.W_obs.T
        return (self.pi_state * m + y @ self.CT_pi.T) @ self.P_inv.T

    def step(self, x: np.ndarray, m: np.ndarray, y: np.ndarray, dt) -> np.ndarray:
        x_star = self.optimum(m, y)
        if isinstance(dt, np.ndarray):
            dt = dt[:, None]
        if self.diagonal:
            if self.p_scalar is None:
                return x_star + np.exp(-self.kappa * dt * self.p_diag) * (x - x_star)
            if isinstance(dt, np.ndarray):
                return x_star + np.exp(-self.kappa * dt * self.p_scalar) * (x - x_star)
            decay = math.exp(-self.kappa * dt * self.p_scalar)
            return x_star if decay < 1e-15 else x_star + decay * (x - x_star)
        V = self.eigvec
        return x_star + (np.exp(-self.kappa * dt * self.eigval) * ((x - x_star) @ V)) @ V.T


def control_flow_step(u: np.ndarray, a_bar: np.ndarray, rate, dt) -> np.ndarray:
    """Exact step of eq. 15's control flow u' = -kappa_a Pi_a (u - a_bar); rate = kappa_a Pi_a
    (a float when all components share it, else an array); dt a float or one per row (B,)."""
    if isinstance(dt, np.ndarray):
        decay = np.exp(-rate * dt[:, None])
    elif isinstance(rate, float):
        decay = math.exp(-rate * dt)
        if decay < 1e-15:  # converged within the step (the paper's rates at 1 ms)
            return a_bar
    else:
        decay = np.exp(-rate * dt)
    return a_bar + decay * (u - a_bar)
