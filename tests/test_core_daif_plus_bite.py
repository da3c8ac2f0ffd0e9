"""daif+ as behaviour (issue 12, mutation round 3): each step against the generative model written
out independently: the joint (x, d) belief is the minimum of F(x, d) (solved as a linear system
here) or its exact flow step (scipy's expm), the prediction adds the hidden cause's response in
closed form, the control prior cancels it inside the clamp, the VFE is its three Gaussian terms,
the precisions adapt as their EWMA rules say, and the disturbance stays within what the command
limit can cancel."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from daif_mav.core import AxisModel, PILaw, gaussian_term, make_controller
from daif_mav.core.daif_plus import DAIFPlusConfig, DAIFPlusController, DelayBank

LOG_2PI = math.log(2.0 * math.pi)
SLOW = dict(kappa_x=0.5, kappa_d=30.0)       # flows that do not converge within a step


def accel_response(lag_s: float, h: float) -> tuple[float, float]:
    """(position, velocity) after h of p' = v, v' = -v / lag + 1 from rest (a unit acceleration)."""
    if lag_s == 0.0:
        return 0.5 * h * h, h
    lam = 1.0 / lag_s
    v = (1.0 - math.exp(-lam * h)) / lam
    return (h - v) / lam, v


def G_of(k: int, lag_s: float, h: float) -> np.ndarray:
    g2, g1 = accel_response(lag_s, h)
    return np.vstack([g2 * np.eye(k), g1 * np.eye(k)])


def joint_system(mu0, y, d_prev, C, pi_s, pi_o, pi_d, G):
    """H z = r for the minimum of F = 1/2|x - mu0 - G d|^2_Ps + 1/2|y - C x|^2_Po + 1/2|d - d_prev|^2_Pd."""
    Ps, Po, Pd = np.diag(pi_s), np.diag(pi_o), np.diag(pi_d)
    H = np.block([[Ps + C.T @ Po @ C, -Ps @ G], [-G.T @ Ps, G.T @ Ps @ G + Pd]])
    r = np.concatenate([Ps @ mu0 + C.T @ Po @ y, -G.T @ Ps @ mu0 + Pd @ d_prev])
    return H, r


def _target(state):
    state = np.asarray(state, dtype=float)
    return lambda t: state if np.ndim(t) == 0 else np.broadcast_to(state, (len(t), len(state))).copy()


def _two_steps(ctrl, y0, y1, dt=0.01, h=0.1, target=None):
    """A first step from y0 at 0, then one at dt from y1; returns what the test needs of both."""
    target = target or _target([1.0, -0.5, 0.2, 0.1])
    ctrl.step(0.0, y0, h, target)
    before = dict(x=ctrl.belief[0].copy(), d=ctrl.d[0].copy(), u=ctrl.u[0].copy(),
                  integral=ctrl.law.integral[0].copy())
    mu0 = ctrl.predictor.predict(before["x"], 0.0, dt)               # eq. 10 over the step
    ctrl.step(dt, y1, dt + h, target)
    return before, mu0


CASES = [(0.0, "pv"), (0.4, "pv"), (0.4, "p"), (0.0, "p")]


def _joint_step(lag_s, measure, cfg, dt=0.01):
    """Two steps of daif+ on ``cfg``; (controller, the first step's state, H, r of F(x, d) at the
    second step, G(dt), the one-step prior mu0)."""
    model = AxisModel(2, lag_s, measure=measure)
    ctrl = DAIFPlusController(model, cfg)
    y0 = np.array([0.1, -0.2, 0.3, 0.05])[:model.p]
    y1 = np.array([0.13, -0.18, 0.9, -0.4])[:model.p]
    before, mu0 = _two_steps(ctrl, y0, y1, dt)
    G = G_of(2, lag_s, dt)
    H, r = joint_system(mu0, y1, before["d"], model.C, ctrl.prec.state, ctrl.prec.obs,
                        np.full(2, 1.0 / (cfg.disturbance_rw * dt)), G)
    return ctrl, before, H, r, G, mu0


@pytest.mark.parametrize("lag_s, measure", CASES)
def test_closed_form_belief_is_the_minimum_of_the_joint_free_energy(lag_s, measure):
    cfg = DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=50.0,
                         state_var=2e-3, obs_var=5e-4)
    ctrl, before, H, r, G, mu0 = _joint_step(lag_s, measure, cfg)
    assert before["d"].tolist() == [0.0, 0.0]
    assert ctrl.prec.state.tolist() == [500.0] * 4 and ctrl.prec.obs.tolist() == [2000.0] * len(ctrl.prec.obs)
    z = np.linalg.solve(H, r)
    it = ctrl.internals
    np.testing.assert_allclose(it.belief, z[:4], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(it.disturbance, z[4:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(it.prior, mu0 + G @ z[4:], rtol=1e-9, atol=1e-12)   # the state prior
    assert np.abs(z[4:]).max() > (1.0 if measure == "pv" else 1e-4)   # a disturbance was inferred


@pytest.mark.parametrize("lag_s, measure", CASES)
def test_the_flow_step_is_exact_from_the_last_belief(lag_s, measure):
    cfg = DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, **SLOW)
    ctrl, before, H, r, G, mu0 = _joint_step(lag_s, measure, cfg)
    dt = 0.01
    z_star = np.linalg.solve(H, r)
    K = np.concatenate([np.full(4, SLOW["kappa_x"]), np.full(2, SLOW["kappa_d"])])
    z = z_star + expm(-(K[:, None] * H) * dt) @ (np.concatenate([before["x"], before["d"]]) - z_star)
    it = ctrl.internals
    np.testing.assert_allclose(it.belief, z[:4], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(it.disturbance, z[4:], rtol=1e-9, atol=1e-12)
    assert not np.allclose(z, z_star, rtol=1e-3)                      # not converged: the flow shows


@pytest.mark.parametrize("batch", [1, 3])
def test_a_batch_of_flows_steps_each_row_exactly(batch):
    """Rows with their own measurements, each slow flow stepped as the row alone would be."""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, **SLOW)
    bat = DAIFPlusController(model, cfg, batch=batch)
    rng = np.random.default_rng(2)
    ys = rng.normal(scale=0.3, size=(3, batch, 4))
    alone = [DAIFPlusController(model, cfg) for _ in range(batch)]
    target = _target([1.0, -0.5, 0.2, 0.1])
    for i in range(3):
        t = 0.01 * i
        ub = bat.step(np.full(batch, t), ys[i], np.full(batch, t + 0.1), target)
        for r in range(batch):
            np.testing.assert_allclose(ub[r], alone[r].step(t, ys[i, r], t + 0.1, target), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bat.d[r], alone[r].d[0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("lag_s", [0.0, 0.4])
@pytest.mark.parametrize("feedforward", [True, False])
def test_prediction_adds_the_hidden_cause_and_the_prior_cancels_it(lag_s, feedforward):
    model = AxisModel(2, lag_s)
    cfg = DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=50.0, k1=3.0, k2=4.0,
                         disturbance_feedforward=feedforward)
    ctrl = DAIFPlusController(model, cfg)
    tgt = np.array([1.0, -0.5, 0.2, 0.1])
    before, _ = _two_steps(ctrl, np.array([0.1, -0.2, 0.3, 0.05]), np.array([0.13, -0.18, 0.9, -0.4]),
                           0.01, 0.1, _target(tgt))
    it = ctrl.internals
    x, d, h = it.belief, it.disturbance, 0.1
    assert it.horizon_s == pytest.approx(h)
    pred = ctrl.predictor.predict(x, 0.01, 0.01 + h) + G_of(2, lag_s, h) @ d   # eq. 10 + G(h) d
    np.testing.assert_allclose(it.predicted, pred, rtol=1e-9, atol=1e-12)
    e = pred - tgt
    offset = -d / model.b if feedforward else np.zeros(2)
    if lag_s == 0.0:
        a_bar = -3.0 * e[:2] - 4.0 * e[2:] + offset
    else:
        a_bar = tgt[2:] - 4.0 * e[:2] - 3.0 * (before["integral"] + e[:2] * 0.01) + offset
    np.testing.assert_allclose(it.a_bar, a_bar, rtol=1e-9, atol=1e-9)
    assert np.abs(d).max() > 1.0


def test_the_cancellation_stays_inside_the_command_limit():
    model = AxisModel(2, 0.0)
    cfg = DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=1e4, max_command=3.0)
    ctrl = DAIFPlusController(model, cfg)
    _two_steps(ctrl, np.zeros(4), np.array([0.0, 0.0, 2.0, -2.0]), 0.01, 0.1, _target(np.zeros(4)))
    assert np.linalg.norm(ctrl.internals.a_bar) == pytest.approx(3.0)
    assert ctrl.internals.saturated


@pytest.mark.parametrize("lag_s, max_disturbance, bound", [(0.4, None, 2.0 * 2.5), (0.0, None, 2.0),
                                                            (0.4, 0.7, 0.7)])
def test_the_disturbance_stays_within_what_the_command_limit_can_cancel(lag_s, max_disturbance, bound):
    model = AxisModel(2, lag_s)
    cfg = DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=1e6, max_command=2.0,
                         max_disturbance=max_disturbance)
    ctrl = DAIFPlusController(model, cfg)
    assert ctrl.max_disturbance == pytest.approx(bound)
    _two_steps(ctrl, np.zeros(4), np.array([0.0, 0.0, 50.0, -50.0]), 0.01, 0.1, _target(np.zeros(4)))
    np.testing.assert_allclose(ctrl.internals.disturbance, [bound, -bound], rtol=1e-12)
    free = DAIFPlusController(model, DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=1e6))
    assert free.max_disturbance is None
    _two_steps(free, np.zeros(4), np.array([0.0, 0.0, 50.0, -50.0]), 0.01, 0.1, _target(np.zeros(4)))
    assert np.abs(free.internals.disturbance).min() > 10 * bound


def test_free_energy_is_its_three_gaussian_terms_plus_the_hidden_cause():
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, state_var=2e-3, obs_var=5e-4,
                         control_var=4e-3, **SLOW)
    ctrl = DAIFPlusController(model, cfg)
    before, _ = _two_steps(ctrl, np.array([0.1, -0.2, 0.3, 0.05]), np.array([0.13, -0.18, 0.9, -0.4]))
    it = ctrl.internals

    def term(eps, var):
        var = np.broadcast_to(var, eps.shape)
        return 0.5 * (np.sum(eps * eps / var) + np.sum(np.log(var)) + eps.size * LOG_2PI)

    state = term(it.belief - it.prior, 2e-3) + term(it.disturbance - before["d"], 50.0 * 0.01)
    sensory = term(it.y - it.belief, 5e-4)
    control = term(it.command - it.a_bar, 4e-3)
    fe = it.free_energy
    assert fe.state == pytest.approx(state, rel=1e-9) and fe.sensory == pytest.approx(sensory, rel=1e-9)
    assert fe.control == pytest.approx(control, rel=1e-9)
    assert it.as_dict()["free_energy"] == pytest.approx(state + sensory + control, rel=1e-9)
    # the first step has no hidden-cause term (no step, no random walk yet)
    first = DAIFPlusController(model, cfg)
    first.step(0.0, np.array([0.1, -0.2, 0.3, 0.05]), 0.1, _target(np.zeros(4)))
    f1 = first.internals.free_energy
    assert f1.state == pytest.approx(term(first.internals.belief - first.internals.prior, 2e-3), rel=1e-12)


def test_adaptive_precisions_follow_the_ewma_of_their_errors_within_bounds():
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_disturbance=False, adapt_time_s=0.05, precision_bound=3.0,
                         closed_form=True)
    ctrl = DAIFPlusController(model, cfg)
    P_s, P_o = ctrl.prec.state.copy(), ctrl.prec.obs.copy()
    _two_steps(ctrl, np.array([0.1, -0.2, 0.3, 0.05]), np.array([0.1003, -0.2, 0.9, -0.4]), 0.01)
    it = ctrl.internals
    w = 1.0 - math.exp(-0.01 / 0.05)
    var_s = 1.0 / P_s + w * ((it.belief - it.prior) ** 2 - 1.0 / P_s)
    var_o = 1.0 / P_o + w * ((it.y - it.belief) ** 2 - 1.0 / P_o)
    np.testing.assert_allclose(it.pi_state, np.clip(1.0 / var_s, P_s / 3.0, P_s * 3.0), rtol=1e-9)
    np.testing.assert_allclose(it.pi_obs, np.clip(1.0 / var_o, P_o / 3.0, P_o * 3.0), rtol=1e-9)
    assert (it.pi_obs < P_o).any() and (it.pi_obs > P_o).any()          # some learned down, some up
    assert (it.pi_obs == P_o / 3.0).any() or (it.pi_obs == P_o * 3.0).any()  # and one at a bound


def test_the_variance_gate_inflates_by_the_innovation_ratio_to_the_power():
    """rw factor = min(max(ratio, 1)^power, max factor), ratio = EWMA of |nu|^2 / (k * 4/3 var_o),
    nu = y_v - (mu0_v + g1 d_prev): from rest, one step."""
    model = AxisModel(2, 0.0)
    for power, cap in ((2.0, 100.0), (1.5, 4.0), (3.0, 1e9)):
        cfg = DAIFPlusConfig(disturbance_adapt_power=power, disturbance_rw_max_factor=cap,
                             disturbance_adapt_time_s=0.03, closed_form=True)
        ctrl = DAIFPlusController(model, cfg)
        _, mu0 = _two_steps(ctrl, np.zeros(4), np.array([0.0, 0.0, 0.2, -0.1]), 0.01, 0.1, _target(np.zeros(4)))
        nu = np.array([0.2, -0.1]) - mu0[2:]
        w = 1.0 - math.exp(-0.01 / 0.03)
        ratio = 1.0 + w * (nu @ nu / (2 * (4.0 / 3.0) * 1e-3) - 1.0)
        assert ctrl.internals.rw_factor == pytest.approx(min(max(ratio, 1.0) ** power, cap), rel=1e-9)
        assert ctrl.rw_axes[0].tolist() == [ctrl.internals.rw_factor] * 2


def test_internals_as_a_dict_hold_the_public_fields_only():
    ctrl = DAIFPlusController(AxisModel(2, 0.4))
    fresh = ctrl.internals.as_dict()
    assert all(v is None for v in fresh.values())                       # nothing computed yet
    ctrl.step(0.0, np.zeros(4), 0.1, _target(np.ones(4)))
    d = ctrl.internals.as_dict()
    public = {"t_s", "t_act", "y", "belief", "prior", "predicted", "target", "error", "a_bar", "command",
              "saturated", "disturbance", "pi_obs", "pi_state", "horizon_s", "rw_factor", "free_energy"}
    assert set(d) == public == set(fresh)
    assert d["free_energy"] == pytest.approx(ctrl.internals.free_energy.total)
    assert d["disturbance"].tolist() == [0.0, 0.0] and d["horizon_s"] == pytest.approx(0.1)


def test_adaptive_precisions_of_a_batch_on_its_own_clocks_are_the_rows_alone():
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, precision_bound=3.0)
    B = 3
    bat = DAIFPlusController(model, cfg, batch=B)
    alone = [DAIFPlusController(model, cfg) for _ in range(B)]
    rng = np.random.default_rng(8)
    t = np.zeros(B)
    target = _target([1.0, -0.5, 0.2, 0.1])
    for i in range(4):
        ys = rng.normal(scale=0.05, size=(B, 4))
        bat.step(t, ys, t + 0.1, target)
        for r in range(B):
            alone[r].step(float(t[r]), ys[r], float(t[r]) + 0.1, target)
            np.testing.assert_allclose(bat.pi_obs[r], alone[r].pi_obs[0], rtol=1e-12)
            np.testing.assert_allclose(bat.pi_state[r], alone[r].pi_state[0], rtol=1e-12)
        t = t + np.array([0.01, 0.02, 0.005])
    assert not np.allclose(bat.pi_obs[0], bat.pi_obs[1])


def _explained_gate(**changes):
    cfg = DAIFPlusConfig(**{"disturbance_adapt_rule": "explained", "disturbance_rw": 1e-2,
                            "disturbance_adapt_power": 2.0, "disturbance_rw_max_factor": 1e4,
                            "disturbance_bias_time_s": 0.1, "disturbance_bias_z": 2.0,
                            "disturbance_model_error": 0.5, **changes})
    ctrl = DAIFPlusController(AxisModel(2, 0.4), cfg)
    ctrl.step(0.0, np.array([0.0, 0.0, 0.1, -0.2]), 0.5, _target(np.zeros(4)))   # builds the belief
    return ctrl, ctrl._gate


@pytest.mark.parametrize("cap", [None, 0.01])
def test_the_explained_gate_scores_the_innovation_mean_against_noise_and_model_error(cap):
    """From rest, one step: z = |mean nu| / sqrt(var wb / (2 - wb) + (e |dv|)^2) with mean = wb nu,
    nu = y_v - (mu0_v + g1 d_prev), var = 4/3 of the sensory variance, dv = wb |mu0_v - x_v|;
    factor = min(max(z / z0, 1)^power, max factor[, cap / (horizon + lag)^4 / rw])."""
    ctrl, gate = _explained_gate(disturbance_rw_cap=cap)
    dt, lag = 0.02, 0.4
    x_v = ctrl.belief[0, 2:].copy()
    mu0 = np.array([[0.0, 0.0, 0.15, -0.1]])
    d_prev = np.array([[0.5, -2.0]])
    y = np.array([[0.0, 0.0, 0.4, -0.3]])
    f = gate.factors(y, mu0, d_prev, dt)
    g1 = accel_response(lag, dt)[1]
    nu = y[0, 2:] - mu0[0, 2:] - g1 * d_prev[0]
    wb = 1.0 - math.exp(-dt / 0.1)
    var = (4.0 / 3.0) * 1e-3
    explained = 0.5 * wb * np.abs(mu0[0, 2:] - x_v)
    z = np.abs(wb * nu) / np.sqrt(var * wb / (2.0 - wb) + explained ** 2)
    want = np.minimum(np.maximum(z / 2.0, 1.0) ** 2.0, 1e4)
    if cap is not None:
        want = np.minimum(want, max(cap / (0.5 + lag) ** 4 / 1e-2, 1.0))
    assert z.max() > 2.0                                               # one axis above z0
    np.testing.assert_allclose(f[0], want, rtol=1e-9)
    np.testing.assert_allclose(gate.mean[0], wb * nu, rtol=1e-12)
    # the calm axis learns the innovation's and d's calm variances, the other keeps them
    calm = z < 2.0
    assert calm.any() and not calm.all()
    wv = 1.0 - math.exp(-dt / 5.0)
    np.testing.assert_allclose(gate.var[0], np.where(calm, var + wv * (nu * nu - var), var), rtol=1e-12)
    np.testing.assert_allclose(gate.d_var[0], np.where(calm, wv * d_prev[0] ** 2, 0.0), rtol=1e-12)


def test_the_explained_gates_cap_follows_the_axis_scale():
    ctrl, gate = _explained_gate(disturbance_rw_cap=0.05, disturbance_rw_max_factor=1e9)
    gate.cap_scale[0] = [0.25, 1.0]
    f = gate.factors(np.array([[0.0, 0.0, 3.0, 3.0]]), np.zeros((1, 4)), np.zeros((1, 2)), 0.02)
    cap = 0.05 / (0.5 + 0.4) ** 4 / 1e-2
    np.testing.assert_allclose(f[0], [max(0.25 * cap, 1.0), cap], rtol=1e-12)


def test_an_axis_cap_is_quartered_on_the_third_sign_flip_not_before():
    ctrl, gate = _explained_gate()
    for i, s in enumerate([1, -1, 1]):                 # significant from the start: two flips
        gate._watch_flips(np.array([[0.0, 2.0 * s]]), 10.0 + 0.5 * i)
    assert gate.cap_scale.tolist() == [[1.0, 1.0]]
    gate._watch_flips(np.array([[0.0, -2.0]]), 11.5)   # the third
    assert gate.cap_scale.tolist() == [[1.0, 0.25]]
    gate._watch_flips(np.array([[1e-4, -2.0]]), 12.0)  # insignificant wander and no flip: nothing
    assert gate.cap_scale.tolist() == [[1.0, 0.25]]


def _flips(gate, seq):
    for t, d in seq:
        gate._watch_flips(np.array(d, dtype=float), t)
    return gate.cap_scale.tolist()


def test_only_significant_sign_flips_within_the_window_count():
    _, gate = _explained_gate()
    # wander below 3 sd (d_var 0: below 1e-3 m/s^2) flipping sign: no flips
    assert _flips(gate, [(10.0 + 0.1 * i, [[0.0, 1e-4 * (-1) ** i]]) for i in range(6)]) == [[1.0, 1.0]]
    # a significant d falling back into the wander and coming back with the same sign: no flip
    assert _flips(gate, [(11.0 + 0.1 * i, [[0.0, -2.0 if i % 2 else 1e-4]]) for i in range(6)]) == [[1.0, 1.0]]
    # three flips spanning exactly the window still count; six quarter the cap twice
    _, gate = _explained_gate()
    assert _flips(gate, [(10.0, [[2.0, 0.0]]), (10.0, [[-2.0, 0.0]]), (12.0, [[2.0, 0.0]]),
                         (14.0, [[-2.0, 0.0]])]) == [[0.25, 1.0]]
    assert _flips(gate, [(14.5, [[2.0, 0.0]]), (15.0, [[-2.0, 0.0]]), (15.5, [[2.0, 0.0]])]) == [[0.0625, 1.0]]


def test_each_row_and_axis_counts_its_own_flips():
    cfg = DAIFPlusConfig(disturbance_adapt_rule="explained")
    ctrl = DAIFPlusController(AxisModel(2, 0.4), cfg, batch=2)
    ctrl.step(np.zeros(2), np.zeros((2, 4)), np.full(2, 0.5), _target(np.zeros(4)))
    gate = ctrl._gate
    seq = [(10.0, [[0.0, 2.0], [0.0, 2.0]]), (10.5, [[0.0, -2.0], [0.0, -2.0]]), (11.0, [[0.0, 2.0], [0.0, 2.0]])]
    assert _flips(gate, seq) == [[1.0, 1.0], [1.0, 1.0]]          # two flips each: none quartered
    assert _flips(gate, [(11.5, [[0.0, -2.0], [0.0, 2.0]])]) == [[1.0, 0.25], [1.0, 1.0]]


@pytest.mark.parametrize("delay_max_s", [None, 0.08])
def test_the_delay_banks_hypotheses_are_the_whole_step_lags_up_to_the_largest(delay_max_s):
    cfg = DAIFPlusConfig(delay_max_s=delay_max_s)
    bank = DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.01, [0.1, 0.02, 0.5], cfg)
    top = [25, 5, 125] if delay_max_s is None else [8, 8, 8]   # ceil(max(2.5 h0, 0.05) / dt) or ceil(0.08 / dt)
    for r, m in enumerate(top):
        assert np.flatnonzero(np.isfinite(bank.pen[:, r])).tolist() == list(range(1, m + 1))
    assert bank.M == max(top) + 1
    assert bank.lag.tolist() == [min(10, top[0]), min(2, top[1]), min(50, top[2])]   # the prior, within
    np.testing.assert_allclose(bank.horizon_s, 0.01 * bank.lag, rtol=1e-12)


@pytest.mark.parametrize("true_lag, d", [("smallest", 0.0), ("largest", 0.0), ("largest", 30.0)])
def test_the_delay_bank_finds_the_lag_that_explains_the_velocities(true_lag, d):
    """Velocities that follow the commands m steps late (plus a known disturbance d), exactly:
    after the warm-up the bank's lag is m, from either end of its hypotheses (its ring holds the
    largest lag's command)."""
    dt = 0.01
    cfg = DAIFPlusConfig(delay_max_s=0.06, delay_warmup_s=0.05, delay_score_time_s=0.02)
    bank = DelayBank(AxisModel(1, 0.0), np.array([1e3]), dt, [0.03], cfg)
    m = 1 if true_lag == "smallest" else 6
    rng = np.random.default_rng(4)
    u = rng.normal(size=200)
    v = np.zeros(201)
    for i in range(1, 201):
        v[i] = v[i - 1] + dt * ((u[i - 1 - m] if i - 1 - m >= 0 else 0.0) + d)
    bank.U[0] = u[0]
    for i in range(1, 200):
        bank.advance(dt, np.array([[0.0, v[i]]]), np.array([[0.0, v[i - 1]]]), np.full((1, 1), d))
        bank.push(np.array([[u[i]]]))
    assert bank.lag.tolist() == [m] and bank.horizon_s[0] == pytest.approx(m * dt)


