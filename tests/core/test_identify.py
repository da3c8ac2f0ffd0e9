"""The velocity-loop fit (daif_mav.core.identify): closed forms, recovery from seeded synthetic
data, and refusals of data that do not support a fit; noise-free data fit exactly wherever the
clock starts; the residuals' colour (their pooled lag-1 autocorrelation) and the effective
sample count it sets; the model read at the measurement times by linear interpolation; the
excitation's documented schedule and what is kept after disturbed seconds; R^2 and NRMSE as the
residuals' share of each axis' variance; the dead time between the profile's grid points; one
axis, small setpoints, a log in which nothing moves; and a summary of plain numbers."""

from __future__ import annotations

import json
import math
import warnings

from scipy import signal
import numpy as np
import pytest

from daif_mav.core.excitation import excitation_at, step_excitation
from daif_mav.core.identify import FitLimits, _ar1, _excitation, _jacobian_cov, _undisturbed, fit_velocity_loop
from daif_mav.core.responses import (ONE_TAU, GridData, cell_means, delayed, first_order_filter, grid_data,
                                     higher_order_filter, second_order_filter, simulate, step_response_t63)


def fly(schedule, dead_time_s, filt, dt=0.001, duration_s=10.0, rate_hz=50.0, noise=0.02, seed=0):
    """A 'true' plant on a 1 ms grid (independent of the fit's 5 ms grid): the setpoint
    schedule through an exact delay and ``filt``, sampled at ``rate_hz`` with seeded noise."""
    t_cmd, v_cmd = schedule
    tg = np.arange(0.0, duration_s, dt)
    j = np.clip(np.searchsorted(t_cmd, tg - dead_time_s, side="right") - 1, 0, len(t_cmd) - 1)
    u = v_cmd[j]
    u[tg - dead_time_s < t_cmd[0]] = v_cmd[0]
    v = signal.lfilter(*filt, u - v_cmd[0], axis=0) + v_cmd[0]  # from rest at the first setpoint
    step = int(round(1.0 / rate_hz / dt))
    rng = np.random.default_rng(seed)
    return tg[::step], v[::step] + rng.normal(0.0, noise, v[::step].shape)


def test_simulated_first_order_step_matches_the_closed_form_at_a_fractional_dead_time():
    dt, theta, tau = 0.005, 0.1234, 0.3
    t = dt * np.arange(400)
    u = np.ones((400, 1))
    u[0] = 0.0  # the step at t = dt
    v = simulate(u, np.zeros(1), theta, dt, first_order_filter(tau, dt))[:, 0]
    exact = np.where(t > theta + dt, 1.0 - np.exp(-(t - theta - dt) / tau), 0.0)
    assert np.max(np.abs(v - exact)) < 0.02  # the fractional step is interpolated over one dt
    late = t > theta + 3 * dt
    assert np.max(np.abs(v[late] - exact[late])) < 0.012


def test_delay_of_whole_steps_is_a_shift_and_fractions_interpolate():
    u = np.arange(10.0)[:, None]
    assert delayed(u, 0.03, 0.01)[5, 0] == pytest.approx(2.0)
    assert delayed(u, 0.035, 0.01)[5, 0] == pytest.approx(1.5)
    assert delayed(u, 0.05, 0.01)[0, 0] == 0.0  # before the start the first value holds


def test_second_order_filter_has_unit_gain_and_its_t63_matches_the_closed_form():
    b, a = second_order_filter(5.0, 0.7, 0.005)
    assert b.sum() / a.sum() == pytest.approx(1.0, abs=1e-12)
    # critically damped: 1 - (1 + wn t) e^{-wn t} = 0.632 at wn t = 2.1462
    wn = 4.0
    x = 2.0
    for _ in range(50):
        g = 1.0 - (1.0 + x) * math.exp(-x) - ONE_TAU
        x -= g / (x * math.exp(-x))
    t63, overshoot = step_response_t63(wn, 1.0)
    assert t63 == pytest.approx(x / wn, abs=1e-4)
    assert overshoot == pytest.approx(0.0, abs=1e-6)
    # underdamped overshoot: exp(-pi zeta / sqrt(1 - zeta^2))
    assert step_response_t63(6.0, 0.5)[1] == pytest.approx(math.exp(-math.pi * 0.5 / math.sqrt(0.75)), abs=2e-3)


