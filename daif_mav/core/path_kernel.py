"""The tracking errors against a path's straight pieces (:mod:`daif_mav.core.paths`) as compiled
functions (numba, cached on disk), for one point or every row of a batch: the signed cross-track
offset from an endless line (the paper's D(t), left of travel positive) and the along-track
distance ahead of the moving target point."""

from __future__ import annotations

from .kernels import njit


@njit(cache=True)
def line_offset(a0, a1, d0, d1, p0, p1):   # pragma: no cover (compiled)
    """D = d x (p - a) of the point (p0, p1) from the line through (a0, a1) along the unit
    horizontal direction (d0, d1)."""
    return d0 * (p1 - a1) - d1 * (p0 - a0)


@njit(cache=True)
def line_offsets(a0, a1, d0, d1, P, out):   # pragma: no cover (compiled)
    """:func:`line_offset` of every row of P (N, >= 2) into out (N,)."""
    for i in range(P.shape[0]):
        out[i] = line_offset(a0, a1, d0, d1, P[i, 0], P[i, 1])


@njit(cache=True)
def along(tx, ty, d0, d1, norm, p0, p1):   # pragma: no cover (compiled)
    """How far (p0, p1) is ahead of the target point (tx, ty) along the direction (d0, d1) of
    horizontal norm ``norm`` (0: no horizontal direction, no distance)."""
    if not norm > 0:
        return 0.0
    return ((p0 - tx) * d0 + (p1 - ty) * d1) / norm


@njit(cache=True)
def alongs(tx, ty, d0, d1, norm, P, out):   # pragma: no cover (compiled)
    """:func:`along` of every row of P (N, >= 2) into out (N,)."""
    for i in range(P.shape[0]):
        out[i] = along(tx, ty, d0, d1, norm, P[i, 0], P[i, 1])


@njit(cache=True)
def line_states(a, vel, t0, t, out):   # pragma: no cover (compiled)
    """out (N, 2k) = the target state [a + vel (t - t0), vel] on an endless line at each time t (N,),
    when every t is after t0 (returns whether; out untouched otherwise)."""
    k = a.shape[0]
    for i in range(t.shape[0]):
        if not t[i] > t0:
            return False
    for i in range(t.shape[0]):
        h = t[i] - t0
        for j in range(k):
            out[i, j] = a[j] + vel[j] * h
            out[i, k + j] = vel[j]
    return True
