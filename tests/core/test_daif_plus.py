"""daif+ (daif_mav.core.daif_plus): the disturbance as a hidden cause.

Inference, prediction, free energy and the issue's targets in the paper scenario; then each step
against the generative model written out independently: the joint (x, d) belief is the minimum
of F(x, d) (solved as a linear system here) or its exact flow step (scipy's expm, also wherever
Gershgorin's bound on its rate is loose, so that only the exact eigenvalues tell a slow flow from
a converged one), the prediction adds the hidden cause's response in closed form, the control
prior cancels it inside the clamp, the VFE is its three Gaussian terms, the precisions adapt as
their EWMA rules say and stop at their bound, and the disturbance stays within what the command
limit can cancel; the delay bank (hypotheses, scoring, hysteresis, warm-up, per-row lags); the
explained gate (significance floor, sign flips, calm-wander EWMA); and the refusals. (That a
batch row is the row flown alone: test_batch_equivalence.py.)"""

from __future__ import annotations

import math

from scipy.linalg import expm
import numpy as np
import pytest

from daif_mav.core import (CONTROLLERS, AxisModel, ControllerConfig, line_path, make_controller, PILaw,
                           gaussian_term)
from daif_mav.core.daif_plus import DAIFPlusConfig, DAIFPlusController, accel_gains, DelayBank
from daif_mav.sim.closed_loop import PAPER_DISTURBANCE, Scenario, simulate_batch
from daif_mav.sim.plants import Disturbance, make_plant


D_TRUE = np.array([1.5, -2.0])


def fly(name, delay_s=0.2, duration_s=4.0, dt=1e-3, config=None, lag_s=0.0):
    """Noise-free closed loop under a constant disturbance; returns controller and history."""
    plant_kind = "double-integrator" if lag_s == 0 else "velocity-loop"
    plant = make_plant(plant_kind, 2, lag_s=lag_s or 0.4, x0=[0.5, -0.5, 0.0, 0.0],
                       disturbances=[Disturbance(0.0, 1e9, tuple(D_TRUE))])
    ctrl = make_controller(name, AxisModel(2, lag_s), config)
    target = line_path((0.0, 0.0), (1.0, 1.0), 1.0).state
    states, preds = [], []
    for i in range(int(round(duration_s / dt))):
        t = i * dt
        u = ctrl.step(t, plant.state.copy(), t + delay_s, target)
        states.append(plant.state.copy())
        preds.append(ctrl.internals.predicted.copy())
        plant.command(u, t + delay_s)
        plant.step(dt)
    return ctrl, np.array(states), np.array(preds)


def test_registered_under_one_name():
    assert CONTROLLERS["daif+"] is DAIFPlusController
    ctrl = make_controller("daif+", AxisModel(2, 0.0), ControllerConfig(k1=100.0))
    assert isinstance(ctrl.config, DAIFPlusConfig) and ctrl.config.k1 == 100.0
    assert ctrl.name == "daif+"


@pytest.mark.parametrize("lag_s", [0.0, 0.4])
def test_infers_constant_disturbance_and_removes_prediction_bias(lag_s):
    delay, dt = 0.2, 1e-3
    n = int(round(delay / dt))
    # noise-free: the innovation never says "moving", so give the random walk room to converge fast
    cfg = DAIFPlusConfig(disturbance_rw=4e4, adapt_disturbance=False)
    ctrl, states, preds = fly("daif+", delay, lag_s=lag_s, config=cfg)
    assert np.allclose(ctrl.internals.disturbance, D_TRUE, rtol=0, atol=1e-3)
    # eq. 10 + hidden cause: the prediction made at t is the true state at t + delay
    err_plus = np.abs(preds[-2 * n:-n] - states[-n:]).max()
    _, states_d, preds_d = fly("daif", delay, lag_s=lag_s)
    err_daif = np.abs(preds_d[-2 * n:-n] - states_d[-n:]).max()
    assert err_plus < 1e-4
    # pure prediction misses the disturbance's effect, ~ d * tau in velocity
    assert err_daif > 0.3 * np.abs(D_TRUE).max() * delay
    d = ctrl.internals.as_dict()
    assert np.allclose(d["disturbance"], D_TRUE, atol=1e-3) and np.isfinite(d["free_energy"])


