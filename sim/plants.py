"""The true vehicles the offline simulator and the SITL emulator fly.

A plant holds the true state ``[p_1..p_k, v_1..v_k]`` and advances it exactly (zero-order hold)
under its input, plus what the controllers' nominal models leave out: external acceleration
disturbances, process noise, an internal dead time, and for the paper's UAV the slow yaw-rate
coupling of eq. 18.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from daif_mav.core.models import AxisModel, check_dt, check_finite


class InputDelayLine:
    """Commands that take effect at given times: a piecewise-constant input signal.

    ``push(t_act, u)`` says u acts from t_act on; ``pieces(t0, t1)`` splits [t0, t1] at every
    switch, so a delay that is not a multiple of the step (the paper's eta) is applied exactly.
    """

    def __init__(self, u0: np.ndarray, t0: float = -np.inf):
        self._times = [t0]
        self._values = [np.array(u0, dtype=float)]

    def push(self, t_act: float, u: np.ndarray) -> None:
        if t_act < self._times[-1]:
            # a later command overtakes queued ones (delay shrank): it replaces them
            i = bisect.bisect_left(self._times, t_act)
            del self._times[max(i, 1):], self._values[max(i, 1):]
        self._times.append(float(t_act))
        self._values.append(np.array(u, dtype=float))

    def value(self, t: float) -> np.ndarray:
        return self._values[bisect.bisect_right(self._times, t) - 1]

    def pieces(self, t0: float, t1: float):
        """Yield (duration, u) covering [t0, t1]; forget commands superseded before t0."""
        i = bisect.bisect_right(self._times, t0) - 1
        if i > 64:  # amortised pruning keeps lookups O(1)
            del self._times[:i], self._values[:i]
            i = 0
        t = t0
        times, values = self._times, self._values
        while True:
            nxt = times[i + 1] if i + 1 < len(times) else np.inf
            end = min(nxt, t1)
            if end - t > 1e-12:  # slivers from float rounding of activation times are dropped
                yield end - t, values[i]
            t = max(t, end)
            if nxt >= t1:
                return
            i += 1


@dataclass
class Disturbance:
    """A constant external acceleration (m/s^2, one entry per axis) acting on [start_s, end_s)."""

    start_s: float
    end_s: float
    accel: tuple[float, ...]

    def at(self, t: float) -> np.ndarray | None:
        return np.asarray(self.accel, dtype=float) if self.start_s <= t < self.end_s else None


class Plant:
    """A true vehicle: an :class:`AxisModel` plus disturbance, noise and dead time.

    Args:
        model: the physics (``lag_s = 0``: acceleration input; ``lag_s > 0``: velocity input).
        x0: initial state; zeros if omitted.
        process_noise: spectral density q (m^2/s^3) of white acceleration noise, applied as a
            zero-order-hold acceleration N(0, q/dt) on each step.
        dead_time_s: the vehicle's own delay between accepting and acting on an input.
        yaw_accel: the paper's yaw angular acceleration (rad/s^2): adds phi_dot(t) * (-v_y, v_x)
            with phi_dot = yaw_accel * t to the horizontal acceleration (eq. 18's turn terms).
        disturbances: external acceleration windows.
        seed: seed of the noise generator (or pass ``rng``).
    """

    def __init__(self, model: AxisModel, x0=None, *, t0: float = 0.0, process_noise: float = 0.0,
                 dead_time_s: float = 0.0, yaw_accel: float = 0.0,
                 disturbances: list[Disturbance] | tuple = (), seed: int | None = 0,
                 rng: np.random.Generator | None = None):
        self.model = model
        k = model.n_axes
        self.n_axes = k
        self.input_kind = model.input_kind
        self.state = np.zeros(2 * k) if x0 is None else np.array(x0, dtype=float)
        if self.state.shape != (2 * k,) or not np.all(np.isfinite(self.state)):
            raise ValueError(f"x0 must be {2 * k} finite numbers [positions, velocities]")
        self.t = check_finite("t0", t0)
        self.process_noise = check_dt("process_noise", process_noise)
        self.dead_time_s = check_dt("dead_time_s", dead_time_s)
        self.yaw_accel = check_finite("yaw_accel", yaw_accel)
        self.disturbances = list(disturbances)
        for d in self.disturbances:
            if len(d.accel) != k:
                raise ValueError(f"disturbance accel must have {k} entries, got {d.accel}")
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self._inputs = InputDelayLine(np.zeros(k), self.t)
        self._noise_block = np.zeros((0, k))
        self._noise_i = 0
        self.last_input = np.zeros(k)

    @property
    def position(self) -> np.ndarray:
        return self.state[: self.n_axes]

    @property
    def velocity(self) -> np.ndarray:
        return self.state[self.n_axes:]

    def external_accel(self, t: float) -> np.ndarray:
        """Disturbances and the paper's yaw-rate coupling at time t (process noise excluded)."""
        k = self.n_axes
        acc = np.zeros(k)
        for d in self.disturbances:
            if d.start_s <= t < d.end_s:
                acc += d.accel
        if self.yaw_accel and k >= 2:
            rate = self.yaw_accel * t
            vx, vy = self.state[k], self.state[k + 1]
            acc[0] -= rate * vy
            acc[1] += rate * vx
        return acc

    def command(self, u: np.ndarray, t: float | None = None) -> None:
        """Accept an input at time t (default now); it acts after the plant's dead time."""
        t = self.t if t is None else t
        self._inputs.push(t + self.dead_time_s, u)

    def _noise(self, dt: float) -> np.ndarray | None:
        """A zero-order-hold sample of the white acceleration noise for a step of dt."""
        if self.process_noise <= 0.0:
            return None
        if self._noise_i >= len(self._noise_block):  # draw in blocks: one generator call per 1024 steps
            self._noise_block = self.rng.standard_normal((1024, self.n_axes))
            self._noise_i = 0
        w = self._noise_block[self._noise_i]
        self._noise_i += 1
        return w * np.sqrt(self.process_noise / dt)

    def step(self, dt: float, u: np.ndarray | None = None) -> np.ndarray:
        """Advance dt seconds. ``u`` (if given) is accepted now, as ``command(u)`` would."""
        dt = check_dt("dt", dt)
        if u is not None:
            self.command(u)
        if dt == 0.0:
            return self.state
        model = self.model
        noise = self._noise(dt)
        t0 = self.t
        for piece, u_act in self._inputs.pieces(t0, t0 + dt):
            acc = self.external_accel(self.t)
            if noise is not None:
                acc += noise
            # an acceleration d on v' = -lam v + b u is the input u + d / b
            self.state = model.propagate(self.state, u_act + acc / model.b, piece)
            self.last_input = u_act
            self.t += piece
        self.t = t0 + dt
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
