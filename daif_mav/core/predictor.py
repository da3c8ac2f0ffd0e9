"""State prediction over the delay horizon (paper eq. 10, with its Gamma integral).

x(t1) = e^{A (t1 - t0)} x(t0) + Gamma,  Gamma = int_{t0}^{t1} e^{A (t1 - s)} B a_act(s) ds

where a_act(s) is the command acting at time s (a command sent at t acts from t + delay).

The Gamma integral is kept as a running quantity: a *shadow model* z, driven by the commands
only (z = 0 at the first command), is advanced exactly from command to command
(z_{j+1} = phi1(d) z_j + phi1(d) phi2(d) a_j, d = the time between activations). Because the
model is linear, Gamma over any window is z(t1) - e^{A (t1 - t0)} z(t0), so

    x(t1) = e^{A (t1 - t0)} (x(t0) - z(t0)) + z(t1).

This is the paper's phi1/phi2 sum evaluated incrementally: its first, partial piece of length
T - eta (the fractional delay) and its whole pieces of length T fall out of the two end
evaluations. A step that varies from sample to sample, a delay that is not a multiple of the
step and a delay that changes at run time need nothing special, and the cost of a prediction
does not grow with the number of buffered commands (a constant number of exponentials plus a
bisection over the buffered activation times).
"""

from __future__ import annotations

import bisect

import numpy as np

from .models import LTIModel, check_finite


class DelayPredictor:
    """Buffer of commands with their activation times, and eq. 10 predictions over it.

    Args:
        model: the nominal model (A, B) the prediction uses.
        keep_s: how much command history before the newest prediction start to keep.
    """

    def __init__(self, model: LTIModel, keep_s: float = 0.1):
        self.model = model
        self.keep_s = float(keep_s)
        self._times: list[float] = []
        self._z: list[np.ndarray] = []
        self._u: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._times)

    @property
    def start(self) -> float:
        """The oldest time a prediction may start from."""
        return self._times[0] if self._times else float("inf")

    def clear(self) -> None:
        """Forget every command (the next push or reset starts a new history)."""
        self._times, self._z, self._u = [], [], []

    def reset(self, t: float, u: np.ndarray | None = None) -> None:
        """Forget all commands; ``u`` (default zero) acts from t on."""
        u = np.zeros(self.model.m) if u is None else np.array(u, dtype=float)
        self._times = [check_finite("t", t)]
        self._z = [np.zeros(self.model.n)]
        self._u = [u]

    def push(self, t_act: float, u: np.ndarray, z_act: np.ndarray | None = None) -> None:
        """Command ``u`` acts from ``t_act`` until the next push.

        A command whose activation precedes the newest buffered one (the delay estimate shrank)
        overtakes it: the predictor drops the overtaken commands. Real autopilots (ArduCopter,
        PX4; AUTOPILOTS.md) and the emulator apply setpoints in arrival order, so on a link that
        keeps order the overtaken command does act, briefly, before the newer one arrives: the
        prediction is off by that command's effect over the gap (issue 12 measured 0.18-0.40 of a
        unit command under reordering). ``z_act``, if given, is ``shadow(t_act)`` already computed.
        """
        if not self._times:
            self.reset(t_act, u)
            return
        times = self._times
        if t_act <= times[-1]:
            i = bisect.bisect_left(times, t_act)
            if i == 0:
                self.reset(t_act, u)
                return
            del times[i:], self._z[i:], self._u[i:]
            z_act = None
        z = z_act if z_act is not None else self.model.propagate(self._z[-1], self._u[-1], t_act - times[-1])
        times.append(t_act)
        self._z.append(z)
        self._u.append(u.copy() if isinstance(u, np.ndarray) else np.array(u, dtype=float))

    def command_at(self, t: float) -> np.ndarray:
        """The command acting at time t."""
        return self._u[self._index(t)]

    def _index(self, t: float) -> int:
        i = bisect.bisect_right(self._times, t) - 1
        if i < 0:
            raise ValueError(
                f"time {t:.6f} s is older than the command history (starts at {self._times[0]:.6f} s)")
        return i

    def shadow(self, t: float) -> np.ndarray:
        """z(t): the command-driven shadow model at time t."""
        if not self._times:
            raise ValueError("the predictor has no commands: call reset() or push() first")
        i = self._index(t)
        return self.model.propagate(self._z[i], self._u[i], t - self._times[i])

    def gamma(self, t0: float, t1: float) -> np.ndarray:
        """Gamma(t0 -> t1) = int_{t0}^{t1} e^{A (t1 - s)} B a_act(s) ds (eq. 10)."""
        self._check_window(t0, t1)
        return self.shadow(t1) - self.model.free(self.shadow(t0), t1 - t0)

    def predict(self, x0: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """x(t1) from x(t0) and the commands acting in between (eq. 10)."""
        self._check_window(t0, t1)
        return self.model.shift(x0, self.shadow(t0), self.shadow(t1), t1 - t0)

    def forget_before(self, t: float) -> None:
        """Drop history not needed for predictions starting at or after ``t - keep_s``."""
        i = bisect.bisect_right(self._times, t - self.keep_s) - 1
        if i > 32:  # amortised: keeps pushes and lookups O(1) on average
            del self._times[:i], self._z[:i], self._u[:i]

    @staticmethod
    def _check_window(t0: float, t1: float) -> None:
        if not t1 >= t0:  # also catches NaN
            raise ValueError(f"prediction horizon must be >= 0, got t0={t0!r}, t1={t1!r}")


def gamma_phi_sum(model: LTIModel, T: float, eta: float, commands: list[np.ndarray]) -> np.ndarray:
    """The paper's Gamma expansion, literally, for a uniform step T and fractional delay eta.

    With tau = N T - eta (0 <= eta < T) and the N commands that act over the window, oldest
    first (the first acts for T - eta, the others for T each):

        Gamma = phi1(NT - eta) phi2(T - eta) a_1 + phi1((N-1)T) phi2(T) a_2 + ... + phi1(T) phi2(T) a_N

    (the paper prints the second factor as phi1(NT - 1): it must be phi1((N - 1)T)). Used as
    the reference that :class:`DelayPredictor` is tested against.
    """
    if not 0.0 <= eta < T:
        raise ValueError(f"eta must be in [0, T), got eta={eta}, T={T}")
    N = len(commands)
    if N < 1:
        raise ValueError("need at least one command")
    total = model.phi1(N * T - eta) @ model.phi2(T - eta) @ np.asarray(commands[0], dtype=float)
    for j in range(1, N):
        total = total + model.phi1((N - j) * T) @ model.phi2(T) @ np.asarray(commands[j], dtype=float)
    return total
