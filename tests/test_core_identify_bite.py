"""The velocity-loop fit as behaviour (issue 12, mutation round 4): noise-free data are fit exactly
and wherever the clock starts, the residuals' colour is their pooled lag-1 autocorrelation and sets
the effective sample count, the model is read at the measurement times by linear interpolation, the
excitation's schedule is the documented one and bad arguments are refused, and the summary is
plain numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from daif_mav.core.identify import (FitLimits, _ar1, _Data, excitation_at, first_order_filter,
                                    fit_velocity_loop, second_order_filter, step_excitation,
                                    step_response_t63)

from test_identify_fit import fly


@pytest.fixture(scope="module")
def first_order_flight():
    """A noise-free first-order loop (dead time 0.12 s, lag 0.3 s) on a 1 ms grid, its fit."""
    sched = step_excitation(1.0, 10.0)
    t, v = fly(sched, 0.12, first_order_filter(0.3, 0.001), noise=0.0)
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


def test_a_fit_does_not_depend_on_where_the_clock_starts(first_order_flight):
    sched, t, v, fit = first_order_flight
    later = fit_velocity_loop(t + 1000.0, sched[1], v, t_cmd_s=sched[0] + 1000.0)
    assert later.ok
    assert later.dead_time_s == pytest.approx(fit.dead_time_s, abs=1e-5)
    assert later.lag_s == pytest.approx(fit.lag_s, rel=1e-5)
    assert later.r2 == pytest.approx(fit.r2, abs=1e-9)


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
    assert _ar1(np.zeros((10, 2))) == 0.0                               # no residual: no colour


def test_the_model_is_read_at_the_measurement_times_by_linear_interpolation():
    t0, dt = 100.0, 0.005
    grid = t0 + dt * np.arange(40)
    v_grid = np.stack([np.sin(3.0 * (grid - t0)) + (grid - t0) ** 2, np.cos(5.0 * (grid - t0))], axis=1)
    t_meas = np.array([t0, t0 + 0.0012, t0 + 0.0049, t0 + 0.0733, t0 + 0.19, grid[-1] - 0.002, grid[-2]])
    d = _Data(grid, np.zeros((40, 2)), t_meas, np.zeros((len(t_meas), 2)), dt, np.zeros(2))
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
