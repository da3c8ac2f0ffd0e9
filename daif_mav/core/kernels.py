"""The compiled per-row arithmetic of a step, shared by every kernel (numba, cached on disk).

Each function works on row ``r`` of arrays with a leading batch axis, so one flight is a batch
of one and a sweep or a fleet runs the same source over its rows. What is here:

* the per-axis model's closed forms (:class:`daif_mav.core.models.AxisModel`): ``gains`` (e^{-lam
  dt}, g1, g2), ``propagate`` (x(t + dt) under a held input: eq. 10 for one piece), ``shift``
  (e^{A dt} (x - z0) + z1: eq. 10 with the predictor's shadow model) and ``free`` (e^{A dt} x);
* the command line (:class:`daif_mav.core.predictor.CommandLine`): ``find`` (the command acting
  at t), ``shadow`` (the shadow model z(t) of eq. 10's Gamma) and ``push`` (a command and its
  activation, overtaken ones collapsed);
* the delay-feedback PI law (eq. 13-14) with its clamp and anti-windup, the control flow's exact
  step (eq. 15) and one Gaussian term of the free energy (eq. 15).

The parameter vector ``P`` of a controller (:func:`daif_mav.core.compiled.parameters`) holds its
constants at the indices named below; its arrays follow the header.
"""

from __future__ import annotations

import math

import numpy as np

try:
    from numba import njit
except ImportError:  # pragma: no cover
    def njit(*_a, **_k):
        return lambda f: f

LOG_2PI = math.log(2.0 * math.pi)

# -- the header of P (floats; flags are 0.0 / 1.0) ------------------------------------------------
K, N, NP, M, LAM, BGAIN, ACCEL, K1, K2, MAXCMD, FF, CLOSED, PHI, KAPPA_X = range(14)
LD_STATE, LD_OBS, LD_CTRL, P_UNIFORM, P_SCALAR, LAG = range(14, 20)
# daif+ (the hidden cause, its gates, the adaptive precisions)
KAPPA_D, RW, ADAPT_D, RULE, D_TIME, POWER, MAX_F, BIAS_T, BIAS_Z, MODEL_ERR = range(20, 30)
CALM_T, RW_CAP, FLIPS, FLIP_WIN, D_FF, MAX_D, ADAPT_P, ADAPT_T, P_BOUND, GIVEN = range(30, 40)
HDR = 40
# meta (int64): the command line's count, an error code and its row, whether to check, first step
MN, MERR, MROW, MCHECK, MFIRST = range(5)
# error codes
E_NONE, E_NONFINITE, E_TIME, E_AHEAD, E_BACK, E_OLD = range(6)


@njit(cache=True)
def arrays(P):   # pragma: no cover (compiled)
    """Offsets of P's arrays: pi_state (n), pi_obs (p), pi_control (m), rate (m), p_diag (n),
    w_prior (n), w_obs (n; 0 where a component is not measured)."""
    n, p, m = int(P[N]), int(P[NP]), int(P[M])
    o_ps = HDR
    o_po = o_ps + n
    o_pc = o_po + p
    o_rate = o_pc + m
    o_pd = o_rate + m
    o_wp = o_pd + n
    o_wo = o_wp + n
    return o_ps, o_po, o_pc, o_rate, o_pd, o_wp, o_wo


@njit(cache=True)
def series_g1(x):   # pragma: no cover (compiled)
    return 1.0 - x * (1.0 / 2.0 - x * (1.0 / 6.0 - x * (1.0 / 24.0 - x / 120.0)))


@njit(cache=True)
def series_g2(x):   # pragma: no cover (compiled)
    return 0.5 - x * (1.0 / 6.0 - x * (1.0 / 24.0 - x * (1.0 / 120.0 - x / 720.0)))


@njit(cache=True)
def gains(lam, dt):   # pragma: no cover (compiled)
    """(e^{-lam dt}, g1, g2): g1 = int_0^dt e^{-lam s} ds, g2 = int_0^dt g1 (AxisModel.gains)."""
    if lam == 0.0:
        return 1.0, dt, dt * dt * 0.5
    x = lam * dt
    if abs(x) < 1e-2:
        return math.exp(-x), dt * series_g1(x), dt * dt * series_g2(x)
    e = math.exp(-x)
    g1 = -math.expm1(-x) / lam
    return e, g1, (dt - g1) / lam


