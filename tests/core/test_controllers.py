"""The controllers (daif_mav.core.controllers) as behaviour: the PI law's closed forms, clamp and
anti-windup per row; each controller's first and second steps against closed forms; D-AIF's two
flows step by step against theirs (eq. 15's control flow towards its prior mean, eq. 10's prior in
the belief); reset; the one-flight vs batch shapes of commands and internals; a long flight's
bounded command history; a batch's saturation flags as a row mask; integer measurements; and the
validation messages. (That a batch row is the row flown alone: test_batch_equivalence.py.)"""

from __future__ import annotations

import math

import numpy as np
import pytest

from daif_mav.core import (AxisModel, ControllerConfig, PILaw, aifc_free_energy, daif_free_energy,
                           make_controller, paper_line, first_order_velocity)
from daif_mav.core.controllers import Controller, Internals
from daif_mav.core.daif_plus import DAIFPlusConfig


# variances 1 and kappa 1: the belief optimum is the mean of prior and measurement, the flow
# decays at exp(-2 dt); kappa_a = 3 with control variance 1: the control flow decays at exp(-3 dt)
SIMPLE = dict(state_var=1.0, obs_var=1.0, control_var=1.0, kappa_x=1.0, kappa_a=3.0)


def _const_target(state):
    state = np.asarray(state, dtype=float)
    return lambda t: state if np.ndim(t) == 0 else np.broadcast_to(state, (len(t), len(state))).copy()


# -- the PI law ------------------------------------------------------------------------------------
def test_pi_law_acceleration_closed_form_has_no_integral():
    law = PILaw(2, "acceleration", k1=3.0, k2=5.0, batch=2)
    e = np.array([[1.0, -2.0, 0.5, 0.25], [0.0, 1.0, -1.0, 2.0]])
    tgt = np.array([[9.0, 9.0, 7.0, 7.0]] * 2)
    for _ in range(3):
        cmd = law(e, tgt, 0.1)
    np.testing.assert_array_equal(cmd, -3.0 * e[:, :2] - 5.0 * e[:, 2:])   # no feed-forward, no integral
    np.testing.assert_array_equal(law.integral, np.zeros((2, 2)))
    assert law.saturated.tolist() == [False, False] and law.saturations.tolist() == [0, 0]


@pytest.mark.parametrize("feedforward", [True, False])
def test_pi_law_velocity_closed_form_integrates_the_position_error(feedforward):
    law = PILaw(2, "velocity", k1=3.0, k2=5.0, feedforward=feedforward, batch=1)
    tgt = np.array([[0.0, 0.0, 0.7, -0.2]])
    e1, e2 = np.array([[1.0, -2.0, 9.0, 9.0]]), np.array([[0.5, 0.5, 9.0, 9.0]])
    ff = tgt[:, 2:] if feedforward else 0.0
    np.testing.assert_allclose(law(e1, tgt, 0.0), -5.0 * e1[:, :2] + ff, atol=1e-15)    # first step: dt = 0
    np.testing.assert_allclose(law(e1, tgt, 0.1), -5.0 * e1[:, :2] - 3.0 * 0.1 * e1[:, :2] + ff, atol=1e-15)
    integral = 0.1 * e1[:, :2] + 0.2 * e2[:, :2]
    np.testing.assert_allclose(law(e2, tgt, 0.2), -5.0 * e2[:, :2] - 3.0 * integral + ff, atol=1e-15)
    np.testing.assert_allclose(law.integral, integral, atol=1e-15)
    offset = np.array([[0.25, -0.5]])
    law.reset()
    np.testing.assert_allclose(law(e1, tgt, 0.0, offset), -5.0 * e1[:, :2] + ff + offset, atol=1e-15)


