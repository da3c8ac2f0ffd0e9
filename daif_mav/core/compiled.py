"""D-AIF's step (eq. 10-16) as one compiled kernel over a leading batch axis, and the
parameter vector and record layout every compiled controller shares.

``daif_step`` runs, per row: the shadow lookups (eq. 10's Gamma), the prior (eq. 10 from the
previous belief), one exact step of the belief flow (eq. 15, or eq. 16's optimum), the
prediction across the horizon (eq. 10), the PI law on psi(t + tau) (eq. 13-14), the control flow
(eq. 15), the command's push into the predictor and the free energy's terms (eq. 15). One
flight is a batch of one: the same source, one call, no array-call overhead.

Each step writes a fresh record ``O`` (B, width) whose columns (:func:`layout`) are what the
controller's ``internals`` show; the next step reads the belief, the command, the shadow and the
sample time from it.
"""

from __future__ import annotations

import math

import numpy as np

from . import kernels as kn
from .kernels import njit


@njit(cache=True)
def layout(n, k, m, p):   # pragma: no cover (compiled)
    """Column offsets of a step record: belief (n), prior (n), predicted (n), target (2k), error
    (2k), a_bar (m), command (m), z_s (n), t_s, t_act, saturated, the free energy's state,
    sensory and control terms, y (p), then daif+'s disturbance (k), d_prev (k), pi_d (k), has
    pi_d, horizon, rw_factor; and the width with and without daif+'s part."""
    ob = 0
    opr = ob + n
    opd = opr + n
    otg = opd + n
    oer = otg + 2 * k
    oab = oer + 2 * k
    ou = oab + m
    oz = ou + m
    ot = oz + n
    ota = ot + 1
    osat = ota + 1
    ofe = osat + 1
    oy = ofe + 3
    od = oy + p
    odp = od + k
    opi = odp + k
    ohas = opi + k
    oh = ohas + 1
    orw = oh + 1
    return (ob, opr, opd, otg, oer, oab, ou, oz, ot, ota, osat, ofe, oy, od, odp, opi, ohas, oh,
            orw, od, orw + 1)


LAYOUT_NAMES = ("belief", "prior", "predicted", "target", "error", "a_bar", "command", "z_s", "t_s",
                "t_act", "saturated", "fe", "y", "disturbance", "d_prev", "pi_d", "has_pi_d",
                "horizon", "rw_factor", "width", "width_plus")


def record_layout(n: int, k: int, m: int, p: int) -> dict[str, int]:
    """:func:`layout` by name."""
    return dict(zip(LAYOUT_NAMES, layout(n, k, m, p)))


def law_parameters(n_axes: int, input_kind: str, k1: float, k2: float, max_command, feedforward: bool,
                   size: int = kn.HDR) -> np.ndarray:
    """The PI law's part of a parameter vector (the rest zero)."""
    P = np.zeros(size)
    P[kn.K], P[kn.N], P[kn.M] = n_axes, 2 * n_axes, n_axes
    P[kn.ACCEL] = 1.0 if input_kind == "acceleration" else 0.0
    P[kn.K1], P[kn.K2] = k1, k2
    P[kn.MAXCMD] = math.inf if max_command is None else max_command
    P[kn.FF] = 1.0 if feedforward else 0.0
    P[kn.BGAIN] = 1.0
    return P


def parameters(model, config, law, prec, flow, rate: np.ndarray) -> np.ndarray:
    """A D-AIF controller's parameter vector (:mod:`daif_mav.core.kernels` names its indices):
    the model's closed-form constants, the law's gains, the precisions and the belief flow's
    diagonal optimum weights."""
    n, p, m = model.n, model.p, model.m
    P = np.zeros(kn.HDR + 4 * n + p + 2 * m)
    P[:kn.HDR] = law.P[:kn.HDR]
    P[kn.N], P[kn.NP], P[kn.M] = n, p, m
    P[kn.LAM], P[kn.BGAIN], P[kn.LAG] = model.lam, model.b, model.lag_s
    P[kn.CLOSED] = float(config.closed_form)
    P[kn.PHI] = float(config.phi_literal)
    P[kn.KAPPA_X] = flow.kappa
    P[kn.LD_STATE] = prec.log_det("state", (n,))
    P[kn.LD_OBS] = prec.log_det("obs", (p,))
    P[kn.LD_CTRL] = prec.log_det("control", (m,))
    P[kn.P_UNIFORM] = 0.0 if flow.p_scalar is None else 1.0
    P[kn.P_SCALAR] = 0.0 if flow.p_scalar is None else flow.p_scalar
    o_ps, o_po, o_pc, o_rate, o_pd, o_wp, o_wo = kn.arrays(P)
    P[o_ps:o_ps + n], P[o_po:o_po + p], P[o_pc:o_pc + m] = prec.state, prec.obs, prec.control
    P[o_rate:o_rate + m] = rate
    P[o_pd:o_pd + n], P[o_wp:o_wp + n] = flow.p_diag, flow.w_prior
    P[o_wo:o_wo + p] = np.diag(flow.W_obs[:p, :p])
    return P


