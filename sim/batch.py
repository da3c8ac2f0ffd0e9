"""Batched closed-loop simulator: many runs of one controller stepped in lockstep with numpy
arrays of shape (runs, axes), the engine behind ``daif-mav sweep``.

It re-implements, for arrays, exactly what :func:`sim.closed_loop.simulate` does per run: the same
plant (exact zero-order hold, the input delay split at the activation instants when it is not a
multiple of the step, the paper UAV's yaw coupling, disturbance windows), the same noise draws
(each run's ``default_rng(seed)`` gives its measurement noise block first, then the per-step
process noise, as in the scalar loop), the same controllers (eq. 10 via the shadow model, eq. 15-16
belief steps, eq. 13-14 PI law, the daif+ hidden cause) and the same metrics and divergence flag
(checked every 50 steps). Results agree with the scalar simulator to rounding (the tests hold
them to 1e-9 relative).

Every operation is elementwise across runs (no BLAS reductions across the batch), so a run's
numbers do not depend on which other runs share its batch: a sweep gives identical results
however it is split over processes or a Dask cluster.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from daif_mav.core import ControllerConfig, make_controller
from daif_mav.core.models import AxisModel

from .closed_loop import Scenario, _nan_to_none
from .plants import make_plant

SUPPORTED_CONTROLLERS = ("daif", "daif+", "aifc", "pi", "smith")
LOG_2PI = math.log(2.0 * math.pi)
_SHARED = ("controller", "config", "plant", "plant_lag_s", "model_lag_s", "start", "duration_s",
           "dt_s", "process_noise", "obs_noise_var", "settle_s", "diverge_m", "record_every")


def batch_key(sc: Scenario) -> tuple:
    """Scenarios with equal keys can share a batch."""
    path = sc.path
    return tuple(getattr(sc, f) for f in _SHARED) + (
        tuple(map(tuple, path.points.tolist())), path.speed_mps, path.t0_s, path.extend)


def _split_delay(delay_s: float, dt: float) -> tuple[int, float]:
    """delay = (N + f) dt with 0 <= f < 1 (f = 0 when the delay is a whole number of steps)."""
    q = delay_s / dt
    n = round(q)
    if abs(q - n) <= 1e-9 * max(1.0, q):
        return int(n), 0.0
    n = math.floor(q)
    return int(n), q - n


def _gain_arrays(model: AxisModel, durations) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e, g1, g2) per run, as columns (B, 1), from the model's exact closed forms."""
    e, g1, g2 = zip(*(model._gains(float(h)) for h in durations))
    return (np.array(e)[:, None], np.array(g1)[:, None], np.array(g2)[:, None])


