"""``daif+``'s step (D-AIF with the input disturbance as a hidden cause) as one compiled kernel
over a leading batch axis: the shadows (eq. 10), the gates of the hidden cause's precision, the
joint (x, d) optimum and its exact flow step (eq. 15-16 with the hidden cause), the adaptive
precisions, the prediction with the hidden cause (eq. 10 + G(h) d), the PI law with the
disturbance's feed-forward (eq. 13-14), the control flow (eq. 15), the push and the free energy.
:mod:`daif_mav.core.daif_plus` is the model and the configuration; this is the arithmetic.

Per row, the state the steps carry beyond the record sits in ``G`` (B, width): the columns
:func:`state_layout` names (the law's integral, the gates' memories, the precisions in use and,
with the delay inferred, the shadows its bank gives).
"""

from __future__ import annotations

import math

import numpy as np

from . import kernels as kn
from .compiled import command, io, layout, start_belief, term
from .kernels import njit


@njit(cache=True)
def state_layout(n, k, p, F):   # pragma: no cover (compiled)
    """Offsets in G: integral (k), ratio, rw_axes (k), rw_factor, pi_state (n), pi_obs (p),
    var_state (n), var_obs (p), nominal_nu, the explained gate's mean, var, dv, d_var, cap_scale,
    sign (k each), horizon, flip counts (k), flip times (k F), the given z_s, z_prev, z_act (n
    each) and horizon; the width."""
    gi = 0
    gratio = gi + k
    grw = gratio + 1
    grwf = grw + k
    gps = grwf + 1
    gpo = gps + n
    gvs = gpo + p
    gvo = gvs + n
    gnom = gvo + p
    gmean = gnom + 1
    gvar = gmean + k
    gdv = gvar + k
    gdvar = gdv + k
    gcap = gdvar + k
    gsign = gcap + k
    ghor = gsign + k
    gfn = ghor + 1
    gft = gfn + k
    gzs = gft + k * F
    gzp = gzs + n
    gza = gzp + n
    gh = gza + n
    return (gi, gratio, grw, grwf, gps, gpo, gvs, gvo, gnom, gmean, gvar, gdv, gdvar, gcap, gsign, ghor,
            gfn, gft, gzs, gzp, gza, gh, gh + 1)


STATE_NAMES = ("integral", "ratio", "rw_axes", "rw_factor", "pi_state", "pi_obs", "var_state", "var_obs",
               "nominal_nu", "mean", "var", "dv", "d_var", "cap_scale", "sign", "horizon", "flip_count",
               "flip_times", "z_s", "z_prev", "z_act", "h", "width")


@njit(cache=True)
def glay(P):   # pragma: no cover (compiled)
    return state_layout(int(P[kn.N]), int(P[kn.K]), int(P[kn.NP]), max(int(P[kn.FLIPS]), 1))


@njit(cache=True)
def variance_gate(P, G, r, y, mu0, d_prev, dt, f):   # pragma: no cover (compiled)
    """The "variance" rule: the velocity innovations' EWMA energy ratio to its resting value,
    to the power, bounded: one inflation of the random walk for every axis of row r."""
    k = int(P[kn.K])
    gratio, gnom = glay(P)[1], glay(P)[8]
    _, g1, _ = kn.gains(P[kn.LAM], dt)
    energy = 0.0
    for a in range(k):
        nu = y[k + a] - mu0[k + a] - g1 * d_prev[a]
        energy += nu * nu
    w = 1.0 - math.exp(-dt / P[kn.D_TIME])
    ratio = G[r, gratio]
    ratio = ratio + w * (energy / (k * G[r, gnom]) - ratio)
    G[r, gratio] = ratio
    fv = min(max(ratio, 1.0) ** P[kn.POWER], P[kn.MAX_F])
    for a in range(k):
        f[a] = fv