def test_belief_is_the_joint_free_energy_minimum():
    """With closed_form the (x, d) belief zeroes the gradient of F(x, d) (joint eq. 16)."""
    rng = np.random.default_rng(3)
    cfg = DAIFPlusConfig(closed_form=True)
    model = AxisModel(2, 0.0)
    ctrl = DAIFPlusController(model, cfg)
    target = line_path((0.0, 0.0), (1.0, 0.0)).state
    dt = 1e-3
    for i in range(30):
        d_prev = ctrl.d[0].copy()
        y = np.array([0.1, 0.2, 0.3, -0.1]) + rng.normal(0, 0.03, 4)
        ctrl.step(i * dt, y, i * dt + 0.1, target)
    it = ctrl.internals
    x, d = it.belief, it.disturbance
    g2, g1 = accel_gains(model, dt)
    G = np.vstack([g2 * np.eye(2), g1 * np.eye(2)])
    mu0 = it.prior - G @ d
    pi_s, pi_o = ctrl.pi_state[0], ctrl.pi_obs[0]
    pi_d = 1.0 / (cfg.disturbance_rw * dt)

    def F(z):
        xx, dd = z[:4], z[4:]
        e = xx - mu0 - G @ dd
        return 0.5 * (e @ (pi_s * e) + (y - xx) @ (pi_o * (y - xx)) + pi_d * (dd - d_prev) @ (dd - d_prev))

    z = np.concatenate([x, d])
    h = 1e-6
    grad = np.array([(F(z + h * np.eye(6)[j]) - F(z - h * np.eye(6)[j])) / (2 * h) for j in range(6)])
    scale = np.array([(F(z + 1e-2 * np.eye(6)[j]) - F(z)) / 1e-2 for j in range(6)])
    assert np.all(np.abs(grad) < 1e-6 * np.maximum(1.0, np.abs(scale)))
    # and moving d alone away from the optimum raises F
    assert F(z + np.r_[np.zeros(4), 0.5, -0.5]) > F(z)


def test_exact_flow_step_matches_fine_euler_integration():
    """A slow flow (not converged in a step) is stepped exactly: e^{-K H dt} vs 20k Euler steps."""
    cfg = DAIFPlusConfig(kappa_x=0.05, kappa_d=20.0, disturbance_rw=1.0)
    ctrl = DAIFPlusController(AxisModel(2, 0.0), cfg)
    dt = 1e-3
    H, E = ctrl._hessian(dt), ctrl._flow_matrix(dt)
    H_inv = np.linalg.inv(H)
    assert E is not None
    rng = np.random.default_rng(0)
    r, z0 = rng.normal(size=6), rng.normal(size=6)
    z_star = H_inv @ r
    exact = z_star + E @ (z0 - z_star)
    K = np.r_[np.full(4, cfg.kappa_x), np.full(2, cfg.kappa_d)]
    z, n = z0.copy(), 20000
    for _ in range(n):
        z = z - (dt / n) * K * (H @ z - r)
    assert np.allclose(exact, z, rtol=1e-6, atol=1e-9)
    assert not np.allclose(exact, z_star)


def test_bad_parameters_raise():
    with pytest.raises(ValueError):
        DAIFPlusConfig(disturbance_rw=0.0)
    with pytest.raises(ValueError):
        DAIFPlusConfig(precision_bound=0.5)
    ctrl = make_controller("daif+", AxisModel(2, 0.0))
    with pytest.raises(ValueError):
        ctrl.step(0.0, np.array([np.nan, 0, 0, 0]), 0.1, line_path((0, 0), (1, 0)).state)


