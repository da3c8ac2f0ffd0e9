"""Free energy (daif_mav.core.free_energy): gradients against finite differences; eq. 16's target
independence; each VFE term against the Gaussian log-density written out on its covariance
matrix (one flight's 1-D vectors too); the exact belief and control steps against the matrix
exponential of their linear flows and against many small Euler steps, for every structure of
P = Pi_mu + C^T Pi_o C the flow distinguishes (uniform diagonal, diagonal, full), and for a
batch on its own clocks against each row's closed form; and every bad input against its error
message."""

from __future__ import annotations

import math
import re

from scipy.integrate import solve_ivp
from scipy.linalg import expm
import numpy as np
import pytest

from daif_mav.core import (BeliefFlow, ControllerConfig, Precisions, aifc_free_energy, aifc_gradient,
                           daif_free_energy, daif_gradients, double_integrator, make_controller, paper_line,
                           line_path, control_flow_step, gaussian_term)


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


def _neg_log_density(eps, precision):
    """-ln N(eps; 0, Sigma) with Sigma = Pi^-1, from the textbook density
    (2 pi)^{-d/2} |Sigma|^{-1/2} exp(-1/2 eps^T Sigma^-1 eps), on the full covariance matrix."""
    sigma = np.diag(1.0 / np.asarray(precision, dtype=float))
    sign, logdet = np.linalg.slogdet(2.0 * np.pi * sigma)
    assert sign > 0
    return 0.5 * float(eps @ np.linalg.solve(sigma, eps)) + 0.5 * logdet


def test_gaussian_term_is_the_negative_log_density():
    rng = np.random.default_rng(5)
    for d in (1, 2, 5):
        eps, prec = rng.normal(size=d), rng.uniform(0.1, 50.0, d)
        assert gaussian_term(eps, prec) == pytest.approx(_neg_log_density(eps, prec), rel=1e-12)


def test_vfe_terms_are_the_three_gaussian_errors():
    """Eq. 15: state prior eps_mu = x - mu_hat, senses eps_o = y - C x, control eps_a = u - a_bar;
    AIFC's VFE has the first two with the target as the prior mean, and no control term."""
    rng = np.random.default_rng(6)
    n, p, m = 4, 2, 2
    C = rng.normal(size=(p, n))
    prec = Precisions(rng.uniform(0.5, 3, n), rng.uniform(0.5, 3, p), rng.uniform(0.5, 3, m))
    x, mu, y = rng.normal(size=n), rng.normal(size=n), rng.normal(size=p)
    u, a_bar = rng.normal(size=m), rng.normal(size=m)
    fe = daif_free_energy(x, mu, y, C, u, a_bar, prec)
    assert fe.state == pytest.approx(_neg_log_density(x - mu, prec.state), rel=1e-12)
    assert fe.sensory == pytest.approx(_neg_log_density(y - C @ x, prec.obs), rel=1e-12)
    assert fe.control == pytest.approx(_neg_log_density(u - a_bar, prec.control), rel=1e-12)
    assert fe.total == pytest.approx(fe.state + fe.sensory + fe.control, rel=1e-15)
    fa = aifc_free_energy(x, mu, y, C, prec)
    assert (fa.state, fa.sensory, fa.control) == (fe.state, fe.sensory, 0.0)


def test_gradients_are_the_analytic_ones_for_a_full_output_matrix():
    """dF/dx = Pi_mu (x - mu) - C^T Pi_o (y - C x), dF/du = Pi_a (u - a_bar), written out
    component by component with a non-square C."""
    rng = np.random.default_rng(7)
    C = rng.normal(size=(3, 4))
    prec = Precisions(rng.uniform(0.5, 3, 4), rng.uniform(0.5, 3, 3), rng.uniform(0.5, 3, 2))
    x, mu, y, u, a = rng.normal(size=4), rng.normal(size=4), rng.normal(size=3), rng.normal(size=2), rng.normal(size=2)
    gx, gu = daif_gradients(x, mu, y, C, u, a, prec)
    want_x = [prec.state[i] * (x[i] - mu[i])
              - sum(C[j, i] * prec.obs[j] * (y[j] - C[j] @ x) for j in range(3)) for i in range(4)]
    np.testing.assert_allclose(gx, want_x, rtol=1e-12)
    np.testing.assert_allclose(gu, [prec.control[i] * (u[i] - a[i]) for i in range(2)], rtol=1e-12)
    np.testing.assert_allclose(aifc_gradient(x, mu, y, C, prec), want_x, rtol=1e-12)


