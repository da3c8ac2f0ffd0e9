"""daif+: the disturbance as a hidden cause (inference, prediction, free energy, targets)."""

import numpy as np
import pytest

from daif_mav.core import CONTROLLERS, AxisModel, ControllerConfig, line_path, make_controller
from daif_mav.core.daif_plus import DAIFPlusConfig, DAIFPlusController, accel_gains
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