def test_adaptive_precisions_stay_within_bounds():
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, precision_bound=4.0)
    ctrl = DAIFPlusController(AxisModel(2, 0.0), cfg)
    rng = np.random.default_rng(1)
    target = line_path((0.0, 0.0), (1.0, 0.0)).state
    for i in range(400):
        ctrl.step(i * 1e-3, rng.normal(0, 0.5, 4), i * 1e-3 + 0.1, target)
    base = ctrl.prec
    for got, ref in ((ctrl.pi_obs[0], base.obs), (ctrl.pi_state[0], base.state)):
        assert np.all(got >= ref / 4.0 - 1e-9) and np.all(got <= ref * 4.0 + 1e-9)
    assert np.all(ctrl.pi_obs[0] < base.obs)  # noisier senses than configured: precision learned down


def test_issue_targets_in_the_paper_scenario():
    """daif+ halves daif's disturbance peak at 0.1 and 0.5 s and is no worse without it."""
    delays = (0.1, 0.5)
    runs = {}
    for name in ("daif", "daif+"):  # one batch per controller: runs may differ in disturbances
        cells = [(dist, d) for dist in (True, False) for d in delays]
        scs = [Scenario(controller=name, delay_s=d, disturbances=(PAPER_DISTURBANCE,) if dist else ())
               for dist, d in cells]
        ms = simulate_batch(scs)
        for dist in (True, False):
            runs[name, dist] = [m for (c_dist, _), m in zip(cells, ms) if c_dist == dist]
    for j, d in enumerate(delays):
        plus, base = runs["daif+", True][j], runs["daif", True][j]
        assert not plus["diverged"] and not base["diverged"]
        assert plus["disturbance_peak_m"] <= 0.5 * base["disturbance_peak_m"], d
        assert runs["daif+", False][j]["rms_cross_track_m"] <= 1.05 * runs["daif", False][j]["rms_cross_track_m"]


@pytest.mark.parametrize("assumed_s", [0.05, 0.2])
def test_infers_the_delay_from_either_side(assumed_s):
    """-50 % and +100 % wrong delay: the bank locks to the true 0.1 s and the loop stays bounded."""
    from daif_mav.core.daif_plus import infer_delay_config
    from daif_mav.sim.closed_loop import simulate_batch, simulate
    cfg = infer_delay_config()
    sc = Scenario(controller="daif+", config=cfg, delay_s=0.1, assumed_delay_s=assumed_s, duration_s=4.0,
                  settle_s=1.0, disturbances=())
    m = simulate(sc).metrics
    fixed = simulate(Scenario(controller="daif+", delay_s=0.1, assumed_delay_s=assumed_s, duration_s=4.0,
                              settle_s=1.0, disturbances=())).metrics
    assert fixed["diverged"]                      # without inference the paper's gains cannot take it
    assert not m["diverged"] and m["max_cross_track_m"] < 1.0
    ctrl = make_controller("daif+", AxisModel(2, 0.0), cfg)
    plant = make_plant("double-integrator", 2, x0=[-1.0, 1.0, 0.0, 0.0], process_noise=1e-3, seed=4)
    rng = np.random.default_rng(5)
    target = line_path((0.0, 0.0), (1.0, 1.0)).state
    lags = []
    for i in range(1500):
        t = i * 1e-3
        u = ctrl.step(t, plant.state + rng.normal(0, 0.03, 4), t + assumed_s, target)
        lags.append(ctrl.internals.horizon_s)
        plant.command(u, t + 0.1)
        plant.step(1e-3)
    late = np.array(lags[-500:])
    assert np.mean(np.abs(late - 0.1) < 1.5e-3) > 0.9


def test_infer_delay_needs_a_uniform_step():
    ctrl = make_controller("daif+", AxisModel(2, 0.0), DAIFPlusConfig(infer_delay=True))
    target = line_path((0.0, 0.0), (1.0, 0.0)).state
    y = np.zeros(4)
    ctrl.step(0.0, y, 0.1, target)
    ctrl.step(0.001, y, 0.101, target)
    with pytest.raises(ValueError, match="uniform step"):
        ctrl.step(0.004, y, 0.104, target)
    with pytest.raises(ValueError, match="velocity"):
        make_controller("daif+", AxisModel(2, 0.0, measure="p"), DAIFPlusConfig(infer_delay=True))


