"""Identification of an autopilot's velocity loop from flight data: dead time + dynamics.

The companion models the velocity loop behind velocity setpoints as a dead time ``theta``
followed by a first-order lag ``tau`` (``Profile``, :class:`daif_mav.core.AxisModel`):

    v(t) + tau v'(t) = v_cmd(t - theta)

:func:`fit_velocity_loop` fits that model, a second-order one
(``v'' + 2 zeta wn v' + wn^2 v = wn^2 v_cmd(t - theta)``) and a third-order one (that second
order times a first-order lag ``tau3``) to setpoints and measured velocities by least squares on
the simulated response:

* the response is simulated on a uniform grid (``dt_s``) by the exact zero-order-hold
  discretisation of the model (``scipy.signal.lfilter``; each setpoint averaged over the grid
  cells it covers), the input delayed by the dead time with a
  linear interpolation between grid samples (a fractional dead time moves the fit smoothly);
* the higher orders (second, and second times a first-order lag: third) start from the
  first-order fit and are chosen when they explain the data clearly better;
* the dead time is first searched on a grid (the profile of the cost over ``theta`` with the
  dynamics re-fitted at each point: it also shows a second minimum, i.e. an ambiguous dead
  time), then refined jointly with the dynamics and the initial velocity of each axis
  (``scipy.optimize.least_squares``);
* quality: R^2 and NRMSE of the velocity, the residuals' lag-1 autocorrelation (whiteness);
* confidence: 95 % intervals from the Jacobian, inflated for coloured residuals (AR(1)
  effective sample count), and for the dead time the wider of that and the profile interval;
* seconds whose residual stands far above the rest (a gust, a saturated manoeuvre: not caused
  by the setpoints) are left out and the fit made again;
* the fit is refused (``refused`` says why) when the data do not support it: too short, too
  little excitation, a parameter at its bound, a poor R^2, an ambiguous dead time, or intervals
  wider than the limits.

What the numbers mean is what the times given mean: with command times at the autopilot (the
instant each setpoint reached it) the dead time is the autopilot's own, from arrival to the first
effect on the reported velocity. The profile's ``lag_s`` is the model's *dominant time constant*:
the time from the end of the dead time to 63 % of a step's final value (``tau`` itself for the
first-order model).

Plain numpy / scipy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize

from .responses import GridData, first_order_filter, grid_data, higher_order_filter, simulate, step_response_t63



@dataclass(frozen=True)
class FitLimits:
    """Search bounds and the thresholds below which a fit is refused."""

    dt_s: float = 0.005                  # simulation grid
    max_dead_time_s: float = 1.0         # dead time searched in [0, max]
    dead_time_grid_s: float = 0.02       # profile grid step (refined 4x around its minimum)
    lag_bounds_s: tuple[float, float] = (0.01, 5.0)
    wn_bounds_rad_s: tuple[float, float] = (0.3, 60.0)
    zeta_bounds: tuple[float, float] = (0.1, 3.0)
    min_samples: int = 30
    min_span_s: float = 2.0
    min_excitation_m_s: float = 0.2      # the setpoint must move at least this much (peak to peak)
    min_r2: float = 0.8
    max_dead_time_ci_s: float = 0.04     # 95 % half-width
    max_lag_ci_rel: float = 0.25         # 95 % half-width / value
    #: the second-order model is preferred when it leaves at most this fraction of the
    #: first-order model's residual sum of squares
    second_order_gain: float = 0.8
    #: disturbances: windows of this length whose RMS residual exceeds this factor times the
    #: median window's (and the floor) are left out, up to this fraction of the data
    disturbance_window_s: float = 1.0
    disturbance_factor: float = 4.0
    disturbance_floor_m_s: float = 0.05
    max_excluded: float = 0.5


@dataclass(frozen=True)
class SecondOrderFit:
    """The second-order report: dead time, natural frequency, damping, and its step response's
    dominant time constant (dead time end to 63 %) and overshoot."""

    dead_time_s: float
    wn_rad_s: float
    zeta: float
    dominant_time_constant_s: float
    overshoot: float
    r2: float
    dead_time_ci_s: float
    dominant_time_constant_ci_s: float
    at_bound: str | None = None
    tau3_s: float | None = None   # the third order's extra lag (None: second order)


@dataclass
class VelocityFit:
    """The result of :func:`fit_velocity_loop`. ``refused`` is None for a fit to use.

    ``dead_time_s`` and ``lag_s`` are the chosen model's (``model``): the first-order fit's
    theta and tau, or a higher order's theta and dominant time constant when it explains the
    data clearly better (``FitLimits.second_order_gain``: second over first, third over the
    chosen one). ``first_order`` always
    holds the first-order fit ``(theta, tau)``. Intervals are 95 % half-widths.
    """

    dead_time_s: float
    lag_s: float
    dead_time_ci_s: float
    lag_ci_s: float
    r2: float
    nrmse: float
    residual_autocorr: float  # lag-1 autocorrelation of the residuals (0: white)
    n_samples: int            # measurement instants (each with every axis)
    n_effective: float
    span_s: float
    excitation_m_s: float
    model: str = "first-order"
    first_order: tuple[float, float] = (math.nan, math.nan)
    second_order: SecondOrderFit | None = None
    third_order: SecondOrderFit | None = None
    r2_per_axis: list = field(default_factory=list)
    excluded_s: float = 0.0   # seconds left out as disturbances the setpoints did not cause
    refused: str | None = None

    @property
    def ok(self) -> bool:
        return self.refused is None

    def summary(self) -> dict:
        """Plain numbers (JSON / TOML ready)."""
        d = {k: getattr(self, k) for k in (
            "dead_time_s", "lag_s", "dead_time_ci_s", "lag_ci_s", "r2", "nrmse", "residual_autocorr",
            "n_samples", "n_effective", "span_s", "excitation_m_s", "excluded_s", "model")}
        d["first_order_dead_time_s"], d["first_order_lag_s"] = self.first_order
        d["r2_per_axis"] = list(self.r2_per_axis)
        for name in ("second_order", "third_order"):
            so = getattr(self, name)
            if so is not None:
                d[name] = {k: getattr(so, k) for k in (
                    "dead_time_s", "wn_rad_s", "zeta", "tau3_s", "dominant_time_constant_s", "overshoot", "r2",
                    "dead_time_ci_s", "dominant_time_constant_ci_s", "at_bound")}
        d["refused"] = self.refused
        return {k: (float(v) if isinstance(v, (np.floating, np.integer)) else v) for k, v in d.items()}


def _ar1(res: np.ndarray) -> float:
    """Lag-1 autocorrelation of the residuals (per axis, pooled)."""
    num = den = 0.0
    for r in res.T:
        r = r - r.mean()
        num += float(np.dot(r[1:], r[:-1]))
        den += float(np.dot(r, r))
    return num / den if den > 0 else 0.0


def _jacobian_cov(res, jac, n_eff_ratio, n: int) -> np.ndarray:
    p = jac.shape[1]
    s2 = float(np.dot(res, res)) / max(n - p, 1)
    try:
        cov = np.linalg.pinv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return np.full((p, p), np.inf)
    return cov / n_eff_ratio


# -- the fits -----------------------------------------------------------------------------------

def _residuals(d: GridData, dead_time_s: float, filt, v0, weighted: bool = True) -> np.ndarray:
    r = d.model_at_meas(simulate(d.u_grid, v0, dead_time_s, d.dt_s, filt)) - d.v_meas
    return (r * d.w[:, None] if weighted else r).ravel()


def _profile_first_order(d: GridData, lim: FitLimits, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cost (SSR) and best tau at each dead time of the grid, the initial velocity held at its
    first-samples estimate."""
    lo, hi = np.log(lim.lag_bounds_s)
    costs, taus = np.empty(len(thetas)), np.empty(len(thetas))
    for i, th in enumerate(thetas):
        def cost(log_tau, th=th):
            r = _residuals(d, th, first_order_filter(math.exp(log_tau), d.dt_s), d.v0)
            return float(np.dot(r, r))
        res = optimize.minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-3})
        costs[i], taus[i] = res.fun, math.exp(res.x)
    return costs, taus


