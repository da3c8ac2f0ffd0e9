"""The path feed-forward: the command that flies a model along a mission path (core/feedforward.py),
checked against the models' own step functions."""

import numpy as np
import pytest

from daif_mav.core.autopilot import AutopilotModel, autopilot_params
from daif_mav.core.feedforward import PathFeedforward, inverse_filter
from daif_mav.core.models import AxisModel
from daif_mav.core.paths import ApproachedPath, SmoothPath, WaypointPath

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


def test_first_order_lag_is_led_by_its_lag_times_the_acceleration():
    lag = 0.25
    path = mission_like()
    ff = PathFeedforward(AxisModel(3, lag))
    # the first leg's speeding up (1 m/s^2 for 2 s), past the roll-off's own settling
    for t in np.arange(0.8, 1.9, 0.1):
        v = path.state(t)[3:]
        assert ff.command(path, t) == pytest.approx(v + lag * np.array([1.0, 0, 0]), abs=2e-3)
    t_cruise = 5.0   # at constant speed: the target's velocity itself
    assert ff.command(path, t_cruise) == pytest.approx(path.state(t_cruise)[3:], abs=1e-6)
    # it leads: at the start the command is already rising towards v + lag a; at rest after the end
    assert 0.0 < ff.command(path, 0.0)[0] < lag * 1.0
    assert np.abs(ff.command(path, path.duration_s + 4.0)).max() < 1e-3


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_model_flown_on_the_feedforward_follows_the_path_velocity(autopilot):
    model = AutopilotModel(autopilot_params(autopilot), 3)
    path = SmoothPath(PTS[:3], [2, 3], 1.0)
    ff = PathFeedforward(model)
    assert ff.active
    _, v_plain, v_tgt = fly_model(model, path, None)
    _, v_ff, _ = fly_model(model, path, ff)
    err_plain = np.linalg.norm(v_plain - v_tgt, axis=1)
    err_ff = np.linalg.norm(v_ff - v_tgt, axis=1)
    # PX4 (SIH's drag against a 0.4 integral) lags a 1 m/s^2 ramp by far more than ArduCopter
    assert err_plain.max() > (1.0 if autopilot == "px4" else 0.4)
    # (ArduCopter's shaper is inverted in its linear range: its jerk limit is left to the feedback)
    assert err_ff.max() < (0.25 if autopilot == "px4" else 0.35) * err_plain.max()
    assert np.sqrt(np.mean(err_ff ** 2)) < 0.1 * np.sqrt(np.mean(err_plain ** 2)) + 0.01


def test_no_stable_inverse_keeps_the_target_velocity_and_polylines_have_none():
    # G = (1 - s) / (s + 1)^2: a zero in the right half-plane
    A = np.array([[0.0, 1.0], [-1.0, -2.0]])
    assert inverse_filter(A, np.array([0.0, 1.0]), np.array([1.0, -1.0])) is None
    ff = PathFeedforward(AxisModel(3, 0.3))
    assert ff.command(WaypointPath([[0, 0], [10, 0], [10, 10]], 2.0), 3.0) is None


def test_an_approach_takes_each_part_feedforward():
    path = mission_like()
    ap = ApproachedPath(path, [-10.0, 5.0, -10.0], 2.0, 1.0)
    ff = PathFeedforward(AxisModel(3, 0.25))
    for t in (0.5, ap.approach_s - 0.5, ap.approach_s + 1.0, ap.approach_s + 20.0):
        sub, ts = ap.part(t)
        assert np.all(ff.command(ap, t) == ff.command(sub, ts))
        assert np.all(ap.state(t) == sub.state(ts))
    assert ap.part(0.5)[0] is ap.approach and ap.part(ap.approach_s + 1.0)[0] is path
