"""The path feed-forward: the command that flies a model along a mission path (core/feedforward.py),
checked against the models' own step functions."""

import numpy as np
import pytest
from scipy.signal import lfilter

from daif_mav.core.autopilot import AutopilotModel, autopilot_params
from daif_mav.core.feedforward import GRID_S, PathFeedforward, inverse_filter
from daif_mav.core.models import AxisModel
from daif_mav.core.mission_paths import ApproachedPath, SmoothPath
from daif_mav.core.paths import WaypointPath

PTS = [[0, 0, -10], [20, 0, -10], [20, 20, -12], [0, 25, -12]]


def mission_like():
    return SmoothPath(PTS, [2, 3, 1.5], 1.0, holds_s=[0, 0, 2, 0])


def fly_model(model, path, ff):
    """The model's own loop (its shaper and linear part at its loop tick) flown on the commands
    ``ff`` gives (None: the target's velocity): (times, the model's velocity, the target's)."""
    k = 3
    z = np.zeros((1, 6 * k))
    vs, as_ = np.zeros((1, k)), np.zeros((1, k))
    h = model.h_s
    t = np.arange(0.0, path.duration_s + 5.0, h)
    v_model, v_tgt = np.empty((len(t), k)), np.empty((len(t), k))
    for i, ti in enumerate(t):
        tgt = path.state(ti)[k:]
        u = tgt if ff is None else ff.command(path, ti)
        vs, as_ = model.shape(u[None], vs, as_)
        z = model.tick(z, vs, as_)
        v_model[i], v_tgt[i] = z[0, k:2 * k], tgt
    return t, v_model, v_tgt


def test_the_inverse_of_a_first_order_lag_leads_by_its_lag_times_the_acceleration():
    lag = 0.25
    path = mission_like()
    num, den, lead = inverse_filter(np.array([[-1 / lag]]), np.array([1 / lag]), np.array([1.0]), GRID_S)
    t = np.arange(0.0, path.duration_s, GRID_S)
    v = path.velocities(t)[:, 0]
    u = np.interp(t + lead, t, lfilter(num, den, v))
    on_ramp = (t > 0.8) & (t < 1.9)            # the first leg's speeding up, 1 m/s^2
    assert u[on_ramp] == pytest.approx(v[on_ramp] + lag * 1.0, abs=3e-3)
    cruise = (t > 4.0) & (t < 9.0)
    assert u[cruise] == pytest.approx(v[cruise], abs=1e-6)


def test_only_px4s_unshaped_loops_are_inverted():
    assert PathFeedforward(AutopilotModel(autopilot_params("px4"), 3)).active
    assert not PathFeedforward(AutopilotModel(autopilot_params("ardupilot"), 3)).active
    assert not PathFeedforward(AxisModel(3, 0.25)).active


def test_the_px4_model_flown_on_the_feedforward_follows_the_path_velocity():
    model = AutopilotModel(autopilot_params("px4"), 3)
    path = SmoothPath(PTS[:3], [2, 3], 1.0)
    ff = PathFeedforward(model)
    _, v_plain, v_tgt = fly_model(model, path, None)
    _, v_ff, _ = fly_model(model, path, ff)
    err_plain = np.linalg.norm(v_plain - v_tgt, axis=1)
    err_ff = np.linalg.norm(v_ff - v_tgt, axis=1)
    assert err_plain.max() > 1.0        # SIH's drag against a 0.4 integral: far behind a 1 m/s^2 ramp
    assert err_ff.max() < 0.25 * err_plain.max()
    assert np.sqrt(np.mean(err_ff ** 2)) < 0.1 * np.sqrt(np.mean(err_plain ** 2))
    # after the end the integral unwinds (the command leads it back), then the target's rest
    end = path.duration_s
    assert np.abs(ff.command(path, end + 14.0)).max() < 0.25 * np.abs(ff.command(path, end + 2.0)).max()
    assert ff.command(path, end + 20.0) is None


def test_no_stable_inverse_keeps_the_target_velocity_and_polylines_have_none():
    # G = (1 - s) / (s + 1)^2: a zero in the right half-plane
    A = np.array([[0.0, 1.0], [-1.0, -2.0]])
    assert inverse_filter(A, np.array([0.0, 1.0]), np.array([1.0, -1.0])) is None
    ff = PathFeedforward(AutopilotModel(autopilot_params("px4"), 3))
    assert ff.command(WaypointPath([[0, 0], [10, 0], [10, 10]], 2.0), 3.0) is None


def test_an_approach_takes_each_part_feedforward():
    path = mission_like()
    ap = ApproachedPath(path, [-10.0, 5.0, -10.0], 2.0, 1.0)
    ff = PathFeedforward(AutopilotModel(autopilot_params("px4"), 3))
    for t in (0.5, ap.approach_s - 0.5, ap.approach_s + 1.0, ap.approach_s + 20.0):
        sub, ts = ap.part(t)
        assert np.all(ff.command(ap, t) == ff.command(sub, ts))
        assert np.all(ap.state(t) == sub.state(ts))
    assert ap.part(0.5)[0] is ap.approach and ap.part(ap.approach_s + 1.0)[0] is path