def _profile_cost(d: GridData, lim: FitLimits, theta: float) -> float:
    return float(_profile_first_order(d, lim, np.array([theta]))[0][0])


def _second_minimum(d: GridData, lim: FitLimits, thetas, costs, best: int, tol: float,
                    min_sep_s: float, candidates: int = 3) -> float | None:
    """A local minimum of the dead-time profile, away from the best one, that fits about as
    well once refined between its grid neighbours (the grid alone may straddle it)."""
    c = costs
    local = [i for i in range(1, len(c) - 1)
             if abs(thetas[i] - thetas[best]) >= min_sep_s and c[i] <= c[i - 1] and c[i] <= c[i + 1]]
    for i in sorted(local, key=lambda i: c[i])[:candidates]:
        res = optimize.minimize_scalar(lambda th: _profile_cost(d, lim, th), method="bounded",
                                       bounds=(thetas[i - 1], thetas[i + 1]), options={"xatol": 1e-3})
        if res.fun <= c[best] * (1.0 + tol):
            # a separate minimum: the profile rises between it and the best one
            a, b = sorted((i, best))
            if c[a:b + 1].max() > res.fun * (1.0 + 0.5 * tol):
                return float(res.x)
    return None


def fit_velocity_loop(t_s, v_cmd, v_meas, t_cmd_s=None, limits: FitLimits | None = None,
                      t_cmd_uncertainty_s: float = 0.0) -> VelocityFit:
    """Fit dead time + first-order lag (and report a second-order fit) of a velocity loop.

    Args:
        t_s: measurement times (s), shape (n,).
        v_cmd: the setpoints per axis, (m, axes) or (m,); each holds from its time until the
            next (zero-order hold). Sampled at ``t_s`` unless ``t_cmd_s`` is given.
        v_meas: the measured velocities at ``t_s``, (n, axes) or (n,).
        t_cmd_s: the setpoints' times, (m,): where they took effect at the autopilot, for the
            dead time to be the autopilot's own.
        limits: bounds and refusal thresholds.
        t_cmd_uncertainty_s: how late a setpoint's recorded time may be after its real change
            (a log that samples the setpoints every I s: I): added to the dead time's interval.

    All axes share one model (as the companion's profile does); ``r2_per_axis`` shows how well
    it explains each.
    """
    lim = limits or FitLimits()
    d = grid_data(t_s, v_cmd, v_meas, t_cmd_s, lim.dt_s)
    n, k = d.v_meas.shape
    span = float(d.t_meas[-1] - d.t_meas[0]) if n else 0.0
    excitation = float(np.ptp(d.u_grid, axis=0).max()) if n else 0.0
    base = dict(n_samples=n, span_s=span, excitation_m_s=excitation)
    nan = math.nan

    def refuse(why: str, **kw) -> VelocityFit:
        vals = dict(dead_time_s=nan, lag_s=nan, dead_time_ci_s=nan, lag_ci_s=nan, r2=nan, nrmse=nan,
                    residual_autocorr=nan, n_effective=0.0)
        vals.update(base)
        vals.update(kw)
        return VelocityFit(**vals, refused=why)

    if n < lim.min_samples or span < lim.min_span_s:
        return refuse(f"too little data: {n} samples over {span:.1f} s "
                      f"(needs {lim.min_samples} over {lim.min_span_s:g} s)")
    if excitation < lim.min_excitation_m_s:
        return refuse(f"too little excitation: the setpoint moves by at most {excitation:.3f} m/s "
                      f"(needs {lim.min_excitation_m_s:g} m/s of steps or sweeps)")

    fit, res_mat, profile = _fit_pass(d, lim, base)
    # 2. disturbances the setpoints did not cause (a gust): seconds whose residuals stand far
    # above the rest are left out, and the fit is made again without them
    # (repeated: a first fit the disturbance pulled off spreads its residuals everywhere)
    for _ in range(4):
        w = _undisturbed(d.t_meas, res_mat, lim)
        if w is None or np.array_equal(w, d.w):
            break
        d.w = w
        fit, res_mat, profile = _fit_pass(d, lim, base)
    fit.excluded_s = float(span * (1.0 - d.w.mean()))
    kept_excitation = _excitation(d)
    if t_cmd_uncertainty_s > 0:  # uniform in [0, I]: a 95 % half-width of 0.475 I
        fit.dead_time_ci_s = math.hypot(fit.dead_time_ci_s, 0.475 * t_cmd_uncertainty_s)
    _judge(fit, lim, d, *profile)
    if fit.excluded_s > 0 and kept_excitation < lim.min_excitation_m_s:
        fit.refused = (f"too little excitation outside the {fit.excluded_s:.1f} s left out (not explained by the setpoints: "
                       f"a gust, a saturated manoeuvre): the "
                       f"setpoint moves by {kept_excitation:.3f} m/s there (needs {lim.min_excitation_m_s:g})")
    return fit