def test_adaptive_disturbance_precision_inflates_only_while_d_moves():
    """The random-walk variance of d rises when the disturbance starts and falls back after."""
    cfg = DAIFPlusConfig()
    assert cfg.adapt_disturbance
    ctrl = make_controller("daif+", AxisModel(2, 0.0), cfg)
    plant = make_plant("double-integrator", 2, x0=[0.0, 0.0, 0.0, 0.0], process_noise=1e-3, seed=2,
                       disturbances=[Disturbance(1.0, 3.0, (-40.0, -50.0))])
    rng = np.random.default_rng(3)
    target = line_path((0.0, 0.0), (1.0, 0.0)).state
    factor, dist = {}, {}
    for i in range(4000):
        t = i * 1e-3
        u = ctrl.step(t, plant.state + rng.normal(0, np.sqrt(1e-3), 4), t + 0.1, target)
        factor[i], dist[i] = ctrl.internals.rw_factor, ctrl.internals.disturbance
        plant.command(u, t + 0.1)
        plant.step(1e-3)
    rest = max(factor[i] for i in range(500, 1000))
    onset = max(factor[i] for i in range(1000, 1100))
    assert rest < 3.0 and onset > 4 * rest and onset <= cfg.disturbance_rw_max_factor
    assert max(factor[i] for i in range(3500, 4000)) < 3.0
    d_true = np.array([-40.0, -50.0])
    assert np.linalg.norm(dist[1150] - d_true) < 0.4 * np.linalg.norm(d_true)  # fast at the onset
    assert np.linalg.norm(dist[2990] - d_true) < 0.05 * np.linalg.norm(d_true)
    assert np.linalg.norm(dist[3999]) < 0.15 * np.linalg.norm(d_true)         # and back after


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


# Flows whose smallest rate is under 36 / dt (not converged within a 10 ms step) while the rows
# of K^1/2 H K^1/2 are dominated by one stiff block: Gershgorin's bound is far below the rate,
# and only its off-diagonal sums (or the exact eigenvalues) say "slow".
LOOSE_BOUND = {
    "stiff state prior, fast d": dict(state_var=1e-5, obs_var=1e-3, disturbance_rw=1e3, kappa_d=5e3),
    "stiff state prior, slow belief": dict(state_var=1e-5, obs_var=1e-3, disturbance_rw=1e3,
                                           kappa_x=0.5, kappa_d=1e5),
    "stiff senses, slow belief": dict(state_var=1e-3, obs_var=1e-5, disturbance_rw=1e3,
                                      kappa_x=0.5, kappa_d=5e3),
    "stiff everything, slow everything": dict(state_var=1e-5, obs_var=1e-5, disturbance_rw=1e-3,
                                              kappa_x=0.01, kappa_d=0.01),
    "vague precisions, stiff d": dict(state_var=100.0, obs_var=100.0, disturbance_rw=1e-3,
                                      kappa_x=100.0, kappa_d=5.0),
}