@njit(cache=True)
def watch_flips(P, G, r, d, t):   # pragma: no cover (compiled)
    """Quarter an axis' cap when its significant d flips sign P[FLIPS] times within P[FLIP_WIN]."""
    k = int(P[kn.K])
    L = glay(P)
    gdvar, gcap, gsign, gfn, gft = L[12], L[13], L[14], L[16], L[17]
    F = max(int(P[kn.FLIPS]), 1)
    for a in range(k):
        significant = d[a] * d[a] > 9.0 * G[r, gdvar + a] + 1e-6
        s = (1.0 if d[a] > 0 else -1.0 if d[a] < 0 else 0.0) if significant else 0.0
        sign = G[r, gsign + a]
        flipped = s != 0.0 and sign != 0.0 and s != sign
        if s != 0.0:
            G[r, gsign + a] = s
        if not flipped:
            continue
        base = gft + a * F
        cnt = int(G[r, gfn + a])
        G[r, base + cnt] = t
        cnt += 1
        drop = 0
        while drop < cnt and G[r, base + drop] < t - P[kn.FLIP_WIN]:
            drop += 1
        for j in range(cnt - drop):
            G[r, base + j] = G[r, base + drop + j]
        cnt -= drop
        if cnt >= P[kn.FLIPS]:
            G[r, gcap + a] *= 0.25
            cnt = 0
        G[r, gfn + a] = cnt


@njit(cache=True)
def explained_gate(P, G, r, y, mu0, belief, d_prev, dt, t_prev, f):   # pragma: no cover (compiled)
    """The "explained" rule (daif_plus._ExplainedGate): the innovation's mean scored against
    what noise and model error explain; the inflation per axis of row r into f."""
    k = int(P[kn.K])
    L = glay(P)
    gmean, gvar, gdv, gdvar, gcap, ghor = L[9], L[10], L[11], L[12], L[13], L[15]
    _, g1, _ = kn.gains(P[kn.LAM], dt)
    wb = 1.0 - math.exp(-dt / P[kn.BIAS_T])
    wv = 1.0 - math.exp(-dt / P[kn.CALM_T])
    for a in range(k):
        nu = y[k + a] - mu0[k + a] - g1 * d_prev[a]
        mean = G[r, gmean + a] + wb * (nu - G[r, gmean + a])
        G[r, gmean + a] = mean
        dv = G[r, gdv + a] + wb * (abs(mu0[k + a] - belief[k + a]) - G[r, gdv + a])
        G[r, gdv + a] = dv
        explained = P[kn.MODEL_ERR] * dv
        var = G[r, gvar + a]
        z = abs(mean) / math.sqrt(var * wb / (2.0 - wb) + explained * explained)
        calm = z < P[kn.BIAS_Z]
        if calm:
            G[r, gvar + a] = var + wv * (nu * nu - var)
        fa = min(max(z / P[kn.BIAS_Z], 1.0) ** P[kn.POWER], P[kn.MAX_F])
        if not math.isnan(P[kn.RW_CAP]):
            loop_s = max(G[r, ghor] + P[kn.LAG], 1e-3)
            cap = P[kn.RW_CAP] / loop_s ** 4 / P[kn.RW] * G[r, gcap + a]
            fa = min(fa, max(cap, 1.0))
        f[a] = fa
        if calm:
            G[r, gdvar + a] = G[r, gdvar + a] + wv * (d_prev[a] * d_prev[a] - G[r, gdvar + a])
    watch_flips(P, G, r, d_prev, t_prev)


@njit(cache=True)
def gate_rows(P, G, Y, MU0, BEL, DP, dt, t_prev):   # pragma: no cover (compiled)
    """The configured gate over every row: the inflations (B, k)."""
    B, k = Y.shape[0], int(P[kn.K])
    f = np.ones((B, k))
    for r in range(B):
        if P[kn.RULE] == 0.0:
            variance_gate(P, G, r, Y[r], MU0[r], DP[r], dt[r], f[r])
        else:
            explained_gate(P, G, r, Y[r], MU0[r], BEL[r], DP[r], dt[r], t_prev[r], f[r])
    return f