def test_precisions_are_inverse_variances_per_component():
    pr = Precisions.from_variances(3, 2, 1, state_var=[0.5, 2.0, 4.0], obs_var=0.25, control_var=10.0)
    np.testing.assert_allclose(pr.state, [2.0, 0.5, 0.25])
    np.testing.assert_allclose(pr.obs, [4.0, 4.0])
    np.testing.assert_allclose(pr.control, [0.1])


@pytest.mark.parametrize("kwargs, message", [
    (dict(state_var=0.0), "state_var must be positive and finite, got 0.0"),
    (dict(state_var=[1.0, -1.0, 1.0]), "state_var must be positive and finite, got [1.0, -1.0, 1.0]"),
    (dict(obs_var=float("nan")), "obs_var must be positive and finite, got nan"),
    (dict(control_var=float("inf")), "control_var must be positive and finite, got inf"),
])
def test_bad_variances_say_which_and_what(kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        Precisions.from_variances(3, 2, 1, **kwargs)


def test_variances_of_the_wrong_size_are_refused():
    with pytest.raises(ValueError):
        Precisions.from_variances(3, 2, 1, state_var=[1.0, 2.0])


# --- the belief flow x' = -kappa (P x - r) --------------------------------------------------------
def _structures():
    """(C, pi_state, pi_obs) giving P uniform diagonal, diagonal but not uniform (all different,
    or all but the first alike), full, and a one-state model."""
    rng = np.random.default_rng(8)
    eye4 = np.eye(4)
    yield "uniform", eye4, np.full(4, 3.0), np.full(4, 2.0)
    yield "diagonal", np.hstack([np.eye(2), np.zeros((2, 2))]), np.array([1.0, 2.0, 3.0, 4.0]), np.array([5.0, 0.5])
    yield "first-differs", eye4, np.array([1.0, 2.0, 2.0, 2.0]), np.ones(4)
    yield "full", rng.normal(size=(3, 4)), rng.uniform(0.5, 2.0, 4), rng.uniform(0.5, 2.0, 3)
    yield "one-state", np.array([[2.0]]), np.array([0.5]), np.array([3.0])


STRUCTURES = list(_structures())


def _P(C, ps, po):
    return np.diag(ps) + C.T @ np.diag(po) @ C


@pytest.mark.parametrize("kind, C, ps, po", STRUCTURES, ids=[s[0] for s in STRUCTURES])
def test_belief_optimum_solves_eq16(kind, C, ps, po):
    rng = np.random.default_rng(9)
    flow = BeliefFlow(C, ps, po, kappa=2.0)
    m, y = rng.normal(size=C.shape[1]), rng.normal(size=C.shape[0])
    want = np.linalg.solve(_P(C, ps, po), ps * m + C.T @ (po * y))
    np.testing.assert_allclose(flow.optimum(m, y), want, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kind, C, ps, po", STRUCTURES, ids=[s[0] for s in STRUCTURES])
@pytest.mark.parametrize("dt", [1e-3, 0.05, 0.4])
def test_belief_step_is_the_matrix_exponential_of_the_flow(kind, C, ps, po, dt):
    """x(t + dt) = x* + e^{-kappa P dt} (x - x*), P's exponential by scipy."""
    rng = np.random.default_rng(10)
    kappa = 1.7
    flow = BeliefFlow(C, ps, po, kappa)
    x, m, y = rng.normal(size=C.shape[1]), rng.normal(size=C.shape[1]), rng.normal(size=C.shape[0])
    x_star = np.linalg.solve(_P(C, ps, po), ps * m + C.T @ (po * y))
    want = x_star + expm(-kappa * _P(C, ps, po) * dt) @ (x - x_star)
    np.testing.assert_allclose(flow.step(x, m, y, dt), want, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("kind, C, ps, po", STRUCTURES, ids=[s[0] for s in STRUCTURES])
def test_belief_step_matches_many_small_euler_steps_on_the_gradient(kind, C, ps, po):
    """The flow is -kappa dF/dx of AIFC's VFE with the prior mean m: 20000 explicit Euler steps
    on that gradient land where one exact step does (to Euler's O(h) error)."""
    rng = np.random.default_rng(11)
    kappa, T, N = 0.8, 0.5, 2000
    prec = Precisions(ps, po, np.ones(1))
    flow = BeliefFlow(C, ps, po, kappa)
    x0, m, y = rng.normal(size=C.shape[1]), rng.normal(size=C.shape[1]), rng.normal(size=C.shape[0])
    x = x0.copy()
    for _ in range(N):
        x = x - (T / N) * kappa * aifc_gradient(x, m, y, C, prec)
    np.testing.assert_allclose(flow.step(x0, m, y, T), x, atol=3e-3)
    assert np.max(np.abs(flow.step(x0, m, y, T) - x0)) > 0.05   # it moved: the check has teeth


@pytest.mark.parametrize("kind, C, ps, po", STRUCTURES, ids=[s[0] for s in STRUCTURES])
def test_belief_step_composes_and_converges(kind, C, ps, po):
    """Two half steps are one step (the flow is time-invariant); a long step lands on x*; a
    zero step stays put."""
    rng = np.random.default_rng(12)
    flow = BeliefFlow(C, ps, po, 3.0)
    x, m, y = rng.normal(size=C.shape[1]), rng.normal(size=C.shape[1]), rng.normal(size=C.shape[0])
    np.testing.assert_allclose(flow.step(flow.step(x, m, y, 0.1), m, y, 0.1), flow.step(x, m, y, 0.2),
                               rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(flow.step(x, m, y, 1e4), flow.optimum(m, y), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(flow.step(x, m, y, 0.0), x, rtol=1e-12, atol=1e-14)


def test_belief_flow_refuses_a_bad_rate():
    C, ps, po = np.eye(2), np.ones(2), np.ones(2)
    for kappa, shown in ((0.0, "0.0"), (-1.0, "-1.0"), (float("nan"), "nan"), (float("inf"), "inf")):
        with pytest.raises(ValueError, match=f"^{re.escape(f'kappa must be positive and finite, got {shown}')}$"):
            BeliefFlow(C, ps, po, kappa)
    assert BeliefFlow(C, ps, po, 1e-9).kappa == 1e-9


def test_belief_flow_keeps_its_inputs():
    C = np.array([[1.0, 0.0], [0.0, 2.0]])
    ps, po = np.array([1.0, 2.0]), np.array([3.0, 4.0])
    flow = BeliefFlow(C, ps, po, 5)
    assert flow.kappa == 5.0 and isinstance(flow.kappa, float)
    np.testing.assert_allclose(flow.P_inv, np.linalg.inv(_P(C, ps, po)))


# --- the control flow u' = -rate (u - a_bar) ------------------------------------------------------
def test_control_flow_step_is_the_exact_exponential_decay():
    u, a_bar = np.array([1.0, -2.0]), np.array([0.5, 0.5])
    for dt in (0.0, 1e-3, 0.3, 2.0):
        np.testing.assert_allclose(control_flow_step(u, a_bar, 2.5, dt), a_bar + np.exp(-2.5 * dt) * (u - a_bar),
                                   rtol=1e-15, atol=0)
    # per-component rates: each component decays at its own rate
    rate = np.array([0.5, 4.0])
    got = control_flow_step(u, a_bar, rate, 0.3)
    np.testing.assert_allclose(got, a_bar + np.exp(-rate * 0.3) * (u - a_bar), rtol=1e-15, atol=0)
    assert abs(got[0] - a_bar[0]) / abs(u[0] - a_bar[0]) > abs(got[1] - a_bar[1]) / abs(u[1] - a_bar[1])


def test_control_flow_step_matches_many_small_euler_steps():
    u0, a_bar, rate, T, N = np.array([2.0, -1.0, 0.3]), np.array([-0.5, 0.5, 0.0]), 1.3, 0.7, 2000
    u = u0.copy()
    for _ in range(N):
        u = u - (T / N) * rate * (u - a_bar)
    np.testing.assert_allclose(control_flow_step(u0, a_bar, rate, T), u, atol=2e-3)
    np.testing.assert_allclose(control_flow_step(u0, a_bar, np.full(3, rate), T), u, atol=2e-3)


def test_control_flow_step_lands_on_its_prior_mean_when_converged():
    u, a_bar = np.array([1e6, -3.0]), np.array([0.25, 0.75])
    got = control_flow_step(u, a_bar, 1e3, 1.0)  # e^{-1000}: converged within the step
    np.testing.assert_array_equal(got, a_bar)
    # not yet converged: the remaining gap is e^{-rate dt} of the initial one, however small
    got = control_flow_step(u, a_bar, 30.0, 1.0)
    assert got[0] != a_bar[0]
    assert (got[0] - a_bar[0]) == pytest.approx(np.exp(-30.0) * (u[0] - a_bar[0]), rel=1e-12)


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