@pytest.mark.parametrize("batch_path", [False, True])
def test_pi_law_clamps_the_norm_keeps_the_direction_and_freezes_the_integral(batch_path):
    law = PILaw(2, "velocity", k1=1.0, k2=1.0, max_command=5.0, feedforward=False, batch=1)
    dt = np.array([0.5]) if batch_path else 0.5
    e = np.array([[-2.0, -1.0, 0.0, 0.0]])
    cmd = law(e, np.zeros((1, 4)), dt)           # -e_p - 0.5 e_p = (3, 1.5): under 5
    np.testing.assert_allclose(cmd, [[3.0, 1.5]], atol=1e-15)
    assert not law.saturated[0] and law.saturations[0] == 0
    np.testing.assert_allclose(law.integral, [[-1.0, -0.5]], atol=1e-15)
    e = np.array([[-10.0, 0.0, 0.0, 0.0]])
    cmd = law(e, np.zeros((1, 4)), dt)           # 10 + 1 + 5 = 16 along x: clamped to 5, same direction
    assert math.isclose(float(np.linalg.norm(cmd)), 5.0, rel_tol=1e-12)
    unclamped = np.array([16.0, 0.5])
    np.testing.assert_allclose(cmd[0], unclamped * 5.0 / np.linalg.norm(unclamped), atol=1e-14)
    assert law.saturated[0] and law.saturations[0] == 1
    np.testing.assert_allclose(law.integral, [[-1.0, -0.5]], atol=1e-15)   # frozen while clamped
    cmd = law(np.array([[-2.0, 0.0, 0.0, 0.0]]), np.zeros((1, 4)), dt)   # 2 + (1 + 1) = 4 by 0.5
    np.testing.assert_allclose(cmd, [[4.0, 0.5]], atol=1e-14)
    assert not law.saturated[0] and law.saturations[0] == 1
    law.reset()
    assert law.saturations[0] == 1 and not law.saturated[0]          # reset keeps the count
    np.testing.assert_array_equal(law.integral, np.zeros((1, 2)))


@pytest.mark.parametrize("batch_path", [False, True])
def test_a_command_exactly_at_the_bound_is_not_clamped(batch_path):
    law = PILaw(2, "acceleration", k1=1.0, k2=0.0, max_command=5.0, batch=1)
    dt = np.array([0.1]) if batch_path else 0.1
    cmd = law(np.array([[-3.0, -4.0, 0.0, 0.0]]), np.zeros((1, 4)), dt)
    assert cmd.tolist() == [[3.0, 4.0]] and not law.saturated[0] and law.saturations[0] == 0


def test_pi_law_clamps_each_row_alone_and_counts_per_row():
    law = PILaw(1, "velocity", k1=1.0, k2=1.0, max_command=2.0, feedforward=False, batch=3)
    e = np.array([[-1.0, 0.0], [-5.0, 0.0], [3.0, 0.0]])
    dt = np.full(3, 0.5)
    cmd = law(e, np.zeros((3, 2)), dt)
    np.testing.assert_allclose(cmd, [[1.5], [2.0], [-2.0]], atol=1e-15)
    assert law.saturated.tolist() == [False, True, True]
    assert law.saturations.tolist() == [0, 1, 1]
    np.testing.assert_allclose(law.integral, [[-0.5], [0.0], [0.0]], atol=1e-15)  # frozen rows stay 0
    law(e, np.zeros((3, 2)), dt)
    assert law.saturations.tolist() == [0, 2, 2]
    law(np.zeros((3, 2)), np.zeros((3, 2)), dt)
    assert law.saturated.tolist() == [False, False, False] and law.saturations.tolist() == [0, 2, 2]


def test_without_a_bound_nothing_is_ever_saturated():
    law = PILaw(1, "acceleration", k1=1e6, k2=1e6, batch=2)
    law(np.full((2, 2), 1e3), np.zeros((2, 2)), np.full(2, 0.1))
    assert law.saturated.tolist() == [False, False] and law.saturations.tolist() == [0, 0]


# -- configuration and construction ----------------------------------------------------------------
@pytest.mark.parametrize("field", ["k1", "k2", "kappa_x", "kappa_a", "kappa_u", "state_var", "obs_var",
                                   "control_var", "max_command"])
@pytest.mark.parametrize("value", [-1.0, math.inf, math.nan, "1"])
def test_config_rejects_non_finite_negative_or_non_numbers_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"^{field} must be a finite number >= 0, got {re_repr(value)}$"):
        ControllerConfig(**{field: value})


def re_repr(value):
    import re
    return re.escape(repr(value))


@pytest.mark.parametrize("field", ["state_var", "obs_var", "control_var", "kappa_x", "kappa_a", "max_command"])
def test_config_rejects_zero_where_it_must_be_positive(field):
    with pytest.raises(ValueError, match=rf"^{field} must be > 0, got 0(\.0)?$"):
        ControllerConfig(**{field: 0.0})


def test_config_accepts_zero_gains_ints_flags_and_no_bound():
    cfg = ControllerConfig(k1=0, k2=0.0, kappa_u=0.0, max_command=None, closed_form=True,
                           feedforward=False, phi_literal=True)
    assert cfg.k1 == 0 and cfg.max_command is None
    new = cfg.with_(k2=3.0, max_command=2)
    assert new.k2 == 3.0 and new.max_command == 2 and new.closed_form and cfg.k2 == 0.0
    with pytest.raises(ValueError, match="k2 must be"):
        cfg.with_(k2=-3.0)