def _excitation(d: GridData) -> float:
    """Peak-to-peak of the setpoint over the kept measurements (and the dead time before them)."""
    cells = np.clip(np.round((d.t_meas[d.w > 0] - d.t_grid[0]) / d.dt_s).astype(int), 0, len(d.u_grid) - 1)
    return float(np.ptp(d.u_grid[cells], axis=0).max()) if len(cells) else 0.0


def _undisturbed(t: np.ndarray, res: np.ndarray, lim: FitLimits) -> np.ndarray | None:
    """A 0/1 weight per measurement leaving out the seconds (and their neighbours) whose RMS
    residual is over ``lim.disturbance_factor`` times the median second's; None when none is,
    or when they would be over ``lim.max_excluded`` of the data (then the fit stands or falls
    on all of it)."""
    bins = np.floor((t - t[0]) / lim.disturbance_window_s).astype(int)
    nb = int(bins.max()) + 1
    if nb < 4:
        return None
    e2 = (res ** 2).sum(axis=1)
    sums = np.bincount(bins, weights=e2, minlength=nb)
    counts = np.bincount(bins, minlength=nb)
    rms = np.sqrt(sums / np.maximum(counts, 1))
    occupied = counts > 0
    med = float(np.median(rms[occupied]))
    bad = occupied & (rms > lim.disturbance_factor * med) & (rms > lim.disturbance_floor_m_s)
    if not bad.any():
        return None
    bad = bad | np.roll(bad, 1) & (np.arange(nb) > 0) | np.roll(bad, -1) & (np.arange(nb) < nb - 1)
    w = (~bad[bins]).astype(float)
    if w.mean() < 1.0 - lim.max_excluded:
        return None
    return w


