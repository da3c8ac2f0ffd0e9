"""Eq. 10: the predictor equals the true future state of a noise-free LTI plant."""

import math

import numpy as np
import pytest

from daif_mav.core import DelayPredictor, LTIModel, double_integrator, first_order_velocity, gamma_phi_sum


def _pieces(acts, t0, t1):
    """The reference input signal, independent of the code under test: (duration, command)
    pieces of [t0, t1] from a plain list of (activation time, command), oldest first."""
    out = []
    for j, (ta, u) in enumerate(acts):
        tb = acts[j + 1][0] if j + 1 < len(acts) else math.inf
        lo, hi = max(ta, t0), min(tb, t1)
        if hi > lo:
            out.append((hi - lo, u))
    return out


def _fly(model, delays, dts, seed=0):
    """Drive a noise-free plant with random commands sent at irregular times, each delayed by
    its own (time-varying, fractional) delay; check every prediction of x(t + delay)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=model.n)
    acts = [(0.0, np.zeros(model.m))]
    pred = DelayPredictor(model)
    pred.reset(0.0)
    t, worst, checked = 0.0, 0.0, 0
    last_act = 0.0
    for i, dt in enumerate(dts):
        delay = delays(t)
        u = rng.normal(size=model.m)
        t_act = max(t + delay, last_act)  # activations stay ordered, as on a FIFO link
        acts.append((t_act, u))
        pred.push(t_act, u)
        last_act = t_act
        # prediction across the whole delay horizon, from the current true state
        x_hat = pred.predict(x, t, t_act)
        # truth: integrate the plant exactly through the same input signal
        x_true = x.copy()
        for piece, u_act in _pieces(acts, t, t_act):
            x_true = model.propagate(x_true, u_act, piece)
        worst = max(worst, float(np.max(np.abs(x_hat - x_true))))
        checked += 1
        for piece, u_act in _pieces(acts, t, t + dt):
            x = model.propagate(x, u_act, piece)
        t += dt
        pred.forget_before(t)
    return worst, checked, pred


@pytest.mark.parametrize("model", [double_integrator(2), first_order_velocity(3, 0.4)])
def test_prediction_exact_fractional_and_varying(model):
    rng = np.random.default_rng(5)
    dts = rng.uniform(0.004, 0.016, 600)          # jittery telemetry: step varies every sample
    worst, n, pred = _fly(model, lambda t: 0.1234 if t < 3 else 0.3371, dts)  # fractional, changes
    assert n == 600
    assert worst < 1e-9
    assert len(pred) < 400                         # history is pruned (keep_s), not unbounded


def test_prediction_exact_with_generic_expm_model():
    m = first_order_velocity(2, 0.25)
    generic = LTIModel(m.A, m.B, m.C)
    worst, _, _ = _fly(generic, lambda t: 0.05 + 0.1 * np.sin(t) ** 2, np.full(200, 0.01))
    assert worst < 1e-9


def test_prediction_detects_a_wrong_model():
    # the same check with a mismatched model fails, so the test above can fail
    truth, wrong = first_order_velocity(2, 0.4), first_order_velocity(2, 0.3)
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=4), rng.normal(size=2)
    pred = DelayPredictor(wrong)
    pred.reset(0.0, u)
    assert np.max(np.abs(pred.predict(x, 0.0, 0.5) - truth.propagate(x, u, 0.5))) > 1e-3


@pytest.mark.parametrize("eta", [0.0, 0.0037, 0.0099])
def test_predictor_equals_the_papers_phi_sum(eta):
    """Gamma of eq. 10 (phi1/phi2 expansion, fractional eta) equals the running predictor."""
    T, N = 0.01, 12
    tau = N * T - eta
    m = first_order_velocity(2, 0.4)
    g = LTIModel(m.A, m.B, m.C)
    rng = np.random.default_rng(3)
    cmds = [rng.normal(size=2) for _ in range(N + 3)]
    pred = DelayPredictor(m)
    pred.reset(-1.0)
    # commands issued on the grid k*T act from k*T + tau
    t_now = 0.0
    for k, u in enumerate(cmds):
        pred.push((k - len(cmds) + 1) * T + tau + t_now, u)
    # the window [t_now, t_now + tau]: the first acting command covers T - eta, then N-1 whole steps
    t0, t1 = t_now, t_now + tau
    acting = [pred.command_at(t0 + 1e-12)] + [pred.command_at(t0 + (T - eta) + j * T + 1e-12)
                                                for j in range(N - 1)]
    ref = gamma_phi_sum(g, T, eta, acting)
    np.testing.assert_allclose(pred.gamma(t0, t1), ref, atol=1e-12)


def test_negative_or_nan_horizon_is_a_value_error():
    pred = DelayPredictor(double_integrator(2))
    pred.reset(0.0)
    with pytest.raises(ValueError, match="horizon"):
        pred.predict(np.zeros(4), 1.0, 0.5)
    with pytest.raises(ValueError, match="horizon"):
        pred.predict(np.zeros(4), 1.0, float("nan"))
    with pytest.raises(ValueError, match="older"):
        pred.predict(np.zeros(4), -5.0, 0.5)
    with pytest.raises(ValueError, match="eta"):
        gamma_phi_sum(double_integrator(1), 0.01, 0.02, [np.zeros(1)])


def test_a_shorter_delay_overtakes_queued_commands():
    m = double_integrator(1)
    pred = DelayPredictor(m)
    pred.reset(0.0)
    pred.push(0.5, np.array([1.0]))
    pred.push(0.3, np.array([2.0]))  # delay shrank: this one arrives first and replaces the other
    assert pred.command_at(0.4)[0] == 2.0 and pred.command_at(0.6)[0] == 2.0