def test_construction_errors_name_the_problem():
    from daif_mav.core import LTIModel
    m = AxisModel(2, 0.0)
    with pytest.raises(ValueError, match=r"^model must be an AxisModel or an AutopilotModel \(per-axis \[position, velocity, \.\.\.\] state\)$"):
        make_controller("pi", LTIModel(m.A, m.B, m.C))
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match=rf"^batch must be a positive integer, got {bad!r}$"):
            make_controller("pi", m, batch=bad)
    assert make_controller("pi", m, batch=2.0).B == 2
    assert make_controller("pi", m).config == ControllerConfig()
    with pytest.raises(NotImplementedError):
        Controller(m).step(0.0, np.zeros(4), 0.1, _const_target(np.zeros(4)))


# -- input validation --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd"])
def test_one_flight_input_errors(name):
    c = make_controller(name, AxisModel(2, 0.3))
    tgt = _const_target(np.zeros(4))
    with pytest.raises(ValueError, match=r"^measurement must have 4 entries, got shape \(3,\)$"):
        c.step(0.0, [0.0, 0.0, 0.0], 0.1, tgt)
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match=r"^measurement contains NaN or Inf$"):
            c.step(0.0, [0.0, bad, 0.0, 0.0], 0.1, tgt)
    with pytest.raises(ValueError, match=r"^t_s must be finite, got nan$"):
        c.step(math.nan, np.zeros(4), 0.1, tgt)
    with pytest.raises(ValueError, match=r"^t_s must be finite, got inf$"):
        c.step(math.inf, np.zeros(4), math.inf, tgt)
    with pytest.raises(ValueError, match=r"^t_act must be >= t_s \(horizon >= 0\), got t_s=1\.0, t_act=0\.5$"):
        c.step(1.0, np.zeros(4), 0.5, tgt)
    c.step(1.0, np.zeros(4), 1.0, tgt)                      # a zero horizon is fine
    c.step(1.0, np.zeros(4), 1.1, tgt)                      # and so is the same sample time again
    with pytest.raises(ValueError, match=r"^sample time went backwards \(0\.5 < 1\.0\): reset\(\) first$"):
        c.step(0.5, np.zeros(4), 0.6, tgt)
    c.reset()
    c.step(0.5, np.zeros(4), 0.6, tgt)                      # after reset, any start


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_batch_input_errors_catch_any_row(name):
    c = make_controller(name, AxisModel(2, 0.3), batch=2)
    tgt = _const_target(np.zeros(4))
    t = np.array([1.0, 1.0])
    with pytest.raises(ValueError, match=r"^measurement must have \(2, 4\) entries, got shape \(2, 3\)$"):
        c.step(t, np.zeros((2, 3)), t + 0.1, tgt)
    with pytest.raises(ValueError, match=r"^measurement must have \(2, 4\) entries, got shape \(1, 4\)$"):
        c.step(t, np.zeros((1, 4)), t + 0.1, tgt)
    with pytest.raises(ValueError, match="t_s must be finite"):
        c.step(np.array([1.0, math.nan]), np.zeros((2, 4)), t + 0.1, tgt)
    with pytest.raises(ValueError, match="t_act must be >= t_s"):
        c.step(t, np.zeros((2, 4)), np.array([1.1, 0.9]), tgt)
    with pytest.raises(ValueError, match="t_act must be >= t_s"):
        c.step(1.0, np.zeros((2, 4)), np.array([1.1, 0.9]), tgt)   # a float t_s, per-row t_act
    c.step(t, np.zeros((2, 4)), t, tgt)                   # a zero horizon is fine in a batch too
    c.step(t, np.zeros((2, 4)), t + 0.1, tgt)
    with pytest.raises(ValueError, match="sample time went backwards"):
        c.step(np.array([1.2, 0.9]), np.zeros((2, 4)), t + 0.3, tgt)


def test_check_false_skips_validation():
    c = make_controller("pi", AxisModel(2, 0.0))
    u = c.step(0.0, [math.nan, 0.0, 0.0, 0.0], 0.1, _const_target(np.zeros(4)), check=False)
    assert u.shape == (2,) and math.isnan(u[0])
    c.step(-1.0, np.zeros(4), -2.0, _const_target(np.zeros(4)), check=False)   # backwards, negative horizon


