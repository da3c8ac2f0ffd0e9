"""Models, round 5 of tools/mutation.py: a batch whose rows run on their own clocks gets, row by
row, the bits one flight gets (the per-row closed forms take the branch each row's own lam*dt
selects), and the generic LTI model steps a batch row by row as it steps one state."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from daif_mav.core import LTIModel, first_order_velocity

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