def test_with_delay_inference_each_row_acts_at_its_own_inferred_horizon():
    """Before the bank has evidence, each row's horizon is its own prior (the caller's delay, in
    whole steps); the command is for t_s + that horizon, and the target is asked for then."""
    cfg = DAIFPlusConfig(infer_delay=True, delay_warmup_s=1.0)
    ctrl = DAIFPlusController(AxisModel(2, 0.0), cfg, batch=2)
    asked = []

    def target(t):
        asked.append(np.array(t, dtype=float).copy())
        return np.zeros((2, 4))

    dt, h0 = 0.01, np.array([0.03, 0.05])
    for i in range(3):
        t = np.full(2, i * dt)
        ctrl.step(t, np.zeros((2, 4)), t + h0, target)
    it = ctrl.internals
    np.testing.assert_allclose(it.horizon_s, h0, rtol=1e-12)
    np.testing.assert_allclose(it.t_act, 2 * dt + h0, rtol=1e-12)
    np.testing.assert_allclose(asked[-1], 2 * dt + h0, rtol=1e-12)
    one = DAIFPlusController(AxisModel(2, 0.0), cfg)
    for i in range(3):
        one.step(i * dt, np.zeros(4), i * dt + 0.04, lambda t: np.zeros(4))
    assert isinstance(one.internals.horizon_s, float) and one.internals.horizon_s == pytest.approx(0.04)
    assert np.ndim(one.internals.t_act) == 0 and one.internals.t_act == pytest.approx(2 * dt + 0.04)
    assert one.internals.predicted.shape == (4,) and one.internals.command.shape == (2,)


