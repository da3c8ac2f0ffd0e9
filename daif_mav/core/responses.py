"""The velocity-loop models' responses on a uniform grid (first, second and third order behind a
dead time, exact zero-order-hold discretisations) and flight data put on that grid
(:class:`GridData`): what :mod:`daif_mav.core.identify` fits with. Pure."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

#: the share of a first-order step reached after one time constant
ONE_TAU = 1.0 - math.exp(-1.0)


# -- the models' responses ---------------------------------------------------------------------

def first_order_filter(tau_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of the lag's exact ZOH discretisation: v[k+1] = e v[k] + (1 - e) u[k]."""
    e = math.exp(-dt_s / tau_s)
    return np.array([0.0, 1.0 - e]), np.array([1.0, -e])


def second_order_step(wn_rad_s: float, zeta: float, t_s):
    """The unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2) at ``t_s`` (closed form)."""
    t = np.asarray(t_s, dtype=float)
    if abs(zeta - 1.0) < 1e-6:
        return 1.0 - (1.0 + wn_rad_s * t) * np.exp(-wn_rad_s * t)
    root = wn_rad_s * np.sqrt(complex(zeta * zeta - 1.0))
    s1, s2 = -zeta * wn_rad_s + root, -zeta * wn_rad_s - root
    return np.real(1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2))


