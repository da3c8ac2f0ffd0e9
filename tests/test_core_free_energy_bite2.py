"""Free energy, round 5 of tools/mutation.py: the belief and control flows of a batch on its own
clocks against each row's closed form, and one flight's free energy (1-D vectors) against the
Gaussian terms written out."""

from __future__ import annotations

import math

import numpy as np

from daif_mav.core import double_integrator, make_controller, paper_line
from daif_mav.core.free_energy import BeliefFlow, Precisions, control_flow_step, gaussian_term

DTS = np.array([1e-4, 1e-3, 4e-3])


def test_scalar_precision_flow_steps_each_row_on_its_own_clock():
    C = np.eye(4)
    flow = BeliefFlow(C, np.full(4, 2.0), np.full(4, 3.0), kappa=40.0)
    assert flow.p_scalar == 5.0                      # the uniform-precision branch
    rng = np.random.default_rng(7)
    x, m, y = (rng.normal(size=(len(DTS), 4)) for _ in range(3))
    out = flow.step(x, m, y, DTS)
    for r, dt in enumerate(DTS):
        x_star = (2.0 * m[r] + 3.0 * y[r]) / 5.0     # eq. 16
        want = x_star + math.exp(-40.0 * dt * 5.0) * (x[r] - x_star)
        np.testing.assert_allclose(out[r], want, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(out[r], flow.step(x[r], m[r], y[r], float(dt)), rtol=1e-12, atol=1e-14)


def test_control_flow_steps_each_row_on_its_own_clock():
    rng = np.random.default_rng(8)
    u, a_bar = rng.normal(size=(len(DTS), 2)), rng.normal(size=(len(DTS), 2))
    rate = 300.0
    out = control_flow_step(u, a_bar, rate, DTS)
    for r, dt in enumerate(DTS):
        want = a_bar[r] + math.exp(-rate * dt) * (u[r] - a_bar[r])   # eq. 15's control flow, exactly
        np.testing.assert_allclose(out[r], want, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(out[r], control_flow_step(u[r], a_bar[r], rate, float(dt)), rtol=1e-12)


def test_one_flights_free_energy_is_its_gaussian_terms():
    model = double_integrator(2)
    ctrl = make_controller("daif", model)
    target = paper_line().state
    rng = np.random.default_rng(9)
    for i in range(5):
        t = 0.01 * i
        ctrl.step(t, rng.normal(0.0, 0.05, 4), t + 0.1, target)
    it = ctrl.internals
    assert it.belief.shape == (4,)                   # one flight: vectors, not a batch of one
    fe = it.free_energy
    prec = ctrl.prec

    def term(eps, pi):                               # 1/2 (eps^T Pi eps - ln|Pi| + d ln 2 pi)
        return 0.5 * (float(np.sum(pi * eps * eps)) - float(np.sum(np.log(pi))) + len(eps) * math.log(2 * math.pi))

    assert math.isclose(fe.state, term(it.belief - it.prior, prec.state), rel_tol=1e-12)
    assert math.isclose(fe.sensory, term(it.y - model.C @ it.belief, prec.obs), rel_tol=1e-12)
    assert math.isclose(fe.control, term(it.command - it.a_bar, prec.control), rel_tol=1e-12)
    # the batch form of the same term, row by row
    eps = rng.normal(size=(3, 4))
    np.testing.assert_allclose(gaussian_term(eps, prec.state), [term(e, prec.state) for e in eps], rtol=1e-12)
    assert isinstance(Precisions.from_variances(4, 4, 2).log_det("state", (4,)), float | np.floating)