@pytest.mark.parametrize("lag_s", [0.0, 0.4])
def test_delay_inference_at_the_callers_delay_flies_as_the_caller_delay(lag_s):
    """While the bank's lag is the caller's delay (in the warm-up), its shadow sequence at whole
    steps is the predictor's: the same commands as daif+ with the caller's delay."""
    base = dict(adapt_disturbance=False, disturbance_rw=4e3, delay_warmup_s=10.0)
    inferred = DAIFPlusController(AxisModel(2, lag_s), DAIFPlusConfig(infer_delay=True, **base))
    caller = DAIFPlusController(AxisModel(2, lag_s), DAIFPlusConfig(**base))
    rng = np.random.default_rng(1)
    target = _target([1.0, -0.5, 0.0, 0.0])
    for i in range(40):
        t, y = 0.01 * i, rng.normal(scale=0.05, size=4)
        u_inf, u_call = inferred.step(t, y, t + 0.05, target), caller.step(t, y, t + 0.05, target)
        np.testing.assert_allclose(u_inf, u_call, rtol=1e-11, atol=1e-11)


def test_flips_further_apart_than_the_window_do_not_add_up_through_the_steps():
    ctrl, gate = _explained_gate()
    for i, s in enumerate([1, -1, 1, -1]):            # one flip every 5 s, window 4 s
        ctrl.t_prev = 10.0 + 5.0 * i
        ctrl.belief = np.zeros((1, 4))
        gate.factors(np.zeros((1, 4)), np.zeros((1, 4)), np.array([[0.0, 2.0 * s]]), 0.02)
    assert gate.cap_scale.tolist() == [[1.0, 1.0]]


