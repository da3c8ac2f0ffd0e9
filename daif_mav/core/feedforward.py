"""The command that flies a model along a path: the feed-forward of an autopilot's velocity loop.

D-AIF's PI law on a velocity-input model commands ``v_ff - k2 e_p - k1 int e_p`` with ``v_ff`` the
target's velocity. That is the right feed-forward only if the vehicle's velocity followed its
command at once. PX4's does not: OFFBOARD velocity setpoints go straight to its velocity PID, and
against SIH's drag (MPC_XY_VEL_I_ACC 0.4 on 1 1/s of drag) it follows a ramp ``drag / I = 2.6 s``
late, its integral still pushing along the old direction for seconds after a corner. The error
then builds up until the feedback takes it out, after the turn.

A mission's path is known in advance and its speed changes and turns are bounded in
acceleration, so the command that flies the model along it can be computed before it is flown:
per axis, the model's velocity response ``G(s)`` (command to velocity), inverted and rolled off
above ``1 / ROLL_OFF_S`` to be proper, ``F(s) = 1 / (G(s) (ROLL_OFF_S s + 1)^r)`` with ``r`` the
relative degree, run over the target's velocity from the path's start and read ``r x
ROLL_OFF_S`` ahead, the roll-off's delay on a ramp (:class:`PathFeedforward`). The law then
commands ``F v_target`` in place of ``v_target``; at constant velocity that is the velocity
itself (``G(0) = 1``). Only where the autopilot does not lead its setpoint itself
(:func:`velocity_response`); a response with a zero in the right half-plane (no stable inverse)
keeps the target's velocity. Pure: numpy and scipy.signal, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg, signal

from .autopilot import IV, AutopilotModel
from .mission_paths import SmoothPath

#: the roll-off of the inverse (s): its high-frequency gain is bounded by it
ROLL_OFF_S = 0.1
#: the grid (s) the feed-forward is computed on and interpolated from
GRID_S = 0.02
#: after the path ends, how long (s) the command goes on settling the model at rest (PX4's
#: integral unwinds with the inverse's slowest pole, I / P = 0.22 1/s: 15 s is 3.3 time constants);
#: after that the target's velocity (rest)
TAIL_S = 15.0


def velocity_response(model, axis: int):
    """(A, b, c) of one axis's velocity response, command in, velocity out, where the autopilot
    passes the command straight to its loops (an autopilot model without a setpoint shaper: PX4
    OFFBOARD); None elsewhere: ArduCopter's GUIDED shaper and position loop lead their setpoint
    themselves (its model's inverse, its shaper taken in its linear range, flown on top: the sample
    mission's legs on the `arducopter` preset 0.04-0.06 m RMS against 0.07-0.08 m without, on real
    ArduCopter SITL one flight each 0.03-0.14 m against 0.03-0.15 m: no clear gain there, so not
    flown), and a dead time + lag model is no autopilot's."""
    if not isinstance(model, AutopilotModel):
        return None
    loop = model.loops[axis]
    if loop.shaped:
        return None
    Aj, Bj = loop.matrices()
    return Aj, Bj[:, 0].copy(), np.eye(Aj.shape[0])[IV]


