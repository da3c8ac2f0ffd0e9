"""The autopilot as a generative model (daif_mav.core.autopilot): its shaper replica, the exact
eq. 10 prediction over it, the parameter mapping, and daif+ on it."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from daif_mav.core import ControllerConfig, make_controller
from daif_mav.core.autopilot_plus import AutopilotDAIFPlusController
from daif_mav.core.autopilot import (ARDUCOPTER_PARAMS, IV, AutopilotModel,
                                     AxisLoopParams, _expm_small, autopilot_params)

AP = autopilot_params("ardupilot")


def test_parameters_map_onto_the_loops_and_bad_values_keep_the_default():
    ap = autopilot_params("ardupilot", {"PSC_JERK_XY": 8.0, "WPNAV_ACCEL": 400.0, "PSC_VELXY_P": 3.0,
                                        "PSC_VELXY_I": float("nan"), "NOT_A_PARAM": 1.0})
    h = ap.horizontal
    assert (h.jerk_max_m_s3, h.accel_max_m_s2, h.vel_p_1_s) == (8.0, 4.0, 3.0)
    assert h.vel_i_1_s2 == ARDUCOPTER_PARAMS["PSC_VELXY_I"]          # NaN read: the default
    assert h.kpa_1_s == pytest.approx(2.0)                             # jerk / accel
    assert dict(ap.source)["PSC_JERK_XY"] == 8.0 and "NOT_A_PARAM" not in dict(ap.source)
    px4 = autopilot_params("px4", {"MPC_XY_VEL_P_ACC": 2.5})
    assert not px4.horizontal.shaped and px4.horizontal.vel_p_1_s == 2.5 and px4.horizontal.pos_p_1_s == 0.0
    with pytest.raises(ValueError, match="unknown autopilot 'inav'"):
        autopilot_params("inav")
    with pytest.raises(ValueError, match="tau_att_s must be > 0"):
        AxisLoopParams(vel_p_1_s=1.0, vel_i_1_s2=0.0, tau_att_s=0.0)


@pytest.mark.parametrize("h", [1e-3, 0.02, 0.4, 3.0])
def test_small_expm_is_scipys_to_rounding(h):
    A = AutopilotModel(AP, 3)._axis[0][1]
    np.testing.assert_allclose(_expm_small(A * h), expm(A * h), rtol=0, atol=1e-13)


def _shaper_run(model, u, seconds):
    vs, acc = np.zeros((1, model.k)), np.zeros((1, model.k))
    out = []
    for _ in range(int(round(seconds / model.h_s))):
        vs, acc = model.shape(np.atleast_2d(u), vs, acc)
        out.append((vs[0].copy(), acc[0].copy()))
    return out


def test_shaper_respects_its_jerk_and_acceleration_limits_and_settles_on_the_command():
    model = AutopilotModel(AP, 2)
    run = _shaper_run(model, [3.0, 4.0], 12.0)       # a 5 m/s step on a diagonal: vector limits
    acc = np.array([a for _, a in run])
    jerk = np.linalg.norm(np.diff(acc, axis=0), axis=1) / model.h_s
    assert jerk.max() <= 5.0 * (1 + 1e-9)
    assert np.linalg.norm(acc, axis=1).max() == pytest.approx(2.5, rel=1e-9)   # it reaches the limit
    np.testing.assert_allclose(run[-1][0], [3.0, 4.0], atol=1e-6)
    assert np.all(np.linalg.norm([v for v, _ in run], axis=1) <= 5.0 * (1 + 1e-3))  # no overshoot
    np.testing.assert_allclose(acc[:, 0] * 4.0 - acc[:, 1] * 3.0, 0.0, atol=1e-12)   # along the error


def test_shaper_compiled_ticks_equal_the_reference_shaper():
    """The predictor's compiled tick loop and ``AutopilotModel.shape`` are one rule."""
    model = AutopilotModel(AP, 3)
    pred = model.predictor(1)
    pred.reset(0.0)
    pred._push(0.01, np.array([[1.5, -0.7, 0.4]]))
    pred._shadow(2.0)
    ref = _shaper_run(model, [1.5, -0.7, 0.4], 2.0)
    i = int(round(1.0 / model.h_s))    # the tick whose shaper has seen i - 4 ticks of the command
    vs, acc = pred._VS[i], pred._AS[i]
    np.testing.assert_allclose(vs[0], ref[i - 5][0], atol=1e-12)
    np.testing.assert_allclose(acc[0], ref[i - 5][1], atol=1e-12)


def _brute_force(model, x0, vs, acc, commands, t0, t1):
    """The full model (shaper + linear loops) ticked from t0 (on the grid) to t1: each tick takes
    the command acting at its start."""
    h = model.h_s
    x = x0[None].copy()
    n = int(round((t1 - t0) / h))
    for i in range(n):
        t = t0 + i * h
        u = [c for ta, c in commands if ta <= t + 1e-12][-1]
        x = model.tick(x, vs, acc)
        vs, acc = model.shape(np.atleast_2d(u), vs, acc)
    return x[0]


def test_prediction_over_the_horizon_is_the_models_own_motion_exactly():
    """eq. 10 through the shaper: e^{A h} (x - z(t0)) + z(t1) equals ticking the whole model
    from x(t0) with the shaper's state at t0 and the commands in flight."""
    model = AutopilotModel(AP, 3)
    h = model.h_s
    pred = model.predictor(1)
    pred.reset(0.0)
    rng = np.random.default_rng(3)
    commands = [(0.0, np.zeros(3))]
    for j in range(1, 40):   # a command every 20 ms, acting between ticks
        t_act = j * 0.02 + 0.0013
        u = rng.normal(0, 1.0, 3)
        pred._push(t_act, u[None])
        commands.append((t_act, u))
    t0, t1 = 200 * h, 280 * h   # on the grid: no interpolation
    x0 = rng.normal(0, 0.3, model.n)
    vs, acc = pred.shaper(t0)
    want = _brute_force(model, x0, vs, acc, commands, t0, t1)
    got = pred.predict(x0, t0, t1)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)