# -- the controllers' steps in closed form ------------------------------------------------------------
def test_daif_first_and_second_steps_in_closed_form():
    model = AxisModel(1, 0.5)                      # velocity input, lam = 2
    cfg = ControllerConfig(k1=0.4, k2=1.5, **SIMPLE)
    c = make_controller("daif", model, cfg)
    tgt_state = np.array([1.0, 0.5])
    tgt = _const_target(tgt_state)
    t0, y0, h = 1.0, np.array([0.2, -0.3]), 0.3
    u0 = c.step(t0, y0, t0 + h, tgt)
    it = c.internals
    np.testing.assert_array_equal(it.prior, y0)          # first step: the measurement is the prior
    np.testing.assert_allclose(it.belief, y0, atol=1e-15)  # ... and the belief (dt = 0)
    x_pred = model.free(y0, h)                          # no command yet: free motion over h
    np.testing.assert_allclose(it.predicted, x_pred, atol=1e-15)
    np.testing.assert_allclose(it.error, x_pred - tgt_state, atol=1e-15)
    a_bar0 = -1.5 * (x_pred[0] - 1.0) + 0.5             # no integral yet, plus feed-forward
    np.testing.assert_allclose(it.a_bar, [a_bar0], atol=1e-14)
    np.testing.assert_array_equal(u0, it.a_bar)         # first command: the prior mean itself
    assert it.t_s == t0 and it.t_act == t0 + h and not it.saturated
    # second step 0.5 s on: the prior is the belief carried through the command that acted from t0 + h
    dt, y1 = 0.5, np.array([0.1, 0.4])
    u1 = c.step(t0 + dt, y1, t0 + dt + h, tgt)
    it = c.internals
    prior = model.propagate(model.free(y0, h), u0, dt - h)
    np.testing.assert_allclose(it.prior, prior, atol=1e-14)
    x_star = 0.5 * (prior + y1)
    belief = x_star + math.exp(-2.0 * dt) * (y0 - x_star)
    np.testing.assert_allclose(it.belief, belief, atol=1e-14)
    x_pred = model.propagate(belief, u0, h)
    np.testing.assert_allclose(it.predicted, x_pred, atol=1e-14)
    e_p = x_pred[0] - 1.0
    a_bar1 = -1.5 * e_p - 0.4 * dt * e_p + 0.5
    np.testing.assert_allclose(it.a_bar, [a_bar1], atol=1e-13)
    np.testing.assert_allclose(u1, a_bar1 + math.exp(-3.0 * dt) * (u0 - a_bar1), atol=1e-13)
    np.testing.assert_allclose(it.eps_obs, y1 - belief, atol=1e-14)
    assert it.t_s == t0 + dt and it.t_act == t0 + dt + h
    fe = daif_free_energy(it.belief, it.prior, it.y, model.C, it.command, it.a_bar, c.prec)
    assert it.free_energy.total == pytest.approx(fe.total, rel=1e-12)
    assert it.as_dict()["free_energy"] == pytest.approx(fe.total, rel=1e-12)


def test_daif_closed_form_belief_is_the_eq16_optimum_from_the_first_step():
    model = AxisModel(1, 0.0)
    cfg = ControllerConfig(k1=2.0, k2=3.0, closed_form=True, **SIMPLE)
    c = make_controller("daif", model, cfg)
    tgt = _const_target(np.zeros(2))
    c.step(0.0, [0.4, 0.2], 0.0, tgt)
    np.testing.assert_allclose(c.internals.belief, [0.4, 0.2], atol=1e-15)
    c.step(0.1, [1.0, 1.0], 0.1, tgt)
    it = c.internals
    np.testing.assert_allclose(it.belief, 0.5 * (it.prior + np.array([1.0, 1.0])), atol=1e-15)
    # the acceleration law with a zero horizon: -k1 e_p - k2 e_v on the belief itself
    np.testing.assert_allclose(it.a_bar, [-2.0 * it.belief[0] - 3.0 * it.belief[1]], atol=1e-14)


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_reset_starts_afresh_even_at_an_earlier_time(name):
    model = AxisModel(2, 0.3)
    cfg = ControllerConfig(k1=0.5, k2=1.2, max_command=2.0) if name != "daif+" else None
    used, fresh = make_controller(name, model, cfg), make_controller(name, model, cfg)
    rng = np.random.default_rng(3)
    path = paper_line(1.0).state
    for i in range(30):
        used.step(5.0 + 0.02 * i, rng.normal(0, 0.5, 4), 5.25 + 0.02 * i, path)
    used.reset()
    for i in range(30):
        t, y = 0.02 * i, rng.normal(0, 0.5, 4)
        assert np.array_equal(used.step(t, y, t + 0.25, path), fresh.step(t, y, t + 0.25, path)), i
    np.testing.assert_array_equal(used.law.integral, fresh.law.integral)