META = 8


@njit(cache=True)
def io(P, B):   # pragma: no cover (compiled)
    """The views of P's tail: this step's times [t_s (B), t_act (B)] and its meta (the command
    line's count, an error code and its row, whether to check, whether it is the first step)."""
    L = P.shape[0]
    return P[L - META - 2 * B:L - META], P[L - META:]


@njit(cache=True)
def start_belief(P, y, x):   # pragma: no cover (compiled)
    """x = C^+ y: the measured components, zero for the unmeasured (C selects components)."""
    p = y.shape[0]
    for i in range(x.shape[0]):
        x[i] = y[i] if i < p else 0.0


@njit(cache=True)
def belief_step(P, x, mu, y, dt, out):   # pragma: no cover (compiled)
    """The belief flow x' = -kappa_x dF/dx one exact step on (eq. 15; eq. 16 with closed_form):
    x* + e^{-kappa P dt} (x - x*), x* = w_prior mu + w_obs y (BeliefFlow)."""
    n, p = x.shape[0], y.shape[0]
    o_ps, o_po, o_pc, o_rate, o_pd, o_wp, o_wo = kn.arrays(P)
    closed = P[kn.CLOSED] != 0.0
    uniform = P[kn.P_UNIFORM] != 0.0
    decay = math.exp(-P[kn.KAPPA_X] * dt * P[kn.P_SCALAR]) if uniform else 0.0
    for i in range(n):
        xs = P[o_wp + i] * mu[i] + (y[i] * P[o_wo + i] if i < p else 0.0)
        if closed:
            out[i] = xs
        elif uniform:
            out[i] = xs if decay < 1e-15 else xs + decay * (x[i] - xs)
        else:
            out[i] = xs + math.exp(-P[kn.KAPPA_X] * dt * P[o_pd + i]) * (x[i] - xs)


@njit(cache=True)
def term(rec, a, b, P, o_prec, d, log_det):   # pragma: no cover (compiled)
    """The Gaussian term (eq. 15) of the error rec[a:a+d] - rec[b:b+d] under P[o_prec:]'s precision."""
    s = 0.0
    for i in range(d):
        e = rec[a + i] - rec[b + i]
        s += e * (P[o_prec + i] * e)
    return 0.5 * (s - log_det + d * kn.LOG_2PI)


@njit(cache=True)
def record_free_energy(P, rec, ob, opr, oy, ou, oab, ofe, n, p, m):   # pragma: no cover (compiled)
    """D-AIF's free energy terms (eq. 15) of a record's row: state prior, senses, control."""
    o_ps, o_po, o_pc = kn.HDR, kn.HDR + n, kn.HDR + n + p
    rec[ofe] = term(rec, ob, opr, P, o_ps, n, P[kn.LD_STATE])
    rec[ofe + 1] = term(rec, oy, ob, P, o_po, p, P[kn.LD_OBS])
    rec[ofe + 2] = term(rec, ou, oab, P, o_pc, m, P[kn.LD_CTRL])


@njit(cache=True)
def command(P, S, Op, rec, r, XT, h, dt, off, e, first, ri):   # pragma: no cover (compiled)
    """The control part of row r's step, shared by the D-AIF and daif+ kernels, from the record's
    prediction: psi(t + tau) = predicted - target (eq. 10-12; eq. 12's Phi with phi_literal), the
    PI law's a_bar with ``off`` (eq. 13-14), the control flow's step (eq. 15) and the times.
    Returns whether the law clamped."""
    k, n, m, p = int(P[kn.K]), int(P[kn.N]), int(P[kn.M]), int(P[kn.NP])
    ob, opr, opd, otg, oer, oab, ou = layout(n, k, m, p)[:7]
    rec[otg:otg + 2 * k] = XT[r]
    for i in range(2 * k):
        rec[oer + i] = rec[opd + i] - XT[r, i]                            # psi(t + tau)
    if P[kn.PHI] != 0.0:
        kn.free(P, rec[oer:oer + 2 * k], -h, e)                           # eq. 12's Phi
    else:
        e[:] = rec[oer:oer + 2 * k]
    ab = rec[oab:oab + m]
    sat = kn.pi_law(P, S, r, e, XT[r], dt, off, ab)                       # eq. 13-14
    if sat:
        ri[r, 1] += 1
    u = rec[ou:ou + m]
    if first:
        u[:] = ab
    else:
        kn.control_flow(P, kn.arrays(P)[3], Op[r, ou:ou + m], ab, dt, u)  # eq. 15
    return sat


