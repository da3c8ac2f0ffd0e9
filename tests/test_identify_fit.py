"""The velocity-loop fit (daif_mav.core.identify): closed forms, recovery from seeded synthetic
data, and refusals of data that do not support a fit."""

import math

import numpy as np
import pytest
from scipy import signal

from daif_mav.core.excitation import excitation_at, step_excitation
from daif_mav.core.identify import FitLimits, fit_velocity_loop
from daif_mav.core.responses import (ONE_TAU, delayed, first_order_filter, second_order_filter, simulate,
                                     step_response_t63)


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