def test_a_coarse_step_still_holds_the_one_step_lag():
    """At 0.1 s steps the default span (0.05 s) is under a step: the hypotheses are lag 1 alone."""
    bank = DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.1, [0.01], DAIFPlusConfig())
    assert np.flatnonzero(np.isfinite(bank.pen[:, 0])).tolist() == [1] and bank.lag.tolist() == [1]


def test_delay_inference_refuses_a_step_half_as_long_again():
    bank = DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.01, [0.03], DAIFPlusConfig())
    y = np.zeros((1, 2))
    bank.advance(0.01 + 5e-6, y, y, np.zeros((1, 1)))            # within the tolerance
    with pytest.raises(ValueError, match=r"infer_delay needs a uniform step: got 0.015 s after 0.01 s"):
        bank.advance(0.015, y, y, np.zeros((1, 1)))


@pytest.mark.parametrize("every", [1, 3])
def test_the_delay_scores_move_every_nth_step(every):
    cfg = DAIFPlusConfig(delay_score_every=every, delay_score_time_s=0.05)
    bank = DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.01, [0.03], cfg)
    rng = np.random.default_rng(6)
    moved = []
    for i in range(1, 10):
        before = bank.S.copy()
        bank.advance(0.01, rng.normal(size=(1, 2)), rng.normal(size=(1, 2)), np.zeros((1, 1)))
        bank.push(rng.normal(size=(1, 1)))
        moved.append(not np.array_equal(bank.S, before))
    assert moved == [i % every == 0 for i in range(1, 10)]
    assert bank.lam == pytest.approx(math.exp(-every * 0.01 / 0.05))   # the memory per scoring