def test_aifc_steps_in_closed_form():
    model = AxisModel(1, 0.5)
    # Pi_mu = 1, Pi_o = 1/3: the optimum is 3/4 prior + 1/4 measurement, the flow decays at exp(-4/3 dt)
    cfg = ControllerConfig(kappa_u=2.0, state_var=1.0, obs_var=3.0, control_var=7.0, kappa_x=1.0)
    c = make_controller("aifc", model, cfg)
    tgt_state = np.array([1.0, 0.5])
    tgt = _const_target(tgt_state)
    y0 = np.array([0.2, -0.3])
    u0 = c.step(1.0, y0, 1.3, tgt)
    it = c.internals
    x0 = 0.75 * tgt_state + 0.25 * y0               # first step: the eq. 7 optimum
    np.testing.assert_allclose(it.belief, x0, atol=1e-15)
    np.testing.assert_array_equal(it.prior, tgt_state)
    eps = y0 - x0
    np.testing.assert_allclose(it.error, eps, atol=1e-15)
    np.testing.assert_allclose(u0, [-2.0 * eps[0] + 0.5], atol=1e-15)   # k2 = kappa_u, dt = 0
    assert it.t_s == 1.0 and it.t_act == 1.3
    y1 = np.array([0.6, 0.1])
    u1 = c.step(1.25, y1, 1.55, tgt)
    x_star = 0.75 * tgt_state + 0.25 * y1
    x1 = x_star + math.exp(-4.0 / 3.0 * 0.25) * (x0 - x_star)   # eq. 4's exact flow step
    np.testing.assert_allclose(c.internals.belief, x1, atol=1e-14)
    eps1 = y1 - x1
    np.testing.assert_allclose(u1, [-2.0 * eps1[0] - 2.0 * 0.25 * eps1[0] + 0.5], atol=1e-14)
    it = c.internals
    assert it.t_s == 1.25 and it.t_act == 1.55
    fe = aifc_free_energy(it.belief, it.prior, it.y, model.C, c.prec)
    assert it.free_energy.total == pytest.approx(fe.total, rel=1e-12)
    np.testing.assert_allclose(c.prec.state, [1.0, 1.0]) and np.testing.assert_allclose(c.prec.obs, [1 / 3, 1 / 3])


def test_pi_is_the_law_on_the_raw_error_at_the_sample_time():
    model = AxisModel(1, 0.0)
    c = make_controller("pi", model, ControllerConfig(k1=2.0, k2=3.0))
    path = lambda t: np.array([t, 1.0]) if np.ndim(t) == 0 else np.stack([t, np.ones_like(t)], axis=-1)
    u = c.step(2.0, [1.5, 0.5], 2.4, path)
    np.testing.assert_allclose(u, [-2.0 * (1.5 - 2.0) - 3.0 * (0.5 - 1.0)], atol=1e-15)
    it = c.internals
    assert it.belief is None and it.prior is None and it.eps_obs is None and it.free_energy is None
    assert it.as_dict()["free_energy"] is None
    np.testing.assert_array_equal(it.target, [2.0, 1.0])
    vel = make_controller("pi", AxisModel(1, 0.4), ControllerConfig(k1=2.0, k2=3.0))
    vel.step(1.0, [0.5, 0.0], 1.1, _const_target([0.0, 0.25]))
    u = vel.step(1.2, [0.5, 0.0], 1.3, _const_target([0.0, 0.25]))
    np.testing.assert_allclose(u, [-3.0 * 0.5 - 2.0 * 0.2 * 0.5 + 0.25], atol=1e-14)
    assert vel.internals.t_s == 1.2 and vel.internals.t_act == 1.3


def test_ppd_with_an_acceleration_input_keeps_k1_on_the_predicted_position():
    c = make_controller("ppd", AxisModel(1, 0.0), ControllerConfig(k1=2.0, k2=3.0))
    u = c.step(1.0, [0.5, 1.0], 1.5, _const_target([0.0, 0.0]))
    np.testing.assert_allclose(u, [-2.0 * (0.5 + 1.0 * 0.5) - 3.0 * 1.0], atol=1e-15)
    np.testing.assert_allclose(c.internals.predicted, [1.0, 1.0], atol=1e-15)
    assert c.law.k1 == 2.0 and make_controller("ppd", AxisModel(1, 0.3)).law.k1 == 0.0