def second_order_filter(wn_rad_s: float, zeta: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(b, a) of wn^2 / (s^2 + 2 zeta wn s + wn^2), exact ZOH discretisation, unit DC gain:
    the poles are exp(s_i dt), the numerator matches the step response's first two samples."""
    root = wn_rad_s * np.sqrt(complex(zeta * zeta - 1.0))
    p1, p2 = np.exp((-zeta * wn_rad_s + root) * dt_s), np.exp((-zeta * wn_rad_s - root) * dt_s)
    a1, a2 = -float(np.real(p1 + p2)), float(np.real(p1 * p2))
    y1, y2 = second_order_step(wn_rad_s, zeta, [dt_s, 2.0 * dt_s])
    b1 = y1
    b2 = (1.0 + a1 + a2) - b1  # unit DC gain (y2 + a1 y1 - b1, without its rounding)
    return np.array([0.0, b1, b2]), np.array([1.0, a1, a2])


def higher_order_filter(wn_rad_s: float, zeta: float, tau3_s: float | None, dt_s: float):
    """(b, a) of the second order, times a first-order lag ``tau3_s`` when given (third order)."""
    b, a = second_order_filter(wn_rad_s, zeta, dt_s)
    if tau3_s is None:
        return b, a
    b1, a1 = first_order_filter(tau3_s, dt_s)
    return np.convolve(b, b1), np.convolve(a, a1)


def delayed(u: np.ndarray, delay_s: float, dt_s: float) -> np.ndarray:
    """``u`` (rows on the grid, ZOH) delayed by ``delay_s``: whole steps shifted, the fraction
    interpolated linearly; before the start, the first value holds."""
    n = len(u)
    steps = delay_s / dt_s
    m = int(math.floor(steps))
    f = steps - m
    idx = np.arange(n) - m
    a = u[np.clip(idx, 0, n - 1)]
    b = u[np.clip(idx - 1, 0, n - 1)]
    return (1.0 - f) * a + f * b


def simulate(u_grid: np.ndarray, v0: np.ndarray, dead_time_s: float, dt_s: float,
             filt: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """The response on the grid to the setpoints ``u_grid`` (n, axes), starting at rest at
    ``v0`` (per axis), through the dead time and the unit-gain filter ``filt``."""
    b, a = filt
    x = delayed(u_grid, dead_time_s, dt_s) - v0
    return signal.lfilter(b, a, x, axis=0) + v0


def step_response_t63(wn_rad_s: float, zeta: float, tau3_s: float | None = None,
                      dt_s: float = 1e-3) -> tuple[float, float]:
    """(time to 63.2 % of the final value, overshoot fraction) of the second-order step (times
    a first-order lag ``tau3_s`` when given)."""
    t_end = 20.0 / max(zeta * wn_rad_s, 0.05) if zeta < 1 else 20.0 * (2 * zeta / wn_rad_s)
    t_end += 10.0 * (tau3_s or 0.0)
    n = int(min(max(t_end, 1.0) / dt_s, 2_000_000))
    y = signal.lfilter(*higher_order_filter(wn_rad_s, zeta, tau3_s, dt_s), np.ones(n))
    k = int(np.argmax(y >= ONE_TAU))
    # linear interpolation between the grid samples around the crossing (y[0] = 0 < 0.632)
    t63 = dt_s * (k - 1 + (ONE_TAU - y[k - 1]) / (y[k] - y[k - 1]))
    return float(t63), float(max(0.0, y.max() - 1.0))


# -- the data on a grid --------------------------------------------------------------------------

@dataclass
class GridData:
    """Setpoints and measurements on one uniform grid (the fit's input)."""

    t_grid: np.ndarray
    u_grid: np.ndarray
    t_meas: np.ndarray
    v_meas: np.ndarray
    dt_s: float
    v0: np.ndarray  # the initial velocity from the first samples (start of the refinement)
    w: np.ndarray = None  # 0/1 weight per measurement (0: left out, a disturbance)

    def __post_init__(self):
        if self.w is None:
            self.w = np.ones(len(self.t_meas))

    def model_at_meas(self, v_grid: np.ndarray) -> np.ndarray:
        pos = (self.t_meas - self.t_grid[0]) / self.dt_s
        i = np.clip(np.floor(pos).astype(int), 0, len(self.t_grid) - 2)
        f = (pos - i)[:, None]
        return (1.0 - f) * v_grid[i] + f * v_grid[i + 1]


def grid_data(t_s, v_cmd, v_meas, t_cmd_s, dt_s) -> GridData:
    """Setpoints (their times ``t_cmd_s``, default ``t_s``) and measured velocities on a grid
    of ``dt_s``, non-finite samples dropped, from the first setpoint on."""
    t_meas = np.asarray(t_s, dtype=float)
    v_meas = np.asarray(v_meas, dtype=float)
    v_cmd = np.asarray(v_cmd, dtype=float)
    if v_meas.ndim == 1:
        v_meas = v_meas[:, None]
    if v_cmd.ndim == 1:
        v_cmd = v_cmd[:, None]
    t_cmd = t_meas if t_cmd_s is None else np.asarray(t_cmd_s, dtype=float)
    if len(t_cmd) != len(v_cmd) or len(t_meas) != len(v_meas) or v_cmd.shape[1] != v_meas.shape[1]:
        raise ValueError("t_s/v_meas and the command times/v_cmd must have matching lengths and axes")
    ok = np.isfinite(t_meas) & np.isfinite(v_meas).all(axis=1)
    t_meas, v_meas = t_meas[ok], v_meas[ok]
    okc = np.isfinite(t_cmd) & np.isfinite(v_cmd).all(axis=1)
    t_cmd, v_cmd = t_cmd[okc], v_cmd[okc]
    om, oc = np.argsort(t_meas, kind="stable"), np.argsort(t_cmd, kind="stable")
    t_meas, v_meas, t_cmd, v_cmd = t_meas[om], v_meas[om], t_cmd[oc], v_cmd[oc]
    if len(t_cmd) == 0 or len(t_meas) < 2:
        return GridData(np.zeros(2), np.zeros((2, v_meas.shape[1])), t_meas, v_meas, dt_s,
                     np.zeros(v_meas.shape[1]))
    # the measurements from the first command on
    keep = t_meas >= t_cmd[0]
    t_meas, v_meas = t_meas[keep], v_meas[keep]
    t0 = t_cmd[0]
    t1 = t_meas[-1] if len(t_meas) else t0
    n = int(math.ceil((t1 - t0) / dt_s)) + 2
    t_grid = t0 + dt_s * np.arange(n)
    u_grid = cell_means(t_cmd, v_cmd, t_grid, dt_s)
    k0 = max(1, min(len(v_meas), 5))
    v0 = v_meas[:k0].mean(axis=0) if len(v_meas) else np.zeros(v_meas.shape[1])
    return GridData(t_grid, u_grid, t_meas, v_meas, dt_s, v0)


def cell_means(t_cmd: np.ndarray, v_cmd: np.ndarray, t_grid: np.ndarray, dt_s: float) -> np.ndarray:
    """The zero-order-hold setpoints averaged over each grid cell [t, t + dt): a switch inside
    a cell blends the two values in proportion (no rounding of switch times to the grid)."""
    edges = np.append(t_grid, t_grid[-1] + dt_s)
    area = np.concatenate((np.zeros((1, v_cmd.shape[1])),
                           np.cumsum(v_cmd[:-1] * np.diff(t_cmd)[:, None], axis=0)))
    j = np.clip(np.searchsorted(t_cmd, edges, side="right") - 1, 0, len(t_cmd) - 1)
    integral = area[j] + v_cmd[j] * (edges - t_cmd[j])[:, None]
    return np.diff(integral, axis=0) / dt_s