@njit(cache=True)
def daif_step(P, S, Op, O, Y_in, XT_in, T, U, Z, ri, nb, t_s_in, t_act_in):   # pragma: no cover (compiled)
    """One D-AIF step of every row (module docstring) into the record O (B, width). Y_in (B, p),
    XT_in (B, 2k) the target at t_act (one flight's: (p,) and (2k,)), Op the previous record, S
    the law's integral (B, k), T/U/Z the command line, ri (B, 2) its lookup hints and the law's
    clamp counts, nb its count; t_s_in and t_act_in this step's times (floats, or (B,) per row:
    written to P's tail with the meta, :func:`io`). Returns the command line's new count, or -1
    when the inputs are refused (meta's error code and row say why; nothing was stepped). The
    record is an argument, not a return: boxing a new array costs more than the step, as does
    each argument (the reason for P's tail)."""
    B = ri.shape[0]
    k, n, m, p = int(P[kn.K]), int(P[kn.N]), int(P[kn.M]), int(P[kn.NP])
    Y, XT = Y_in.reshape((B, p)), XT_in.reshape((B, 2 * k))
    tt, meta = io(P, B)
    tt[:B] = t_s_in          # every row's time (a float) or each row's (B,)
    tt[B:] = t_act_in
    meta[kn.MN] = nb
    ob, opr, opd, otg, oer, oab, ou, oz, ot, ota, osat, ofe, oy, _, _, _, _, _, _, width, _ = layout(n, k, m, p)
    first = meta[kn.MFIRST] != 0
    if meta[kn.MCHECK] != 0 and not kn.check_rows(meta, Y, tt, Op[:, ot], first):
        return -1
    hint = ri[:, 0]
    scratch = np.zeros(2 * n + 3 * k)
    mu, za, e, off = scratch[:n], scratch[n:2 * n], scratch[2 * n:2 * n + 2 * k], scratch[2 * n + 2 * k:]
    for r in range(B):
        t_s, t_a = tt[r], tt[B + r]
        y, rec = Y[r], O[r]
        zs = rec[oz:oz + n]
        if not kn.shadow(P, T, U, Z, hint, r, nb, t_s, zs):
            meta[kn.MERR], meta[kn.MROW] = kn.E_OLD, r
            return -1
        x = rec[ob:ob + n]
        if first:
            dt = 0.0
            start_belief(P, y, mu)
            belief_step(P, mu, mu, y, dt, x)                                   # eq. 15 / 16
        else:
            dt = t_s - Op[r, ot]
            kn.shift(P, Op[r, ob:ob + n], Op[r, oz:oz + n], zs, dt, mu)       # eq. 10, the prior
            belief_step(P, Op[r, ob:ob + n], mu, y, dt, x)                    # eq. 15 / 16
        rec[opr:opr + n] = mu
        if not kn.shadow(P, T, U, Z, hint, r, nb, t_a, za):
            meta[kn.MERR], meta[kn.MROW] = kn.E_OLD, r
            return -1
        h = t_a - t_s
        kn.shift(P, x, zs, za, h, rec[opd:opd + n])                           # eq. 10, the horizon
        sat = command(P, S, Op, rec, r, XT, h, dt, off, e, first, ri)         # eq. 12-15
        kn.push(P, T, U, Z, hint, r, nb, t_a, rec[ou:ou + m], za)
        rec[ot], rec[ota], rec[osat] = t_s, t_a, 1.0 if sat else 0.0
        rec[oy:oy + p] = y
        record_free_energy(P, rec, ob, opr, oy, ou, oab, ofe, n, p, m)
    meta[kn.MN] = nb + 1
    meta[kn.MFIRST] = 0.0
    return nb + 1