def test_smith_adds_the_models_own_motion_over_the_horizon():
    model = AxisModel(1, 0.5)
    c = make_controller("smith", model, ControllerConfig(k1=0.7, k2=1.0, feedforward=False))
    tgt = _const_target([0.3, 0.0])
    u0 = c.step(1.0, [1.0, 0.0], 1.3, tgt)
    np.testing.assert_allclose(c.internals.predicted, [1.0, 0.0], atol=0)   # no command yet: z = 0
    np.testing.assert_allclose(u0, [-0.7], atol=1e-15)                      # dt = 0: no integral
    y1 = np.array([0.8, -0.2])
    u1 = c.step(1.2, y1, 1.5, tgt)
    z = lambda t: model.propagate(np.zeros(2), u0, max(t - 1.3, 0.0))   # u0 acts from 1.3
    x_pred = y1 + z(1.5) - z(1.2)
    it = c.internals
    np.testing.assert_allclose(it.predicted, x_pred, atol=1e-15)
    np.testing.assert_allclose(it.error, x_pred - [0.3, 0.0], atol=1e-15)
    e_p = x_pred[0] - 0.3
    np.testing.assert_allclose(u1, [-e_p - 0.7 * 0.2 * e_p], atol=1e-15)
    assert it.belief is None and it.t_s == 1.2 and it.t_act == 1.5
    # third step: both commands have acted by t_s, z(t_s) != 0
    y2 = np.array([0.5, 0.1])
    c.step(1.8, y2, 2.1, tgt)

    def z(t):
        out = model.propagate(np.zeros(2), u0, min(max(t - 1.3, 0.0), 0.2))   # u0 over [1.3, 1.5)
        return model.propagate(out, u1, t - 1.5) if t > 1.5 else out
    np.testing.assert_allclose(c.internals.predicted, y2 + z(2.1) - z(1.8), atol=1e-14)
    assert np.abs(z(1.8)).max() > 0.05


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_constructed_directly_a_controller_flies_one_flight(name):
    from daif_mav.core import CONTROLLERS
    c = CONTROLLERS[name](AxisModel(2, 0.3))
    assert c.B == 1
    assert c.step(0.0, np.zeros(4), 0.1, paper_line().state).shape == (2,)


# -- shapes ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_one_flight_and_batch_shapes_of_commands_and_internals(name):
    model = AxisModel(3, 0.4)
    cfg = ControllerConfig(max_command=0.5) if name != "daif+" else DAIFPlusConfig(max_command=0.5)
    one, bat = make_controller(name, model, cfg), make_controller(name, model, cfg, batch=2)
    path = _const_target(np.arange(6.0))
    for i in range(3):
        u1 = one.step(0.1 * i, np.zeros(6), 0.1 * i + 0.2, path)
        ub = bat.step(np.full(2, 0.1 * i), np.zeros((2, 6)), np.full(2, 0.1 * i + 0.2), path)
    assert u1.shape == (3,) and ub.shape == (2, 3)
    it, ib = one.internals, bat.internals
    assert it.y.shape == (6,) and it.command.shape == (3,) and it.error.shape == (6,)
    assert it.predicted.shape == (6,) and it.target.shape == (6,)
    assert isinstance(it.saturated, bool) and it.saturated
    assert ib.y.shape == (2, 6) and ib.command.shape == (2, 3) and ib.error.shape == (2, 6)
    assert ib.saturated.shape == (2,) and ib.saturated.all()
    if name in ("daif", "daif+"):
        assert it.a_bar.shape == (3,) and ib.a_bar.shape == (2, 3)
    if name in ("daif", "aifc", "daif+"):
        assert it.belief.shape == (6,) and it.prior.shape == (6,) and it.eps_obs.shape == (6,)
        assert ib.belief.shape == (2, 6) and ib.eps_obs.shape == (2, 6)
        assert isinstance(it.free_energy.total, float) and ib.free_energy.total.shape == (2,)
    d = it.as_dict()
    assert (set(d) >= {"t_s", "t_act", "y", "belief", "prior", "predicted", "target", "error", "a_bar",
                      "command", "saturated", "free_energy"}) if name == "daif+" else (set(d) == {
        "t_s", "t_act", "y", "belief", "prior", "predicted", "target", "error", "a_bar", "command",
        "saturated", "free_energy"})
    assert it.t_s == 0.2 and it.t_act == pytest.approx(0.4) and ib.t_s.tolist() == [0.2, 0.2]


def test_internals_start_empty():
    it = Internals()
    assert it.belief is None and it.eps_obs is None and it.free_energy is None
    assert all(v is None for v in it.as_dict().values())


def test_pi_law_clamps_each_row_of_a_batch_stepped_with_one_float_dt():
    law = PILaw(1, "acceleration", k1=1.0, k2=0.0, max_command=2.0, batch=2)
    cmd = law(np.array([[-1.0, 0.0], [-5.0, 0.0]]), np.zeros((2, 2)), 0.1)
    assert cmd.tolist() == [[1.0], [2.0]]
    assert law.saturated.tolist() == [False, True] and law.saturations.tolist() == [0, 1]


