"""The eq. 10 predictor of an autopilot model (:class:`daif_mav.core.autopilot.AutopilotModel`):
the commands in flight, a replica of the autopilot's setpoint shaper run on them at its loop
tick (the compiled :func:`_run_ticks`), and the shadow model of the linear rest."""

from __future__ import annotations

import bisect
import math

import numpy as np

from .kernels import njit


def _scalar_time(t) -> float:
    """One time for every row: the autopilot model steps all rows on one grid."""
    if isinstance(t, np.ndarray):
        t0 = float(t.flat[0])
        if t.size > 1 and not np.all(t == t0):
            raise ValueError("the autopilot model steps every row of a batch on one time grid: "
                             "give all rows the same times")
        return t0
    return float(t)


class ShapedPredictor:
    """The eq. 10 predictor of an :class:`AutopilotModel`: the commands in flight, a replica of
    the autopilot's shaper run on them at its loop tick, and the shadow model z of the linear
    part driven by the shaper's output (z = 0 and the shaper at rest on ``reset``).

    The interface the controllers use (:class:`daif_mav.core.predictor.DelayPredictor`'s):
    ``reset``, ``clear``, ``start``, ``_shadow(t)``, ``_push(t_act, u, z_act)``,
    ``forget_before(t)``. The shadow is kept at every tick up to the newest instant asked
    for; a command that acts before that instant (the delay estimate shrank) rewinds it.
    Between ticks z is interpolated linearly (its error is second order in the 2.5 ms tick).
    Each tick uses the command acting at its start, as the autopilot reads its latest setpoint
    once per loop.
    """

    def __init__(self, model, batch: int = 1, keep_s: float = 0.5):
        self.model, self.B, self.keep_s = model, int(batch), float(keep_s)
        self.clear()

    def clear(self) -> None:
        B, k, n = self.B, self.model.k, self.model.n
        self._t0 = math.inf        # time of tick 0
        self._cmds: list[tuple[float, np.ndarray]] = []   # (t_act, u (B, k)), oldest first
        self._acts: list[float] = []                      # their t_act, for a bisection
        cap = 512
        self._Z, self._VS, self._AS = np.zeros((cap, B, n)), np.zeros((cap, B, k)), np.zeros((cap, B, k))
        self._count = 0            # ticks held: 0 .. count - 1

    @property
    def start(self) -> float:
        return self._t0

    def __len__(self) -> int:
        return len(self._cmds)

    def reset(self, t, u: np.ndarray | None = None) -> None:
        """Forget everything; the shaper rests at velocity ``u`` (default zero) from t on."""
        self.clear()
        t = _scalar_time(t)
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        B, k = self.B, self.model.k
        u = np.zeros((B, k)) if u is None else np.broadcast_to(np.asarray(u, dtype=float), (B, k)).copy()
        self._t0 = t
        self._cmds, self._acts = [(t, u)], [t]
        self._VS[0] = u
        self._count = 1

    def _tick_of(self, t: float) -> int:
        """The first tick at or after t."""
        return int(math.ceil((t - self._t0) / self.model.h_s - 1e-9))

    def _extend(self, t: float) -> None:
        """Ticks up to the first one at or after t, each with the command acting at its start."""
        need = self._tick_of(t)
        if need < self._count:
            return
        if need + 1 > len(self._Z):
            self._grow(need + 1)
        cmds, acts = self._cmds, self._acts
        h, t0 = self.model.h_s, self._t0
        i = self._count - 1                       # the last tick held: step on from it
        while i < need:
            # the command acting at tick i's start: the last whose first tick is at or before i
            j = bisect.bisect_right(acts, t0 + (i + 1e-9) * h) - 1
            stop = need if j + 1 >= len(cmds) else min(need, max(self._tick_of(acts[j + 1]), i + 1))
            _run_ticks(self._Z, self._VS, self._AS, i, stop - i, cmds[j][1], *self.model._kernel)
            i = stop
        self._count = need + 1

    def _grow(self, size: int) -> None:
        cap = max(size, 2 * len(self._Z))
        for name in ("_Z", "_VS", "_AS"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:])
            new[:self._count] = old[:self._count]
            setattr(self, name, new)

    def _shadow(self, t) -> np.ndarray:
        """z(t) (B, n)."""
        t = _scalar_time(t)
        if self._count == 0:
            raise ValueError("no commands: call reset() or push() first")
        if t < self._t0 - 1e-9:
            raise ValueError(f"time {t:.6f} s is older than the command history (starts at {self._t0:.6f} s)")
        self._extend(t)
        x = (t - self._t0) / self.model.h_s
        i = min(int(math.floor(x)), self._count - 2)
        if i < 0:
            return self._Z[0].copy()
        f = x - i
        Z = self._Z
        return Z[i] + f * (Z[i + 1] - Z[i])

    def shadow(self, t) -> np.ndarray:
        z = self._shadow(t)
        return z[0] if self.B == 1 and np.ndim(t) == 0 else z

    def shaper(self, t) -> tuple[np.ndarray, np.ndarray]:
        """The shaper replica's (v_s, a_s) (B, k) at the last tick at or before t."""
        t = _scalar_time(t)
        self._extend(t)
        i = max(0, min(int(math.floor((t - self._t0) / self.model.h_s + 1e-9)), self._count - 1))
        return self._VS[i].copy(), self._AS[i].copy()

    def _push(self, t_act, u: np.ndarray, z_act: np.ndarray | None = None) -> None:
        """Command u acts from t_act on (the first tick at or after it)."""
        t_act = _scalar_time(t_act)
        u = np.broadcast_to(np.asarray(u, dtype=float), (self.B, self.model.k)).copy()
        if self._count == 0:
            self.reset(t_act, None)
        while len(self._cmds) > 1 and self._cmds[-1][0] >= t_act:
            self._cmds.pop()          # overtaken: never acts
            self._acts.pop()
        self._cmds.append((t_act, u))
        self._acts.append(t_act)
        # ticks whose inputs came after t_act's tick were computed with an older command: rewind
        self._count = min(self._count, max(self._tick_of(t_act), 0) + 1)

    push = _push

    def forget_before(self, t) -> None:
        """Ticks and commands older than t - keep_s go (tick 0 moves on)."""
        t = _scalar_time(t) - self.keep_s
        drop = int(math.floor((t - self._t0) / self.model.h_s))
        if drop > 256 and drop < self._count - 1:
            n = self._count - drop
            for buf in (self._Z, self._VS, self._AS):
                buf[:n] = buf[drop:self._count].copy()
            self._count = n
            self._t0 += drop * self.model.h_s
        while len(self._cmds) > 1 and self._cmds[1][0] <= self._t0:
            self._cmds.pop(0)
            self._acts.pop(0)

    def predict(self, x0: np.ndarray, t0, t1) -> np.ndarray:
        """x(t1) from x(t0) and the commands in flight (eq. 10)."""
        x0 = np.atleast_2d(np.asarray(x0, dtype=float))
        out = self.model.shift(x0, self._shadow(t0), self._shadow(t1), _scalar_time(t1) - _scalar_time(t0))
        return out[0] if self.B == 1 and np.ndim(t0) == 0 else out