@pytest.mark.parametrize("case", list(LOOSE_BOUND))
def test_the_flow_step_is_exact_where_the_rate_bound_is_loose(case):
    """z+ = z* + e^{-K H dt} (z - z*) from the last belief, against scipy's expm, for flows whose
    slowest mode only the exact eigenvalues (not the diagonal of K H) reveal."""
    cfg = DAIFPlusConfig(adapt_disturbance=False, **LOOSE_BOUND[case])
    dt = 0.01
    ctrl, before, H, r, G, mu0 = _joint_step(0.0, "pv", cfg, dt)
    K = np.concatenate([np.full(4, cfg.kappa_x), np.full(2, cfg.kappa_d)])
    KH = K[:, None] * H
    assert np.linalg.eigvals(KH).real.min() * dt < 36.0             # slow: not converged in the step
    z_star = np.linalg.solve(H, r)
    z0 = np.concatenate([before["x"], before["d"]])
    z = z_star + expm(-KH * dt) @ (z0 - z_star)
    it = ctrl.internals
    np.testing.assert_allclose(it.belief, z[:4], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(it.disturbance, z[4:], rtol=1e-9, atol=1e-12)
    assert not np.allclose(z, z_star, rtol=1e-7, atol=1e-10)          # the flow shows, beyond the tolerance


def test_precisions_learned_from_vanishing_errors_grow_up_to_their_bound_not_beyond():
    """At rest on a still target every prediction error is 0: each EWMA variance decays by
    (1 - w) a step, its precision grows by 1 / (1 - w) until configured * bound holds it."""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.05, precision_bound=3.0, closed_form=True)
    ctrl = DAIFPlusController(model, cfg)
    P_s, P_o = ctrl.prec.state.copy(), ctrl.prec.obs.copy()
    w = 1.0 - math.exp(-0.01 / 0.05)
    target = _target(np.zeros(4))
    ctrl.step(0.0, np.zeros(4), 0.1, target)
    for n in range(1, 10):
        ctrl.step(0.01 * n, np.zeros(4), 0.01 * n + 0.1, target)
        grown = (1.0 - w) ** -n
        np.testing.assert_allclose(ctrl.pi_state[0], P_s * min(grown, 3.0), rtol=1e-12)
        np.testing.assert_allclose(ctrl.pi_obs[0], P_o * min(grown, 3.0), rtol=1e-12)
    assert (1.0 - w) ** -9 > 3.0                                      # the bound was reached


def _still_bank(margin: float | None = None) -> DelayBank:
    """A bank past its warm-up whose commands and measurements are all zero: every hypothesis'
    error is 0, each score only decays (their ratios stay)."""
    cfg = DAIFPlusConfig(delay_warmup_s=0.0, delay_max_s=0.05,
                         **({} if margin is None else {"delay_switch_margin": margin}))
    return DelayBank(AxisModel(1, 0.0), np.array([1e3]), 0.01, [0.02], cfg)


@pytest.mark.parametrize("margin, better, switches", [(None, 0.97, False), (None, 0.90, True),
                                                      (0.0, 0.97, True), (0.2, 0.90, False)])
def test_the_delay_bank_switches_only_to_a_lag_scoring_the_margin_better(margin, better, switches):
    bank = _still_bank(margin)
    assert bank.lag.tolist() == [2]
    bank.S[:, 0] = 1.0
    bank.S[3, 0] = better                                             # lag 3 a little better than 2
    zero = np.zeros((1, 2))
    bank.advance(0.01, zero, zero, np.zeros((1, 1)))
    assert bank.lag.tolist() == ([3] if switches else [2])


def _lagged_velocities(model: AxisModel, dt: float, lags, steps: int, seed: int):
    """Commands (steps, B) and the velocities (steps + 1, B) of v' = -lam v + b u(t - m dt)
    sampled every dt, each row's command acting ``lags[r]`` steps late."""
    e, g1, _ = model.gains(dt)
    u = np.random.default_rng(seed).normal(size=(steps, len(lags)))
    v = np.zeros((steps + 1, len(lags)))
    for i in range(1, steps + 1):
        for r, m in enumerate(lags):
            late = u[i - 1 - m, r] if i - 1 - m >= 0 else 0.0
            v[i, r] = e * v[i - 1, r] + g1 * model.b * late
    return u, v


def _fly_bank(bank: DelayBank, u, v, steps: int) -> list:
    """The bank through the flight (no disturbance); its lags after each step."""
    B = u.shape[1]
    bank.U[0] = u[0][:, None]
    lags = []
    for i in range(1, steps):
        y = np.stack([np.zeros(B), v[i]], axis=1)
        y_prev = np.stack([np.zeros(B), v[i - 1]], axis=1)
        bank.advance(bank.dt, y, y_prev, np.zeros((B, 1)))
        bank.push(u[i][:, None])
        lags.append(bank.lag.tolist())
    return lags


