"""The velocity-loop fit as behaviour, continued (issue 12, mutation round 5): the excitation kept
after the disturbed seconds, R^2 and NRMSE as the residuals' share of each axis' variance, the
dead time between the profile's grid points, one axis and small setpoints, and a log in which nothing
moves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daif_mav.core.excitation import excitation_at, step_excitation
from daif_mav.core.identify import FitLimits, _excitation, fit_velocity_loop
from daif_mav.core.responses import GridData, first_order_filter, grid_data, higher_order_filter, step_response_t63

from test_identify_fit import fly


def test_the_excitation_is_each_axis_range_of_the_setpoint_over_the_kept_measurements():
    """Per axis, peak to peak of the grid setpoint at the cells of the measurements kept (weight
    > 0), the largest over the axes; an axis' offset is no excitation."""
    dt = 0.01
    grid = 50.0 + dt * np.arange(8)
    u = np.array([[0.0, 5.0], [0.3, 5.0], [0.3, 5.1], [1.0, 5.1], [1.0, 5.1], [2.0, 5.1], [0.5, 5.1], [0.5, 5.1]])
    t_meas = grid[:6] + 0.004                                             # each in its own cell
    d = GridData(grid, u, t_meas, np.zeros((6, 2)), dt, np.zeros(2))
    assert _excitation(d) == pytest.approx(2.0)                           # axis 0, cells 0..5
    d.w = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 0.0])                        # cells 1..4 kept
    assert _excitation(d) == pytest.approx(0.7)
    d.w = np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0])                        # cells 0 and 3
    assert _excitation(d) == pytest.approx(1.0)
    d.w = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])                        # one cell: nothing moves
    assert _excitation(d) == 0.0
    d.t_meas = grid[:6] + 0.006                                           # nearest cell: the next
    d.w = np.array([0.0, 1.0, 1.0, 1.0, 0.0, 0.0])                        # cells 2..4
    assert _excitation(d) == pytest.approx(0.7)


@pytest.fixture(scope="module")
def offset_flight():
    """Noise-free, the dead time (0.13 s) half-way between the profile's grid points, one axis
    moving about an offset of 0.5 m/s."""
    sched = step_excitation(1.0, 10.0)
    sched = (sched[0], sched[1] + np.array([0.0, 0.5]))
    t, v = fly(sched, 0.13, first_order_filter(0.3, 0.001), noise=0.0)
    return t, v, fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])


def test_a_dead_time_between_the_grid_points_is_found_by_the_finer_profile(offset_flight):
    """The profile's fine grid (a quarter step around its best point) holds 0.13 s: its interval
    is under a millisecond (the coarse grid's nearest points are 10 ms away)."""
    _, _, fit = offset_flight
    assert fit.ok and fit.model == "first-order", fit.refused
    assert fit.dead_time_s == pytest.approx(0.13, abs=1e-3) and fit.lag_s == pytest.approx(0.3, rel=5e-3)
    assert fit.dead_time_ci_s < 1e-3
    assert fit.excitation_m_s == pytest.approx(2.0)                      # per axis: the offset is no excitation


def test_r2_and_nrmse_are_the_residuals_share_of_the_variance_about_each_axis_mean(offset_flight):
    """1 - R^2 = NRMSE^2 = SSR / SST, SST about each axis' own mean: the pooled R^2 is the
    per-axis ones weighted by each axis' variance."""
    _, v, fit = offset_flight
    sst = ((v - v.mean(axis=0)) ** 2).sum(axis=0)
    pooled = float(((1.0 - np.array(fit.r2_per_axis)) * sst).sum() / sst.sum())
    assert 0.0 < 1.0 - fit.r2 < 1e-5
    assert 1.0 - fit.r2 == pytest.approx(pooled, rel=1e-6)
    assert fit.nrmse ** 2 == pytest.approx(1.0 - fit.r2, rel=1e-6)


def test_one_axis_of_small_setpoints_fits_as_well():
    """A single axis (1-D arrays), setpoints of +/- 0.12 m/s logged at 10 Hz (variance well under
    one): fit exactly."""
    sched = step_excitation(0.12, 10.0, axes=1)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.0, rate_hz=10.0)
    fit = fit_velocity_loop(t, sched[1][:, 0], v[:, 0], t_cmd_s=sched[0])
    assert fit.ok and fit.model == "first-order", fit.refused
    assert fit.n_samples == 100 and len(fit.r2_per_axis) == 1
    assert fit.dead_time_s == pytest.approx(0.12, abs=2e-3) and fit.lag_s == pytest.approx(0.3, rel=1e-2)
    assert fit.r2 > 1.0 - 1e-5 and fit.r2_per_axis[0] == pytest.approx(fit.r2, abs=1e-12)
    assert fit.nrmse == pytest.approx(math.sqrt(1.0 - fit.r2), rel=1e-6)
    assert 0.9 < fit.second_order.r2 < 1.0 and 0.9 < fit.third_order.r2 < 1.0   # the higher orders' too