@njit(cache=True)
def _run_ticks(Z, VS, AS, i0, n, u, Ad, Bd, groups, kpa, jerk, amax, h):   # pragma: no cover (compiled)
    """n ticks on from tick i0 under the command u (B, k): the linear part (exact ZOH, Ad (k, 6,
    6), Bd (k, 6, 2) per axis) on the shaper's output held over the tick, then the shaper
    (``AutopilotModel.shape``'s rule) per group of axes ``groups`` (G, 2: first axis, count;
    ``kpa[g] <= 0``: unshaped, the command passes through)."""
    B, k = u.shape[0], u.shape[1]
    for step in range(n):
        i = i0 + step
        for b in range(B):
            for j in range(k):
                for r in range(6):
                    acc = Bd[j, r, 0] * VS[i, b, j] + Bd[j, r, 1] * AS[i, b, j]
                    for c in range(6):
                        acc += Ad[j, r, c] * Z[i, b, c * k + j]
                    Z[i + 1, b, r * k + j] = acc
            for g in range(groups.shape[0]):
                a0, cnt = groups[g, 0], groups[g, 1]
                if kpa[g] <= 0.0:
                    for j in range(a0, a0 + cnt):
                        VS[i + 1, b, j] = u[b, j]
                        AS[i + 1, b, j] = 0.0
                    continue
                mag = 0.0
                for j in range(a0, a0 + cnt):
                    VS[i + 1, b, j] = VS[i, b, j] + AS[i, b, j] * h
                    e = u[b, j] - VS[i + 1, b, j]
                    mag += e * e
                mag = math.sqrt(mag)
                p, lim = kpa[g], jerk[g]
                linear = lim / (p * p)
                if mag > linear:
                    corr = math.sqrt(2.0 * lim * (mag - 0.5 * linear))
                else:
                    corr = mag * p
                corr = min(corr, mag / h)
                scale = corr / mag if mag > 0.0 else 0.0
                if corr > amax[g]:
                    scale *= amax[g] / corr
                dn = 0.0
                for j in range(a0, a0 + cnt):
                    d = (u[b, j] - VS[i + 1, b, j]) * scale - AS[i, b, j]
                    dn += d * d
                dn = math.sqrt(dn)
                js = 1.0
                if dn > lim * h:
                    js = lim * h / dn
                for j in range(a0, a0 + cnt):
                    d = (u[b, j] - VS[i + 1, b, j]) * scale - AS[i, b, j]
                    AS[i + 1, b, j] = AS[i, b, j] + d * js