def test_a_batch_with_one_slow_and_one_converged_flow_steps_each_as_alone():
    """The variance gate inflates row 1's random walk (a velocity jump) and not row 0's: row 1's
    d-flow is then slow (stepped by e^{-K H dt}), row 0's lands on its optimum within the step."""
    model = AxisModel(2, 0.0)
    cfg = DAIFPlusConfig(disturbance_rw=1.0, kappa_d=50.0, disturbance_rw_max_factor=100.0)
    bat = DAIFPlusController(model, cfg, batch=2)
    alone = [DAIFPlusController(model, cfg) for _ in range(2)]
    target = _target(np.zeros(4))
    ys = [np.zeros((2, 4)), np.array([[0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 3.0, -3.0]]),
          np.array([[0.0, 0.0, 0.0, 0.01], [0.0, 0.0, 3.5, -2.5]])]
    for i, y in enumerate(ys):
        t = 0.01 * i
        ub = bat.step(np.full(2, t), y, np.full(2, t + 0.1), target)
        for r in range(2):
            np.testing.assert_allclose(ub[r], alone[r].step(t, y[r], t + 0.1, target), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bat.d[r], alone[r].d[0], rtol=1e-12, atol=1e-12)
    assert bat.rw_factor[1] > 10 * bat.rw_factor[0]
    # row 1's flow did not converge in the step: the closed form differs from it
    closed = DAIFPlusController(model, DAIFPlusConfig(disturbance_rw=1.0, kappa_d=50.0, disturbance_rw_max_factor=100.0,
                                                      closed_form=True))
    for i, y in enumerate(ys):
        closed.step(0.01 * i, y[1], 0.01 * i + 0.1, target)
    assert not np.allclose(closed.d[0], bat.d[1], rtol=1e-3)