def test_a_command_that_overtakes_rewinds_the_shadow():
    model = AutopilotModel(AP, 2)
    a, b = model.predictor(1), model.predictor(1)
    for p in (a, b):
        p.reset(0.0)
        p._push(0.10, np.array([[1.0, 0.0]]))
    a._shadow(0.5)                       # computed with the 1 m/s command up to 0.5 s
    a._push(0.30, np.array([[0.0, 1.0]]))  # then a command acting before that: a rewind
    b._push(0.30, np.array([[0.0, 1.0]]))
    np.testing.assert_array_equal(a._shadow(0.9), b._shadow(0.9))


def test_a_steady_disturbance_is_taken_out_by_the_autopilots_own_integral():
    """With d constant and the command held, the model's vehicle returns to its position target
    and nothing is left uncancelled (what daif+'s feed-forward would add)."""
    model = AutopilotModel(AP, 2)
    x = np.zeros((1, model.n))
    x[0, model.k * 5:] = [0.0, 2.0]      # d = 2 m/s^2 east
    x = model.free(x, 30.0)
    X = model.axes_view(x)[0]
    assert abs(X[0, 1]) < 1e-3 and abs(X[IV, 1]) < 1e-3                 # back on the target
    np.testing.assert_allclose(model.uncancelled(x), 0.0, atol=1e-3)
    x0 = np.zeros((1, model.n))
    x0[0, model.k * 5 + 1] = 2.0
    assert model.uncancelled(x0)[0, 1] == pytest.approx(2.0)           # at the onset: all of it


def test_daif_plus_on_an_autopilot_model_is_its_own_class_and_infers_the_disturbance():
    model = AutopilotModel(AP, 2)
    ctrl = make_controller("daif+", model, ControllerConfig(k1=0.0, k2=1.6, max_command=5.0))
    assert isinstance(ctrl, AutopilotDAIFPlusController)
    # the vehicle accelerates east at 1 m/s^2 though the model predicts rest: d follows
    target = lambda t: np.zeros(4)
    for i in range(100):
        t = i * 0.02
        y = np.array([0.0, 0.5 * t * t, 0.0, t])
        ctrl.step(t, y, t + 0.3, target)
    assert ctrl.internals.disturbance[1] > 0.5 and abs(ctrl.internals.disturbance[0]) < 0.2
    fe = ctrl.internals.free_energy
    assert math.isfinite(fe.total) and fe.control >= -50


def test_times_must_be_one_grid_for_every_row():
    model = AutopilotModel(AP, 2)
    ctrl = make_controller("daif", model, batch=2)
    with pytest.raises(ValueError, match="one time grid"):
        ctrl.step(np.array([0.0, 0.01]), np.zeros((2, 4)), np.array([0.3, 0.31]), lambda t: np.zeros((2, 4)))


def test_predicted_velocity_of_a_step_is_the_models_step_response():
    from daif_mav.core.autopilot_plus import predict_velocity
    t = np.arange(0.0, 4.0, 0.02)
    v = predict_velocity(AP, np.array([0.5]), np.array([[1.0, 0.0]]), t)
    model = AutopilotModel(AP, 2)
    pred = model.predictor(1)
    pred.reset(0.0)
    pred._push(0.5 + AP.dead_time_s, np.array([[1.0, 0.0]]))
    want = np.array([pred._shadow(x)[0, 2] for x in t])
    np.testing.assert_allclose(v[:, 0], want, atol=1e-12)
    assert v[0, 0] == 0.0 and 0.95 < v[-1, 0] < 1.01 and np.all(np.abs(v[:, 1]) < 1e-12)


def test_identify_reports_how_well_the_parameter_model_predicts():
    """The check is the prediction error: zero on the model's own response, larger on a loop
    that is not the model (a plain first-order lag)."""
    from daif_mav.companion.flightlog import VelocityData
    from daif_mav.companion.identify import parameter_model_check
    from daif_mav.core.autopilot_plus import predict_velocity

    class Fit:
        first_order = (0.2, 0.4)

    t = np.arange(0.0, 8.0, 0.02)
    t_cmd = np.arange(0.0, 8.0, 0.02)
    cmd = np.where((t_cmd > 1.0) & (t_cmd < 4.0), 1.0, 0.0)[:, None] * np.array([[1.0, 0.0]])
    own = VelocityData(t, predict_velocity(AP, t_cmd, cmd, t), t_cmd, cmd, "test", "ardupilot")
    check = parameter_model_check(own, Fit())
    assert check["rms_error_pct_of_step"] < 0.01 and check["step_m_s"] == 1.0
    lag = np.zeros_like(t)
    for i in range(1, len(t)):
        u = 1.0 if 1.2 < t[i] < 4.2 else 0.0
        lag[i] = lag[i - 1] + (u - lag[i - 1]) * 0.02 / 0.4
    other = VelocityData(t, np.stack([lag, 0 * lag], 1), t_cmd, cmd, "test", "ardupilot")
    check = parameter_model_check(other, Fit())
    assert check["rms_error_pct_of_step"] > 3.0 and check["first_order_pct_of_step"] < 2.0