def test_a_log_in_which_nothing_moves_is_refused_with_an_undefined_r2():
    """The setpoints move, the vehicle does not (a log of the wrong vehicle): no variance to
    explain, R^2 and NRMSE are NaN, and the fit is refused."""
    sched = step_excitation(1.0, 10.0)
    t = np.arange(0.0, 10.0, 0.02)
    cmd = np.array([excitation_at(sched, x) for x in t])
    fit = fit_velocity_loop(t, cmd, np.zeros((len(t), 2)))
    assert fit.refused == "dead time at the search bound (1 s)"             # every dead time fits as badly
    assert math.isnan(fit.r2) and math.isnan(fit.nrmse) and all(math.isnan(r) for r in fit.r2_per_axis)



def _square_wave_fit(dead_time_s: float, half_period_s: float):
    """Noise-free, a square wave (a periodic excitation), the measurements from 1.5 s on."""
    t_cmd = np.arange(0.0, 20.0, half_period_s)
    v_cmd = np.where(np.arange(len(t_cmd)) % 2 == 0, 1.0, -1.0)[:, None]
    t, v = fly((t_cmd, v_cmd), dead_time_s, first_order_filter(0.05, 0.001), duration_s=12.0, noise=0.0)
    late = t >= 1.5
    return fit_velocity_loop(t[late], v_cmd, v[late], t_cmd_s=t_cmd)


def test_an_alias_a_period_later_next_to_the_search_bound_is_named():
    """Period 0.8 s, dead time 0.18 s: 0.98 s, a grid step from the search's end, fits as well."""
    fit = _square_wave_fit(0.18, 0.4)
    assert fit.refused == ("ambiguous dead time: 180 ms and 980 ms fit about as well "
                           "(periodic excitation? add steps of different lengths)")


def test_an_alias_at_zero_dead_time_widens_the_interval_over_both():
    """Period 0.8 s, dead time 0.8 s: 0 s fits as well, but the search's end is no local minimum
    to name; the profile interval spans both."""
    fit = _square_wave_fit(0.8, 0.4)
    assert fit.dead_time_s == pytest.approx(0.8, abs=2e-3)
    assert fit.refused == "dead time not confident: +/- 800 ms (limit 40 ms)"


def test_a_response_that_seems_to_lead_its_setpoints_has_a_dead_time_of_zero():
    """Setpoint times logged 30 ms late on a 10 ms loop: the best dead time would be negative; the
    fit stops at zero (the lag takes up the rest), and so do the higher orders (at a bound)."""
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.01, first_order_filter(0.3, 0.001), noise=0.0)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0] + 0.03)
    assert fit.model == "first-order"
    assert 0.0 <= fit.dead_time_s < 1e-6 and fit.first_order[0] == fit.dead_time_s
    assert fit.dead_time_ci_s < 1e-3                                      # no dead time below zero in the profile
    for higher in (fit.second_order, fit.third_order):
        assert 0.0 <= higher.dead_time_s < 1e-6 and higher.at_bound is not None, higher


def test_the_intervals_are_the_least_squares_ones_of_the_model_sensitivities():
    """White noise: the lag's 95 % half-width is 1.96 tau sqrt(s^2 [(J^T J)^-1]_tau) with J the
    model's sensitivities to (theta, log tau, v0 per axis) at the fit, by differences of the
    simulated response read at the measurement times, and s^2 = SSR / (n k - p) (over the
    effective fraction); the dead time's is at least its own such width."""
    from daif_mav.core.responses import cell_means, simulate

    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.02, seed=11)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok and fit.model == "first-order", fit.refused
    dt = 0.005
    grid = dt * np.arange(int(math.ceil(t[-1] / dt)) + 2)
    u = cell_means(sched[0], sched[1], grid, dt)

    def model(x):                                                        # theta, log tau, v0 x, v0 y
        sim = simulate(u, x[2:], x[0], dt, first_order_filter(math.exp(x[1]), dt))
        return np.stack([np.interp(t, grid, sim[:, j]) for j in range(2)], axis=1).ravel()

    x = np.array([fit.dead_time_s, math.log(fit.lag_s), 0.0, 0.0])
    steps = np.array([1e-4, 1e-4, 1e-4, 1e-4])
    jac = np.stack([(model(x + h) - model(x - h)) / (2 * h[i]) for i, h in enumerate(np.diag(steps))], axis=1)
    n = v.size
    ssr = fit.nrmse ** 2 * float(((v - v.mean(axis=0)) ** 2).sum())
    rho = max(fit.residual_autocorr, 0.0)
    cov = np.linalg.inv(jac.T @ jac) * ssr / (n - 4) * (1.0 + rho) / (1.0 - rho)
    assert fit.lag_ci_s == pytest.approx(1.96 * fit.lag_s * math.sqrt(cov[1, 1]), rel=0.01)
    assert fit.dead_time_ci_s >= 0.97 * 1.96 * math.sqrt(cov[0, 0])


