"""The true plant's step (:class:`sim.plants.Plant`) as compiled kernels over a leading batch
axis (numba, cached on disk): the input delay line's lookup, the exact zero-order-hold
propagation over the pieces the activations split a step into, the external acceleration
(disturbance windows, the paper's yaw-rate coupling) and the process noise.

Per row r, a step [t0, t1] is cut at the activations of the row's commands (times ``T[r]``,
commands ``U[r]``: :class:`daif_mav.core.predictor.CommandLine`'s buffers, padded with inf
past the newest); each piece is propagated exactly under its command plus the external
acceleration at the piece's start over b (an acceleration d on v' = -lam v + b u is the input
u + d / b). Slivers under 1e-12 s (float rounding of activation times) are stepped as zero
length. The arithmetic is the closed form of :func:`daif_mav.core.kernels.propagate`.
"""

from __future__ import annotations

import numpy as np

from daif_mav.core import kernels as kn
from daif_mav.core.kernels import njit


def model_parameters(model) -> np.ndarray:
    """The parameter vector the per-axis closed forms read (:mod:`daif_mav.core.kernels`): the
    number of axes, lam and b of an :class:`~daif_mav.core.models.AxisModel`."""
    P = np.zeros(kn.HDR)
    P[kn.K], P[kn.N], P[kn.M] = model.n_axes, 2 * model.n_axes, model.n_axes
    P[kn.LAM], P[kn.BGAIN] = model.lam, model.b
    return P


@njit(cache=True)
def windows_at(r, t, start, end, acc, out):   # pragma: no cover (compiled)
    """out = the sum over row r's disturbance windows of (start <= t < end) * acceleration, in
    window order; whether any window is on."""
    k = out.shape[0]
    on_any = False
    for w in range(start.shape[1]):
        on = 1.0 if start[r, w] <= t < end[r, w] else 0.0
        on_any = on_any or on != 0.0
        for a in range(k):
            v = on * acc[r, w, a]
            out[a] = v if w == 0 else out[a] + v
    return on_any


@njit(cache=True)
def windows_rows(t, start, end, acc, out):   # pragma: no cover (compiled)
    """:func:`windows_at` of every row at its time t[r] into out (B, k); whether any is on."""
    on_any = False
    for r in range(out.shape[0]):
        on_any = windows_at(r, t[r], start, end, acc, out[r]) or on_any
    return on_any


@njit(cache=True)
def external(r, t, x, start, end, acc, yaw, out):   # pragma: no cover (compiled)
    """out = row r's external acceleration at t (state x): its disturbance windows plus the
    yaw coupling phi_dot (-v_y, v_x), phi_dot = yaw t (eq. 18's turn terms); whether any."""
    k = out.shape[0]
    have = windows_at(r, t, start, end, acc, out)
    if yaw != 0.0 and k >= 2:
        rate = yaw * t
        c0, c1 = (rate * -1.0) * x[k + 1], (rate * 1.0) * x[k]
        if have:
            out[0] += c0
            out[1] += c1
            for a in range(2, k):
                out[a] += 0.0
        else:
            out[0], out[1] = c0, c1
            for a in range(2, k):
                out[a] = 0.0
        have = True
    return have


@njit(cache=True)
def external_rows(t, X, start, end, acc, yaw, out):   # pragma: no cover (compiled)
    """:func:`external` of every row at time t into out (B, k) (zero where there is none)."""
    for r in range(X.shape[0]):
        if not external(r, t, X[r], start, end, acc, yaw, out[r]):
            out[r, :] = 0.0


@njit(cache=True)
def step(P, X, T, U, hint, n, t0, t1, start, end, acc, yaw, noise, scale, last):   # pragma: no cover
    """Advance every row of X (B, 2k) in place from t0 to t1 (module docstring); ``noise``
    (B, k) times ``scale`` is the step's zero-order-hold noise acceleration (none when scale is
    0); ``last`` gets the command acting at t1. Returns -1, or the first row whose history
    starts after t0."""
    k, b = int(P[kn.K]), P[kn.BGAIN]
    noisy = scale > 0.0
    a_ext = np.empty(k)
    w = np.empty(k)
    for r in range(X.shape[0]):
        j = kn.find(T, hint, r, n, t0)
        if j < 0:
            return r
        x = X[r]
        cur = t0
        while True:
            nxt = T[r, j + 1]
            end_ = min(nxt, t1)
            dur = end_ - cur
            if not dur > 1e-12:
                dur = 0.0
            have = external(r, cur, x, start, end, acc, yaw, a_ext)
            if noisy:
                for a in range(k):
                    a_ext[a] = a_ext[a] + noise[r, a] * scale if have else noise[r, a] * scale
                have = True
            if have:
                for a in range(k):
                    w[a] = U[r, j, a] + (a_ext[a] if b == 1.0 else a_ext[a] / b)
            else:
                w[:] = U[r, j]
            kn.propagate(P, x, w, dur, x)
            if nxt >= t1:
                break
            cur = max(cur, end_)
            j += 1
        last[r] = U[r, j]
    return -1
