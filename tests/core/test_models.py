"""Models (daif_mav.core.models): discretisation and the phi1/phi2 terms against scipy and numeric
integration; the closed-form ZOH gains against high-precision arithmetic on both sides of the
small-lam*dt series branch (per row of a batch on its own clocks too: each row takes the branch its
own lam*dt selects, with the bits one flight gets); the generic expm path against the per-axis
closed forms, and stepping a batch row by row; phi2 against quadrature; and every bad input
against its error message."""

from __future__ import annotations

import math
import re
from decimal import Decimal, localcontext

from scipy.integrate import solve_ivp, quad_vec
from scipy.linalg import expm
from scipy.signal import cont2discrete
import numpy as np
import pytest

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


def _exact_gains(lam: float, dt: float) -> tuple[float, float, float]:
    """(e^{-lam dt}, int_0^dt e^{-lam s} ds, int_0^dt int_0^s e^{-lam r} dr ds) in 50-digit
    decimal arithmetic: no cancellation whatever lam*dt."""
    with localcontext() as ctx:
        ctx.prec = 50
        L, T = Decimal(lam), Decimal(dt)
        if L == 0:
            return 1.0, dt, float(T * T / 2)
        e = (-L * T).exp()
        g1 = (1 - e) / L
        g2 = (T - g1) / L
        return float(e), float(g1), float(g2)


# lam*dt from 1e-9 to 50, with points just either side of the series/exact switch at 1e-2
LAM_DT = [(1.0 / 0.4, 1e-9 * 0.4), (2.5, 4e-3), (1.0, 0.0099), (1.0, 0.009999999), (1.0, 0.01),
          (1.0, 0.010000001), (1.0, 0.0101), (3.0, 0.1), (2.5, 0.2), (0.5, 3.0), (10.0, 5.0)]


@pytest.mark.parametrize("lam, dt", LAM_DT)
def test_axis_gains_match_high_precision_closed_forms(lam, dt):
    m = AxisModel(1, 1.0 / lam)
    e, g1, g2 = m.gains(dt)
    e0, g10, g20 = _exact_gains(m.lam, dt)
    # the series is cut after x^4: its error is x^5/720 of g1 (1.3e-13 at x = 1e-2)
    assert e == pytest.approx(e0, rel=1e-15, abs=0)
    assert g1 == pytest.approx(g10, rel=3e-13, abs=0)
    assert g2 == pytest.approx(g20, rel=1e-13, abs=0)


def test_axis_gains_are_continuous_across_the_series_switch():
    """Both branches of the one-flight gains agree at lam*dt = 1e-2 to the series' truncation error."""
    m = AxisModel(2, 1.0)
    below = m.gains(0.01 * (1 - 1e-12))
    above = m.gains(0.01 * (1 + 1e-12))
    for b, a in zip(below, above):
        assert b == pytest.approx(a, rel=3e-13)


def test_double_integrator_gains_are_exact():
    m = double_integrator(3)
    for dt in (0.0, 1e-3, 0.37, 12.0):
        assert m.gains(dt) == (1.0, dt, dt * dt / 2.0)


