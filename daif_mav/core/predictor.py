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

import numpy as np

from .models import LTIModel, all_true, any_true


class CommandLine:
    """Commands and the instants they take effect, per row of a batch of B flights stepped
    together: what acts when. The predictor's command buffer and the plant's input delay line.

    Times are a float (every row) or an array (B,); commands (B, m). A command whose activation
    precedes buffered ones (a shorter delay) overtakes them: they never act (their entries
    collapse onto the new activation time).
    """

    def __init__(self, m: int, batch: int = 1, keep_s: float = 0.0, n_shadow: int = 0):
        self.m, self.B, self.keep_s, self._n_shadow = int(m), int(batch), float(keep_s), int(n_shadow)
        self._rows = np.arange(self.B)
        self._cap = 64
        self.clear()

    def _allocate(self, t: np.ndarray, u: np.ndarray, z: np.ndarray) -> None:
        """Install the buffers (B, cap, ...) and their flat views (B * cap, ...): entry j of
        row r is flat entry ``_base[r] + j`` (one ``take`` per lookup instead of a 2-D gather)."""
        self._t, self._u, self._z = t, u, z
        self._cap = t.shape[1]
        rows = t.shape[0] * t.shape[1]
        self._tf, self._uf, self._zf = (a.reshape((rows,) + a.shape[2:]) for a in (t, u, z))
        self._base = self._rows * self._cap

    def __len__(self) -> int:
        return self._n

    @property
    def start(self) -> float:
        """The oldest time a lookup may ask for (the latest over the rows)."""
        return float(self._t[:, 0].max()) if self._n else float("inf")

    def clear(self) -> None:
        """Forget every command (the next push or reset starts a new history)."""
        B, cap = self.B, self._cap
        self._allocate(np.full((B, cap), np.inf), np.zeros((B, cap, self.m)),
                       np.zeros((B, cap, self._n_shadow)))
        self._n = 0
        self._hint = np.zeros(B, dtype=np.int64)
        self._forget = None

    def reset(self, t, u: np.ndarray | None = None) -> None:
        """Forget all commands; ``u`` (default zero) acts from t on."""
        self.clear()
        t = np.broadcast_to(np.asarray(t, dtype=float), (self.B,))
        if not np.all(np.isfinite(t)):
            raise ValueError(f"t must be finite, got {t if self.B > 1 else float(t[0])}")
        self._t[:, 0] = t
        if u is not None:
            self._u[:, 0] = u
        self._n = 1

    def _find(self, t) -> int | np.ndarray:
        """Per row, the index of the command acting at t (the last activation <= t): one int
        when it is the same for every row."""
        last, T = self._n - 1, self._t
        if last < 0:
            raise ValueError("no commands: call reset() or push() first")
        if self.B == 1:   # one row: its flat view is the row
            t0 = float(t) if not isinstance(t, np.ndarray) else float(t[0])
            row = self._tf
            if t0 >= row[last]:
                return last
            j = min(int(self._hint[0]) + 1, last)   # one entry on from the last answer, usually
            if not (row[j] <= t0 < row[j + 1]):
                j = int(np.searchsorted(row[:last + 1], t0, side="right")) - 1
                if j < 0:
                    self._too_old(t0)
            self._hint[0] = j
            return j
        if all_true(t >= T[:, last]):
            return last
        return self._find_rows(t, last)

    def _find_rows(self, t, last: int) -> np.ndarray:
        """``_find`` for a batch: each row's answer walks from one entry on from its last one
        (on a lockstep loop every row moves on by one entry per lookup), then, if a row is still
        not there after four moves, a bisection per row."""
        T, tf, base = self._t, self._tf, self._base
        j = np.minimum(self._hint + 1, last)
        moved_back = False
        for _ in range(4):
            i = base + j
            fwd = tf.take(i + 1) <= t     # T is padded with inf past the newest command
            back = tf.take(i) > t
            any_back = any_true(back)
            if not (any_back or any_true(fwd)):
                if moved_back and j.min() < 0:
                    self._too_old(float(np.min(t)))
                self._hint = j
                return j
            moved_back = moved_back or any_back
            j = j + fwd - back
        j = np.array([int(np.searchsorted(T[r, :last + 1], tr, side="right")) - 1
                      for r, tr in zip(self._rows, np.broadcast_to(t, (self.B,)))])
        if j.min() < 0:
            self._too_old(float(np.min(t)))
        self._hint = j
        return j

    def _too_old(self, t: float):
        raise ValueError(f"time {t:.6f} s is older than the command history "
                         f"(starts at {self.start:.6f} s)")

    def _take(self, flat: np.ndarray, j) -> np.ndarray:
        """Entry j (an int, or one per row) of every row of a buffer given by its flat view."""
        return flat[j::self._cap] if isinstance(j, int) else flat.take(self._base + j, axis=0)

    def _since(self, t, j):
        """t - (activation time of entry j) per row; a float for one flight asked at a float
        time (the float fast path of the models' closed forms)."""
        if self.B == 1 and not isinstance(t, np.ndarray) and isinstance(j, int):
            return t - float(self._tf[j])
        return t - self._take(self._tf, j)

    def command_at(self, t) -> np.ndarray:
        """The command acting at time t, (B, m)."""
        return self._take(self._uf, self._find(t))

    def _push(self, t_act, u: np.ndarray, z_act: np.ndarray | None = None) -> None:
        """Command u (B, m) acts from t_act on, until the next push."""
        if self._n == 0:
            self.reset(t_act, u)
            return
        if self.B == 1 and not isinstance(t_act, np.ndarray):   # one flight: a float compare
            over = None
            overtaking = t_act <= self._tf[self._n - 1]
        else:
            over = t_act <= self._t[:, self._n - 1]
            overtaking = any_true(over)
        if overtaking:
            over = np.ones(1, dtype=bool) if over is None else over
            z_act = self._overtake(np.broadcast_to(np.asarray(t_act, dtype=float), (self.B,)), over, z_act)
        if self._n == self._cap - 1:   # one spare slot: the inf that ends every row
            self._make_room()
        i = self._n
        if self.B == 1 and not isinstance(t_act, np.ndarray):   # one flight: the flat views are the row
            self._tf[i], self._uf[i] = t_act, u
            if z_act is not None:
                self._zf[i] = z_act
        else:
            self._t[:, i] = t_act
            self._u[:, i] = u
            if z_act is not None:
                self._z[:, i] = z_act
        self._n = i + 1

    def _overtake(self, t_act: np.ndarray, over: np.ndarray, z_act):
        """The overtaken commands of each row collapse onto t_act; returns z_act."""
        last, T = self._n - 1, self._t
        for r in np.flatnonzero(over):
            i = int(np.searchsorted(T[r, :last + 1], t_act[r], side="left"))
            T[r, i:last + 1] = t_act[r]
            z_act = self._restart_shadow(r, i, t_act[r], z_act)
        self._hint = np.minimum(self._hint, last)
        return z_act

    def _restart_shadow(self, r: int, i: int, t: float, z_act):
        """Hook for the predictor: the shadow of a command that overtook entries i.. of row r."""
        return z_act

    def _make_room(self) -> None:
        """Drop what no lookup from ``forget_before``'s time on needs, or grow."""
        n = self._n
        keep = 0
        if self._forget is not None:
            # per row, the entry acting at the forget time: the number of activations <= it, - 1
            # (the rows are sorted: a bisection's answer, for all rows at once)
            tf = np.broadcast_to(self._forget - self.keep_s, (self.B,))
            keep = max(0, int(np.count_nonzero(self._t[:, :n] <= tf[:, None], axis=1).min()) - 1)
        fills = ((self._t, np.inf), (self._u, 0.0), (self._z, 0.0))
        if keep < self._cap // 4:  # not enough to drop: grow
            bufs = []
            for old, fill in fills:
                new = np.full((self.B, 2 * self._cap) + old.shape[2:], fill)
                new[:, :n - keep] = old[:, keep:n]
                bufs.append(new)
            self._allocate(*bufs)
        else:                      # drop in place: the kept entries move to the front
            for buf, fill in fills:
                buf[:, :n - keep] = buf[:, keep:n].copy()
                buf[:, n - keep:n] = fill
        self._n = n - keep
        self._hint = np.clip(self._hint - keep, 0, max(self._n - 1, 0))

    def forget_before(self, t) -> None:
        """History older than what lookups at or after ``t - keep_s`` need may go."""
        self._forget = t   # minus keep_s when room is made (rarely): no arithmetic per step

    def pieces(self, t0: float, t1: float, floats: bool = False):
        """Yield (start, duration, command) per row covering [t0, t1], split at activations:
        start (B,) or a float, duration (B,) (zero once a row is done), command (B, m).
        Slivers under 1e-12 s (float rounding of activation times) are dropped. ``floats``
        (one row only): durations as floats, the fast path of the models' closed forms."""
        j = self._find(t0)
        cur = t0
        if floats:
            T = self._t[0]
            while True:
                nxt = float(T[j + 1])
                end = min(nxt, t1)
                dur = end - cur
                yield cur, (dur if dur > 1e-12 else 0.0), self._u[:, j]
                if nxt >= t1:
                    return
                cur, j = max(cur, end), j + 1
        i = self._base + j   # flat indices: row r's entry j is i[r]
        while True:
            nxt = self._tf.take(i + 1)
            end = np.minimum(nxt, t1)
            dur = end - cur
            yield cur, np.where(dur > 1e-12, dur, 0.0), self._uf.take(i, axis=0)
            more = nxt < t1
            if not any_true(more):
                return
            cur = np.maximum(cur, end)
            i = i + more


