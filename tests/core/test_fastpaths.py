"""The speed-ups are branches of the one implementation: each gives the bits of the plain
computation it replaces (checked here against that computation written out term by term)."""

import numpy as np
import pytest

from daif_mav.core.models import AxisModel
from daif_mav.sim.plants import Disturbance, Plant


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=float).tobytes()


@pytest.mark.parametrize("lag", [0.0, 0.3])
def test_closed_forms_are_the_term_by_term_formulas(lag):
    m, k = AxisModel(2, lag), 2
    rng = np.random.default_rng(3)
    x = rng.normal(0, 5, (6, 4))
    x[0, 0], x[1, 2] = -0.0, np.inf      # signed zero and a non-finite entry ride along
    u, z0, z1 = rng.normal(0, 5, (6, 2)), rng.normal(0, 5, (6, 4)), rng.normal(0, 5, (6, 4))
    for dt in (rng.uniform(0, 0.05, 6), np.zeros(6), 0.01):
        _check_forms(m, k, x, u, z0, z1, dt)


@np.errstate(invalid="ignore")
def _check_forms(m, k, x, u, z0, z1, dt):
    if True:
        e, g1, g2 = m.gains(dt)
        bu = m.b * u
        p, v = x[:, :k], x[:, k:]
        want = np.concatenate((p + g1 * v + g2 * bu, e * v + g1 * bu), axis=1)
        assert _bits(m.propagate(x, u, dt)) == _bits(want)
        assert _bits(m.free(x, dt)) == _bits(np.concatenate((p + g1 * v, e * v), axis=1))
        d = x - z0
        want = np.concatenate((d[:, :k] + g1 * d[:, k:] + z1[:, :k], e * d[:, k:] + z1[:, k:]), axis=1)
        assert _bits(m.shift(x, z0, z1, dt)) == _bits(want)


def _plant(lag, x0, **kw):
    return Plant(AxisModel(2, lag), x0, process_noise=1e-3, yaw_accel=0.005, batch=3,
                 disturbances=(Disturbance(0.02, 0.05, (-40.0, -50.0)),), rngs=None, seed=4, **kw)


@pytest.mark.parametrize("lag", [0.0, 0.4])
@pytest.mark.parametrize("x0, skips", [
    ([-3.0, -3.0, 0.0, 0.0], True),                                     # zeros until noise moves them
    ([[1.0, 2.0, 0.5, -0.5], [1.0, -0.0, 2.0, 3.0], [2.0, 1.0, -1.0, 1.0]], True),  # a signed zero
    ([[1.0, 2.0, 0.5, -0.5], [1e200, 1.0, 1.0, 1.0], [2.0, 1.0, -1.0, 1.0]], False)])  # huge: stepped
def test_plant_skips_only_pieces_that_change_no_bit(lag, x0, skips, monkeypatch):
    """Zero-length pieces (an activation within 1e-12 s of a step boundary) are skipped only when
    stepping them would give the same bits: the same trajectory as stepping every piece."""
    fast, slow = _plant(lag, x0), _plant(lag, x0)
    monkeypatch.setattr(slow, "_inert", lambda *a: False)
    rng = np.random.default_rng(5)
    delay = np.array([0.01, 0.02, 0.03])   # activations within 1e-12 s of step boundaries
    skipped = 0
    real_inert = fast._inert

    def counting(*a):
        nonlocal skipped
        hit = real_inert(*a)
        skipped += hit
        return hit

    monkeypatch.setattr(fast, "_inert", counting)
    for i in range(200):
        t = i * 1e-3
        u = rng.normal(0, 2, (3, 2))
        if i == 150:
            u[1, 0] = np.inf                 # a non-finite command: stepped, never skipped
        for p in (fast, slow):
            p.command(u, t + delay)
            with np.errstate(all="ignore"):
                p.step(1e-3)
        assert _bits(fast.state) == _bits(slow.state), i
        assert _bits(fast.last_input) == _bits(slow.last_input), i
    assert (skipped > 0) == skips


@pytest.mark.parametrize("batch", [1, 2])
def test_plant_steps_a_zero_length_piece_that_would_flip_a_signed_zero(batch, monkeypatch):
    """-0 + 0 = +0: a zero-length last piece over a state of signed zeros is stepped, not skipped."""
    fast, slow = (Plant(AxisModel(2, 0.0), [-0.0] * 4, batch=batch) for _ in range(2))
    monkeypatch.setattr(slow, "_inert", lambda *a: False)
    for p in (fast, slow):
        p.command(np.full((batch, 2), -0.0) if batch > 1 else np.full(2, -0.0), 0.0)
        p.command(np.zeros((batch, 2)) if batch > 1 else np.zeros(2), 1e-3 - 1e-13)
        p.step(1e-3)
    assert np.all(np.signbit(slow.state) == np.signbit(fast.state))
    assert not np.any(np.signbit(slow.state))


def test_gains_without_lag_are_the_series_at_zero():
    """lam = 0 skips the series: e^0 = 1, g1 = dt * 1, g2 = dt^2 * 0.5, the same bits."""
    from daif_mav.core.models import _series_g1, _series_g2
    m = AxisModel(2, 0.0)
    for dt in (1e-3, 0.0123456789, -0.37, 0.0):
        want = (np.exp(-0.0 * dt), dt * _series_g1(0.0 * dt), dt * dt * _series_g2(0.0 * dt))
        assert _bits(m.gains(dt)) == _bits(want)
        arr = np.array([dt, 2 * dt])
        got = [np.broadcast_to(g, (2, 1)) for g in m.gains(arr)]
        col = arr[:, None]
        assert _bits(got) == _bits([np.exp(-0.0 * col), col * _series_g1(0.0 * col), col * col * _series_g2(0.0 * col)])


def test_free_energy_terms_with_the_remembered_log_dets_are_the_computed_ones():
    from daif_mav.core.free_energy import Precisions, gaussian_term
    prec = Precisions(np.array([1e3, 2e3, 3.3e3, 0.7]), np.array([5.0, 1e-2]), np.array([9.0]))
    rng = np.random.default_rng(6)
    for shape in ((4,), (7, 4)):
        eps = rng.normal(0, 1, shape)
        assert _bits(gaussian_term(eps, prec.state, prec.log_det("state", shape))) == \
            _bits(gaussian_term(eps, prec.state))
        assert prec.log_det("state", shape) is prec.log_det("state", shape)   # computed once