def test_excitation_is_bounded_and_returns_to_its_start():
    sched = step_excitation(1.5, 10.0)
    t, rows = sched
    assert np.abs(rows).max() == 1.5 and t[-1] < 10.0
    assert np.all(rows[-1] == 0.0)
    tg = np.arange(0.0, 10.0, 0.001)
    v = np.array([excitation_at(sched, x) for x in tg])
    assert np.abs(v.sum(axis=0) * 0.001).max() < 1e-6  # integrates to zero on each axis


@pytest.mark.parametrize("dead_time_s,lag_s", [(0.05, 0.25), (0.123, 0.3), (0.28, 0.4), (0.4, 0.8)])
def test_recovers_dead_time_and_lag_of_a_first_order_loop(dead_time_s, lag_s):
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, dead_time_s, first_order_filter(lag_s, 0.001), seed=int(lag_s * 100))
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok, fit.refused
    assert fit.model == "first-order"
    assert abs(fit.dead_time_s - dead_time_s) < 0.02
    assert abs(fit.lag_s / lag_s - 1.0) < 0.15
    assert fit.r2 > 0.98 and fit.dead_time_ci_s < 0.04
    # the interval covers the truth
    assert abs(fit.dead_time_s - dead_time_s) <= fit.dead_time_ci_s + 0.005
    assert abs(fit.lag_s - lag_s) <= fit.lag_ci_s + 0.01


@pytest.mark.parametrize("dead_time_s,wn,zeta", [(0.05, 6.0, 0.6), (0.15, 4.0, 0.45)])
def test_second_order_loop_with_overshoot_reports_its_dead_time_and_dominant_time_constant(dead_time_s, wn, zeta):
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, dead_time_s, second_order_filter(wn, zeta, 0.001), seed=3)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok, fit.refused
    assert fit.model == "second-order"
    t63 = step_response_t63(wn, zeta)[0]
    assert abs(fit.dead_time_s - dead_time_s) < 0.02
    assert abs(fit.lag_s / t63 - 1.0) < 0.15
    so = fit.second_order
    assert so.wn_rad_s == pytest.approx(wn, rel=0.1) and so.zeta == pytest.approx(zeta, abs=0.08)
    # the first-order fit trades dead time for lag: more apparent dead time, less lag
    assert fit.first_order[0] > dead_time_s + 0.03


def test_commands_sampled_with_the_measurements():
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.2, first_order_filter(0.35, 0.001), seed=5)
    cmd = np.array([excitation_at(sched, x) for x in t])
    fit = fit_velocity_loop(t, cmd, v)
    assert fit.ok and abs(fit.dead_time_s - 0.2) < 0.02 and abs(fit.lag_s / 0.35 - 1) < 0.15


def test_refuses_a_flat_log():
    t = np.arange(0.0, 20.0, 0.02)
    rng = np.random.default_rng(0)
    fit = fit_velocity_loop(t, np.full((len(t), 2), 0.3), 0.3 + rng.normal(0, 0.02, (len(t), 2)))
    assert not fit.ok and "too little excitation" in fit.refused


def test_refuses_too_little_data():
    fit = fit_velocity_loop(np.arange(0.0, 1.0, 0.1), np.ones(10), np.ones(10))
    assert not fit.ok and "too little data" in fit.refused


def test_refuses_a_response_the_model_does_not_explain():
    sched = step_excitation(1.0, 10.0)
    t = np.arange(0.0, 10.0, 0.02)
    rng = np.random.default_rng(1)
    fit = fit_velocity_loop(t, sched[1], rng.normal(0.0, 0.5, (len(t), 2)), t_cmd_s=sched[0])
    assert not fit.ok and ("poor fit" in fit.refused or "bound" in fit.refused)


def test_refuses_an_ambiguous_dead_time_under_periodic_excitation():
    # a square wave of period 0.4 s, the measurements from the middle of it (a log's window):
    # dead times 0.4 s apart fit the same
    t_cmd = np.arange(0.0, 20.0, 0.2)
    v_cmd = np.where(np.arange(len(t_cmd)) % 2 == 0, 1.0, -1.0)[:, None]
    t, v = fly((t_cmd, v_cmd), 0.15, first_order_filter(0.05, 0.001), duration_s=20.0, seed=2, noise=0.05)
    late = t >= 1.5
    fit = fit_velocity_loop(t[late], v_cmd, v[late], t_cmd_s=t_cmd)
    assert not fit.ok and "ambiguous dead time" in fit.refused, fit.refused


