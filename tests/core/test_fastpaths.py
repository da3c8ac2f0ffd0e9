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


def _pieces(acts, t0, t1):
    """(start, duration, command) of one row's commands [(t_act, u), ...] over [t0, t1]: the
    delay line's pieces (an overtaken command never acts; slivers under 1e-12 s are zero)."""
    out, cur = [], t0
    live = [a for i, a in enumerate(acts) if all(a[0] < b[0] for b in acts[i + 1:])]
    for j, (ta, u) in enumerate(live):
        tb = live[j + 1][0] if j + 1 < len(live) else np.inf
        if tb <= t0 or ta > t1:
            continue
        end = min(tb, t1)
        d = end - cur
        out.append((cur, d if d > 1e-12 else 0.0, u))
        cur = max(cur, end)
    return out


@pytest.mark.parametrize("lag", [0.0, 0.4])
@pytest.mark.parametrize("x0", [
    [-3.0, -3.0, 0.0, 0.0],                                                   # zeros until noise moves them
    [[1.0, 2.0, 0.5, -0.5], [1.0, -0.0, 2.0, 3.0], [2.0, 1.0, -1.0, 1.0]],    # a signed zero
    [[1.0, 2.0, 0.5, -0.5], [1e200, 1.0, 1.0, 1.0], [2.0, 1.0, -1.0, 1.0]]])  # huge
def test_plant_step_is_the_piecewise_closed_form_term_by_term(lag, x0):
    """The compiled plant's step: per row, each piece between activations (zero-length ones
    from activations within 1e-12 s of a step boundary included) propagated by the model's
    closed form under its command + (windows + yaw coupling + noise) / b at the piece's start."""
    plant, model = _plant(lag, x0), AxisModel(2, lag)
    rng, noise_rng = np.random.default_rng(5), [np.random.default_rng([4, r]) for r in range(3)]
    noise = np.stack([g.standard_normal((1024, 2)) for g in noise_rng], axis=1)
    delay = np.array([0.01, 0.02, 0.03])   # activations within 1e-12 s of step boundaries
    x = np.array(plant.states)
    acts = [[(0.0, np.zeros(2))] for _ in range(3)]
    dt = 1e-3
    for i in range(200):
        t = plant.t
        u = rng.normal(0, 2, (3, 2))
        if i == 150:
            u[1, 0] = np.inf                 # a non-finite command rides along
        for r in range(3):
            acts[r].append((i * 1e-3 + delay[r], u[r]))
        plant.command(u, i * 1e-3 + delay)
        with np.errstate(all="ignore"):
            plant.step(dt)
            last = []
            for r in range(3):
                for start, d, ur in _pieces(acts[r], t, t + dt):
                    rate = 0.005 * start
                    acc = np.array([rate * -1.0 * x[r, 3], rate * 1.0 * x[r, 2]])
                    if 0.02 <= start < 0.05:
                        acc = np.array([-40.0, -50.0]) + acc
                    acc = acc + noise[i, r] * np.sqrt(1e-3 / dt)
                    w = ur + (acc if model.b == 1.0 else acc / model.b)
                    x[r] = model.propagate(x[r:r + 1], w[None], np.array([d]))[0]
                last.append(ur)
        assert _bits(plant.states) == _bits(x), i
        assert _bits(plant.last_input) == _bits(last), i


@pytest.mark.parametrize("batch", [1, 2])
def test_plant_steps_a_zero_length_piece_that_flips_a_signed_zero(batch):
    """-0 + 0 = +0: a zero-length last piece over a state of signed zeros is stepped like any other."""
    p = Plant(AxisModel(2, 0.0), [-0.0] * 4, batch=batch)
    p.command(np.full((batch, 2), -0.0) if batch > 1 else np.full(2, -0.0), 0.0)
    p.command(np.zeros((batch, 2)) if batch > 1 else np.zeros(2), 1e-3 - 1e-13)
    p.step(1e-3)
    assert not np.any(np.signbit(p.state))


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