@pytest.mark.parametrize("lag_s", [0.4, 2.0])
def test_the_true_lag_explains_a_first_order_plant_exactly(lag_s):
    """Velocities of a first-order plant (input gain b = 1 / lag, not 1): the hypothesis of the
    true lag predicts each step's velocity exactly (its score stays 0 to rounding), the others
    do not, and the bank settles on it."""
    dt, m = 0.01, 4
    model = AxisModel(1, lag_s)
    assert model.b != 1.0
    cfg = DAIFPlusConfig(delay_max_s=0.06, delay_warmup_s=0.05, delay_score_time_s=0.02)
    bank = DelayBank(model, np.array([1e3]), dt, [0.02], cfg)
    u, v = _lagged_velocities(model, dt, [m], 100, seed=7)
    assert _fly_bank(bank, u, v, 100)[-1] == [m]
    allowed = np.isfinite(bank.pen[:, 0])
    others = allowed & (np.arange(bank.M) != m)
    assert bank.S[m, 0] < 1e-12 * bank.S[others, 0].min()


def test_each_row_of_a_delay_bank_finds_its_own_lag():
    dt = 0.01
    cfg = DAIFPlusConfig(delay_max_s=0.06, delay_warmup_s=0.05, delay_score_time_s=0.02)
    model = AxisModel(1, 0.0)
    bank = DelayBank(model, np.array([1e3]), dt, [0.03, 0.03, 0.03], cfg)
    u, v = _lagged_velocities(model, dt, [1, 5, 3], 150, seed=9)
    assert _fly_bank(bank, u, v, 150)[-1] == [1, 5, 3]


def test_the_delay_bank_holds_the_prior_through_the_warm_up_and_switches_at_its_end():
    """Warm-up 4 steps (1/64 s steps, exact in binary): the prior lag (3) for three steps, the
    evidence's lag (1) from the fourth."""
    dt = 1.0 / 64.0
    cfg = DAIFPlusConfig(delay_max_s=6 * dt, delay_warmup_s=4 * dt, delay_score_time_s=dt / 10.0)
    model = AxisModel(1, 0.0)
    bank = DelayBank(model, np.array([1e3]), dt, [3 * dt], cfg)
    u, v = _lagged_velocities(model, dt, [1], 10, seed=3)
    lags = _fly_bank(bank, u, v, 10)
    assert lags[:3] == [[3]] * 3 and lags[3:] == [[1]] * 6


def test_a_small_flip_with_no_calm_wander_is_significant():
    """With no calm wander learned (variance 0) any d beyond 1e-3 m/s^2 is significant: three
    sign flips of 0.01 m/s^2 quarter the axis' cap."""
    _, gate = _explained_gate()
    assert gate.d_var.tolist() == [[0.0, 0.0]]
    seq = [(10.0 + 0.5 * i, [[0.0, 0.01 * (-1) ** i]]) for i in range(4)]
    assert _flips(gate, seq) == [[1.0, 0.25]]


def test_the_calm_wander_of_d_is_an_ewma_over_the_steps():
    """Two calm steps (the innovation exactly what d explains: z = 0): d's calm variance is the
    EWMA of d_prev^2 with weight 1 - e^{-dt / calm time}, step after step."""
    ctrl, gate = _explained_gate()
    dt = 0.02
    wv = 1.0 - math.exp(-dt / 5.0)
    _, g1, _ = ctrl.model.gains(dt)
    want = np.zeros(2)
    for d_prev in ([0.5, -2.0], [1.0, 0.3], [-0.2, 0.0]):
        d_prev = np.array([d_prev])
        mu0 = ctrl.belief.copy()
        y = mu0.copy()
        y[:, 2:] += g1 * d_prev                                       # nu = 0
        gate.factors(y, mu0, d_prev, dt)
        want = want + wv * (d_prev[0] ** 2 - want)
        np.testing.assert_allclose(gate.d_var[0], want, rtol=1e-12)