def test_a_disturbance_that_stands_out_only_once_a_bigger_one_is_left_out_is_left_out_too():
    """Noise-free, the first step saturated at 0.2 m/s (the vehicle could not follow: the first fit
    is pulled off and its residuals spread) and a gust of 0.15 m/s later: the first pass leaves out
    the saturation's seconds, the second the gust's as well, and the fit is exact again."""
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.0, duration_s=12.0)
    saturated = (t > 0.5) & (t < 2.6)
    v[saturated, 0] = np.minimum(v[saturated, 0], 0.2)
    gust = (t > 10.0) & (t < 11.0)
    v[gust, 1] += 0.15 * np.sin(np.pi * (t[gust] - 10.0))
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok, fit.refused
    assert 5.5 <= fit.excluded_s <= 6.5                                  # 3 s around each
    assert fit.dead_time_s == pytest.approx(0.12, abs=1e-3) and fit.lag_s == pytest.approx(0.3, rel=5e-3)


def test_noise_free_third_order_data_are_fit_by_the_third_order():
    """A second order times a lag (wn 5, zeta 0.7, tau3 0.2 s, dead time 0.1 s): the third order
    is chosen, started from the second order's fit, and recovers them (the cascade of two ZOH
    discretisations against the 1 ms plant costs ~1.5 ms of dead time); the model's figures are
    its own, the second order's stay reported beside them."""
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.1, higher_order_filter(5.0, 0.7, 0.2, 0.001), noise=0.0)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok and fit.model == "third-order", fit.refused
    to, so = fit.third_order, fit.second_order
    assert to.dead_time_s == pytest.approx(0.1, abs=3e-3) and to.wn_rad_s == pytest.approx(5.0, rel=1e-2)
    assert to.zeta == pytest.approx(0.7, abs=1e-2) and to.tau3_s == pytest.approx(0.2, rel=3e-2)
    t63, overshoot = step_response_t63(5.0, 0.7, 0.2)
    assert to.dominant_time_constant_s == pytest.approx(t63, rel=5e-3)
    assert to.overshoot == pytest.approx(overshoot, abs=2e-3)
    assert to.at_bound is None and to.r2 > 1.0 - 1e-5 and so.r2 < to.r2 and so.tau3_s is None
    assert (fit.dead_time_s, fit.lag_s, fit.r2) == (to.dead_time_s, to.dominant_time_constant_s, to.r2)
    assert (fit.dead_time_ci_s, fit.lag_ci_s) == (to.dead_time_ci_s, to.dominant_time_constant_ci_s)
    assert to.dead_time_ci_s < 5e-3 and to.dominant_time_constant_ci_s < 0.01 * t63
    assert fit.nrmse == pytest.approx(math.sqrt(1.0 - to.r2), rel=1e-3)


