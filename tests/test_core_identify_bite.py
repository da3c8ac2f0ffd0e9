"""The velocity-loop fit as behaviour (issue 12, mutation round 4): noise-free data are fit exactly
and wherever the clock starts, the residuals' colour is their pooled lag-1 autocorrelation and sets
the effective sample count, the model is read at the measurement times by linear interpolation, the
excitation's schedule is the documented one and bad arguments are refused, and the summary is
plain numbers."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from scipy import signal

from daif_mav.core.excitation import excitation_at, step_excitation
from daif_mav.core.identify import FitLimits, _ar1, _jacobian_cov, _undisturbed, fit_velocity_loop
from daif_mav.core.responses import (GridData, cell_means, delayed, first_order_filter, higher_order_filter,
                                     second_order_filter, simulate, step_response_t63)

from test_identify_fit import fly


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
