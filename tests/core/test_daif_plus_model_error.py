"""daif+ under model error: the "explained" rule lets the hidden cause move fast only while the
innovations carry a one-signed mean that neither noise nor the model's own response explains."""

import numpy as np
import pytest

from daif_mav.core import AxisModel, ControllerConfig, line_path, make_controller
from daif_mav.core.daif_plus import DAIFPlusConfig, model_error_config
from daif_mav.sim.closed_loop import Scenario, simulate
from daif_mav.sim.plants import Disturbance

GAINS = dict(k1=1.0, k2=1.6, kappa_u=1.2, max_command=5.0)


def _gate(**changes):
    ctrl = make_controller("daif+", AxisModel(2, 0.4), model_error_config(**GAINS, **changes))
    ctrl.step(0.0, np.zeros(4), 0.5, line_path((0.0, 0.0), (1.0, 0.0)).state)  # builds the belief
    return ctrl, ctrl._gate


def _feed(ctrl, gate, nu, dv, steps, t0=0.0, dt=0.02, d=None):
    """Innovations nu (per axis) with the model's own velocity change dv over each step."""
    f = None
    d = np.zeros((1, 2)) if d is None else d
    for i in range(steps):
        ctrl.t_prev = t0 + i * dt
        ctrl.belief = np.zeros((1, 4))
        mu0 = np.zeros((1, 4))
        mu0[0, 2:] = dv
        y = mu0.copy()
        y[0, 2:] += nu[i] if np.ndim(nu) > 1 else nu
        f = gate.factors(y, mu0, d, dt)
    return f


def test_noise_alone_does_not_inflate_and_an_unexplained_mean_does():
    ctrl, gate = _gate()
    rng = np.random.default_rng(0)
    noise = rng.normal(0.0, 0.01, (2000, 2))
    f_calm = _feed(ctrl, gate, noise, 0.0, 2000)
    assert np.all(f_calm < 3.0)
    assert np.all(np.abs(np.sqrt(gate.var) - 0.01) < 0.002)     # it learned the calm variance
    f_gust = _feed(ctrl, gate, noise[:50] + [0.0, 0.08], 0.0, 50)
    assert f_gust[0, 1] > 1e3 and f_gust[0, 0] < 3.0             # per axis: only east inflates


def test_a_mean_the_models_own_response_explains_does_not_inflate():
    ctrl, gate = _gate()
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 0.01, (400, 2))
    _feed(ctrl, gate, noise, 0.0, 400)
    # the same innovation mean, while the model itself predicts a velocity change 5x larger
    f = _feed(ctrl, gate, noise[:50] + [0.0, 0.08], np.array([0.0, 0.4]), 50)
    assert f[0, 1] < 10.0


def test_the_cap_shrinks_with_the_loop_and_after_oscillation():
    ctrl, gate = _gate()
    rng = np.random.default_rng(2)
    _feed(ctrl, gate, rng.normal(0.0, 0.01, (400, 2)), 0.0, 400)
    gate.horizon_s = 0.3
    short = _feed(ctrl, gate, [0.0, 0.5], 0.0, 30, t0=8.0)[0, 1]
    gate.horizon_s = 1.0
    long_ = _feed(ctrl, gate, [0.0, 0.5], 0.0, 30, t0=9.0)[0, 1]
    cfg = ctrl.config
    assert short == pytest.approx(cfg.disturbance_rw_cap / 0.7 ** 4 / cfg.disturbance_rw)
    assert long_ == pytest.approx(cfg.disturbance_rw_cap / 1.4 ** 4 / cfg.disturbance_rw)
    # a significant d flipping sign three times within the window quarters the axis' cap
    for i, s in enumerate([1, -1, 1, -1]):
        gate._watch_flips(np.array([[0.0, 2.0 * s]]), 10.0 + 0.5 * i)
    assert gate.cap_scale.tolist() == [[1.0, 0.25]]
    for i, s in enumerate([1, -1, 1, -1]):          # flips spread wider than the window: no change
        gate._watch_flips(np.array([[0.0, 2.0 * s]]), 20.0 + 3.0 * i)
    assert gate.cap_scale.tolist() == [[1.0, 0.25]]


def test_unknown_rule_is_named():
    with pytest.raises(ValueError, match="disturbance_adapt_rule must be 'variance' or 'explained', got 'fast'"):
        DAIFPlusConfig(disturbance_adapt_rule="fast")


def _flight(controller, config, plant_lag_s, delay_s):
    sc = Scenario(controller=controller, config=config, plant="velocity-loop", plant_lag_s=plant_lag_s,
                  model_lag_s=0.4, delay_s=delay_s, assumed_delay_s=0.4, dt_s=0.02, duration_s=20.0,
                  start=(0.0, 0.0), path=line_path((0.0, 0.0), (1.0, 0.0)), obs_noise_var=1e-5,
                  process_noise=1e-4, disturbances=(Disturbance(10.0, 20.0, (0.0, 1.5)),))
    r = simulate(sc)
    calm = r.cross_track[(r.t > 3.0) & (r.t < 10.0)]
    return np.sqrt(np.mean(calm ** 2)), np.abs(r.cross_track[r.t >= 10.0]).max()


@pytest.mark.parametrize("plant_lag_s, delay_s", [(0.3, 0.3), (0.5, 0.5)])
def test_with_a_wrong_model_calm_is_daifs_and_the_gust_peak_lower(plant_lag_s, delay_s):
    calm_d, peak_d = _flight("daif", ControllerConfig(**GAINS), plant_lag_s, delay_s)
    calm_p, peak_p = _flight("daif+", model_error_config(**GAINS), plant_lag_s, delay_s)
    assert calm_p <= 1.02 * calm_d
    assert peak_p < 0.93 * peak_d