@njit(cache=True)
def flips_rows(P, G, D, t):   # pragma: no cover (compiled)
    for r in range(D.shape[0]):
        watch_flips(P, G, r, D[r], t[r])


@njit(cache=True)
def joint_optimum(P, G, r, mu0, y, d_prev, pi_d, dt, x, d):   # pragma: no cover (compiled)
    """z* = H^-1 r of row r, the joint (x, d) optimum (eq. 16 with the hidden cause) by the
    Schur complement of each axis' (p, v, d) block; returns whether the flow may be slower than
    the step (Gershgorin's bound on K^1/2 H K^1/2 below 36 / dt)."""
    k, p = int(P[kn.K]), y.shape[0]
    gps, gpo = glay(P)[4], glay(P)[5]
    _, g1, g2 = kn.gains(P[kn.LAM], dt)
    kx, kd = P[kn.KAPPA_X], P[kn.KAPPA_D]
    s = math.sqrt(kx * kd)
    low = math.inf
    for a in range(k):
        i, j = a, k + a
        ps_i, ps_j = G[r, gps + i], G[r, gps + j]
        if p > k:
            S_i, S_j = ps_i + G[r, gpo + i], ps_j + G[r, gpo + j]
            R_i, R_j = ps_i * mu0[i] + G[r, gpo + i] * y[i], ps_j * mu0[j] + G[r, gpo + j] * y[j]
        else:
            S_i, S_j = ps_i + G[r, gpo + i], ps_j + 0.0
            R_i, R_j = ps_i * mu0[i] + G[r, gpo + i] * y[i], ps_j * mu0[j] + 0.0
        c_i, c_j = -ps_i * g2, -ps_j * g1
        r2 = (c_i * mu0[i] + c_j * mu0[j]) + pi_d[a] * d_prev[a]
        D = g2 * g2 * ps_i + g1 * g1 * ps_j + pi_d[a]
        da = (r2 - c_i * R_i / S_i - c_j * R_j / S_j) / (D - c_i * c_i / S_i - c_j * c_j / S_j)
        d[a] = da
        x[i] = (R_i - c_i * da) / S_i
        x[j] = (R_j - c_j * da) / S_j
        low = min(low, kx * S_i - s * abs(c_i), kx * S_j - s * abs(c_j), kd * D - s * (abs(c_i) + abs(c_j)))
    return low * dt < 36.0


@njit(cache=True)
def hessian(P, G, r, pi_d, dt, p):   # pragma: no cover (compiled)
    """H of row r's F(x, d) = 1/2 z^T H z - r^T z (the module docstring of daif_plus)."""
    k, n = int(P[kn.K]), int(P[kn.N])
    gps, gpo = glay(P)[4], glay(P)[5]
    _, g1, g2 = kn.gains(P[kn.LAM], dt)
    H = np.zeros((n + k, n + k))
    for i in range(n):
        H[i, i] = G[r, gps + i] + (G[r, gpo + i] if i < p else 0.0)
        a = i % k
        H[i, n + a] = H[n + a, i] = -(G[r, gps + i] * (g2 if i < k else g1))
    for a in range(k):
        H[n + a, n + a] = g2 * g2 * G[r, gps + a] + g1 * g1 * G[r, gps + k + a] + pi_d[a]
    return H