def test_each_refusal_says_why_with_its_figures():
    """The refusals as written: too little data or excitation before any fit; a poor R^2, a lag at
    its bound, a lag interval over its limit after one."""
    short = fit_velocity_loop(np.arange(0.0, 1.0, 0.1), np.ones(10), np.ones(10))
    assert short.refused == "too little data: 10 samples over 0.9 s (needs 30 over 2 s)"
    assert all(math.isnan(getattr(short, k)) for k in ("dead_time_s", "lag_s", "dead_time_ci_s", "lag_ci_s", "r2",
                                                       "nrmse", "residual_autocorr"))
    assert short.n_effective == 0.0 and short.excluded_s == 0.0 and short.model == "first-order"
    assert fit_velocity_loop(np.arange(0.0, 1.0, 0.01), np.ones(100), np.ones(100)).refused == (
        "too little data: 100 samples over 1.0 s (needs 30 over 2 s)")                   # many, but too short
    assert fit_velocity_loop(np.arange(0.0, 20.0), np.ones(20), np.ones(20)).refused == (
        "too little data: 20 samples over 19.0 s (needs 30 over 2 s)")                   # long, but too few
    t = np.arange(0.0, 20.0, 0.02)
    assert fit_velocity_loop(t, np.full((len(t), 2), 0.3), np.full((len(t), 2), 0.3)).refused == (
        "too little excitation: the setpoint moves by at most 0.000 m/s (needs 0.2 m/s of steps or sweeps)")
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.7, seed=3)
    assert fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0]).refused == (
        "poor fit: R^2 0.25 below 0.8 (the model does not explain the velocity)")
    t, v = fly(sched, 0.1, first_order_filter(30.0, 0.001), seed=4, noise=0.002)
    assert fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0], limits=FitLimits(min_r2=0.0)).refused == (
        "lag at a bound (5.000 s, bounds 0.01-5 s)")
    t, v = fly(sched, 0.12, first_order_filter(2.0, 0.001), noise=0.05, seed=5)     # a 2 s lag, +/- 2.4 %
    assert fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0], limits=FitLimits(max_lag_ci_rel=0.0149)).refused == (
        "lag not confident: +/- 2 % (limit 1 %)")
    assert fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0], limits=FitLimits(max_lag_ci_rel=0.03)).ok


def test_a_fit_whose_only_excitation_was_left_out_is_refused():
    """One step of the setpoint, and a gust during it: its seconds are left out, and what is left
    does not move the setpoint."""
    t_cmd, v_cmd = np.array([0.0, 3.0, 4.0]), np.array([[0.0], [1.0], [0.0]])
    t, v = fly((t_cmd, v_cmd), 0.12, first_order_filter(0.3, 0.001), noise=0.01, duration_s=8.0)
    gust = (t > 3.0) & (t < 4.5)
    v[gust, 0] += 0.5 * np.sin(np.pi * (t[gust] - 3.0) / 1.5)
    fit = fit_velocity_loop(t, v_cmd, v, t_cmd_s=t_cmd)
    assert fit.excluded_s == pytest.approx(4.0, abs=0.05)                 # its seconds and their neighbours
    assert fit.refused == ("too little excitation outside the 4.0 s left out (not explained by the setpoints: a gust, "
                           "a saturated manoeuvre): the setpoint moves by 0.000 m/s there (needs 0.2)")


def test_data_exactly_at_the_limits_are_enough():
    """30 samples over 2 s, the setpoint moving by exactly the configured minimum: fit."""
    t = np.linspace(0.0, 2.0, 30)
    t_cmd, v_cmd = np.array([0.0, 0.5]), np.array([[0.0], [0.25]])
    tt, v = fly((t_cmd, v_cmd), 0.1, first_order_filter(0.2, 0.001), noise=0.0, duration_s=2.1, rate_hz=1000.0)
    v = np.interp(t, tt, v[:, 0])
    moved = fit_velocity_loop(t, v_cmd[:, 0], v, t_cmd_s=t_cmd).excitation_m_s
    fit = fit_velocity_loop(t, v_cmd[:, 0], v, t_cmd_s=t_cmd,
                            limits=FitLimits(min_samples=30, min_span_s=2.0, min_excitation_m_s=moved))
    assert (fit.n_samples, fit.span_s, fit.excitation_m_s) == (30, 2.0, moved)
    assert fit.ok, fit.refused
    assert fit.dead_time_s == pytest.approx(0.1, abs=1e-3) and fit.lag_s == pytest.approx(0.2, rel=1e-2)


def test_logs_without_setpoints_or_measurements_after_them_are_refused_before_any_fit():
    t = np.arange(0.0, 10.0, 0.02)
    no_setpoint = fit_velocity_loop(t, np.full(len(t), np.nan), np.zeros(len(t)))       # every setpoint NaN
    assert (no_setpoint.n_samples, no_setpoint.span_s, no_setpoint.excitation_m_s) == (500, pytest.approx(9.98), 0.0)
    assert no_setpoint.refused.startswith("too little excitation: the setpoint moves by at most 0.000 m/s")
    late = fit_velocity_loop(t, np.ones((3, 2)), np.zeros((len(t), 2)), t_cmd_s=np.array([20.0, 21.0, 22.0]))
    assert late.refused == "too little data: 0 samples over 0.0 s (needs 30 over 2 s)"   # all before the first
    assert (late.n_samples, late.span_s, late.excitation_m_s, late.r2_per_axis) == (0, 0.0, 0.0, [])
    one = fit_velocity_loop(t[:1], np.ones(1), np.zeros(1))
    assert one.refused == "too little data: 1 samples over 0.0 s (needs 30 over 2 s)"
    assert (one.n_samples, one.span_s, one.excitation_m_s) == (1, 0.0, 0.0)