@njit(cache=True)
def propagate(P, z, u, dt, out):   # pragma: no cover (compiled)
    """out = x(t + dt) from z (2k,) under the held input u (k,): eq. 10's one-piece Gamma."""
    k, b = int(P[K]), P[BGAIN]
    e, g1, g2 = gains(P[LAM], dt)
    for a in range(k):
        bu = u[a] if b == 1.0 else b * u[a]
        out[a] = z[a] + g1 * z[k + a] + g2 * bu
        out[k + a] = e * z[k + a] + g1 * bu


@njit(cache=True)
def shift(P, x, z0, z1, dt, out):   # pragma: no cover (compiled)
    """out = e^{A dt} (x - z0) + z1 (eq. 10 with the shadow model)."""
    k = int(P[K])
    e, g1, _ = gains(P[LAM], dt)
    for a in range(k):
        dp, dv = x[a] - z0[a], x[k + a] - z0[k + a]
        out[a] = dp + g1 * dv + z1[a]
        out[k + a] = e * dv + z1[k + a]


@njit(cache=True)
def free(P, x, dt, out):   # pragma: no cover (compiled)
    """out = e^{A dt} x."""
    k = int(P[K])
    e, g1, _ = gains(P[LAM], dt)
    for a in range(k):
        out[a] = x[a] + g1 * x[k + a]
        out[k + a] = e * x[k + a]


@njit(cache=True)
def find(T, hint, r, n, t):   # pragma: no cover (compiled)
    """Row r's entry acting at t (the last activation <= t), from one on from its last answer,
    else a bisection; -1 when t is older than the row's history."""
    last = n - 1
    if t >= T[r, last]:
        return last
    j = min(hint[r] + 1, last)
    if not (T[r, j] <= t < T[r, j + 1]):
        lo, hi = 0, last + 1        # searchsorted(T[r, :last + 1], t, side="right") - 1
        while lo < hi:
            mid = (lo + hi) // 2
            if T[r, mid] <= t:
                lo = mid + 1
            else:
                hi = mid
        j = lo - 1
        if j < 0:
            return -1
    hint[r] = j
    return j


@njit(cache=True)
def shadow(P, T, U, Z, hint, r, n, t, out):   # pragma: no cover (compiled)
    """out = z(t) of row r (the shadow model of eq. 10); False when t is too old."""
    j = find(T, hint, r, n, t)
    if j < 0:
        return False
    propagate(P, Z[r, j], U[r, j], t - T[r, j], out)
    return True


@njit(cache=True)
def push(P, T, U, Z, hint, r, n, t_act, u, z_act):   # pragma: no cover (compiled)
    """Row r's command u acts from t_act (entry n, which the caller counts in). Buffered
    commands at or after t_act are overtaken: their activations collapse onto t_act (they never
    act) and z_act restarts from the last command activated before it."""
    last = n - 1
    if t_act <= T[r, last]:
        lo, hi = 0, last + 1        # searchsorted(..., side="left")
        while lo < hi:
            mid = (lo + hi) // 2
            if T[r, mid] < t_act:
                lo = mid + 1
            else:
                hi = mid
        for j in range(lo, last + 1):
            T[r, j] = t_act
        if lo == 0:
            z_act[:] = 0.0
        else:
            propagate(P, Z[r, lo - 1], U[r, lo - 1], t_act - T[r, lo - 1], z_act)
        hint[r] = min(hint[r], last)
    T[r, n] = t_act
    U[r, n, :] = u
    Z[r, n, :] = z_act


@njit(cache=True)
def pi_law(P, integral, r, e, tgt, dt, offset, cmd):   # pragma: no cover (compiled)
    """The delay-feedback PI law (eq. 13-14) of row r into cmd (k,): acceleration input
    -k1 e_p - k2 e_v, velocity input v_ff - k2 e_p - k1 int e_p; plus ``offset``; the norm clamped
    to P[MAXCMD], the integral frozen while clamped. Returns whether it clamped."""
    k = int(P[K])
    k1, k2 = P[K1], P[K2]
    accel = P[ACCEL] != 0.0
    for a in range(k):
        if accel:
            cmd[a] = e[a] * -k1 + e[k + a] * -k2
        else:
            i_new = integral[r, a] + e[a] * dt
            c = -k2 * e[a] - k1 * i_new
            if P[FF] != 0.0:
                c = c + tgt[k + a]
            cmd[a] = c
        cmd[a] = cmd[a] + offset[a]
    sat = False
    lim = P[MAXCMD]
    if lim < math.inf:
        s = 0.0
        for a in range(k):
            s += cmd[a] * cmd[a]
        norm = math.sqrt(s)
        if norm > lim:
            sat = True
            f = lim / norm
            for a in range(k):
                cmd[a] = cmd[a] * f
    if not accel and not sat:
        for a in range(k):
            integral[r, a] = integral[r, a] + e[a] * dt
    return sat