@njit(cache=True)
def flow_matrix(P, G, r, pi_d, dt, p):   # pragma: no cover (compiled)
    """e^{-K H dt} of row r's joint flow (H the Hessian of F(x, d), K = diag(kappa_x, kappa_d)),
    and whether the step needs it: False when the exact test says the flow lands on the optimum
    within the step (the smallest eigenvalue of K^1/2 H K^1/2 above 36 / dt) or the matrix is
    below 1e-15."""
    k, n = int(P[kn.K]), int(P[kn.N])
    NN = n + k
    H = hessian(P, G, r, pi_d, dt, p)
    Kv = np.empty(NN)
    for i in range(NN):
        Kv[i] = P[kn.KAPPA_X] if i < n else P[kn.KAPPA_D]
    Ms = np.empty((NN, NN))
    for i in range(NN):
        for j in range(NN):
            Ms[i, j] = math.sqrt(Kv[i]) * H[i, j] * math.sqrt(Kv[j])
    if np.linalg.eigvalsh(Ms).min() * dt >= 36.0:
        return Ms, False
    for i in range(NN):
        for j in range(NN):
            Ms[i, j] = -(Kv[i] * H[i, j]) * dt
    E = kn.expm_small(Ms)
    return E, np.abs(E).max() >= 1e-15


@njit(cache=True)
def flow_step(P, G, r, pi_d, dt, x_prev, d_prev, x, d, p):   # pragma: no cover (compiled)
    """The exact step of the joint flow z' = -K (H z - r) from [x_prev, d_prev] to the optimum
    [x, d] (in place): z* + e^{-K H dt} (z - z*), unless :func:`flow_matrix` says it landed."""
    k, n = int(P[kn.K]), int(P[kn.N])
    E, needed = flow_matrix(P, G, r, pi_d, dt, p)
    if not needed:
        return
    NN = n + k
    zs = np.empty(NN)
    dz = np.empty(NN)
    for i in range(n):
        zs[i], dz[i] = x[i], x_prev[i] - x[i]
    for a in range(k):
        zs[n + a], dz[n + a] = d[a], d_prev[a] - d[a]
    for i in range(NN):
        acc = 0.0
        for j in range(NN):
            acc += E[i, j] * dz[j]
        if i < n:
            x[i] = zs[i] + acc
        else:
            d[i - n] = zs[i] + acc


@njit(cache=True)
def adapt(P, G, r, eps_state, eps_obs, dt):   # pragma: no cover (compiled)
    """EWMA variances of the prediction errors -> precisions within [P/b, P*b] (row r)."""
    n, p, k = eps_state.shape[0], eps_obs.shape[0], int(P[kn.K])
    L = glay(P)
    gps, gpo, gvs, gvo, gnom = L[4], L[5], L[6], L[7], L[8]
    o_ps, o_po = kn.HDR, kn.HDR + n
    w = 1.0 - math.exp(-dt / P[kn.ADAPT_T])
    b = P[kn.P_BOUND]
    for i in range(n):
        G[r, gvs + i] += w * (eps_state[i] * eps_state[i] - G[r, gvs + i])
        G[r, gps + i] = min(max(1.0 / max(G[r, gvs + i], 1e-300), P[o_ps + i] / b), P[o_ps + i] * b)
    for i in range(p):
        G[r, gvo + i] += w * (eps_obs[i] * eps_obs[i] - G[r, gvo + i])
        G[r, gpo + i] = min(max(1.0 / max(G[r, gvo + i], 1e-300), P[o_po + i] / b), P[o_po + i] * b)
    if p > k:
        s = 0.0
        for a in range(k):
            s += 1.0 / G[r, gpo + k + a]
        G[r, gnom] = (4.0 / 3.0) * (s / k)