def _fit_pass(d: GridData, lim: FitLimits, base: dict):
    """One fit on the measurements weighted by ``d.w``: (fit, residual matrix, profile)."""
    nan = math.nan
    n, k = d.v_meas.shape
    kept = d.w > 0
    # 1. the dead-time profile (first order), then the joint refinement
    thetas = np.arange(0.0, lim.max_dead_time_s + 1e-9, lim.dead_time_grid_s)
    costs, taus = _profile_first_order(d, lim, thetas)
    # finer around the best grid point
    fine = np.arange(-4, 5) * lim.dead_time_grid_s / 4 + thetas[int(np.argmin(costs))]
    fine = fine[(fine >= 0) & (fine <= lim.max_dead_time_s) & ~np.isin(np.round(fine, 9), np.round(thetas, 9))]
    fc, ft = _profile_first_order(d, lim, fine)
    order = np.argsort(np.concatenate((thetas, fine)), kind="stable")
    thetas = np.concatenate((thetas, fine))[order]
    costs, taus = np.concatenate((costs, fc))[order], np.concatenate((taus, ft))[order]
    best = int(np.argmin(costs))
    x0 = np.concatenate(([thetas[best], math.log(taus[best])], d.v0))
    lo = np.concatenate(([0.0, math.log(lim.lag_bounds_s[0])], np.full(k, -np.inf)))
    hi = np.concatenate(([lim.max_dead_time_s, math.log(lim.lag_bounds_s[1])], np.full(k, np.inf)))

    def res1(x):
        return _residuals(d, x[0], first_order_filter(math.exp(x[1]), d.dt_s), x[2:])

    sol = optimize.least_squares(res1, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi),
                                 diff_step=np.concatenate(([1e-3 / max(x0[0], 1e-2)], np.full(k + 1, 1e-4))),
                                 x_scale=np.concatenate(([0.05, 0.1], np.full(k, 0.1))))
    theta, tau = float(sol.x[0]), math.exp(sol.x[1])
    r = sol.fun
    ssr1 = float(np.dot(r, r))
    res_all = _residuals(d, theta, first_order_filter(tau, d.dt_s), sol.x[2:], weighted=False).reshape(n, k)
    res_mat = res_all[kept]
    vm = d.v_meas[kept]
    n_kept = len(vm)
    sst = float(((vm - vm.mean(axis=0)) ** 2).sum())
    r2 = 1.0 - ssr1 / sst if sst > 0 else nan
    nrmse = math.sqrt(ssr1 / sst) if sst > 0 else nan
    rho = _ar1(res_mat)
    ratio = (1.0 - max(rho, 0.0)) / (1.0 + max(rho, 0.0))  # AR(1) effective-sample fraction
    n_eff = max(n_kept * k * ratio, 1.0)
    cov = _jacobian_cov(r, sol.jac, ratio, n_kept * k)
    z = 1.96
    theta_ci = z * math.sqrt(max(cov[0, 0], 0.0))
    tau_ci = z * tau * math.sqrt(max(cov[1, 1], 0.0))  # d tau = tau d log tau
    # the profile interval: dead times whose cost is within the 95 % chi-square of the best
    tol = 3.84 / n_eff
    inside = thetas[costs <= costs[best] * (1.0 + tol)]
    if len(inside):
        theta_ci = max(theta_ci, float(max(inside.max() - theta, theta - inside.min())))
    per_axis = [1.0 - float((res_mat[:, j] ** 2).sum()) / float(((vm[:, j] - vm[:, j].mean()) ** 2).sum())
                if np.ptp(vm[:, j]) > 0 else nan for j in range(k)]
    fit = VelocityFit(dead_time_s=theta, lag_s=tau, dead_time_ci_s=theta_ci, lag_ci_s=tau_ci, r2=r2,
                      nrmse=nrmse, residual_autocorr=rho, n_effective=n_eff, first_order=(theta, tau),
                      r2_per_axis=per_axis, **base)

    # the second-order report
    # the higher orders: each is chosen over the simpler one chosen so far when it leaves at
    # most ``second_order_gain`` of its residual, and is confident and off its bounds
    chosen_ssr = ssr1
    so = None
    for name, third in (("second-order", False), ("third-order", True)):
        so, ssr_h = _fit_second_order(d, lim, theta, tau, sst, ratio, n_kept * k, third=third, start=so)
        setattr(fit, name.replace("-", "_"), so)
        if (so is not None and so.at_bound is None and ssr_h <= lim.second_order_gain * chosen_ssr
                and so.dead_time_ci_s <= lim.max_dead_time_ci_s
                and so.dominant_time_constant_ci_s <= lim.max_lag_ci_rel * so.dominant_time_constant_s):
            chosen_ssr = ssr_h
            fit.model = name
            fit.dead_time_s, fit.lag_s = so.dead_time_s, so.dominant_time_constant_s
            fit.dead_time_ci_s, fit.lag_ci_s = so.dead_time_ci_s, so.dominant_time_constant_ci_s
            fit.r2 = so.r2
            fit.nrmse = math.sqrt(max(ssr_h, 0.0) / sst) if sst > 0 else nan
    return fit, res_all, (thetas, costs, best, tol)