@njit(cache=True)
def pi_law_rows(P, integral, saturations, e, tgt, dt, offset, cmd, sat):   # pragma: no cover (compiled)
    """:func:`pi_law` over every row (dt (B,)) into the commands ``cmd`` (B, k) and which rows
    clamped ``sat`` (B,); returns whether any did. The outputs are arguments, not returns:
    boxing new arrays costs more than the law."""
    any_sat = False
    for r in range(e.shape[0]):
        s = pi_law(P, integral, r, e[r], tgt[r], dt[r], offset[r], cmd[r])
        sat[r] = s
        if s:
            saturations[r] += 1
            any_sat = True
    return any_sat


@njit(cache=True)
def control_flow(P, o_rate, u, a_bar, dt, out):   # pragma: no cover (compiled)
    """Exact step of eq. 15's control flow u' = -kappa_a Pi_a (u - a_bar) (converged to a_bar
    when the decay is below 1e-15)."""
    for a in range(u.shape[0]):
        decay = math.exp(-P[o_rate + a] * dt)
        out[a] = a_bar[a] if decay < 1e-15 else a_bar[a] + decay * (u[a] - a_bar[a])


@njit(cache=True)
def gaussian(eps, P, o_prec, log_det):   # pragma: no cover (compiled)
    """1/2 (eps^T Pi eps - ln|Pi| + d ln 2 pi) with the diagonal Pi at P[o_prec:]."""
    s = 0.0
    for i in range(eps.shape[0]):
        s += eps[i] * (P[o_prec + i] * eps[i])
    return 0.5 * (s - log_det + eps.shape[0] * LOG_2PI)


@njit(cache=True)
def gaussian_at(eps, prec, log_det):   # pragma: no cover (compiled)
    """:func:`gaussian` with the precision as its own vector."""
    s = 0.0
    for i in range(eps.shape[0]):
        s += eps[i] * (prec[i] * eps[i])
    return 0.5 * (s - log_det + eps.shape[0] * LOG_2PI)


@njit(cache=True)
def check_rows(meta, Y, tt, t_prev, first):   # pragma: no cover (compiled)
    """The step's input checks (the order of Controller._check: every row's measurement, then
    its times) into meta (code, row); True when they pass. tt = [t_s (B), t_act (B)]."""
    B = Y.shape[0]
    for r in range(B):
        for i in range(Y.shape[1]):
            if not math.isfinite(Y[r, i]):
                meta[MERR], meta[MROW] = E_NONFINITE, r
                return False
    for code in (E_TIME, E_AHEAD, E_BACK):
        for r in range(B):
            t_s, t_a = tt[r], tt[B + r]
            bad = ((code == E_TIME and not math.isfinite(t_s)) or (code == E_AHEAD and not t_a >= t_s)
                   or (code == E_BACK and not first and t_s < t_prev[r]))
            if bad:
                meta[MERR], meta[MROW] = code, r
                return False
    return True


@njit(cache=True)
def expm_small(M):   # pragma: no cover (compiled)
    """e^M of a small matrix by scaling and squaring a Taylor series, in plain loops (no BLAS
    call: a multithreaded BLAS on a busy machine takes milliseconds for a 6 x 6 product). The
    series is summed until its terms fall below 1e-17 of the sum: exact to rounding."""
    n = M.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(M[i, j])
        norm = max(norm, row)
    s = 0
    while norm > 0.5:
        norm *= 0.5
        s += 1
    X = M * (0.5 ** s)
    E = np.eye(n)
    term = np.eye(n)
    for k in range(1, 30):
        term = matmul(term, X) / k
        E += term
        if np.max(np.abs(term)) < 1e-17 * np.max(np.abs(E)):
            break
    for _ in range(s):
        E = matmul(E, E)
    return E


@njit(cache=True)
def matmul(a, b):   # pragma: no cover (compiled)
    """a @ b in plain loops (see :func:`expm_small`)."""
    n, m, p = a.shape[0], a.shape[1], b.shape[1]
    out = np.zeros((n, p))
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for r in range(m):
                acc += a[i, r] * b[r, j]
            out[i, j] = acc
    return out