def test_refuses_a_lag_at_its_bound():
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.1, first_order_filter(30.0, 0.001), seed=4, noise=0.002)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0], limits=FitLimits(min_r2=0.0))
    assert not fit.ok and ("lag at a bound" in fit.refused or "not confident" in fit.refused), fit.refused


@pytest.mark.parametrize("wn,zeta", [(5.0, 0.3), (5.0, 1.0), (5.0, 2.5), (40.0, 0.7)])
def test_second_order_filter_samples_the_closed_form_step_response(wn, zeta):
    from daif_mav.core.responses import second_order_step
    y = signal.lfilter(*second_order_filter(wn, zeta, 0.005), np.ones(400))
    assert np.abs(y - second_order_step(wn, zeta, 0.005 * np.arange(400))).max() < 1e-9


def test_a_gust_the_setpoints_did_not_cause_is_left_out():
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.2, first_order_filter(0.4, 0.001), seed=6, duration_s=14.0)
    gust = (t > 11.0) & (t < 12.5)
    v[gust, 1] += 0.4 * np.sin(np.pi * (t[gust] - 11.0) / 1.5)  # pushed sideways for 1.5 s
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok, fit.refused
    assert 1.0 <= fit.excluded_s <= 5.0
    assert abs(fit.dead_time_s - 0.2) < 0.02 and abs(fit.lag_s / 0.4 - 1) < 0.15


@pytest.fixture(scope="module")
def first_order_flight():
    """A noise-free first-order loop (dead time 0.12 s, lag 0.3 s) on a 1 ms grid, its fit."""
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                                  # a fit is silent
        return sched, t, v, fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])


def test_noise_free_first_order_data_are_fit_exactly(first_order_flight):
    """Up to the 1 ms plant grid against the fit's 5 ms one: the dead time to 1 ms, the lag to
    0.5 %, R^2 1 to 1e-5, and tight intervals."""
    _, _, _, fit = first_order_flight
    assert fit.ok and fit.model == "first-order", fit.refused
    assert fit.dead_time_s == pytest.approx(0.12, abs=1e-3) and fit.lag_s == pytest.approx(0.3, rel=5e-3)
    assert fit.first_order == (fit.dead_time_s, fit.lag_s)
    assert fit.r2 > 1.0 - 1e-5 and fit.nrmse < 1e-2 and min(fit.r2_per_axis) > 1.0 - 1e-5
    assert fit.dead_time_ci_s < 5e-3 and fit.lag_ci_s < 0.01 * fit.lag_s
    assert fit.n_samples == 500 and fit.span_s == pytest.approx(9.98) and fit.excitation_m_s == pytest.approx(2.0)
    assert fit.excluded_s == 0.0
    # to the higher orders a first-order loop is overdamped: their damping runs to its bound
    assert fit.second_order.at_bound == fit.third_order.at_bound == "zeta 3.00"


def test_a_fit_does_not_depend_on_where_the_clock_starts_and_a_late_log_widens_its_interval(first_order_flight):
    """The same flight on a clock from 1000 s, its setpoints logged up to 20 ms late: the same fit,
    the dead time's interval widened in quadrature by the uniform lateness' 95 % (0.475 x 20 ms)."""
    sched, t, v, fit = first_order_flight
    later = fit_velocity_loop(t + 1000.0, sched[1], v, t_cmd_s=sched[0] + 1000.0, t_cmd_uncertainty_s=0.02)
    assert later.ok
    assert later.dead_time_s == pytest.approx(fit.dead_time_s, abs=1e-5)
    assert later.lag_s == pytest.approx(fit.lag_s, rel=1e-5)
    assert later.r2 == pytest.approx(fit.r2, abs=1e-9)
    assert later.dead_time_ci_s == pytest.approx(math.hypot(fit.dead_time_ci_s, 0.475 * 0.02), rel=1e-5)