def _judge(fit: VelocityFit, lim: FitLimits, d: GridData, thetas, costs, best, tol) -> None:
    """Sets ``fit.refused`` when the data do not support the fit."""
    theta, tau = fit.first_order
    r2 = fit.r2
    lag_lo, lag_hi = lim.lag_bounds_s
    other = _second_minimum(d, lim, thetas, costs, best, max(tol, 0.02), 5 * lim.dead_time_grid_s)
    if theta >= lim.max_dead_time_s - lim.dead_time_grid_s:
        fit.refused = f"dead time at the search bound ({lim.max_dead_time_s:g} s)"
    elif tau <= lag_lo * 1.02 or tau >= lag_hi * 0.98:
        fit.refused = f"lag at a bound ({tau:.3f} s, bounds {lag_lo:g}-{lag_hi:g} s)"
    elif not r2 >= lim.min_r2:
        fit.refused = f"poor fit: R^2 {r2:.2f} below {lim.min_r2:g} (the model does not explain the velocity)"
    elif other is not None:
        fit.refused = (f"ambiguous dead time: {theta * 1000:.0f} ms and {other * 1000:.0f} ms fit about "
                       f"as well (periodic excitation? add steps of different lengths)")
    elif fit.dead_time_ci_s > lim.max_dead_time_ci_s:
        fit.refused = (f"dead time not confident: +/- {fit.dead_time_ci_s * 1000:.0f} ms "
                       f"(limit {lim.max_dead_time_ci_s * 1000:.0f} ms)")
    elif fit.lag_ci_s > lim.max_lag_ci_rel * fit.lag_s:
        fit.refused = (f"lag not confident: +/- {100 * fit.lag_ci_s / fit.lag_s:.0f} % "
                       f"(limit {100 * lim.max_lag_ci_rel:.0f} %)")


