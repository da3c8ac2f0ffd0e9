"""Behaviour of D-AIF's two flows, checked step by step against their closed forms (issue 12's
surviving mutants: `u = a_bar` in place of eq. 15's control flow, and a belief without eq. 10's
prior, both left every earlier test green)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daif_mav.core import AxisModel, ControllerConfig, make_controller, paper_line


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
