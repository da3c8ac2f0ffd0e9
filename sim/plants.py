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

from daif_mav.core import kernels
from daif_mav.core.models import AxisModel, any_true, check_dt, check_finite
from daif_mav.core.predictor import CommandLine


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
        # [first start, last end] over all windows: a step outside it needs no window test
        self.span = (float(self.start.min()), float(self.end.max())) if W else (np.inf, -np.inf)
        self.bound = float(np.abs(self.acc).sum(axis=1).max()) if W else 0.0   # of |sum of windows|
        self.disturbances = value

    def at(self, t) -> np.ndarray | None:
        """(B, k) acceleration at time t (a float or (B,)); None when no window is on."""
        if not self.start.shape[1]:
            return None
        tc = t[:, None] if isinstance(t, np.ndarray) else t
        on = (self.start <= tc) & (tc < self.end)
        return np.sum(on[:, :, None] * self.acc, axis=1) if any_true(on) else None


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


_TURN = np.array([-1.0, 1.0])   # phi_dot * (-v_y, v_x): eq. 18's turn terms, applied to (v_y, v_x)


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
        self._float_times = B == 1   # one vehicle given float times: float durations (fast path)
        self._inputs.reset(self.t)
        self._noise_block = np.zeros((0, B, k))
        self._noise_i = 0
        self._last_input = np.zeros((B, k))
        # one row over a float piece: the core's compiled closed form (kernels.propagate, the
        # bits of model.propagate) on this header
        self._kP = None
        if B == 1 and isinstance(model, AxisModel):
            self._kP = np.zeros(kernels.HDR)
            self._kP[kernels.K], self._kP[kernels.LAM], self._kP[kernels.BGAIN] = k, model.lam, model.b

    @property
    def disturbances(self):
        return self._windows.disturbances

    @disturbances.setter
    def disturbances(self, value) -> None:
        self._windows = DisturbanceWindows(value, self.B, self.n_axes)

    def _external(self, t, x: np.ndarray, windows: bool = True) -> np.ndarray | None:
        """(B, k) acceleration at time t (a float or (B,)) from the disturbances and the yaw
        coupling; None when there is none. ``windows=False``: t lies outside every disturbance
        window (the caller knows it from the windows' ``span``)."""
        acc = self._windows.at(t) if windows else None
        if self.yaw_accel and self.n_axes >= 2:
            k = self.n_axes
            rate = self.yaw_accel * (t[:, None] if isinstance(t, np.ndarray) else t)
            coup = (rate * _TURN) * x[:, k + 1:k - 1:-1] if k == 2 else \
                np.concatenate(((rate * _TURN) * x[:, k + 1:k - 1:-1], np.zeros((self.B, k - 2))), axis=1)
            acc = coup if acc is None else acc + coup
        return acc

    def external_accel(self, t: float) -> np.ndarray:
        """Disturbances and the paper's yaw-rate coupling at time t (process noise excluded)."""
        acc = self._external(t, self._x)
        acc = np.zeros((self.B, self.n_axes)) if acc is None else acc
        return acc[0] if self.B == 1 else acc

    def command(self, u: np.ndarray, t=None) -> None:
        """Accept an input (k,) or (B, k) at time t (default now); it acts after the dead time."""
        t = self.t if t is None else t
        self._float_times = self._float_times and not isinstance(t, np.ndarray)
        self._inputs._push(t + self.dead_time_s, np.asarray(u, dtype=float))
        self._inputs.forget_before(self.t)

    def _noise(self, dt: float) -> np.ndarray | None:
        """A zero-order-hold sample (B, k) of the white acceleration noise for a step of dt."""
        if self.process_noise <= 0.0:
            return None
        if self._noise_i >= len(self._noise_block):  # draw in blocks: one generator call per 1024 steps
            self._noise_block = np.stack([g.standard_normal((1024, self.n_axes)) for g in self.rngs], axis=1)
            self._noise_block_max = float(np.abs(self._noise_block).max())
            self._noise_i = 0
        w = self._noise_block[self._noise_i]
        self._noise_i += 1
        scale = math.sqrt(self.process_noise / dt)
        self._noise_max = self._noise_block_max * scale
        return w * scale

    def _inert(self, piece, u_act: np.ndarray, t_max: float, noise_max: float) -> bool:
        """Whether stepping this piece would give the state its own bits back, so it can be
        skipped. A piece of zero length in every row has e = 1 and g1 = g2 = 0: p + 0 v + 0 w = p
        and v + 0 w = v exactly, unless an entry of the state is zero (-0 + 0 = +0) or the input
        w (the command plus the external acceleration / b) is not finite. So: skipped when no state
        entry is zero, every state and command entry is below 1e100, and the external
        acceleration's bound keeps w far from overflow; otherwise stepped like any other piece.
        (A lockstep loop has one such piece most steps: an activation within 1e-12 s of a step's
        start or end.)"""
        if (piece != 0.0) if isinstance(piece, float) else any_true(piece):
            return False
        x, b = self._x, self.model.b
        return (np.count_nonzero(x) == x.size and np.abs(x).max() < 1e100 and np.abs(u_act).max() < 1e100
                and self._windows.bound + noise_max < 1e300 * b and abs(self.yaw_accel) * t_max < 1e200 * b)

    def step(self, dt: float, u: np.ndarray | None = None) -> np.ndarray:
        """Advance dt seconds. ``u`` (if given) is accepted now, as ``command(u)`` would."""
        dt = check_dt("dt", dt)
        if u is not None:
            self.command(u)
        if dt == 0.0:
            return self.state
        model = self.model
        noise = self._noise(dt)
        t0, t1 = self.t, self.t + dt
        windows = self._windows.span[0] <= t1 and t0 < self._windows.span[1]   # a window may be on in [t0, t1]
        noise_max, t_max = (0.0 if noise is None else self._noise_max), max(abs(t0), abs(t1))
        for start, piece, u_act in self._inputs.pieces(t0, t1, self._float_times):
            if self._inert(piece, u_act, t_max, noise_max):
                self._last_input = u_act
                continue
            acc = self._external(start, self._x, windows)
            if noise is not None:
                acc = noise if acc is None else acc + noise
            # an acceleration d on v' = -lam v + b u is the input u + d / b
            w = u_act if acc is None else u_act + (acc if model.b == 1.0 else acc / model.b)
            if self._kP is not None and type(piece) is float:
                out = np.empty((1, 2 * self.n_axes))
                kernels.propagate(self._kP, self._x[0], np.ascontiguousarray(w[0]), piece, out[0])
                self._x = out
            else:
                self._x = model.propagate(self._x, w, piece)
            self._last_input = u_act
        self.t = t1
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