@pytest.mark.parametrize("name", ["daif", "smith", "daif+"])
def test_a_long_flight_keeps_a_bounded_command_history(name):
    """20 s at 100 Hz with a 0.1 s delay: the predictor keeps what the next steps can ask for
    (the horizon plus keep_s), not one entry per command ever sent."""
    model = first_order_velocity(2, 0.4)
    ctrl = make_controller(name, model, ControllerConfig(k1=1.0, k2=3.0))
    target = _const_target([1.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(3)
    x, sent = np.zeros(4), [np.zeros(2)] * 10          # the plant: the model, commands 10 steps late
    for i in range(2000):
        t = 0.01 * i
        sent.append(ctrl.step(t, x + rng.normal(scale=0.01, size=4), t + 0.1, target))
        x = model.propagate(x, sent[-11], 0.01)
    assert np.abs(x - [1.0, 0.0, 0.0, 0.0]).max() < 0.1  # it flew to the target
    assert len(ctrl.predictor) < 64
    # ... and still answers for the window the next step needs
    ctrl.predictor.shadow(19.99 - ctrl.predictor.keep_s)


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_a_batchs_saturation_flags_are_a_row_mask(name):
    """``internals.saturated`` selects the clamped rows of a batch (none before any clamp)."""
    model = AxisModel(2, 0.4)
    cfg = (DAIFPlusConfig if name == "daif+" else ControllerConfig)(max_command=0.5)
    ctrl = make_controller(name, model, cfg, batch=3)
    target = _const_target(np.zeros(4))
    y = np.zeros((3, 4))
    ctrl.step(np.zeros(3), y, np.full(3, 0.1), target)          # at the target: nothing clamped
    sat = ctrl.internals.saturated
    assert sat.dtype == bool and sat.shape == (3,)
    assert ctrl.internals.command[sat].shape == (0, 2) and ctrl.internals.command[~sat].shape == (3, 2)
    y[1, :2] = 50.0                                             # row 1 far off: clamped
    ctrl.step(np.full(3, 0.01), y, np.full(3, 0.11), target)
    sat = ctrl.internals.saturated
    assert sat.dtype == bool and sat.tolist() == [False, True, False]
    np.testing.assert_allclose(np.linalg.norm(ctrl.internals.command[sat], axis=1), [0.5])


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_integer_measurements_fly_as_the_floats_they_are(name):
    model = AxisModel(2, 0.4)
    as_int, as_float = make_controller(name, model), make_controller(name, model)
    target = _const_target([1.0, -2.0, 0.5, 0.0])
    for i, y in enumerate(([0, 0, 0, 0], [1, -1, 2, 0], [3, 2, -1, 1])):
        t = 0.01 * i
        u_int = as_int.step(t, y, t + 0.1, target)
        u_float = as_float.step(t, np.array(y, dtype=float), t + 0.1, target)
        assert np.array_equal(u_int, u_float)
        assert as_int.internals.y.dtype == np.float64 and as_int.internals.y.tolist() == [float(v) for v in y]


@pytest.mark.parametrize("field, value", [("disturbance_bias_z", -1.0), ("disturbance_calm_time_s", float("nan")),
                                          ("delay_max_s", float("inf")), ("disturbance_flip_window_s", -4.0)])
def test_a_subclass_configs_numbers_are_checked_after_its_flags_too(field, value):
    """Every numeric field is finite and >= 0, also those that follow a flag or a None default."""
    with pytest.raises(ValueError, match=rf"^{field} must be a finite number >= 0, got {value!r}$"):
        DAIFPlusConfig(**{field: value})


def test_the_pi_laws_no_saturation_mask_is_shared_read_only():
    """Before any command nothing is saturated; the all-False mask a step hands out cannot be
    written into (it is the one every unsaturated step returns); the counts are integers."""
    law = PILaw(1, "acceleration", k1=1.0, k2=0.0, max_command=2.0, batch=2)
    assert law.saturated.dtype == bool and law.saturated.tolist() == [False, False]
    law(np.zeros((2, 2)), np.zeros((2, 2)), 0.1)
    mask = law.saturated
    with pytest.raises(ValueError, match="read-only"):
        mask[:] = True
    law(np.array([[-1.0, 0.0], [-5.0, 0.0]]), np.zeros((2, 2)), 0.1)
    law(np.zeros((2, 2)), np.zeros((2, 2)), 0.1)
    assert law.saturated.tolist() == [False, False]
    assert np.issubdtype(law.saturations.dtype, np.integer) and law.saturations.tolist() == [0, 1]


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_internals_before_the_first_step_are_empty_not_missing(name):
    """A dashboard may read a controller's internals before it has stepped (daif+'s used to raise
    AttributeError: its subclass' __slots__ hid the base fields from Internals.__init__)."""
    it = make_controller(name, AxisModel(2, 0.4)).internals
    assert it.belief is None and it.command is None and it.free_energy is None and it.eps_obs is None
    d = it.as_dict()
    assert {"t_s", "belief", "command", "free_energy"} <= set(d) and all(v is None for v in d.values())


def _run(name, config, horizon_s=0.0, steps=40, dt=0.02, seed=0):
    """Steps a controller on noisy measurements of a line; yields (internals snapshot) per step."""
    rng = np.random.default_rng(seed)
    model = AxisModel(2, 0.3)
    ctrl = make_controller(name, model, config)
    path = paper_line(1.0)
    out = []
    for i in range(steps):
        t = i * dt
        y = path.state(t) + rng.normal(0, 0.05, 4) + np.array([0.3, -0.2, 0.1, 0.0])
        u = ctrl.step(t, y, t + horizon_s, path.state)
        it = ctrl.internals
        out.append({"t": t, "y": y, "u": np.array(u), "a_bar": np.array(it.a_bar),
                    "prior": np.array(it.prior), "belief": np.array(it.belief)})
    return model, out


@pytest.mark.parametrize("name", ["daif", "daif+"])
def test_control_follows_the_eq15_flow_towards_its_prior_mean(name):
    """u_k = a_bar_k + e^{-kappa_a Pi_a dt} (u_{k-1} - a_bar_k), with kappa_a Pi_a = 2 /s: the
    command lags its prior mean by the flow, it is not the prior mean itself."""
    cfg = ControllerConfig(k1=0.4, k2=1.5, kappa_a=2.0, control_var=1.0)
    _, steps = _run(name, cfg, horizon_s=0.2)
    decay = math.exp(-2.0 * 0.02)
    gaps = []
    for prev, cur in zip(steps, steps[1:]):
        want = cur["a_bar"] + decay * (prev["u"] - cur["a_bar"])
        assert np.allclose(cur["u"], want, rtol=0, atol=1e-12), (cur["t"], cur["u"], want)
        gaps.append(np.abs(cur["u"] - cur["a_bar"]).max())
    assert max(gaps) > 1e-3  # the flow visibly lags: `u = a_bar` would fail the check above


def test_belief_blends_the_eq10_prior_with_the_measurement():
    """Closed form (eq. 16) with equal precisions: belief_k = (prior_k + y_k) / 2, and with a zero
    horizon the prior is the previous belief propagated through the command that acted since
    (eq. 10 over one step): dropping the prior, or predicting from the measurement, fails."""
    cfg = ControllerConfig(k1=0.4, k2=1.5, state_var=1.0, obs_var=1.0, closed_form=True)
    model, steps = _run("daif", cfg, horizon_s=0.0)
    for prev, cur in zip(steps, steps[1:]):
        prior = model.propagate(prev["belief"], prev["u"], cur["t"] - prev["t"])
        assert np.allclose(cur["prior"], prior, atol=1e-12), cur["t"]
        assert np.allclose(cur["belief"], (prior + cur["y"]) / 2.0, atol=1e-12), cur["t"]
    # the prior carries information the measurement does not: the belief is not the measurement
    assert max(np.abs(s["belief"] - s["y"]).max() for s in steps[1:]) > 1e-3


def test_phi_literal_runs_the_law_on_the_papers_phi():
    """With phi_literal the PI law acts on eq. 12's Phi = e^{-A tau} psi(t + tau): for the double
    integrator Phi_p = psi_p - tau psi_v, Phi_v = psi_v, so a_bar = -k1 Phi_p - k2 Phi_v."""
    from daif_mav.core import ControllerConfig, double_integrator, make_controller, paper_line
    cfg = ControllerConfig(k1=3.0, k2=4.0, phi_literal=True)
    ctrl = make_controller("daif", double_integrator(2), cfg)
    rng = np.random.default_rng(1)
    tau = 0.2
    for i in range(50):
        t = 0.01 * i
        ctrl.step(t, rng.normal(0, 0.1, 4), t + tau, paper_line().state)
        psi = ctrl.internals.error
        phi_p, phi_v = psi[:2] - tau * psi[2:], psi[2:]
        np.testing.assert_allclose(ctrl.internals.a_bar, -3.0 * phi_p - 4.0 * phi_v, rtol=1e-12, atol=1e-12)
    # and the default acts on psi itself
    plain = make_controller("daif", double_integrator(2), ControllerConfig(k1=3.0, k2=4.0))
    plain.step(0.0, np.array([0.3, -0.2, 0.5, 0.1]), tau, paper_line().state)
    e = plain.internals.error
    np.testing.assert_allclose(plain.internals.a_bar, -3.0 * e[:2] - 4.0 * e[2:], rtol=1e-12)