def test_noise_free_second_order_data_are_fit_exactly():
    sched = step_excitation(1.0, 10.0)
    wn, zeta, theta = 6.0, 0.5, 0.08
    t, v = fly(sched, theta, second_order_filter(wn, zeta, 0.001), noise=0.0)
    fit = fit_velocity_loop(t, sched[1], v, t_cmd_s=sched[0])
    assert fit.ok and fit.model == "second-order", fit.refused
    so = fit.second_order
    assert so.dead_time_s == pytest.approx(theta, abs=1e-3) and fit.dead_time_s == so.dead_time_s
    assert so.wn_rad_s == pytest.approx(wn, rel=5e-3) and so.zeta == pytest.approx(zeta, abs=5e-3)
    t63, overshoot = step_response_t63(wn, zeta)
    assert so.dominant_time_constant_s == pytest.approx(t63, rel=5e-3) and fit.lag_s == so.dominant_time_constant_s
    assert so.overshoot == pytest.approx(overshoot, abs=5e-3) and so.at_bound is None and so.tau3_s is None
    assert so.r2 > 1.0 - 1e-5 and fit.r2 == so.r2
    assert fit.third_order.at_bound == "tau3 0.010 s"                    # no third pole: its lag runs to its bound


def test_the_residual_colour_sets_the_effective_sample_count():
    """Residuals coloured by AR(1) noise (rho 0.6): their lag-1 autocorrelation is reported, and
    the effective count is n k (1 - rho) / (1 + rho)."""
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.0)
    rng = np.random.default_rng(5)
    w, e = rng.normal(0.0, 0.03, v.shape), np.zeros_like(v)
    for i in range(1, len(v)):
        e[i] = 0.6 * e[i - 1] + w[i]
    fit = fit_velocity_loop(t, sched[1], v + e, t_cmd_s=sched[0])
    assert fit.ok, fit.refused
    rho = fit.residual_autocorr
    assert 0.45 < rho < 0.7
    assert fit.n_effective == pytest.approx(fit.n_samples * 2 * (1.0 - rho) / (1.0 + rho), rel=1e-12)


def test_the_residual_autocorrelation_is_pooled_over_the_axes_about_each_mean():
    rng = np.random.default_rng(2)
    res = rng.normal(size=(200, 2)) + np.array([3.0, -1.0])            # offsets: each axis' mean
    res[:, 1] = np.cumsum(res[:, 1]) * 0.1 - 1.0                        # one axis strongly coloured
    num = den = 0.0
    for j in range(2):
        r = res[:, j] - res[:, j].mean()
        num, den = num + r[1:] @ r[:-1], den + r @ r
    assert _ar1(res) == pytest.approx(num / den, rel=1e-12)
    assert _ar1(1e-3 * res) == pytest.approx(num / den, rel=1e-9)      # small residuals: the same colour
    assert _ar1(np.zeros((10, 2))) == 0.0                               # no residual: no colour


def test_the_parameter_covariance_is_the_least_squares_one_over_the_effective_fraction():
    """cov = (J^T J)^-1 SSR / (n - p) / (effective fraction), with at least one degree of freedom."""
    rng = np.random.default_rng(3)
    jac, res = rng.normal(size=(12, 3)), rng.normal(size=12)
    want = np.linalg.inv(jac.T @ jac) * (res @ res) / (12 - 3)
    np.testing.assert_allclose(_jacobian_cov(res, jac, 0.5, 12), want / 0.5, rtol=1e-10)
    few = rng.normal(size=(4, 3))
    np.testing.assert_allclose(_jacobian_cov(res[:4], few, 1.0, 4), np.linalg.inv(few.T @ few) * (res[:4] @ res[:4]),
                               rtol=1e-10)                                # n - p = 1
    np.testing.assert_allclose(_jacobian_cov(res[:3], few[:3], 1.0, 3), np.linalg.pinv(few[:3].T @ few[:3])
                               * (res[:3] @ res[:3]), rtol=1e-10)       # none: divided by 1