def _path_states(path, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Target positions and velocities (B, k) at per-run times (vectorised ``path.state``)."""
    k = path.n_axes
    s = (times - path.t0_s) * path.speed_mps
    pos = np.empty((len(times), k))
    vel = np.zeros((len(times), k))
    if path._line is not None:
        start, v = path._line
        ahead = s > 0.0
        if ahead.all():
            return start + v * (times - path.t0_s)[:, None], np.broadcast_to(v, pos.shape)
        pos[:] = path.points[0]
        pos[ahead] = start + v * (times[ahead] - path.t0_s)[:, None]
        vel[ahead] = v
        return pos, vel
    for r, t in enumerate(times):
        st = path.state(float(t))
        pos[r], vel[r] = st[:k], st[k:]
    return pos, vel


class _Noise:
    """Each run's measurement and process noise, drawn in chunks from its own generator in the
    order the scalar simulator draws them (the whole measurement block first)."""

    def __init__(self, seeds, n_steps: int, p: int, k: int, obs_sd: float, proc_sd: float | None,
                 chunk: int):
        self.n_steps, self.p, self.k, self.chunk = n_steps, p, k, chunk
        self.obs_sd, self.proc_sd = obs_sd, proc_sd
        self.g_obs = [np.random.default_rng(s) for s in seeds]
        self.g_proc = []
        if proc_sd is not None:
            for s in seeds:
                g = np.random.default_rng(s)
                left = n_steps * p
                while left:  # skip the measurement block (chunk-invariant stream)
                    m = min(left, 1 << 18)
                    g.standard_normal(m)
                    left -= m
                self.g_proc.append(g)
        self.start = -(1 << 60)

    def load(self, i: int) -> None:
        m = min(self.chunk, self.n_steps - i)
        self.start = i
        self.obs = np.stack([g.normal(0.0, self.obs_sd, (m, self.p)) for g in self.g_obs], axis=1)
        if self.proc_sd is not None:
            self.proc = np.stack([g.normal(0.0, self.proc_sd, (m, self.k)) for g in self.g_proc], axis=1)

    def at(self, i: int):
        if not self.start <= i < self.start + self.chunk:
            self.load(i)
        j = i - self.start
        return self.obs[j], (self.proc[j] if self.proc_sd is not None else None)


class _PILaw:
    """PILaw (eq. 13-14) on arrays; same conditional-integration anti-windup and clamp."""

    def __init__(self, B: int, k: int, input_kind: str, k1: float, k2: float, cfg: ControllerConfig):
        self.k, self.kind, self.k1, self.k2 = k, input_kind, float(k1), float(k2)
        self.max_command, self.feedforward = cfg.max_command, cfg.feedforward
        self.integral = np.zeros((B, k))
        self.saturations = np.zeros(B, dtype=np.int64)

    def __call__(self, e_p, e_v, tgt_v, dt: float, alive, offset=None) -> np.ndarray:
        if self.kind == "acceleration":
            cmd = -self.k1 * e_p - self.k2 * e_v
            integral = None
        else:
            integral = self.integral + e_p * dt
            cmd = -self.k2 * e_p - self.k1 * integral
            if self.feedforward:
                cmd = cmd + tgt_v
        if offset is not None:
            cmd = cmd + offset
        sat = None
        if self.max_command is not None:
            norm = np.sqrt(np.sum(cmd * cmd, axis=1))
            sat = norm > self.max_command
            if np.any(sat):
                cmd = np.where(sat[:, None], cmd * (self.max_command / np.where(sat, norm, 1.0))[:, None], cmd)
                self.saturations += sat & alive
        if integral is not None:
            self.integral = integral if sat is None else np.where(sat[:, None], self.integral, integral)
        return cmd


def _gauss(eps: np.ndarray, prec: np.ndarray) -> np.ndarray:
    """gaussian_term per run: 1/2 (eps^T Pi eps - ln|Pi| + d ln 2 pi)."""
    return 0.5 * (np.sum(eps * eps * prec, axis=1) - float(np.sum(np.log(prec))) + eps.shape[1] * LOG_2PI)


def simulate_batch(scenarios: Sequence[Scenario], chunk_steps: int = 1000,
                   spe_series: list | None = None) -> list[dict]:
    """Run scenarios that differ only in delay, assumed delay, disturbances and seed; return the
    metrics dict :func:`sim.closed_loop.simulate` would give for each.

    ``spe_series``, if a list, receives ``(t, |y - Cx| per run)`` at every recorded step after
    the settling time (the active-inference controllers only): Fig. 10 without a scalar run."""
    scs = list(scenarios)
    if not scs:
        return []
    sc0 = scs[0]
    key = batch_key(sc0)
    for sc in scs[1:]:
        if batch_key(sc) != key:
            raise ValueError("a batch needs scenarios that differ only in delay_s, assumed_delay_s, "
                             "disturbances and seed")
    name = sc0.controller
    if name not in SUPPORTED_CONTROLLERS:
        raise ValueError(f"the batched simulator has no controller {name!r}; "
                         f"choose one of {', '.join(SUPPORTED_CONTROLLERS)}")
    cfg = sc0.config
    if name == "daif+" and getattr(cfg, "adapt_precision", False):
        raise ValueError("the batched simulator does not support adapt_precision; use simulate()")
    B, path = len(scs), sc0.path
    k = path.n_axes
    dt = float(sc0.dt_s)
    plant = make_plant(sc0.plant, k, lag_s=sc0.plant_lag_s)
    pm = plant.model
    model = AxisModel(k, pm.lag_s if sc0.model_lag_s is None else sc0.model_lag_s)
    if model.measure != "pv":
        raise ValueError("the batched simulator supports position+velocity measurements only")
    ctrl = make_controller(name, model, cfg)   # the scalar controller: its constants, validation
    cfg = ctrl.config
    n, p = model.n, model.p
    n_steps = int(round(sc0.duration_s / dt))
    every = max(1, int(sc0.record_every))
    yaw = plant.yaw_accel if k >= 2 else 0.0
    rows = np.arange(B)

    # -- per-run delays: true (plant) and assumed (controller) -------------------------------
    true_split = [_split_delay(sc.delay_s, dt) for sc in scs]
    assumed = [sc.delay_s if sc.assumed_delay_s is None else sc.assumed_delay_s for sc in scs]
    ass_split = [_split_delay(a, dt) for a in assumed]
    N_true = np.array([s[0] for s in true_split])
    f_true = np.array([s[1] for s in true_split])
    N_ass = np.array([s[0] for s in ass_split])
    f_ass = np.array([s[1] for s in ass_split])
    L = int(max(N_true.max(), N_ass.max())) + 3
    infer = name == "daif+" and getattr(cfg, "infer_delay", False)
    if infer:  # DelayBank's hypotheses: lags 0..M_r - 1 per run (the caller's delay is the prior)
        M_r = np.array([max(2, int(math.ceil((cfg.delay_max_s if cfg.delay_max_s is not None
                                                 else max(2.5 * a, 0.05)) / dt)) + 1) for a in assumed])
        M = int(M_r.max())
        L = max(L, M + 3)
        lags = np.arange(M)
        lag_pen = np.where((lags[:, None] < M_r[None, :]) & (lags[:, None] >= 1), 0.0, np.inf)  # (M, B)
        lag = np.minimum(np.maximum(np.round(np.array(assumed) / dt), 1), M_r - 1).astype(np.int64)
        S_bank = np.zeros((M, B))
        every_bank = max(1, int(cfg.delay_score_every))
        lam_bank = math.exp(-every_bank * dt / cfg.delay_score_time_s)
        warm = int(math.ceil(cfg.delay_warmup_s / dt))
        keep_bank = 1.0 - cfg.delay_switch_margin
        tabs = [model._gains(m * dt) for m in range(M)]
        tab_e = np.array([g[0] for g in tabs]); tab_g1 = np.array([g[1] for g in tabs])
        tab_g2 = np.array([g[2] for g in tabs])
    frac_true = bool(np.any(f_true > 0))
    # plant gains: whole step; first piece f dt and rest (1 - f) dt for fractional delays
    Pe, Pg1, Pg2 = pm._gains(dt)
    pb = pm.b
    if frac_true:
        P1 = _gain_arrays(pm, f_true * dt)
        P2 = _gain_arrays(pm, (1.0 - f_true) * dt)
    # model gains: one step, the shadow's partial step (1 - fa) dt, and the horizon
    Me, Mg1, Mg2 = model._gains(dt)
    mb = model.b
    Ze, Zg1, Zg2 = _gain_arrays(model, np.where(f_ass > 0, (1.0 - f_ass) * dt, 0.0))
    He, Hg1, Hg2 = _gain_arrays(model, assumed)
    A_col = np.array(assumed)
    j_off = N_ass + (f_ass > 0)      # the shadow at t_s sits after command i - j_off

    # -- disturbances (per run, padded) -------------------------------------------------------
    W = max(len(sc.disturbances) for sc in scs)
    d_start = np.full((B, max(W, 1)), np.inf)
    d_end = np.full((B, max(W, 1)), -np.inf)
    d_acc = np.zeros((B, max(W, 1), k))
    for r, sc in enumerate(scs):
        for w, dist in enumerate(sc.disturbances):
            if len(dist.accel) != k:
                raise ValueError(f"disturbance accel must have {k} entries, got {dist.accel}")
            d_start[r, w], d_end[r, w], d_acc[r, w] = dist.start_s, dist.end_s, dist.accel
    has_dist = np.array([bool(sc.disturbances) for sc in scs])
    win0 = np.where(has_dist, d_start.min(axis=1), np.inf)
    win1 = np.where(has_dist, d_end.max(axis=1) + 5.0, -np.inf)

    def external(t: float, v: np.ndarray) -> np.ndarray | None:
        acc = None
        if W:
            on = (d_start <= t) & (t < d_end)
            if on.any():
                acc = np.sum(d_acc * on[:, :, None], axis=1) if W > 1 else d_acc[:, 0] * on[:, :1]
        if yaw:
            rate = yaw * t
            coup = np.empty_like(v)
            coup[:, 0] = -rate * v[:, 1]
            coup[:, 1] = rate * v[:, 0]
            coup[:, 2:] = 0.0
            acc = coup if acc is None else acc + coup
        return acc

    # -- state ------------------------------------------------------------------------------
    pp = np.tile(np.asarray(sc0.start, dtype=float), (B, 1))   # plant position
    pv = np.zeros((B, k))                                      # plant velocity
    U2 = np.zeros((2 * L, B, k))                               # commands, ring buffer by step,
    U = U2[:L]                                                 # twice (contiguous lag windows)
    Zp = np.zeros((L, B, k))                                   # shadow at each activation
    Zv = np.zeros((L, B, k))
    proc_sd = math.sqrt(sc0.process_noise / dt) if sc0.process_noise > 0.0 else None
    noise = _Noise([sc.seed for sc in scs], n_steps, p, k, math.sqrt(sc0.obs_noise_var), proc_sd,
                   chunk_steps)
    kind = model.input_kind
    if name == "aifc":
        law = _PILaw(B, k, kind, cfg.kappa_u, cfg.kappa_u, cfg)
    else:
        law = _PILaw(B, k, kind, cfg.k1, cfg.k2, cfg)
    has_belief = name in ("daif", "daif+", "aifc")
    if has_belief:
        pi_s, pi_o = ctrl.prec.state, ctrl.prec.obs
        pi_a = ctrl.prec.control
        flow = ctrl.flow
        if not flow.diagonal or not np.all(pi_s == pi_s[0]) or not np.all(pi_o == pi_o[0]):
            raise ValueError("the batched simulator needs uniform diagonal precisions")
        w_prior, w_obs = float(flow.w_prior[0]), float(flow.W_obs[0, 0])
        p_scalar = flow.p_scalar
        fe_const_s = -float(np.sum(np.log(pi_s))) + n * LOG_2PI
        fe_const_o = -float(np.sum(np.log(pi_o))) + p * LOG_2PI
        fe_const_a = -float(np.sum(np.log(pi_a))) + k * LOG_2PI
        ps0, po0, pa0 = float(pi_s[0]), float(pi_o[0]), float(pi_a[0])
        fe_const = fe_const_s + fe_const_o + (fe_const_a if name != "aifc" else 0.0)
    if name in ("daif", "daif+"):
        rate = ctrl.control_rate
        if not isinstance(rate, float):
            raise ValueError("the batched simulator needs a uniform control precision")
        c_decay = math.exp(-rate * dt)
    if name == "daif+":
        Gm, Hm, Hinv, Em, pi_d = ctrl._hessian(dt, ctrl.pi_state, ctrl.pi_obs)
        # per-axis 3x3 blocks over (p_a, v_a, d_a); the joint problem must decouple by axis
        idx = [np.array([a, k + a, n + a]) for a in range(k)]
        blk = Hinv[np.ix_(idx[0], idx[0])]
        full = np.zeros_like(Hinv)
        for ia in idx:
            full[np.ix_(ia, ia)] = blk
        if not np.allclose(full, Hinv, rtol=0, atol=1e-12 * np.abs(Hinv).max()):
            raise ValueError("the batched daif+ needs precisions that decouple by axis")
        Hb = [[float(blk[a, b]) for b in range(3)] for a in range(3)]
        Eb = None
        if Em is not None:
            eb = Em[np.ix_(idx[0], idx[0])]
            Eb = [[float(eb[a, b]) for b in range(3)] for a in range(3)]
        Gg2, Gg1 = float(Gm[0, 0]), float(Gm[k, 0])
        fe_const_d = -k * math.log(pi_d) + k * LOG_2PI
        dpl = np.zeros((B, k))
        adapt_d = cfg.adapt_disturbance
        if adapt_d:  # per-run Pi_d: the per-axis 3x3 joint optimum in closed form
            if Em is not None or ctrl._hessian(dt, ctrl.pi_state, ctrl.pi_obs,
                                                cfg.disturbance_rw_max_factor)[3] is not None:
                raise ValueError("the batched daif+ needs a belief flow that converges within a step")
            nominal_d = (4.0 / 3.0) * float(np.mean(1.0 / ctrl.pi_obs[k:]))
            w_d = 1.0 - math.exp(-dt / cfg.disturbance_adapt_time_s)
            ratio_d = np.ones(B)
            A_d = ps0 + po0
            den_d = ps0 * (Gg1 * Gg1 + Gg2 * Gg2) * po0 / A_d
        d_ff = cfg.disturbance_feedforward
        d_max = ctrl.max_disturbance  # the scalar controller's bound (configured, or what max_command cancels)
    bp = bv = u_prev = zsp_prev = zsv_prev = yv_prev = None

    def belief_step(mp, mv, yp, yv, bp, bv, exact: bool):
        """The belief flow's exact step towards the optimum (eq. 16; eq. 7 for AIFC, prior = target)."""
        xsp, xsv = w_prior * mp + w_obs * yp, w_prior * mv + w_obs * yv
        if exact:
            return xsp, xsv
        decay = math.exp(-flow.kappa * dt * p_scalar)
        if decay < 1e-15:
            return xsp, xsv
        return xsp + decay * (bp - xsp), xsv + decay * (bv - xsv)

    # -- metrics accumulators ----------------------------------------------------------------
    alive = np.ones(B, dtype=bool)
    diverged_at = np.full(B, np.nan)
    acc_d2 = np.zeros(B); acc_a2 = np.zeros(B); n_set = 0
    max_d = np.full(B, -np.inf); peak = np.full(B, -np.inf); any_win = np.zeros(B, dtype=bool)
    acc_spe2 = np.zeros((B, k)); acc_fe = np.zeros((B, k)); fe_konst = 0.0
    acc_fe_d = np.zeros(B)      # daif+ with adaptive Pi_d: the per-run -ln|Pi_d| terms
    acc_e = np.zeros((B, k))
    record = spe2 = fe_c = None
    fe_k = 0.0
    line = None
    if path._line is not None:  # endless straight line: D(t) = d x (p - a), the paper's formula
        a0 = path.points[0, :2]
        seg = path.points[1, :2] - a0
        dd = seg / float(np.hypot(*seg))
        la0, la1, ld0, ld1 = float(a0[0]), float(a0[1]), float(dd[0]), float(dd[1])
        line = True

    def accumulators() -> dict:
        return {"d2": acc_d2.copy(), "a2": acc_a2.copy(), "n": np.full(B, n_set), "max": max_d.copy(),
                "peak": peak.copy(), "win": any_win.copy(), "spe2": acc_spe2.sum(axis=1),
                "fe": acc_fe.sum(axis=1) + fe_konst + acc_fe_d, "e": acc_e.sum(axis=1) * dt}

    frozen = {key_: np.zeros(B, dtype=arr.dtype) for key_, arr in accumulators().items()}
    limit0 = sc0.diverge_m
    speed = path.speed_mps

    t_plant = 0.0
    true_delay = np.array([sc.delay_s for sc in scs])
    with np.errstate(all="ignore"):
        for i in range(n_steps):
            t = i * dt
            record = i % every == 0 and t >= sc0.settle_s
            obs, proc = noise.at(i)
            yp = pp + obs[:, :k]
            yv = pv + obs[:, k:]
            slot = i % L
            # ---- controller ----
            if name in ("daif", "daif+", "smith"):
                if i > 0:  # shadow at the activation of command i (eq. 10's running Gamma)
                    jp = (i - 1) % L
                    up = U[jp] * mb
                    zp_last, zv_last = Zp[jp], Zv[jp]
                    Zp[slot] = zp_last + Mg1 * zv_last + Mg2 * up
                    Zv[slot] = Me * zv_last + Mg1 * up
                if infer and i > 0:
                    scored = i % every_bank == 0
                    if scored:
                        # DelayBank: score each lag's one-step velocity prediction
                        q = (i - 1) % L + L                               # U[i-1-m], m = 0..M-1,
                        lagged = U2[q - M + 1:q + 1][::-1]                # as a view (M, B, k)
                        base = yv - Me * yv_prev - Mg1 * dpl
                        eps_b = np.multiply(lagged, -(Mg1 * mb))
                        eps_b += base
                        np.square(eps_b, out=eps_b)
                        eps_b *= po0
                        ssum = eps_b.sum(axis=-1)
                        S_bank *= lam_bank
                        S_bank += (1.0 - lam_bank) * ssum
                    if i >= warm and scored:
                        best = np.argmin(S_bank + lag_pen, axis=0)
                        lag = np.where(S_bank[best, rows] < keep_bank * S_bank[lag, rows], best, lag)
                    js, jq = i - lag, i - 1 - lag
                    zsp = np.where((js >= 0)[:, None], Zp[js % L, rows], 0.0)
                    zsv = np.where((js >= 0)[:, None], Zv[js % L, rows], 0.0)
                    zpp = np.where((jq >= 0)[:, None], Zp[jq % L, rows], 0.0)
                    zpv = np.where((jq >= 0)[:, None], Zv[jq % L, rows], 0.0)
                    He, Hg1, Hg2 = tab_e[lag][:, None], tab_g1[lag][:, None], tab_g2[lag][:, None]
                    tgt_p, tgt_v = _path_states(path, t + lag * dt)
                else:
                    # z(t_s): the shadow after command j = i - j_off, advanced (1 - fa) dt
                    js = (i - j_off) % L
                    zj_p, zj_v, uj = Zp[js, rows], Zv[js, rows], U[js, rows] * mb
                    zsp = zj_p + Zg1 * zj_v + Zg2 * uj
                    zsv = Ze * zj_v + Zg1 * uj
                    zpp, zpv = zsp_prev, zsv_prev
                    tgt_p, tgt_v = _path_states(path, t + A_col)
                zap, zav = Zp[slot], Zv[slot]
            if name in ("daif", "daif+"):
                if i == 0:
                    xp, xv = yp.copy(), yv.copy()
                    mup, muv = xp, xv
                    d = dpl if name == "daif+" else None
                    step_dt = 0.0
                else:
                    step_dt = dt
                    dp_, dv_ = bp - zpp, bv - zpv             # eq. 10 from the last belief
                    mup = dp_ + Mg1 * dv_ + zsp
                    muv = Me * dv_ + zsv
                    if name == "daif":
                        xp, xv = belief_step(mup, muv, yp, yv, bp, bv, cfg.closed_form)  # eq. 15/16
                    else:
                        # joint (x, d) optimum per axis: r = [Pi_mu mu0 + Pi_o y; -G^T Pi_mu mu0 + Pi_d d]
                        r0 = ps0 * mup + po0 * yp
                        r1 = ps0 * muv + po0 * yv
                        if adapt_d:
                            # adaptive Pi_d from the velocity innovation (DAIFPlusController._adapt_disturbance)
                            nu = yv - muv - Gg1 * dpl
                            ratio_d += w_d * (np.sum(nu * nu, axis=1) / (k * nominal_d) - ratio_d)
                            fac = np.minimum(np.maximum(ratio_d, 1.0) ** cfg.disturbance_adapt_power,
                                             cfg.disturbance_rw_max_factor)
                            pid = (1.0 / (cfg.disturbance_rw * fac * dt))[:, None]
                            r2 = -(Gg2 * (ps0 * mup) + Gg1 * (ps0 * muv)) + pid * dpl
                            zs2 = (r2 + ps0 * (Gg2 * r0 + Gg1 * r1) / A_d) / (den_d + pid)
                            zs0 = (r0 + ps0 * Gg2 * zs2) / A_d
                            zs1 = (r1 + ps0 * Gg1 * zs2) / A_d
                        else:
                            r2 = -(Gg2 * (ps0 * mup) + Gg1 * (ps0 * muv)) + pi_d * dpl
                            zs0 = Hb[0][0] * r0 + Hb[0][1] * r1 + Hb[0][2] * r2
                            zs1 = Hb[1][0] * r0 + Hb[1][1] * r1 + Hb[1][2] * r2
                            zs2 = Hb[2][0] * r0 + Hb[2][1] * r1 + Hb[2][2] * r2
                        if Eb is None:
                            xp, xv, d = zs0, zs1, zs2
                        else:
                            e0, e1, e2 = bp - zs0, bv - zs1, dpl - zs2
                            xp = zs0 + Eb[0][0] * e0 + Eb[0][1] * e1 + Eb[0][2] * e2
                            xv = zs1 + Eb[1][0] * e0 + Eb[1][1] * e1 + Eb[1][2] * e2
                            d = zs2 + Eb[2][0] * e0 + Eb[2][1] * e1 + Eb[2][2] * e2
                        if d_max is not None:
                            d = np.clip(d, -d_max, d_max)
                        mup = mup + Gg2 * d
                        muv = muv + Gg1 * d
                # eq. 10 over the horizon (+ the hidden cause's closed-form effect)
                ep, ev = xp - zsp, xv - zsv
                xpp = ep + Hg1 * ev + zap
                xpv = He * ev + zav
                if name == "daif+":
                    xpp = xpp + Hg2 * d
                    xpv = xpv + Hg1 * d
                phi_p, phi_v = xpp - tgt_p, xpv - tgt_v
                a_bar = law(phi_p, phi_v, tgt_v, step_dt, alive,
                            -d / mb if name == "daif+" and d_ff else None)
                if i == 0:
                    u = a_bar
                elif c_decay < 1e-15:
                    u = a_bar
                else:
                    u = a_bar + c_decay * (u_prev - a_bar)
                if record:  # per-component squares; reduced at the end
                    spe2 = (yp - xp) ** 2 + (yv - xv) ** 2
                    fe_c = ps0 * ((xp - mup) ** 2 + (xv - muv) ** 2) + po0 * spe2 + pa0 * (u - a_bar) ** 2
                    if name == "daif+" and i > 0 and adapt_d:
                        fe_c += pid * (d - dpl) ** 2
                        fe_k = fe_const
                        acc_fe_d += -k * np.log(pid[:, 0]) + k * LOG_2PI
                    elif name == "daif+" and i > 0:
                        fe_c += pi_d * (d - dpl) ** 2
                        fe_k = fe_const + fe_const_d
                    else:
                        fe_k = fe_const
                bp, bv, u_prev, zsp_prev, zsv_prev = xp, xv, u, zsp, zsv
                if name == "daif+":
                    dpl = d
            elif name == "aifc":
                tgt = path.state(t)
                tp, tv = tgt[:k], tgt[k:]
                xp, xv = belief_step(tp, tv, yp, yv, bp, bv, cfg.closed_form or i == 0)  # eq. 4/7
                eop, eov = yp - xp, yv - xv
                u = law(eop, eov, tv, 0.0 if i == 0 else dt, alive)   # eq. 6
                if record:
                    spe2 = eop ** 2 + eov ** 2
                    fe_c = ps0 * ((xp - tp) ** 2 + (xv - tv) ** 2) + po0 * spe2
                    fe_k = fe_const
                bp, bv = xp, xv
            elif name == "pi":
                tgt = path.state(t)
                u = law(yp - tgt[:k], yv - tgt[k:], tgt[k:], 0.0 if i == 0 else dt, alive)
            else:  # smith: y + z(t_act) - z(t_s) - target(t_act)
                xpp = yp + zap - zsp
                xpv = yv + zav - zsv
                u = law(xpp - tgt_p, xpv - tgt_v, tgt_v, 0.0 if i == 0 else dt, alive)
            U[slot] = u
            if infer:
                U2[slot + L] = u
            yv_prev = yv

            # ---- metrics of the record at t (state before the step); dead runs are frozen
            # by the snapshot taken when they diverged ----
            if i % every == 0:
                settled = t >= sc0.settle_s
                inwin = (t >= win0) & (t <= win1)
                if settled or inwin.any():
                    if line is not None:
                        D = ld0 * (pp[:, 1] - la1) - ld1 * (pp[:, 0] - la0)
                    else:
                        D = path.cross_track(pp)
                    aD = np.abs(D)
                if settled:
                    acc_d2 += D * D
                    n_set += 1
                    np.maximum(max_d, aD, out=max_d)
                    s_al = (t - path.t0_s) * speed
                    si = path._segment(min(max(s_al, 0.0), path.length_m))
                    tgt_now = path.state(t)[:k]
                    d2 = path._tangents[si][:2]
                    nd = float(np.linalg.norm(d2))
                    if nd > 0:
                        al = ((pp[:, 0] - tgt_now[0]) * d2[0] + (pp[:, 1] - tgt_now[1]) * d2[1]) / nd
                        acc_a2 += al * al
                    if has_belief:
                        acc_spe2 += spe2
                        acc_fe += fe_c
                        fe_konst += fe_k
                        if spe_series is not None:
                            spe_series.append((t, np.sqrt(spe2.sum(axis=1))))
                if inwin.any():
                    peak = np.where(inwin, np.maximum(peak, aD), peak)
                    any_win |= inwin

            # ---- plant: commands act after the true delay ----
            # the plant's clock is a running sum of dt, as in Plant.step (disturbance onsets
            # and the yaw rate are evaluated on it)
            if frac_true:
                ua = U[(i - N_true - 1) % L, rows]       # first piece: the older command
                ub = U[(i - N_true) % L, rows]
                e1_, g11, g21 = P1
                e2_, g12, g22 = P2
                acc = external(t_plant, pv)
                w_ = pb * ua if acc is None and proc is None else pb * (ua + _acc_sum(acc, proc) / pb)
                pp, pv = pp + g11 * pv + g21 * w_, e1_ * pv + g11 * w_
                # the second piece starts at the command's activation instant t_j + delay
                acc = _external_at(external, (i - N_true) * dt + true_delay, f_true, pv, t_plant)
                w_ = pb * ub if acc is None and proc is None else pb * (ub + _acc_sum(acc, proc) / pb)
                pp, pv = pp + g12 * pv + g22 * w_, e2_ * pv + g12 * w_
            else:
                ua = U[(i - N_true) % L, rows]
                acc = external(t_plant, pv)
                w_ = pb * ua if acc is None and proc is None else pb * (ua + _acc_sum(acc, proc) / pb)
                pp, pv = pp + Pg1 * pv + Pg2 * w_, Pe * pv + Pg1 * w_
            t_plant = t_plant + dt
            acc_e += u * u
            if i % 50 == 0:
                lim = limit0 + speed * t
                ok = (np.all(np.isfinite(pp), axis=1) & np.all(np.isfinite(pv), axis=1)
                      & (np.maximum(np.abs(pp).max(axis=1), np.abs(pv).max(axis=1)) < lim)
                      & np.all(np.isfinite(u), axis=1))
                newly = alive & ~ok
                if newly.any():
                    diverged_at[newly] = t
                    alive &= ok
                    snap = accumulators()
                    for key_, arr in snap.items():
                        frozen[key_][newly] = arr[newly]
                    if not alive.any():
                        break

    # -- metrics dicts like simulate() -------------------------------------------------------
    fin = accumulators()
    dead = ~alive
    for key_ in fin:
        fin[key_][dead] = frozen[key_][dead]
    sum_d2, sum_a2, n_run, max_d = fin["d2"], fin["a2"], fin["n"], fin["max"]
    peak, any_win, sum_spe2, energy = fin["peak"], fin["win"], fin["spe2"], fin["e"]
    sum_fe = 0.5 * fin["fe"]
    out = []
    for r, sc in enumerate(scs):
        cnt = int(n_run[r])
        rms = math.sqrt(sum_d2[r] / cnt) if cnt else float("nan")
        mx = float(max_d[r]) if cnt else float("nan")
        div = bool(np.isfinite(diverged_at[r]))
        m = {
            "controller": sc.controller,
            "delay_s": sc.delay_s,
            "assumed_delay_s": assumed[r],
            "plant": sc.plant,
            "seed": sc.seed,
            "rms_cross_track_m": rms,
            "max_cross_track_m": mx,
            "rms_along_track_m": math.sqrt(sum_a2[r] / cnt) if cnt else float("nan"),
            "rms_spe": (_nan_to_none(math.sqrt(sum_spe2[r] / cnt)) if cnt else None) if has_belief else None,
            "mean_free_energy": _nan_to_none(sum_fe[r] / cnt) if has_belief and cnt else None,
            "control_energy": float(energy[r]),
            "saturations": int(law.saturations[r]),
            "disturbance_peak_m": (float(peak[r]) if any_win[r] else None) if has_dist[r] else None,
            "diverged": div,
            "diverged_at_s": float(diverged_at[r]) if div else None,
        }
        if div:
            m["rms_cross_track_m"] = _nan_to_none(m["rms_cross_track_m"])
            m["max_cross_track_m"] = _nan_to_none(m["max_cross_track_m"])
        out.append(m)
    return out


def _acc_sum(acc, proc):
    if acc is None:
        return proc
    if proc is None:
        return acc
    return acc + proc


def _external_at(external, t_act: np.ndarray, f_true: np.ndarray, v: np.ndarray, t_plant: float):
    """External acceleration at the start of each run's second piece: its activation instant
    (runs with a whole-step delay have an empty first piece: their plant clock)."""
    starts = np.where(f_true > 0, t_act, t_plant)
    uniq = np.unique(starts)
    if len(uniq) == 1:
        return external(float(uniq[0]), v)
    acc = None
    for s in uniq:
        sel = starts == s
        a = external(float(s), v)
        if a is None:
            continue
        if acc is None:
            acc = np.zeros_like(v)
        acc[sel] = a[sel]
    return acc
