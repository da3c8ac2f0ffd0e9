"""The offline closed loop's work between two controller steps (:func:`sim.closed_loop.simulate_batch`)
as one compiled kernel over the batch's rows (numba, cached on disk): the record's metrics (the
cross- and along-track errors, their sums after the settling time, the peak in the disturbance
window), the command's push into the plant's input delay line, the plant's step
(:func:`sim.plant_kernel.step`), the control energy, the divergence check and the next
measurement y = C x + noise.

The running sums of every row sit in ``A`` (FIELDS, B); a row that diverges keeps, in ``F``,
the sums and the clamp count it had then.
"""

from __future__ import annotations

import math

from daif_mav.core import kernels as kn
from daif_mav.core.kernels import njit
from daif_mav.core.path_kernel import along, line_offset

from . import plant_kernel

#: the rows of A: sums of D^2, along^2, spe^2, free energy and u^2 dt; max |D|, peak |D| in the
#: window, whether the window was seen, the count of settled records
D2, A2, SPE2, FE, E, MAX, PEAK, WIN, N = range(9)
FIELDS = 9


@njit(cache=True)
def _nan_max(a, b):   # pragma: no cover (compiled)
    """np.maximum's: NaN if either is."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit(cache=True)
def sensory_error(Y, Bel, C, r):   # pragma: no cover (compiled)
    """|y - C x| of row r's measurement Y[r] and belief Bel[r] (the SPE)."""
    s = 0.0
    for i in range(Y.shape[1]):
        cx = 0.0
        for j in range(Bel.shape[1]):
            cx += Bel[r, j] * C[i, j]
        e = Y[r, i] - cx
        s = e * e if i == 0 else s + e * e
    return math.sqrt(s)


@njit(cache=True)
def metrics(X, k, t, settled, win0, win1, line, D, frame, tgt, Y, Bel, C, spe, fe, has_belief, Al,
            A):   # pragma: no cover (compiled)
    """The record at t of every row (state X before the step): D (B,) its cross-track error
    (computed here from the line ``frame`` (a0, a1, d0, d1) when ``line``, else given), Al (B,)
    its along-track error from ``tgt`` (:meth:`WaypointPath.along_frame`), with ``has_belief``
    spe (B,) its SPE from the controller's y, belief and C, and the sums (fe (B,): its free
    energy)."""
    for r in range(X.shape[0]):
        x = X[r]
        if has_belief:
            spe[r] = sensory_error(Y, Bel, C, r)
        if line:
            D[r] = line_offset(frame[0], frame[1], frame[2], frame[3], x[0], x[1])
        d = D[r]
        Al[r] = along(tgt[0], tgt[1], tgt[2], tgt[3], tgt[4], x[0], x[1])
        if settled:
            A[D2, r] += d * d
            A[A2, r] += Al[r] * Al[r]
            A[N, r] += 1.0
            A[MAX, r] = _nan_max(A[MAX, r], abs(d))
            if has_belief:
                A[SPE2, r] += spe[r] * spe[r]
                A[FE, r] += fe[r]
        if win0[r] <= t <= win1[r]:
            A[PEAK, r] = _nan_max(A[PEAK, r], abs(d))
            A[WIN, r] = 1.0


@njit(cache=True)
def account(X, t, dt, u, check, lim, alive, diverged_at, A, F, sat, sat_frozen):   # pragma: no cover
    """After the plant's step from t: add each row's u^2 dt to its energy; with ``check``, mark
    the rows whose state X left |x| < lim or whose command u is not finite as diverged at t
    (their sums and clamp counts frozen into F and sat_frozen)."""
    B, k = X.shape[0], u.shape[1]
    for r in range(B):
        s = 0.0
        for a in range(k):
            s = u[r, a] * u[r, a] if a == 0 else s + u[r, a] * u[r, a]
        A[E, r] += s * dt
    if not check:
        return
    for r in range(B):
        ok = True
        for i in range(X.shape[1]):
            v = X[r, i]
            if not (math.isfinite(v) and abs(v) < lim):
                ok = False
        for a in range(k):
            if not math.isfinite(u[r, a]):
                ok = False
        if alive[r] and not ok:
            diverged_at[r] = t
            alive[r] = False
            F[:, r] = A[:, r]
            sat_frozen[r] = sat[r]


@njit(cache=True)
def advance(Pm, X, T, U, Z, hint, n, t_plant, dt, t_act, u, start, end, acc, yaw, noise, scale, last, t,
            check, lim, alive, diverged_at, A, F, sat, sat_frozen, CT, obs_noise, Y):   # pragma: no cover
    """After the controller's step at t: push each row's command u (B, k) to act from t_act
    (B,), step the plant (X, its delay line T/U/Z/hint with n commands) from its time t_plant
    to t_plant + dt (:func:`sim.plant_kernel.step`), :func:`account` for it, then Y = X C^T +
    obs_noise for the next step. Returns -1, or the first row whose history starts after
    t_plant (nothing stepped past the pushes)."""
    B = X.shape[0]
    no_axes = Pm.copy()
    no_axes[kn.K] = 0.0     # the plant's line keeps no shadow: push collapses and stores only
    for r in range(B):
        kn.push(no_axes, T, U, Z, hint, r, n, t_act[r], u[r], Z[r, n])
    bad = plant_kernel.step(Pm, X, T, U, hint, n + 1, t_plant, t_plant + dt, start, end, acc, yaw, noise,
                            scale, last)
    if bad >= 0:
        return bad
    account(X, t, dt, u, check, lim, alive, diverged_at, A, F, sat, sat_frozen)
    p = Y.shape[1]
    for r in range(B):
        for i in range(p):
            s = 0.0
            for j in range(X.shape[1]):
                s += X[r, j] * CT[j, i]
            Y[r, i] = s + obs_noise[r, i]
    return -1