def test_the_model_is_read_at_the_measurement_times_by_linear_interpolation():
    t0, dt = 100.0, 0.005
    grid = t0 + dt * np.arange(40)
    v_grid = np.stack([np.sin(3.0 * (grid - t0)) + (grid - t0) ** 2, np.cos(5.0 * (grid - t0))], axis=1)
    t_meas = np.array([t0, t0 + 0.0012, t0 + 0.0049, t0 + 0.0733, t0 + 0.19, grid[-1] - 0.002, grid[-2]])
    d = GridData(grid, np.zeros((40, 2)), t_meas, np.zeros((len(t_meas), 2)), dt, np.zeros(2))
    got = d.model_at_meas(v_grid)
    for j in range(2):
        np.testing.assert_allclose(got[:, j], np.interp(t_meas, grid, v_grid[:, j]), rtol=1e-12, atol=1e-12)


# -- the excitation ---------------------------------------------------------------------------------

@pytest.mark.parametrize("duration_s, lead_s, axes", [(10.0, 0.5, 2), (7.0, 1.0, 1), (12.0, 0.3, 3)])
def test_the_excitation_fills_its_duration_with_steps_of_unequal_lengths(duration_s, lead_s, axes):
    t, rows = step_excitation(0.8, duration_s, axes, lead_s)
    unit = (duration_s - lead_s) / axes / 4.8
    assert t[0] == 0.0 and t[1] == pytest.approx(lead_s)
    np.testing.assert_allclose(np.diff(t[1:]), unit * np.array(([1.0, 1.4] * 2 * axes)[:-1]), rtol=1e-12)
    assert t[-1] + 1.4 * unit == pytest.approx(duration_s)              # the last hold ends it
    for ax in range(axes):
        moves = rows[1 + 4 * ax: 5 + 4 * ax]
        np.testing.assert_array_equal(moves[:, ax], [0.8, 0.0, -0.8, 0.0])
        assert not np.delete(moves, ax, axis=1).any()                   # one axis at a time


def test_each_setpoint_holds_from_its_own_instant():
    sched = step_excitation(1.0, 10.0)
    t, rows = sched
    for i in range(1, len(t)):
        np.testing.assert_array_equal(excitation_at(sched, t[i]), rows[i])
        np.testing.assert_array_equal(excitation_at(sched, t[i] - 1e-9), rows[i - 1])
    np.testing.assert_array_equal(excitation_at(sched, -1.0), rows[0])


@pytest.mark.parametrize("speed, duration, lead", [(0.0, 10.0, 0.5), (-1.0, 10.0, 0.5), (1.0, 0.5, 0.5),
                                                   (1.0, 0.2, 0.5)])
def test_an_excitation_without_speed_or_room_after_its_lead_is_refused(speed, duration, lead):
    with pytest.raises(ValueError, match=r"^the excitation needs a positive speed and a duration beyond its lead$"):
        step_excitation(speed, duration, lead_s=lead)


def test_the_summary_is_plain_numbers_of_the_fit(first_order_flight):
    _, _, _, fit = first_order_flight
    s = fit.summary()
    assert json.loads(json.dumps(s)) == s                                # JSON ready
    for k in ("dead_time_s", "lag_s", "dead_time_ci_s", "lag_ci_s", "r2", "nrmse", "residual_autocorr",
              "n_samples", "n_effective", "span_s", "excitation_m_s", "excluded_s", "model", "refused"):
        assert s[k] == getattr(fit, k) and type(s[k]) in (float, int, str, type(None)), k
    assert (s["first_order_dead_time_s"], s["first_order_lag_s"]) == fit.first_order
    assert s["r2_per_axis"] == list(fit.r2_per_axis)
    so = s["second_order"]
    for k in ("dead_time_s", "wn_rad_s", "zeta", "tau3_s", "dominant_time_constant_s", "overshoot", "r2",
              "dead_time_ci_s", "dominant_time_constant_ci_s", "at_bound"):
        assert so[k] == getattr(fit.second_order, k), k
    assert s["third_order"]["tau3_s"] == fit.third_order.tau3_s is not None
    refused = fit_velocity_loop(np.arange(0.0, 1.0, 0.1), np.ones(10), np.ones(10)).summary()
    assert refused["refused"].startswith("too little data") and "second_order" not in refused
    assert math.isnan(refused["dead_time_s"]) and refused["n_samples"] == 10


# -- the data on the grid ---------------------------------------------------------------------------