# -- the configuration ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["disturbance_rw", "kappa_d", "adapt_time_s", "delay_score_time_s",
                                  "disturbance_adapt_time_s", "disturbance_adapt_power"])
def test_a_rate_or_time_that_must_be_positive_is_refused_naming_it(name):
    with pytest.raises(ValueError, match=rf"^{name} must be > 0, got 0\.0$"):
        DAIFPlusConfig(**{name: 0.0})


@pytest.mark.parametrize("name", ["disturbance_rw_max_factor", "precision_bound"])
def test_a_bound_below_one_is_refused_and_one_holds_the_configured_value(name):
    with pytest.raises(ValueError, match=rf"^{name} must be >= 1, got 0\.9$"):
        DAIFPlusConfig(**{name: 0.9})
    assert getattr(DAIFPlusConfig(**{name: 1.5}), name) == 1.5
    # a bound of exactly 1: the inflation, or the learned precisions, held at the configured value
    cfg = DAIFPlusConfig(**{name: 1.0, "adapt_precision": True, "disturbance_adapt_time_s": 0.01})
    ctrl = DAIFPlusController(AxisModel(2, 0.4), cfg)
    target = _target(np.zeros(4))
    for i, y in enumerate([np.zeros(4), np.array([0.0, 0.1, 2.0, -3.0]), np.array([0.05, 0.1, 4.0, -1.0])]):
        ctrl.step(0.01 * i, y, 0.01 * i + 0.1, target)
    if name == "precision_bound":
        assert ctrl.pi_obs[0].tolist() == ctrl.prec.obs.tolist()
        assert ctrl.pi_state[0].tolist() == ctrl.prec.state.tolist()
        assert ctrl.rw_factor[0] > 1.0
    else:
        assert ctrl.rw_factor[0] == 1.0 and not np.array_equal(ctrl.pi_obs[0], ctrl.prec.obs)


def test_delay_inference_without_velocities_is_refused_saying_so():
    with pytest.raises(ValueError, match=r"^infer_delay needs velocity measurements \(measure='pv'\)$"):
        DAIFPlusController(AxisModel(2, 0.4, measure="p"), DAIFPlusConfig(infer_delay=True))


# -- the variance gate's rest level ---------------------------------------------------------------

def test_the_variance_gates_rest_level_is_the_learned_velocity_precision():
    """With learned precisions the innovation's rest variance is 4/3 of the mean learned
    velocity variance (the positions' do not enter): one gate step from a known ratio."""
    model = AxisModel(2, 0.4)
    cfg = DAIFPlusConfig(adapt_precision=True, adapt_time_s=0.02, disturbance_adapt_time_s=0.03,
                         disturbance_adapt_power=2.0, disturbance_rw_max_factor=1e9, closed_form=True)
    ctrl = DAIFPlusController(model, cfg)
    target = _target(np.zeros(4))
    for i, y in enumerate([np.zeros(4), np.array([0.2, -0.1, 0.05, 0.0]), np.array([0.3, -0.1, 0.06, 0.01])]):
        ctrl.step(0.01 * i, y, 0.01 * i + 0.1, target)
    var_v = 1.0 / ctrl.pi_obs[0, 2:]
    assert not np.allclose(1.0 / ctrl.pi_obs[0, :2], var_v, rtol=0.1)   # positions learned apart
    gate, ratio = ctrl._gate, float(ctrl._gate.ratio[0])
    dt, d_prev = 0.01, np.array([[0.3, -0.2]])
    mu0 = np.array([[0.0, 0.0, 0.1, -0.05]])
    y = np.array([[0.0, 0.0, 0.25, 0.1]])
    f = gate.factors(y, mu0, d_prev, dt)
    g1 = (1.0 - math.exp(-dt / 0.4)) * 0.4
    nu = y[0, 2:] - mu0[0, 2:] - g1 * d_prev[0]
    w = 1.0 - math.exp(-dt / 0.03)
    want_ratio = ratio + w * (nu @ nu / (2 * (4.0 / 3.0) * var_v.mean()) - ratio)
    assert gate.ratio[0] == pytest.approx(want_ratio, rel=1e-12)
    assert f[0].tolist() == pytest.approx([max(want_ratio, 1.0) ** 2.0] * 2, rel=1e-12)


