"""Free energy (daif_mav/core/free_energy.py) against independent evaluations: each VFE term
against the Gaussian log-density written out on its covariance matrix, the exact belief and control steps against the matrix
exponential of their linear flows and against many small Euler steps, for every structure of
P = Pi_mu + C^T Pi_o C the flow distinguishes (uniform diagonal, diagonal, full), and every bad
input against its error message (tools/mutation.py's survivors)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.linalg import expm

from daif_mav.core import (BeliefFlow, Precisions, aifc_free_energy, aifc_gradient, control_flow_step,
                           daif_free_energy, daif_gradients, gaussian_term)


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
