"""Discretisation and the phi1/phi2 terms against scipy and numeric integration."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from daif_mav.core import AxisModel, LTIModel, double_integrator, first_order_velocity


@pytest.mark.parametrize("lag_s", [0.0, 0.4, 1e-4, 3.0])
@pytest.mark.parametrize("dt", [1e-3, 0.02, 0.7])
def test_closed_form_matches_cont2discrete(lag_s, dt):
    m = AxisModel(3, lag_s)
    Ad, Bd, *_ = cont2discrete((m.A, m.B, m.C, np.zeros((m.p, m.m))), dt, method="zoh")
    Ad2, Bd2 = m.discretize(dt)
    np.testing.assert_allclose(Ad2, Ad, atol=1e-12)
    np.testing.assert_allclose(Bd2, Bd, atol=1e-12)
    # the generic expm path agrees too
    Ad3, Bd3 = LTIModel(m.A, m.B, m.C).discretize(dt)
    np.testing.assert_allclose(Ad3, Ad, atol=1e-12)
    np.testing.assert_allclose(Bd3, Bd, atol=1e-12)


@pytest.mark.parametrize("model", [double_integrator(2), first_order_velocity(2, 0.4)])
def test_propagate_matches_numeric_integration(model):
    rng = np.random.default_rng(1)
    x0, u = rng.normal(size=model.n), rng.normal(size=model.m)
    dt = 0.37
    sol = solve_ivp(lambda t, x: model.A @ x + model.B @ u, (0, dt), x0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model.propagate(x0, u, dt), sol.y[:, -1], atol=1e-9)
    np.testing.assert_allclose(model.free(x0, dt), model.propagate(x0, np.zeros(model.m), dt), atol=1e-14)


def test_phi1_phi2_are_the_zoh_terms():
    m = first_order_velocity(2, 0.4)
    g = LTIModel(m.A, m.B, m.C)
    for zeta in (0.01, 0.3, 1.1):
        Ad, Bd = g.discretize(zeta)
        np.testing.assert_allclose(g.phi1(zeta), Ad, atol=1e-13)
        # phi1(z) phi2(z) = e^{Az} int_0^z e^{-As} ds B = int_0^z e^{A s} ds B
        np.testing.assert_allclose(g.phi1(zeta) @ g.phi2(zeta), Bd, atol=1e-13)


@pytest.mark.parametrize("bad", [
    dict(A=np.zeros((2, 3)), B=np.zeros((2, 1))),
    dict(A=np.zeros((2, 2)), B=np.zeros((3, 1))),
    dict(A=[[np.nan, 0], [0, 0]], B=np.zeros((2, 1))),
    dict(A=np.zeros((2, 2)), B=np.zeros((2, 1)), C=np.zeros((1, 3))),
])
def test_bad_matrices_raise_value_error(bad):
    with pytest.raises(ValueError):
        LTIModel(**bad)


def test_bad_model_parameters_raise_value_error():
    with pytest.raises(ValueError, match="dt"):
        double_integrator(2).discretize(-0.1)
    with pytest.raises(ValueError, match="lag_s"):
        first_order_velocity(2, 0.0)
    with pytest.raises(ValueError, match="n_axes"):
        AxisModel(0)
    with pytest.raises(ValueError, match="lag_s"):
        AxisModel(2, float("nan"))