def test_a_position_only_flight_steps_without_numpy_warnings():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl = DAIFPlusController(AxisModel(2, 0.4, measure="p"), DAIFPlusConfig(adapt_precision=True))
        for i in range(3):
            ctrl.step(0.01 * i, np.array([0.1 * i, -0.05 * i]), 0.01 * i + 0.1, _target(np.zeros(4)))


# -- internals, the first step, the literal Phi ---------------------------------------------------

def test_one_flight_reports_plain_numbers_when_its_times_are_arrays():
    ctrl = DAIFPlusController(AxisModel(2, 0.4))
    for i in range(2):
        t = np.array([0.01 * i])
        ctrl.step(t, np.array([0.0, 0.0, 0.3 * i, 0.0]), t + 0.1, _target(np.zeros(4)))
    it = ctrl.internals
    assert isinstance(it.horizon_s, float) and it.horizon_s == pytest.approx(0.1)
    assert isinstance(it.rw_factor, float) and it.pi_obs.shape == (4,)


def test_the_first_step_integrates_nothing():
    """No time has passed at the first measurement: the PI law's integral adds nothing, the
    prior is k2 on the predicted position error (plus the target's velocity) alone."""
    lag = 0.4
    model = AxisModel(2, lag)
    cfg = DAIFPlusConfig(k1=3.0, k2=4.0, adapt_disturbance=False)
    ctrl = DAIFPlusController(model, cfg)
    tgt = np.array([1.0, -0.5, 0.2, 0.1])
    y = np.array([0.1, -0.2, 0.3, 0.05])
    ctrl.step(0.0, y, 0.1, _target(tgt))
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), -np.eye(2) / lag]])
    e = expm(A * 0.1) @ y - tgt                                      # no command yet: the free motion
    np.testing.assert_allclose(ctrl.internals.a_bar, tgt[2:] - 4.0 * e[:2], rtol=1e-12)


@pytest.mark.parametrize("lag_s", [0.0, 0.4])
def test_with_the_literal_phi_the_law_acts_on_the_error_taken_back_over_the_horizon(lag_s):
    """eq. 12's Phi = e^{-A h} psi(t + h) for the PI law, with the hidden cause in psi."""
    model = AxisModel(2, lag_s)
    cfg = DAIFPlusConfig(closed_form=True, adapt_disturbance=False, disturbance_rw=50.0, k1=3.0, k2=4.0,
                         phi_literal=True)
    ctrl = DAIFPlusController(model, cfg)
    tgt = np.array([1.0, -0.5, 0.2, 0.1])
    target = _target(tgt)
    ctrl.step(0.0, np.array([0.1, -0.2, 0.3, 0.05]), 0.1, target)
    integral = ctrl.law.integral[0].copy()
    ctrl.step(0.01, np.array([0.13, -0.18, 0.9, -0.4]), 0.11, target)
    it = ctrl.internals
    lam = 0.0 if lag_s == 0.0 else 1.0 / lag_s
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), -lam * np.eye(2)]])
    phi = expm(-A * 0.1) @ (it.predicted - tgt)
    offset = -it.disturbance / model.b
    if lag_s == 0.0:
        a_bar = -3.0 * phi[:2] - 4.0 * phi[2:] + offset
    else:
        a_bar = tgt[2:] - 4.0 * phi[:2] - 3.0 * (integral + phi[:2] * 0.01) + offset
    np.testing.assert_allclose(it.a_bar, a_bar, rtol=1e-9, atol=1e-9)
    assert np.abs(it.disturbance).max() > 1.0