@pytest.mark.parametrize("lag_s", [0.0, 1e-3, 0.4, 7.0])
@pytest.mark.parametrize("dt", [0.0, 2e-3, 0.05, 1.3])
def test_axis_closed_forms_equal_the_generic_expm_model(lag_s, dt):
    """AxisModel's float-only discretize/propagate/free/shift equal LTIModel's block-expm ones
    for 3 axes, whatever x, u, z0, z1."""
    ax = AxisModel(3, lag_s)
    gen = LTIModel(ax.A, ax.B, ax.C)
    rng = np.random.default_rng(int(1000 * lag_s + 10 * dt))
    x, u, z0, z1 = rng.normal(size=6), rng.normal(size=3), rng.normal(size=6), rng.normal(size=6)
    for got, want in zip(ax.discretize(dt), gen.discretize(dt)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(ax.propagate(x, u, dt), gen.propagate(x, u, dt), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(ax.free(x, dt), gen.free(x, dt), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(ax.shift(x, z0, z1, dt), gen.shift(x, z0, z1, dt), rtol=1e-12, atol=1e-13)
    # and the generic ones are what they say: e^{A dt} (x - z0) + z1 etc.
    eA = expm(ax.A * dt)
    np.testing.assert_allclose(gen.free(x, dt), eA @ x, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(gen.shift(x, z0, z1, dt), eA @ (x - z0) + z1, rtol=1e-12, atol=1e-13)


def test_zero_step_is_the_identity():
    for m in (AxisModel(2, 0.3), LTIModel([[0.0, 1.0], [-4.0, -0.3]], [[0.0], [1.0]])):
        Ad, Bd = m.discretize(0.0)
        np.testing.assert_array_equal(Ad, np.eye(m.n))
        np.testing.assert_array_equal(Bd, np.zeros((m.n, m.m)))
        x = np.arange(1.0, m.n + 1)
        np.testing.assert_allclose(m.propagate(x, np.ones(m.m), 0.0), x, atol=0)


def test_axis_model_step_responses():
    """Physics of the two per-axis models, from a state with p = 1, v = 2 under u = 3."""
    x0, u, t = np.array([1.0, 2.0]), np.array([3.0]), 0.8
    # double integrator: the input is an acceleration
    di = double_integrator(1)
    np.testing.assert_allclose(di.propagate(x0, u, t), [1 + 2 * t + 3 * t * t / 2, 2 + 3 * t], rtol=1e-15)
    # first-order velocity loop: v relaxes towards the commanded u with time constant T
    T = 0.4
    fo = first_order_velocity(1, T)
    v = 3 + (2 - 3) * math.exp(-t / T)
    p = 1 + 3 * t + (2 - 3) * T * (1 - math.exp(-t / T))
    np.testing.assert_allclose(fo.propagate(x0, u, t), [p, v], rtol=1e-13)
    assert (di.input_kind, fo.input_kind) == ("acceleration", "velocity")
    assert (fo.lam, fo.b, di.lam, di.b) == (1 / T, 1 / T, 0.0, 1.0)


def test_axes_are_independent_and_measure_selects_the_outputs():
    m = AxisModel(3, 0.5, "p")
    x = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    assert (m.n, m.m, m.p) == (6, 3, 3)
    np.testing.assert_array_equal(m.C @ x, x[:3])
    np.testing.assert_array_equal(AxisModel(3, 0.5, "pv").C @ x, x)
    # axis i's future depends on axis i's state and input only
    u = np.array([1.0, -1.0, 0.5])
    one = AxisModel(1, 0.5)
    got = m.propagate(x, u, 0.3)
    for i in range(3):
        np.testing.assert_allclose(got[[i, 3 + i]], one.propagate(x[[i, 3 + i]], u[[i]], 0.3), rtol=1e-15)


def test_generic_lti_propagate_matches_numerical_integration():
    """A coupled two-input, three-output plant, nothing like the per-axis models."""
    A = [[0.0, 1.0], [-4.0, -0.3]]
    B = [[0.0, 1.0], [1.0, 0.5]]
    C = [[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]]
    m = LTIModel(A, B, C)
    assert (m.n, m.m, m.p) == (2, 2, 3)
    x0, u = np.array([0.3, -1.2]), np.array([0.7, -0.4])
    sol = solve_ivp(lambda t, x: m.A @ x + m.B @ u, (0, 1.7), x0, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(m.propagate(x0, u, 1.7), sol.y[:, -1], atol=1e-10)
    np.testing.assert_allclose(m.free(x0, 1.7), expm(m.A * 1.7) @ x0, rtol=1e-13)
    np.testing.assert_array_equal(LTIModel(A, B).C, np.eye(2))


@pytest.mark.parametrize("zeta", [0.3, 1.1, -0.6])
def test_phi1_phi2_against_quadrature(zeta):
    """phi1(z) = e^{A z}; phi2(z) = int_0^z e^{-A s} ds B by adaptive quadrature (a negative
    zeta integrates backwards)."""
    m = LTIModel([[0.0, 1.0], [-4.0, -0.3]], [[0.0], [1.0]])
    want2, _ = quad_vec(lambda s: expm(-m.A * s) @ m.B, 0.0, zeta, epsabs=1e-13, epsrel=1e-13)
    np.testing.assert_allclose(m.phi2(zeta), want2, rtol=1e-10, atol=1e-12)
    # phi1 is the state transition: the zero-input solution of x' = A x
    x0 = np.array([1.0, -0.5])
    sol = solve_ivp(lambda t, x: m.A @ x, (0, zeta), x0, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(m.phi1(zeta) @ x0, sol.y[:, -1], atol=1e-10)


def test_one_dimensional_input_becomes_a_column_where_one_column_is_expected():
    m = LTIModel([[0.0]], [[2.0]], [3.0, 4.0])   # C of a 1-state model given as a flat vector
    assert m.C.shape == (2, 1) and m.p == 2
    np.testing.assert_array_equal(m.C @ [0.5], [1.5, 2.0])
    with pytest.raises(ValueError, match=re.escape("B must be a 2-D matrix, got shape (2,)")):
        LTIModel(np.zeros((2, 2)), [1.0, 2.0])   # B takes any number of columns: a flat B is ambiguous


def test_integer_input_is_stored_as_float():
    m = LTIModel([[0, 1], [0, 0]], [[0], [1]])
    assert m.A.dtype == float and m.B.dtype == float and m.C.dtype == float


@pytest.mark.parametrize("kwargs, message", [
    (dict(A=np.zeros((2, 2, 2)), B=np.zeros((2, 1))), "A must be a 2-D matrix, got shape (2, 2, 2)"),
    (dict(A=np.zeros((2, 3)), B=np.zeros((2, 1))), "A must be square, got shape (2, 3)"),
    (dict(A=np.zeros((2, 2)), B=np.zeros((3, 1))), "B must have 2 rows, got shape (3, 1)"),
    (dict(A=np.zeros((2, 2)), B=np.zeros((2, 1)), C=np.zeros((1, 3))), "C must have 2 columns, got shape (1, 3)"),
    (dict(A=[[np.nan, 0], [0, 0]], B=np.zeros((2, 1))), "A contains NaN or Inf"),
    (dict(A=np.zeros((2, 2)), B=[[np.inf], [0]]), "B contains NaN or Inf"),
    (dict(A=np.zeros((2, 2)), B=np.zeros((2, 1)), C=[[0, -np.inf]]), "C contains NaN or Inf"),
])
def test_bad_matrices_say_what_is_wrong(kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        LTIModel(**kwargs)


def test_bad_steps_and_parameters_say_what_is_wrong():
    def raises(message, fn, *args):
        with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
            fn(*args)

    di, gen = double_integrator(2), LTIModel([[0.0]], [[1.0]])
    raises("dt must be >= 0, got -0.1", di.discretize, -0.1)
    raises("dt must be >= 0, got -1e-12", gen.discretize, -1e-12)
    raises("dt must be finite, got nan", di.discretize, float("nan"))
    raises("dt must be finite, got inf", gen.discretize, float("inf"))
    raises("zeta must be finite, got nan", gen.phi1, float("nan"))
    raises("zeta must be finite, got -inf", gen.phi2, float("-inf"))
    raises("n_axes must be a positive integer, got 0", AxisModel, 0)
    raises("n_axes must be a positive integer, got -2", AxisModel, -2)
    raises("n_axes must be a positive integer, got 1.5", AxisModel, 1.5)
    raises("lag_s must be >= 0, got -0.2", AxisModel, 2, -0.2)
    raises("lag_s must be finite, got nan", AxisModel, 2, float("nan"))
    raises("measure must be 'pv' or 'p', got 'v'", AxisModel, 2, 0.0, "v")
    raises("lag_s must be > 0 for a first-order velocity loop, got 0.0", first_order_velocity, 2, 0.0)
    raises("lag_s must be > 0 for a first-order velocity loop, got -1", first_order_velocity, 2, -1)
    # what is allowed: one axis, an integral float count, a zero step, a tiny lag
    assert AxisModel(1).n == 2 and AxisModel(2.0).n_axes == 2
    assert first_order_velocity(1, 1e-9).lam == pytest.approx(1e9)


def test_factories_pass_their_arguments_on():
    m = double_integrator(3, "p")
    assert (m.n_axes, m.lag_s, m.measure, m.p) == (3, 0.0, "p", 3)
    m = first_order_velocity(1, 0.25, "p")
    assert (m.n_axes, m.lag_s, m.measure, m.p) == (1, 0.25, "p", 1)


# per-row steps on both sides of the series branch (lam * dt < 1e-2) and far from it
DTS = np.array([1e-4, 2e-3, 0.05, 0.3])


@pytest.mark.parametrize("lag_s", [1.0, 0.4, 0.05])
def test_per_row_gains_are_each_rows_own_float_gains(lag_s):
    model = first_order_velocity(2, lag_s)
    e, g1, g2 = model.gains(DTS)
    assert e.shape == g1.shape == g2.shape == (len(DTS), 1)
    for r, dt in enumerate(DTS):
        # numpy's exp may differ from math's by an ulp; the expm1 form instead of the series
        # would be off by ~1e-12 in g2 at the smallest lam*dt (its cancellation)
        np.testing.assert_allclose((e[r, 0], g1[r, 0], g2[r, 0]), model.gains(float(dt)), rtol=1e-14, atol=0)
        # each row alone gets the bits it gets in the batch, whatever branch the other rows take
        assert tuple(float(v[0, 0]) for v in model.gains(DTS[r:r + 1])) == (e[r, 0], g1[r, 0], g2[r, 0])


def test_a_batch_on_its_own_clocks_propagates_each_row_as_one_flight():
    model = first_order_velocity(2, 1.0)     # lam = 1: a gain of exactly one is no shortcut
    rng = np.random.default_rng(5)
    x, u = rng.normal(size=(len(DTS), 4)), rng.normal(size=(len(DTS), 2))
    out = model.propagate(x, u, DTS)
    for r, dt in enumerate(DTS):
        np.testing.assert_array_equal(out[r], model.propagate(x[r:r + 1], u[r:r + 1], float(dt))[0])
        # against the matrix exponential of the same model
        Ad, Bd = LTIModel(model.A, model.B).discretize(float(dt))
        np.testing.assert_allclose(out[r], Ad @ x[r] + Bd @ u[r], rtol=1e-12, atol=1e-14)


def _damped_oscillator() -> LTIModel:
    return LTIModel([[0.0, 1.0], [-4.0, -0.4]], [[0.0], [1.0]])


def test_generic_model_steps_a_batch_row_by_row():
    model = _damped_oscillator()
    rng = np.random.default_rng(6)
    x, u = rng.normal(size=(3, 2)), rng.normal(size=(3, 1))
    dts = np.array([0.01, 0.2, 1.5])
    out, free = model.propagate(x, u, dts), model.free(x, dts)
    assert out.shape == free.shape == (3, 2)
    for r, dt in enumerate(dts):
        ea = expm(model.A * dt)
        np.testing.assert_allclose(free[r], ea @ x[r], rtol=1e-12)
        np.testing.assert_allclose(out[r], model.propagate(x[r], u[r], float(dt)), rtol=1e-12)
    # one step for every row
    np.testing.assert_allclose(model.propagate(x, u, 0.2)[0], model.propagate(x[0], u[0], 0.2), rtol=1e-12)
    np.testing.assert_allclose(model.shift(x, x[::-1], x, dts)[2], expm(model.A * 1.5) @ (x[2] - x[0]) + x[2],
                               rtol=1e-12)