@njit(cache=True)
def belief(P, G, r, mu0, y, x_prev, d_prev, dt, t_prev, x, d, mu_hat, pi_d):   # pragma: no cover (compiled)
    """The joint belief over the state and the hidden cause of row r after a step dt from the
    one-step prediction mu0 (eq. 15-16 with the hidden cause): x, d, the prior mu0 + G d, Pi_d."""
    k, n, p = int(P[kn.K]), int(P[kn.N]), y.shape[0]
    L = glay(P)
    grw, grwf = L[2], L[3]
    if P[kn.ADAPT_D] != 0.0 and p > k:
        f = G[r, grw:grw + k]
        if P[kn.RULE] == 0.0:
            variance_gate(P, G, r, y, mu0, d_prev, dt, f)
        else:
            explained_gate(P, G, r, y, mu0, x_prev, d_prev, dt, t_prev, f)
        G[r, grwf] = f.max()
    for a in range(k):
        pi_d[a] = 1.0 / (P[kn.RW] * G[r, grw + a] * dt)
    slow = joint_optimum(P, G, r, mu0, y, d_prev, pi_d, dt, x, d)
    if P[kn.CLOSED] == 0.0 and slow:
        flow_step(P, G, r, pi_d, dt, x_prev, d_prev, x, d, p)
    _, g1, g2 = kn.gains(P[kn.LAM], dt)
    for a in range(k):
        if P[kn.MAX_D] < math.inf:
            d[a] = min(max(d[a], -P[kn.MAX_D]), P[kn.MAX_D])
        mu_hat[a] = mu0[a] + g2 * d[a]
        mu_hat[k + a] = mu0[k + a] + g1 * d[a]
    if P[kn.ADAPT_P] != 0.0:
        eps_s, eps_o = np.empty(n), np.empty(p)
        for i in range(n):
            eps_s[i] = x[i] - mu_hat[i]
        for i in range(p):
            eps_o[i] = y[i] - x[i]
        adapt(P, G, r, eps_s, eps_o, dt)


@njit(cache=True)
def plus_free_energy(P, G, r, rec, L, n, k, m, p):   # pragma: no cover (compiled)
    """daif+'s free energy terms of row r's record: the state prior (with the hidden cause's
    random-walk step when it stepped), the senses (with the precisions in use), the control."""
    ob, opr, oab, ou, ofe, oy, od, odp, opi, ohas = L[0], L[1], L[5], L[6], L[11], L[12], L[13], L[14], L[15], L[16]
    gps, gpo = glay(P)[4], glay(P)[5]
    ld_s, ld_o, ld_d = 0.0, 0.0, 0.0
    for i in range(n):
        ld_s += math.log(G[r, gps + i])
    for i in range(p):
        ld_o += math.log(G[r, gpo + i])
    state = 0.0
    s = 0.0
    for i in range(n):
        e = rec[ob + i] - rec[opr + i]
        s += e * (G[r, gps + i] * e)
    state = 0.5 * (s - ld_s + n * kn.LOG_2PI)
    if rec[ohas] != 0.0:
        s = 0.0
        for a in range(k):
            e = rec[od + a] - rec[odp + a]
            s += e * (rec[opi + a] * e)
            ld_d += math.log(rec[opi + a])
        state = state + 0.5 * (s - ld_d + k * kn.LOG_2PI)
    s = 0.0
    for i in range(p):
        e = rec[oy + i] - rec[ob + i]
        s += e * (G[r, gpo + i] * e)
    rec[ofe] = state
    rec[ofe + 1] = 0.5 * (s - ld_o + p * kn.LOG_2PI)
    rec[ofe + 2] = term(rec, ou, oab, P, kn.HDR + n + p, m, P[kn.LD_CTRL])


