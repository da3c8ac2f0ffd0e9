"""Free-energy gradients against finite differences; exact flows; eq. 16's target independence."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from daif_mav.core import (BeliefFlow, ControllerConfig, Precisions, aifc_free_energy, aifc_gradient,
                           daif_free_energy, daif_gradients, double_integrator, make_controller,
                           paper_line, line_path)


def _fd(f, x, h=1e-6):
    g = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("measure", ["pv", "p"])
def test_daif_gradients_match_finite_differences(measure):
    m = double_integrator(2, measure)
    rng = np.random.default_rng(0)
    prec = Precisions(rng.uniform(0.5, 3, m.n), rng.uniform(0.5, 3, m.p), rng.uniform(0.5, 3, m.m))
    x, mu, y = rng.normal(size=m.n), rng.normal(size=m.n), rng.normal(size=m.p)
    u, a_bar = rng.normal(size=m.m), rng.normal(size=m.m)
    gx, gu = daif_gradients(x, mu, y, m.C, u, a_bar, prec)
    np.testing.assert_allclose(gx, _fd(lambda v: daif_free_energy(v, mu, y, m.C, u, a_bar, prec).total, x), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(gu, _fd(lambda v: daif_free_energy(x, mu, y, m.C, v, a_bar, prec).total, u), rtol=1e-6, atol=1e-7)
    ga = aifc_gradient(x, mu, y, m.C, prec)
    np.testing.assert_allclose(ga, _fd(lambda v: aifc_free_energy(v, mu, y, m.C, prec).total, x), rtol=1e-6, atol=1e-7)


def test_free_energy_constant_terms():
    # 1/2 (eps' Pi eps - ln|Pi| + d ln 2pi): at eps = 0 and Pi = I only the normaliser remains
    m = double_integrator(1)
    prec = Precisions(np.ones(2), np.ones(2), np.ones(1))
    z = np.zeros(2)
    fe = daif_free_energy(z, z, z, m.C, np.zeros(1), np.zeros(1), prec)
    assert fe.total == pytest.approx(0.5 * 5 * np.log(2 * np.pi))


def test_exact_belief_step_matches_integrated_gradient_flow():
    m = double_integrator(2, "p")
    prec = Precisions(np.full(4, 2.0), np.full(2, 5.0), np.ones(2))
    flow = BeliefFlow(m.C, prec.state, prec.obs, kappa=0.7)
    rng = np.random.default_rng(2)
    x0, mu, y = rng.normal(size=4), rng.normal(size=4), rng.normal(size=2)
    rhs = lambda t, x: -0.7 * aifc_gradient(x, mu, y, m.C, prec)  # same quadratic form
    sol = solve_ivp(rhs, (0, 0.9), x0, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(flow.step(x0, mu, y, 0.9), sol.y[:, -1], atol=1e-8)
    # a long step lands on the optimum, where the gradient vanishes (eq. 16)
    x_star = flow.optimum(mu, y)
    np.testing.assert_allclose(flow.step(x0, mu, y, 1e3), x_star, atol=1e-12)
    np.testing.assert_allclose(aifc_gradient(x_star, mu, y, m.C, prec), 0, atol=1e-12)


def test_exact_step_is_stable_where_euler_is_not():
    # the paper's kappa=100 and precision 1/0.001 at 1 ms: Euler's factor is |1 - 200| >> 1
    m = double_integrator(2)
    c = make_controller("daif", m)
    flow = c.flow
    x, mu, y = np.full(4, 5.0), np.zeros(4), np.zeros(4)
    euler = x - 1e-3 * flow.kappa * aifc_gradient(x, mu, y, m.C, c.prec)
    assert np.max(np.abs(euler)) > 100 * np.max(np.abs(x))       # Euler blows up
    assert np.max(np.abs(flow.step(x, mu, y, 1e-3))) <= 5.0      # the exact step contracts


def test_daif_belief_is_independent_of_the_target_but_aifc_is_not():
    """Eq. 16: x depends on the prediction and the measurement, not on the target (eq. 7 does)."""
    m = double_integrator(2)
    ys = np.random.default_rng(4).normal(0, 0.1, (50, 4))
    near, far = paper_line(), line_path((30.0, -20.0), (0.0, 1.0), 3.0)
    cfg = ControllerConfig(k1=1.0, k2=2.0, kappa_u=1.0)
    for name, expect_same in (("daif", True), ("aifc", False)):
        a, b = make_controller(name, m, cfg), make_controller(name, m, cfg)
        for i, y in enumerate(ys[:-1]):
            a.step(i * 0.01, y, i * 0.01 + 0.1, near.state)
            b.step(i * 0.01, y, i * 0.01 + 0.1, near.state)
        t = (len(ys) - 1) * 0.01
        ua = a.step(t, ys[-1], t + 0.1, near.state)
        ub = b.step(t, ys[-1], t + 0.1, far.state)
        same = np.allclose(a.internals.belief, b.internals.belief, atol=1e-12)
        assert same is expect_same, name
        assert not np.allclose(ua, ub)   # the command does depend on the target