def _fit_second_order(d: GridData, lim: FitLimits, theta1: float, tau1: float, sst: float,
                      ratio: float, n_used: int, third: bool = False,
                      start: SecondOrderFit | None = None) -> tuple[SecondOrderFit | None, float]:
    """Dead time + second order (``third``: times a first-order lag ``tau3``), started from the
    first-order fit: a coarse dead-time grid below it (higher orders explain part of the apparent
    dead time), then joint refinement. ``start``: the second-order fit the third order starts
    from (its dead time and below, its wn and zeta)."""
    n, k = d.v_meas.shape
    wlo, whi = lim.wn_bounds_rad_s
    zlo, zhi = lim.zeta_bounds
    tlo, thi = lim.lag_bounds_s
    m = 3 if third else 2
    lo_dyn = [math.log(wlo), zlo] + ([math.log(tlo)] if third else [])
    hi_dyn = [math.log(whi), zhi] + ([math.log(thi)] if third else [])

    def filt(x):
        return higher_order_filter(math.exp(x[0]), x[1], math.exp(x[2]) if third else None, d.dt_s)

    best = None
    wn0 = min(max(2.0 / tau1, wlo * 1.01), whi * 0.99)
    if third and start is not None:
        thetas = np.arange(max(0.0, start.dead_time_s - 0.12), start.dead_time_s + 0.001, 0.02)
        starts = [(min(max(start.wn_rad_s * f, wlo * 1.01), whi * 0.99), min(max(start.zeta, zlo * 1.01), zhi * 0.99), t3)
                  for f, t3 in ((1.0, 0.05), (1.5, 0.3))]
    else:
        thetas = np.arange(max(0.0, theta1 - 0.2), theta1 + 0.021, 0.02)
        starts = [(wn0, z0, 0.1) for z0 in (0.5, 1.0)]
    for th in thetas:
        for w0, z0, t3 in starts:
            x0 = [math.log(w0), z0] + ([math.log(t3)] if third else [])
            sr = optimize.least_squares(lambda x, th=th: _residuals(d, th, filt(x), d.v0), x0,
                                        bounds=(lo_dyn, hi_dyn), max_nfev=40)
            if best is None or sr.cost < best[0]:
                best = (sr.cost, th, sr.x)
    _, th, xd = best
    x0 = np.concatenate(([th], xd, d.v0))
    lo = np.concatenate(([0.0], lo_dyn, np.full(k, -np.inf)))
    hi = np.concatenate(([lim.max_dead_time_s], hi_dyn, np.full(k, np.inf)))
    try:
        sol = optimize.least_squares(lambda x: _residuals(d, x[0], filt(x[1:m + 1]), x[m + 1:]),
                                     np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi),
                                     diff_step=np.concatenate(([1e-3 / max(th, 1e-2)], np.full(k + m, 1e-4))),
                                     x_scale=np.concatenate(([0.05], np.full(m, 0.1), np.full(k, 0.1))))
    except ValueError:
        return None, math.inf
    theta, wn, zeta = float(sol.x[0]), math.exp(sol.x[1]), float(sol.x[2])
    tau3 = math.exp(sol.x[3]) if third else None
    ssr = float(np.dot(sol.fun, sol.fun))
    t63, overshoot = step_response_t63(wn, zeta, tau3)
    # this model's own residuals' colour (not the first order's, whose misfit may be the colour)
    rho = _ar1(sol.fun.reshape(n, k)[d.w > 0])
    ratio = (1.0 - max(rho, 0.0)) / (1.0 + max(rho, 0.0))
    cov = _jacobian_cov(sol.fun, sol.jac, ratio, n_used)
    # the dominant time constant's interval: its gradient in the dynamics' parameters, by differences
    h = 1e-4
    dyn = sol.x[1:m + 1]
    g = []
    for i in range(m):
        x = dyn.copy()
        x[i] += h
        g.append((step_response_t63(math.exp(x[0]), min(x[1], zhi), math.exp(x[2]) if third else None)[0] - t63) / h)
    g = np.array(g)
    t63_ci = 1.96 * math.sqrt(max(float(g @ cov[1:m + 1, 1:m + 1] @ g), 0.0))
    at = None
    if wn <= wlo * 1.02 or wn >= whi * 0.98:
        at = f"wn {wn:.2f} rad/s"
    elif zeta <= zlo * 1.02 or zeta >= zhi * 0.98:
        at = f"zeta {zeta:.2f}"
    elif third and (tau3 <= tlo * 1.02 or tau3 >= thi * 0.98):
        at = f"tau3 {tau3:.3f} s"
    elif theta >= lim.max_dead_time_s - lim.dead_time_grid_s or theta <= 1e-3:
        at = f"dead time {theta:.3f} s"
    so = SecondOrderFit(dead_time_s=theta, wn_rad_s=wn, zeta=zeta, dominant_time_constant_s=t63,
                        overshoot=overshoot, r2=1.0 - ssr / sst if sst > 0 else math.nan,
                        dead_time_ci_s=1.96 * math.sqrt(max(cov[0, 0], 0.0)),
                        dominant_time_constant_ci_s=t63_ci, at_bound=at, tau3_s=tau3)
    return so, ssr