def test_a_setpoint_switching_inside_a_cell_blends_the_cell_by_the_time_each_held():
    t_cmd = np.array([0.0, 0.012, 0.02, 0.031])
    v_cmd = np.array([[1.0, 0.0], [3.0, -1.0], [-2.0, 2.0], [0.5, 0.5]])
    grid = 0.01 * np.arange(5)
    got = cell_means(t_cmd, v_cmd, grid, 0.01)
    # [0, .01): the first; [.01, .02): 0.2 of it, then the second; [.02, .03): the third;
    # [.03, .04): 0.1 of the third, then the last; after: the last
    want = np.array([v_cmd[0], 0.2 * v_cmd[0] + 0.8 * v_cmd[1], v_cmd[2], 0.1 * v_cmd[2] + 0.9 * v_cmd[3], v_cmd[3]])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    early = cell_means(t_cmd + 0.02, v_cmd, grid, 0.01)                 # a grid from before the first setpoint
    np.testing.assert_allclose(early[:3], [v_cmd[0]] * 3, rtol=1e-12)      # which holds there


@pytest.mark.parametrize("delay_s, want", [(0.0, [0.0, 1.0, 2.0, 3.0, 4.0]), (0.02, [0.0, 0.0, 0.0, 1.0, 2.0]),
                                           (0.0125, [0.0, 0.0, 0.75, 1.75, 2.75]),
                                           (0.0075, [0.0, 0.25, 1.25, 2.25, 3.25]),
                                           (-0.02, [2.0, 3.0, 4.0, 4.0, 4.0]),      # an advance: the last holds
                                           (-0.015, [1.5, 2.5, 3.5, 4.0, 4.0])])
def test_a_delay_shifts_by_whole_steps_and_interpolates_the_fraction(delay_s, want):
    np.testing.assert_allclose(delayed(np.arange(5.0)[:, None], delay_s, 0.01)[:, 0], want, rtol=1e-12, atol=1e-12)


def test_the_simulated_response_holds_through_the_dead_time_then_follows_the_lag():
    """First order, unit gain, from rest at v0 (the setpoint held at v0 before the record): a
    step at 0.1 s reaches the output one cell after the dead time, and 63 % of the way one lag on."""
    dt, n = 0.005, 2000
    v0, u1 = np.array([0.2, 0.3]), np.array([1.0, -0.5])
    u = np.tile(v0, (n, 1))
    u[20:] = u1
    v = simulate(u, v0, 0.05, dt, first_order_filter(0.3, dt))
    np.testing.assert_array_equal(v[:31], np.tile(v0, (31, 1)))          # 0.1 s + 0.05 s dead time + one cell
    assert not np.allclose(v[31], v0)
    np.testing.assert_allclose(v[90], v0 + (u1 - v0) * (1.0 - math.exp(-1.0)), rtol=1e-9)
    np.testing.assert_allclose(v[-1], u1, atol=1e-9)


def test_shuffled_data_with_gaps_fit_as_the_clean_data(first_order_flight):
    """Unsorted measurements and setpoints, NaN rows (of either), measurements before the first
    setpoint: sorted, dropped and left out before the fit."""
    sched, t, v, fit = first_order_flight
    rng = np.random.default_rng(1)
    order = rng.permutation(len(t))
    t2, v2 = t[order].copy(), v[order].copy()
    v2[5] = np.nan
    t2 = np.append(t2, [-1.0, np.nan])
    v2 = np.vstack([v2, [[9.0, 9.0], [0.0, 0.0]]])
    corder = rng.permutation(len(sched[0]))
    t_cmd = np.append(sched[0][corder], [4.0, np.nan])                  # a NaN setpoint, a setpoint at no time
    v_cmd = np.vstack([sched[1][corder], [[np.nan, 0.0], [5.0, 5.0]]])
    got = fit_velocity_loop(t2, v_cmd, v2, t_cmd_s=t_cmd)
    assert got.ok and got.n_samples == fit.n_samples - 1
    assert got.dead_time_s == pytest.approx(fit.dead_time_s, abs=1e-4) and got.lag_s == pytest.approx(fit.lag_s, rel=1e-3)


def test_inputs_of_mismatched_lengths_or_axes_are_refused():
    t = np.arange(0.0, 3.0, 0.02)
    with pytest.raises(ValueError, match=r"^t_s/v_meas and the command times/v_cmd must have matching lengths and axes$"):
        fit_velocity_loop(t, np.zeros((len(t), 2)), np.zeros((len(t), 3)))
    with pytest.raises(ValueError, match="matching lengths"):
        fit_velocity_loop(t, np.zeros(5), np.zeros(len(t)), t_cmd_s=np.arange(6.0))


