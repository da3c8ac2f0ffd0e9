"""One implementation for one flight and for a batch: every controller's batch rows are the
same bits as each row run alone, and a batch of one matches the one-flight API."""

import numpy as np
import pytest

from daif_mav.core import CONTROLLERS, AxisModel, ControllerConfig, make_controller, paper_line
from daif_mav.core.daif_plus import DAIFPlusConfig, model_error_config

HORIZONS = np.array([0.1, 0.37, 0.25, 0.5])
# every controller, plus daif+ with the "explained" rule of the hidden cause's precision
NAMES = list(CONTROLLERS) + ["daif+explained"]


def _config(name, lag):
    gains = dict(k1=1.0, k2=1.6, max_command=3.0) if lag else dict(k1=20.0, k2=30.0, max_command=50.0)
    if name == "daif+explained":
        return model_error_config(**gains)
    return DAIFPlusConfig(**gains) if name == "daif+" else ControllerConfig(**gains)


def _make(name, model, config, batch=1):
    return make_controller(name.removesuffix("explained"), model, config, batch=batch)


@pytest.mark.parametrize("lag", [0.0, 0.35])
@pytest.mark.parametrize("name", NAMES)
def test_a_batch_row_is_the_row_alone(name, lag):
    model = AxisModel(2, lag)
    batch = _make(name, model, _config(name, lag), batch=4)
    alone = [_make(name, model, _config(name, lag)) for _ in range(4)]
    rng = np.random.default_rng(0)
    target = paper_line().state
    for i in range(400):
        t = np.full(4, 0.01 * i)
        y = rng.normal(0, 0.5, (4, 4))
        u = batch.step(t, y, t + HORIZONS, target)
        for r, c in enumerate(alone):
            ur = c.step(t[r:r + 1], y[r:r + 1], t[r:r + 1] + HORIZONS[r:r + 1], target)
            assert np.array_equal(u[r], ur[0]), (name, i, r, u[r] - ur[0])
    assert u.shape == (4, 2)


@pytest.mark.parametrize("name", NAMES)
def test_one_flight_api_matches_a_batch_of_one(name):
    model = AxisModel(3, 0.4)
    one = _make(name, model, _config(name, 0.4))
    bat = _make(name, model, _config(name, 0.4), batch=1)
    rng = np.random.default_rng(2)
    path = paper_line().state
    target = lambda t: np.concatenate([path(t)[:2], [0.0], path(t)[2:], [0.0]], axis=-1) \
        if np.ndim(t) == 0 else np.stack([target(float(x)) for x in t])
    t = 0.0
    for i in range(300):
        t += 0.02 + rng.uniform(-0.005, 0.005)
        h = 0.3 + rng.uniform(-0.05, 0.05)
        y = rng.normal(0, 0.3, 6)
        u1 = one.step(t, y, t + h, target)
        ub = bat.step(np.array([t]), y[None], np.array([t + h]), target)
        assert u1.shape == (3,) and ub.shape == (1, 3)
        np.testing.assert_allclose(u1, ub[0], rtol=1e-9, atol=1e-12)
    it = one.internals
    assert it.command.shape == (3,) and it.predicted.shape == (6,)


def test_batch_shape_errors_name_the_problem():
    ctrl = make_controller("daif", AxisModel(2, 0.0), batch=3)
    with pytest.raises(ValueError, match=r"measurement must have \(3, 4\) entries"):
        ctrl.step(np.zeros(3), np.zeros((2, 4)), np.full(3, 0.1), paper_line().state)
    with pytest.raises(ValueError, match="batch must be a positive integer"):
        make_controller("daif", AxisModel(2, 0.0), batch=0)