@pytest.mark.parametrize("kappa_d, converged", [(34.0, False), (35.2, True)])
def test_a_flow_slower_than_the_bound_but_converged_to_rounding_lands_on_the_optimum(kappa_d, converged):
    """d's rate just under 36 / dt: e^{-K H dt} is about 1e-15 relative: below it the step is the
    joint optimum itself, above it the exact flow step (both agree with the optimum to 1e-14)."""
    model = AxisModel(2, 0.0)
    cfg = DAIFPlusConfig(disturbance_rw=1.0, kappa_d=kappa_d, adapt_disturbance=False)
    flow = DAIFPlusController(model, cfg)
    closed = DAIFPlusController(model, DAIFPlusConfig(disturbance_rw=1.0, kappa_d=kappa_d,
                                                      adapt_disturbance=False, closed_form=True))
    ys = [np.zeros(4), np.array([0.0, 0.0, 0.3, -0.2])]
    for i, y in enumerate(ys):
        for c in (flow, closed):
            c.step(0.01 * i, y, 0.01 * i + 0.1, _target(np.zeros(4)))
    E = flow._flow_matrix(0.01)
    assert (E is None) == converged
    np.testing.assert_allclose(flow.d, closed.d, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(flow.belief, closed.belief, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("batch", [1, 2])
def test_a_repeated_sample_time_keeps_the_belief(batch):
    """A second measurement at the same instant (dt = 0): no step, the belief and d stay."""
    ctrl = DAIFPlusController(AxisModel(2, 0.4), DAIFPlusConfig(), batch=batch)
    target = _target(np.zeros(4))
    t = (lambda v: v) if batch == 1 else (lambda v: np.full(batch, v))
    y = np.array([0.1, 0.0, 0.5, -0.3]) if batch == 1 else np.tile([0.1, 0.0, 0.5, -0.3], (batch, 1))
    ctrl.step(t(0.0), y * 0, t(0.1), target)
    ctrl.step(t(0.01), y, t(0.11), target)
    belief, d = ctrl.belief.copy(), ctrl.d.copy()
    ctrl.step(t(0.01), 2 * y, t(0.11), target)
    assert np.array_equal(ctrl.belief, belief) and np.array_equal(ctrl.d, d)
    assert ctrl.internals.free_energy is not None


def test_the_hidden_causes_free_energy_term_is_its_random_walk_step():
    model = AxisModel(2, 0.0)
    cfg = DAIFPlusConfig(adapt_disturbance=False, disturbance_rw=50.0, closed_form=True)
    ctrl = DAIFPlusController(model, cfg)
    target = _target(np.zeros(4))
    for i, y in enumerate([np.zeros(4), np.array([0.0, 0.0, 0.3, -0.2]), np.array([0.0, 0.0, 0.5, -0.1])]):
        d_prev = ctrl.d[0].copy()
        ctrl.step(0.01 * i, y, 0.01 * i + 0.1, target)
    it = ctrl.internals
    assert np.abs(d_prev).min() > 0.1                                  # a d to step from
    dd = it.disturbance - d_prev
    var = 50.0 * 0.01
    term = 0.5 * (dd @ dd / var + 2 * math.log(var) + 2 * LOG_2PI)
    base = gaussian_term(it.belief - it.prior, ctrl.pi_state[0])
    assert it.free_energy.state == pytest.approx(base + term, rel=1e-9)


def test_a_one_step_prior_delay_is_the_one_step_lag():
    bank = DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.01, [0.01, 0.004], DAIFPlusConfig())
    assert bank.lag.tolist() == [1, 1]