@pytest.mark.parametrize("dead_time_s, filt, second, third, refused", [
    (0.1, first_order_filter(0.02, 0.001), "wn 60.00 rad/s", "wn 60.00 rad/s", None),   # a fast first-order loop
    (0.1, first_order_filter(0.004, 0.001), "wn 60.00 rad/s", "wn 60.00 rad/s",          # faster than the lag's floor
     "lag at a bound (0.010 s, bounds 0.01-5 s)"),
    (0.0, higher_order_filter(6.0, 0.5, None, 0.001), "dead time 0.000 s", "tau3 0.010 s",
     "dead time not confident: +/- 44 ms (limit 40 ms)")])
def test_a_higher_order_at_a_bound_names_it(dead_time_s, filt, second, third, refused):
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, dead_time_s, filt, noise=0.0)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert (fit.second_order.at_bound, fit.third_order.at_bound) == (second, third)
    assert fit.model == "first-order" and fit.refused == refused          # neither is chosen at a bound


def test_rows_at_the_same_instant_keep_their_order_the_last_given_holds():
    """A log read newest first, each instant twice (a superseded setpoint, then the one that
    holds; two measurements): sorted by time, rows of one instant keep the order given."""
    times = np.repeat(np.arange(20.0)[::-1], 2)                          # 19, 19, 18, 18, ...
    v_cmd = np.stack([np.where(np.arange(40) % 2 == 0, -9.0, times), np.zeros(40)], axis=1)
    v_meas = np.stack([np.arange(40.0), -np.arange(40.0)], axis=1)
    d = grid_data(times, v_cmd, v_meas, times, 0.5)
    np.testing.assert_array_equal(d.t_meas, np.repeat(np.arange(20.0), 2))
    np.testing.assert_array_equal(d.v_meas[:, 0], np.arange(40.0).reshape(20, 2)[::-1].ravel())
    np.testing.assert_array_equal(d.u_grid[::2, 0], np.arange(20.0))         # the holding one, each second


def test_the_second_orders_intervals_are_the_least_squares_ones_of_its_sensitivities():
    """White noise on a second-order loop: the second order's dead-time half-width is 1.96 sqrt(s^2
    [(J^T J)^-1]_theta) with J its sensitivities to (theta, log wn, zeta, v0 per axis), and its
    dominant time constant's is 1.96 sqrt(g' C g), g the t63's gradient in (log wn, zeta)."""
    from daif_mav.core.responses import cell_means, simulate

    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.1, higher_order_filter(5.0, 0.5, None, 0.001), noise=0.02, seed=12)
    so = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0]).second_order
    assert so.at_bound is None and so.wn_rad_s == pytest.approx(5.0, rel=0.02)
    dt = 0.005
    grid = dt * np.arange(int(math.ceil(t[-1] / dt)) + 2)
    u = cell_means(sched[0], sched[1], grid, dt)

    def model(x):                                                        # theta, log wn, zeta, v0 x, v0 y
        sim = simulate(u, x[3:], x[0], dt, higher_order_filter(math.exp(x[1]), x[2], None, dt))
        return np.stack([np.interp(t, grid, sim[:, j]) for j in range(2)], axis=1).ravel()

    x = np.array([so.dead_time_s, math.log(so.wn_rad_s), so.zeta, 0.0, 0.0])
    jac = np.stack([(model(x + h) - model(x - h)) / 2e-4 for h in np.eye(5) * 1e-4], axis=1)
    ssr = (1.0 - so.r2) * float(((v - v.mean(axis=0)) ** 2).sum())
    cov = np.linalg.inv(jac.T @ jac) * ssr / (v.size - 5)
    assert so.dead_time_ci_s == pytest.approx(1.96 * math.sqrt(cov[0, 0]), rel=0.01)
    h = 1e-4
    g = np.array([step_response_t63(math.exp(x[1] + h), x[2])[0] - step_response_t63(math.exp(x[1] - h), x[2])[0],
                  step_response_t63(so.wn_rad_s, x[2] + h)[0] - step_response_t63(so.wn_rad_s, x[2] - h)[0]]) / (2 * h)
    assert so.dominant_time_constant_ci_s == pytest.approx(1.96 * math.sqrt(g @ cov[1:3, 1:3] @ g), rel=0.01)