class DelayPredictor(CommandLine):
    """The command buffer plus eq. 10 predictions over it (the shadow model z at each
    command's activation), for one flight or a batch (see :class:`CommandLine`).

    Args:
        model: the nominal model (A, B) the prediction uses.
        keep_s: how much command history before the newest prediction start to keep.
        batch: the number of rows B.

    The public methods answer in the caller's shape: one flight gets (n,) vectors back.

    The link is modelled as order-keeping at the estimated delay: each command acts from its
    activation until the next one's. Real ArduCopter and PX4 SITL, and the emulator, act on
    setpoints in arrival order and never reject one for its timestamp (measured with
    ``tools/check_reorder.py``; README, "The SITL emulator"). An overtaken command (the delay
    estimate shrank) never acts in the prediction: the frames queued behind a congestion that
    clears arrive in a burst. On a link that reorders frames, a late older setpoint acts until
    the next arrives; that is an input error the prediction cannot see.
    """

    def __init__(self, model: LTIModel, keep_s: float = 0.1, batch: int = 1):
        self.model = model
        super().__init__(model.m, batch, keep_s, model.n)

    def _shadow(self, t) -> np.ndarray:
        """z(t) per row, (B, n)."""
        j = self._find(t)
        if isinstance(j, int):
            return self.model.propagate(self._take(self._zf, j), self._take(self._uf, j), self._since(t, j))
        i = self._base + j   # one flat index for the three buffers
        return self.model.propagate(self._zf.take(i, axis=0), self._uf.take(i, axis=0), t - self._tf.take(i))

    def _push(self, t_act, u: np.ndarray, z_act: np.ndarray | None = None) -> None:
        """``z_act`` is ``_shadow(t_act)`` if the caller has it (else computed here)."""
        if z_act is None and self._n:
            last = self._n - 1
            z_act = self.model.propagate(self._z[:, last], self._u[:, last], self._since(t_act, last))
        super()._push(t_act, u, z_act)

    def _restart_shadow(self, r: int, i: int, t: float, z_act):
        z_act = np.array(z_act, dtype=float)
        if i == 0:             # every buffered command overtaken: a new history
            z_act[r] = 0.0
        else:                  # from the last command activated before t
            z_act[r] = self.model.propagate(self._z[r, i - 1], self._u[r, i - 1], t - self._t[r, i - 1])
        return z_act

    # -- the one-flight (or batch) interface ----------------------------------------------------
    def _out(self, t, arr: np.ndarray) -> np.ndarray:
        return arr[0] if self.B == 1 and np.ndim(t) == 0 else arr

    def push(self, t_act, u: np.ndarray, z_act: np.ndarray | None = None) -> None:
        """Command ``u`` acts from ``t_act`` until the next push (see the class docstring for a
        command that overtakes buffered ones). ``z_act``, if given, is ``shadow(t_act)``."""
        self._push(t_act, np.asarray(u, dtype=float), z_act)

    def command_at(self, t) -> np.ndarray:
        """The command acting at time t."""
        return self._out(t, super().command_at(t))

    def shadow(self, t) -> np.ndarray:
        """z(t): the command-driven shadow model at time t."""
        return self._out(t, self._shadow(t))

    def gamma(self, t0, t1) -> np.ndarray:
        """Gamma(t0 -> t1) = int_{t0}^{t1} e^{A (t1 - s)} B a_act(s) ds (eq. 10)."""
        self._check_window(t0, t1)
        return self._out(t0, self._shadow(t1) - self.model.free(self._shadow(t0), t1 - t0))

    def predict(self, x0: np.ndarray, t0, t1) -> np.ndarray:
        """x(t1) from x(t0) and the commands acting in between (eq. 10)."""
        self._check_window(t0, t1)
        return self._out(t0, self.model.shift(x0, self._shadow(t0), self._shadow(t1), t1 - t0))

    @staticmethod
    def _check_window(t0, t1) -> None:
        if not np.all(t1 >= t0):  # also catches NaN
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