def _windows(rms_by_second, per_s=50, t0=0.0):
    t = t0 + np.arange(len(rms_by_second) * per_s) / per_s
    res = np.repeat(np.asarray(rms_by_second, dtype=float), per_s)[:, None] * np.array([[1.0, 0.0]])
    return t, res


def test_seconds_far_above_the_median_residual_are_left_out_with_their_neighbours():
    lim = FitLimits(disturbance_factor=4.0, disturbance_floor_m_s=0.05, max_excluded=0.5)
    t, res = _windows([0.02] * 4 + [0.5] + [0.02] * 5)
    w = _undisturbed(t, res, lim)
    assert w.reshape(10, 50).mean(axis=1).tolist() == [1, 1, 1, 0, 0, 0, 1, 1, 1, 1]
    t, res = _windows([0.5] + [0.02] * 9)                                # at the start: one neighbour
    assert _undisturbed(t, res, lim).reshape(10, 50).mean(axis=1).tolist() == [0, 0] + [1] * 8
    t, res = _windows([0.02] * 8 + [0.019, 0.5])                           # at the end
    assert _undisturbed(t, res, lim).reshape(10, 50).mean(axis=1).tolist() == [1] * 8 + [0, 0]
    t, res = _windows([0.02] * 3 + [0.5], t0=1000.25)                      # four windows, a late clock
    assert _undisturbed(t, res, lim).reshape(4, 50).mean(axis=1).tolist() == [1, 1, 0, 0]
    t, res = _windows([0.01] * 4 + [0.06] + [0.01] * 5, per_s=1)           # one measurement a second
    assert _undisturbed(t, res, lim).tolist() == [1, 1, 1, 0, 0, 0, 1, 1, 1, 1]
    # a log with a long gap: the empty seconds neither set the median nor count
    t, res = _windows([0.06] * 8 + [0.3])
    t = np.where(t >= 4.0, t + 14.0, t)
    assert _undisturbed(t, res, lim).reshape(9, 50).mean(axis=1).tolist() == [1] * 7 + [0, 0]


def test_the_disturbance_windows_are_as_long_as_configured():
    lim = FitLimits(disturbance_window_s=0.5, disturbance_factor=4.0, disturbance_floor_m_s=0.05, max_excluded=0.5)
    t, res = _windows([0.02] * 4 + [0.5] + [0.02] * 5)                  # 1 s of 0.5: two half-second windows
    w = _undisturbed(t, res, lim)
    assert w.reshape(20, 25).mean(axis=1).tolist() == [1] * 7 + [0] * 4 + [1] * 9


@pytest.mark.parametrize("rms, why", [([0.02] * 10, "all calm"), ([0.02] * 3, "under 4 windows"),
                                      ([0.01] * 4 + [0.045] + [0.01] * 5, "under the floor"),
                                      ([0.02] * 4 + [0.079] + [0.02] * 5, "under 4 x the median"),
                                      ([0.5, 0.02, 0.5, 0.02, 0.5, 0.02, 0.02, 0.02], "over half")])
def test_nothing_is_left_out_when_no_second_stands_out_or_too_many_would(rms, why):
    t, res = _windows(rms)
    assert _undisturbed(t, res, FitLimits(disturbance_factor=4.0, disturbance_floor_m_s=0.05,
                                          max_excluded=0.5)) is None, why


# -- the higher orders' closed forms ----------------------------------------------------------------

def _continuous_step(wn, zeta, tau3, t):
    num = [wn * wn]
    den = [1.0, 2.0 * zeta * wn, wn * wn]
    if tau3 is not None:
        den = np.polymul(den, [tau3, 1.0])
    return signal.step(signal.lti(num, den), T=t)[1]


@pytest.mark.parametrize("wn, zeta, tau3", [(5.0, 0.3, None), (5.0, 0.3, 0.2), (2.0, 2.5, None), (0.5, 2.5, 0.5),
                                            (40.0, 0.7, 0.05), (3.0, 1.0, None)])