@njit(cache=True)
def plus_step(P, G, Op, O, Y_in, XT_in, T, U, Z, ri, nb, t_s_in, t_act_in):   # pragma: no cover (compiled)
    """One daif+ step of every row (module docstring) into the record O: as
    :func:`daif_mav.core.compiled.daif_step` (its inputs, its return), G holding the law's
    integral and the hidden cause's state; with P[GIVEN] the shadows and the horizon are G's
    (the delay bank's)."""
    B = ri.shape[0]
    k, n, m, p = int(P[kn.K]), int(P[kn.N]), int(P[kn.M]), int(P[kn.NP])
    Y, XT = Y_in.reshape((B, p)), XT_in.reshape((B, 2 * k))
    tt, meta = io(P, B)
    tt[:B] = t_s_in          # every row's time (a float) or each row's (B,)
    tt[B:] = t_act_in
    meta[kn.MN] = nb
    L = layout(n, k, m, p)
    ob, opr, opd, otg, oer, oab, ou, oz, ot, ota, osat, ofe, oy, od, odp, opi, ohas, oh, orw = L[:19]
    GL = glay(P)
    ghor, grwf, gzs, gzp, gza, gh = GL[15], GL[3], GL[18], GL[19], GL[20], GL[21]
    first = meta[kn.MFIRST] != 0
    given = P[kn.GIVEN] != 0.0
    if meta[kn.MCHECK] != 0 and not kn.check_rows(meta, Y, tt, Op[:, ot], first):
        return -1
    hint = ri[:, 0]
    scratch = np.zeros(2 * n + 3 * k)
    mu0, za, e, off = scratch[:n], scratch[n:2 * n], scratch[2 * n:2 * n + 2 * k], scratch[2 * n + 2 * k:]
    stepped = True       # every row's dt > 0 (else no row's belief steps)
    if not first:
        for r in range(B):
            if not tt[r] - Op[r, ot] > 0.0:
                stepped = False
    for r in range(B):
        t_s, t_a = tt[r], tt[B + r]
        y, rec = Y[r], O[r]
        G[r, ghor] = t_a - t_s
        h = G[r, gh] if given else t_a - t_s
        zs = rec[oz:oz + n]
        if given:
            zs[:] = G[r, gzs:gzs + n]
        elif not kn.shadow(P, T, U, Z, hint, r, nb, t_s, zs):
            meta[kn.MERR], meta[kn.MROW] = kn.E_OLD, r
            return -1
        x, d, mu = rec[ob:ob + n], rec[od:od + k], rec[opr:opr + n]
        d_prev = rec[odp:odp + k]
        if first:
            dt = 0.0
            d_prev[:] = 0.0
            start_belief(P, y, x)
            mu[:] = x
            d[:] = d_prev
        else:
            dt = t_s - Op[r, ot]
            d_prev[:] = Op[r, od:od + k]
            z_prev = G[r, gzp:gzp + n] if given else Op[r, oz:oz + n]
            kn.shift(P, Op[r, ob:ob + n], z_prev, zs, dt, mu0)                # eq. 10, one step
            if stepped:
                belief(P, G, r, mu0, y, Op[r, ob:ob + n], d_prev, dt, Op[r, ot], x, d, mu, rec[opi:opi + k])
                rec[ohas] = 1.0
            else:
                x[:] = Op[r, ob:ob + n]
                d[:] = d_prev
                mu[:] = mu0
        if given:
            t_a = t_s + h
            za[:] = G[r, gza:gza + n]
        elif not kn.shadow(P, T, U, Z, hint, r, nb, t_a, za):
            meta[kn.MERR], meta[kn.MROW] = kn.E_OLD, r
            return -1
        xp = rec[opd:opd + n]
        kn.shift(P, x, zs, za, h, xp)                                         # eq. 10 + hidden cause
        _, g1h, g2h = kn.gains(P[kn.LAM], h)
        for a in range(k):
            xp[a] = xp[a] + g2h * d[a]
            xp[k + a] = xp[k + a] + g1h * d[a]
            off[a] = -d[a] / P[kn.BGAIN] if P[kn.D_FF] != 0.0 else 0.0
        sat = command(P, G, Op, rec, r, XT, h, dt, off, e, first, ri)         # eq. 12-15
        if not given:
            kn.push(P, T, U, Z, hint, r, nb, t_a, rec[ou:ou + m], za)
        rec[ot], rec[ota], rec[osat], rec[oh], rec[orw] = t_s, t_a, 1.0 if sat else 0.0, h, G[r, grwf]
        rec[oy:oy + p] = y
        plus_free_energy(P, G, r, rec, L, n, k, m, p)
    if not given:
        nb += 1
        meta[kn.MN] = nb
    meta[kn.MFIRST] = 0.0
    return nb
