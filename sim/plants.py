"""The true vehicles the offline simulator and the SITL emulator fly.

A plant holds the true state ``[p_1..p_k, v_1..v_k]`` and advances it exactly (zero-order hold)
under its input, plus what the controllers' nominal models leave out: external acceleration
disturbances, process noise, an internal dead time, and for the paper's UAV the slow yaw-rate
coupling of eq. 18.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from daif_mav.core.models import AxisModel, check_dt, check_finite
from daif_mav.core.predictor import CommandLine

from . import plant_kernel
from .plant_kernel import windows_rows


@dataclass
class Disturbance:
    """A constant external acceleration (m/s^2, one entry per axis) acting on [start_s, end_s)."""

    start_s: float
    end_s: float
    accel: tuple[float, ...]

    def at(self, t: float) -> np.ndarray | None:
        return np.asarray(self.accel, dtype=float) if self.start_s <= t < self.end_s else None


class DisturbanceWindows:
    """Acceleration windows of B rows as arrays: start, end (B, W) and acceleration (B, W, k);
    ``disturbances`` the same for every row, or one sequence of them per row."""

    def __init__(self, disturbances, batch: int, n_axes: int):
        value = list(disturbances)
        per_row = [list(v) for v in value] if value and not isinstance(value[0], Disturbance) else [value] * batch
        if len(per_row) != batch:
            raise ValueError(f"disturbances: one sequence per row ({batch}) or one for all, got {len(per_row)}")
        k, W = n_axes, max([len(v) for v in per_row] + [0])
        self.start = np.full((batch, W), np.inf)
        self.end = np.full((batch, W), -np.inf)
        self.acc = np.zeros((batch, W, k))
        for r, windows in enumerate(per_row):
            for w, d in enumerate(windows):
                if len(d.accel) != k:
                    raise ValueError(f"disturbance accel must have {k} entries, got {d.accel}")
                self.start[r, w], self.end[r, w], self.acc[r, w] = d.start_s, d.end_s, d.accel
        self.disturbances = value

    def at(self, t) -> np.ndarray | None:
        """(B, k) acceleration at time t (a float or (B,)); None when no window is on."""
        if not self.start.shape[1]:
            return None
        B, k = self.acc.shape[0], self.acc.shape[2]
        out = np.empty((B, k))
        on = windows_rows(np.broadcast_to(np.asarray(t, dtype=float), (B,)), self.start, self.end, self.acc, out)
        return out if on else None


class StateView:
    """The true state ``_x`` (B, 2k) of B rows as callers read it: one vehicle (B = 1) as (n,)
    vectors, a batch as (B, n)."""

    @property
    def state(self) -> np.ndarray:
        return self._x[0] if self.B == 1 else self._x

    @state.setter
    def state(self, value) -> None:
        self._x[:] = value

    @property
    def states(self) -> np.ndarray:
        """The state as (B, n) whatever B (a view: writes go to the plant)."""
        return self._x

    @property
    def position(self) -> np.ndarray:
        return self.state[..., : self.n_axes]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[..., self.n_axes:]

    @property
    def last_input(self) -> np.ndarray:
        return self._last_input[0] if self.B == 1 else self._last_input


class Plant(StateView):
    """A true vehicle, or a batch of B of them stepped together: an :class:`AxisModel` plus
    disturbance, noise and dead time.

    Args:
        model: the physics (``lag_s = 0``: acceleration input; ``lag_s > 0``: velocity input).
        x0: initial state (n,) or one per row (B, n); zeros if omitted.
        process_noise: spectral density q (m^2/s^3) of white acceleration noise, applied as a
            zero-order-hold acceleration N(0, q/dt) on each step.
        dead_time_s: the vehicle's own delay between accepting and acting on an input.
        yaw_accel: the paper's yaw angular acceleration (rad/s^2): adds phi_dot(t) * (-v_y, v_x)
            with phi_dot = yaw_accel * t to the horizontal acceleration (eq. 18's turn terms).
        disturbances: external acceleration windows, the same for every row, or one sequence
            of them per row.
        seed: seed of the noise generator (or pass ``rng``, or ``rngs``: one per row).
        batch: the number of rows B.

    One vehicle (``batch=1``) reads and writes ``state`` as an (n,) vector; a batch as (B, n).
    """

    def __init__(self, model: AxisModel, x0=None, *, t0: float = 0.0, process_noise: float = 0.0,
                 dead_time_s: float = 0.0, yaw_accel: float = 0.0,
                 disturbances=(), seed: int | None = 0,
                 rng: np.random.Generator | None = None, rngs=None, batch: int = 1):
        self.model = model
        k, B = model.n_axes, int(batch)
        self.n_axes, self.B = k, B
        self.input_kind = model.input_kind
        x = np.zeros((B, 2 * k)) if x0 is None else np.array(np.broadcast_to(np.asarray(x0, dtype=float), (B, 2 * k)))
        if not np.all(np.isfinite(x)):
            raise ValueError(f"x0 must be {2 * k} finite numbers [positions, velocities]")
        self._x = x
        self.t = check_finite("t0", t0)
        self.process_noise = check_dt("process_noise", process_noise)
        self.dead_time_s = check_dt("dead_time_s", dead_time_s)
        self.yaw_accel = check_finite("yaw_accel", yaw_accel)
        self.disturbances = disturbances
        if rngs is None:
            rngs = [rng if rng is not None else np.random.default_rng(seed)] if B == 1 else \
                [np.random.default_rng(None if seed is None else [seed, r]) for r in range(B)]
        if len(rngs) != B:
            raise ValueError(f"rngs must hold one generator per row ({B}), got {len(rngs)}")
        self.rngs = list(rngs)
        self._inputs = CommandLine(k, B)
        self._inputs.reset(self.t)
        self._P = plant_kernel.model_parameters(model)
        self._noise_block = np.zeros((0, B, k))
        self._no_noise = np.zeros((B, k))
        self._noise_i = 0
        self._last_input = np.zeros((B, k))

    @property
    def disturbances(self):
        return self._windows.disturbances

    @disturbances.setter
    def disturbances(self, value) -> None:
        self._windows = DisturbanceWindows(value, self.B, self.n_axes)

    def external_accel(self, t: float) -> np.ndarray:
        """Disturbances and the paper's yaw-rate coupling at time t (process noise excluded)."""
        w, acc = self._windows, np.empty((self.B, self.n_axes))
        plant_kernel.external_rows(float(t), self._x, w.start, w.end, w.acc, self.yaw_accel, acc)
        return acc[0] if self.B == 1 else acc

    def command(self, u: np.ndarray, t=None) -> None:
        """Accept an input (k,) or (B, k) at time t (default now); it acts after the dead time."""
        t = self.t if t is None else t
        self._inputs._push(t + self.dead_time_s, np.asarray(u, dtype=float))
        self._inputs.forget_before(self.t)

    def _noise(self, dt: float) -> tuple[np.ndarray, float]:
        """The standard normal sample (B, k) of this step's white acceleration noise and its
        zero-order-hold scale sqrt(q / dt) (zero without noise)."""
        if self.process_noise <= 0.0:
            return self._no_noise, 0.0
        if self._noise_i >= len(self._noise_block):  # draw in blocks: one generator call per 1024 steps
            self._noise_block = np.stack([g.standard_normal((1024, self.n_axes)) for g in self.rngs], axis=1)
            self._noise_i = 0
        w = self._noise_block[self._noise_i]
        self._noise_i += 1
        return w, math.sqrt(self.process_noise / dt)

    def step(self, dt: float, u: np.ndarray | None = None) -> np.ndarray:
        """Advance dt seconds. ``u`` (if given) is accepted now, as ``command(u)`` would."""
        dt = check_dt("dt", dt)
        if u is not None:
            self.command(u)
        if dt == 0.0:
            return self.state
        noise, scale = self._noise(dt)
        line, win = self._inputs, self._windows
        x, last = self._x.copy(), np.empty((self.B, self.n_axes))
        t0, t1 = self.t, self.t + dt
        bad = plant_kernel.step(self._P, x, line._t, line._u, line._hint, line._n, t0, t1, win.start, win.end,
                                win.acc, self.yaw_accel, noise, scale, last)
        if bad >= 0:
            line._too_old(t0)
        self._x, self._last_input, self.t = x, last, t1
        return self.state


def make_plant(kind: str, n_axes: int = 2, *, lag_s: float = 0.4, **kwargs) -> Plant:
    """Plants by name: ``paper-uav`` (eq. 17-18), ``double-integrator``, ``velocity-loop``."""
    if kind == "paper-uav":
        kwargs.setdefault("yaw_accel", 0.005)
        return Plant(AxisModel(n_axes, 0.0), **kwargs)
    if kind == "double-integrator":
        return Plant(AxisModel(n_axes, 0.0), **kwargs)
    if kind == "velocity-loop":
        if lag_s <= 0:
            raise ValueError(f"the velocity-loop plant needs lag_s > 0, got {lag_s}")
        return Plant(AxisModel(n_axes, lag_s), **kwargs)
    raise ValueError(f"unknown plant {kind!r}; choose paper-uav, double-integrator or velocity-loop")


PLANTS = ("paper-uav", "double-integrator", "velocity-loop")