def test_the_t63_and_overshoot_are_the_continuous_step_responses(wn, zeta, tau3):
    t = np.linspace(0.0, 40.0 / max(zeta * wn, 0.2) + 10 * (tau3 or 0.0), 10001)
    y = _continuous_step(wn, zeta, tau3, t)
    k = int(np.argmax(y >= 1.0 - math.exp(-1.0)))
    t63 = t[k - 1] + (1.0 - math.exp(-1.0) - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1])
    got_t63, got_over = step_response_t63(wn, zeta, tau3)
    # (the third order cascades two ZOH discretisations: about half a 1 ms cell late)
    assert got_t63 == pytest.approx(t63, rel=2e-3 if tau3 is None else 1e-2)
    assert got_over == pytest.approx(max(0.0, y.max() - 1.0), abs=2e-3)


@pytest.mark.parametrize("wn, zeta, tau3", [(5.0, 0.3, 0.2), (8.0, 1.7, 0.05), (5.0, 1.0, None)])
def test_the_higher_order_filter_has_unit_gain_and_follows_the_continuous_step(wn, zeta, tau3):
    """The second order sampled exactly; the third (two ZOH discretisations in cascade) within 1 %."""
    dt = 0.005
    b, a = higher_order_filter(wn, zeta, tau3, dt)
    assert b.sum() / a.sum() == pytest.approx(1.0, abs=1e-9)              # unit DC gain
    y = signal.lfilter(b, a, np.ones(600))
    t = dt * np.arange(600)
    if tau3 is None:
        np.testing.assert_allclose(y, _continuous_step(wn, zeta, None, t), atol=1e-9)
    else:
        assert np.abs(y - _continuous_step(wn, zeta, tau3, t)).max() < 0.01


def test_the_seconds_left_out_weigh_nothing_in_the_fit():
    """Noise-free data with a gust: once its seconds are left out the fit is exact again (with
    them it is not even confident)."""
    sched = step_excitation(1.0, 8.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.0, duration_s=12.0)
    gust = (t > 9.0) & (t < 10.5)
    v[gust, 1] += 0.4 * np.sin(np.pi * (t[gust] - 9.0) / 1.5)
    fit = fit_velocity_loop(t + 500.0, sched[1], v, t_cmd_s=sched[0] + 500.0)   # a clock from 500 s
    assert fit.ok and 3.0 <= fit.excluded_s <= 4.5, fit.refused
    assert fit.dead_time_s == pytest.approx(0.12, abs=1e-3) and fit.lag_s == pytest.approx(0.3, rel=5e-3)
    assert fit.r2 > 1.0 - 1e-5 and min(fit.r2_per_axis) > 1.0 - 1e-5          # the gust's axis too


def test_a_singular_jacobian_gives_an_infinite_covariance():
    """A Jacobian the SVD cannot take (NaN: a model that could not be simulated): no interval."""
    jac = np.full((10, 3), np.nan)
    cov = _jacobian_cov(np.ones(10), jac, 1.0, 10)
    assert cov.shape == (3, 3) and cov.dtype == float and np.isposinf(cov).all()


def test_an_ambiguous_dead_time_is_refused_naming_two_that_fit_a_period_apart():
    """A square wave of period 0.4 s, noise-free, from its middle: dead times 0.4 s apart fit the
    same; the refusal names the fit's and another, both the true one modulo the period."""
    import re
    t_cmd = np.arange(0.0, 20.0, 0.2)
    v_cmd = np.where(np.arange(len(t_cmd)) % 2 == 0, 1.0, -1.0)[:, None]
    t, v = fly((t_cmd, v_cmd), 0.15, first_order_filter(0.05, 0.001), duration_s=12.0, noise=0.0)
    late = t >= 1.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")                                  # silent, the second minimum's search too
        fit = fit_velocity_loop(t[late], v_cmd, v[late], t_cmd_s=t_cmd)
    m = re.fullmatch(r"ambiguous dead time: (\d+) ms and (\d+) ms fit about as well "
                     r"\(periodic excitation\? add steps of different lengths\)", fit.refused or "")
    assert m, fit.refused
    a, b = (int(x) / 1000.0 for x in m.groups())
    assert a == pytest.approx(fit.dead_time_s, abs=1e-3) and abs(a - b) >= 0.1
    for x in (a, b):
        assert min(abs((x - 0.15) % 0.4), 0.4 - abs((x - 0.15) % 0.4)) < 0.005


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