def _krylov(A: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """An orthonormal basis (n, r) of span{b, A b, A^2 b, ...} (Arnoldi: robust where the
    powers of A are far apart in size)."""
    basis = []
    w = np.asarray(b, dtype=float)
    scale = np.linalg.norm(w)
    for _ in range(len(A)):
        for q in basis:
            w = w - (q @ w) * q
        for q in basis:       # twice: orthogonal to working precision
            w = w - (q @ w) * q
        nw = np.linalg.norm(w)
        if not nw > tol * max(scale, 1e-300):
            break
        q = w / nw
        basis.append(q)
        w = A @ q
        scale = np.linalg.norm(w)
    return np.array(basis).T


def minimal(A, b, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part of (A, b, c) that the input reaches and the output sees (a minimal realization)."""
    A, b, c = (np.asarray(x, dtype=float) for x in (A, b, c))
    T = _krylov(A, b)                        # the reachable subspace
    A1, b1, c1 = T.T @ A @ T, T.T @ b, c @ T
    S = _krylov(A1.T, c1)                    # within it, what the output sees
    return S.T @ A1 @ S, S.T @ b1, c1 @ S


def inverse_filter(A, b, c, h_s: float = GRID_S, roll_off_s: float = ROLL_OFF_S):
    """The discrete inverse of the velocity response (its transfer function's numerator and
    denominator at ``h_s``, first-order hold), rolled off, and the roll-off's delay on a ramp (r x roll_off_s: the path being known
    ahead, its table is read that much earlier); None when the response has no stable inverse."""
    A, b, c = minimal(A, b, c)
    n = len(A)
    # zeros: the finite eigenvalues of the system's pencil [[A, b], [c, 0]] - s [[I, 0], [0, 0]]
    M = np.block([[A, b[:, None]], [c[None, :], np.zeros((1, 1))]])
    N = np.zeros((n + 1, n + 1))
    N[:n, :n] = np.eye(n)
    lam = linalg.eigvals(M, N)
    z = lam[np.isfinite(lam) & (np.abs(lam) < 1e6)]
    p = np.linalg.eigvals(A)
    k = float(c @ np.linalg.matrix_power(A, n - len(z) - 1) @ b)    # the high-frequency gain
    if not (math.isfinite(k) and k != 0.0) or np.any(z.real >= -1e-9) or np.any(p.real > 1e-9):
        return None
    r = len(p) - len(z)
    roll = np.full(r, -1.0 / roll_off_s)
    # F = prod(s - p) / (k prod(s - z)) / (roll_off s + 1)^r, gain so that F(0) = 1 / G(0)
    gain = (1.0 / k) * (1.0 / roll_off_s) ** r
    # (the roots come in conjugate pairs: the realization is real up to rounding)
    Ac, Bc, Cc, Dc = (np.real(x) for x in signal.zpk2ss(p, np.concatenate((z, roll)), gain))
    Ad, Bd, Cd, Dd = signal.cont2discrete((Ac, Bc, Cc, Dc), h_s, method="foh")[:4]
    num, den = signal.ss2tf(Ad, Bd, Cd, Dd)
    return np.ravel(num), np.ravel(den), r * roll_off_s


class PathFeedforward:
    """The feed-forward commands of one model (:func:`inverse_filter` per axis group), along
    the paths it is asked about: each path's table is computed once, over its whole duration
    (from rest at its start), and interpolated."""

    def __init__(self, model, n_axes: int = 3):
        self.n_axes = n_axes
        self.filters = []
        for j in range(n_axes):
            response = velocity_response(model, j)
            self.filters.append(None if response is None else inverse_filter(*response))
        self._tables: dict = {}

    @property
    def active(self) -> bool:
        return any(f is not None for f in self.filters)

    def table(self, path) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,), command velocity (N, k)) of ``path`` (a SmoothPath: its own time from 0)."""
        key = id(path)
        got = self._tables.get(key)
        if got is not None and got[0] is path:
            return got[1], got[2]
        t = np.arange(0.0, path.duration_s + TAIL_S, GRID_S)
        k = path.n_axes
        v = path.velocities(t)
        u = v.copy()
        for j in range(min(k, self.n_axes)):
            f = self.filters[j]
            if f is None:
                continue
            num, den, lead_s = f
            out = signal.lfilter(num, den, v[:, j])
            lead = int(round(lead_s / GRID_S))   # the roll-off's delay taken out: read ahead
            u[:len(t) - lead, j] = out[lead:]
            u[len(t) - lead:, j] = out[-1]
        if len(self._tables) > 16:
            self._tables.pop(next(iter(self._tables)))
        self._tables[key] = (path, t, u)
        return t, u

    def prepare(self, path) -> None:
        """Compute the tables of ``path`` and of its parts now (when it is set, not in a step)."""
        if isinstance(path, SmoothPath):
            self.table(path)
        for part in (getattr(path, "path", None), getattr(path, "approach", None)):
            if part is not None:
                self.prepare(part)

    def velocity(self, path, t: float) -> np.ndarray | None:
        """The command velocity (k,) at path time ``t`` (None: not a path with a table)."""
        tab_t, tab_u = self.table(path)
        if t <= 0.0:
            return tab_u[0].copy()
        if t >= tab_t[-1]:
            return None
        i = min(int(t / GRID_S), len(tab_t) - 2)
        w = min(max((t - tab_t[i]) / GRID_S, 0.0), 1.0)
        return tab_u[i] * (1.0 - w) + tab_u[i + 1] * w

    def command(self, path, t: float) -> np.ndarray | None:
        """The command velocity of ``path`` (a SmoothPath, or an ApproachedPath of them) at the
        time ``t`` its ``state`` is asked for; None for a path without bounded accelerations
        (a polyline at constant speed, an endless line): the target's velocity stands."""
        part = getattr(path, "part", None)
        if part is not None:
            sub, ts = part(t)
            return self.command(sub, ts)
        if isinstance(path, SmoothPath):
            return self.velocity(path, t - path.t0_s)
        return None
