"""The controllers as behaviour (issue 12, mutation round 3): a long flight keeps a bounded
command history; the saturation flags of a batch are a boolean row mask; measurements given as
integers fly and are recorded as the floats they are."""

from __future__ import annotations

import numpy as np
import pytest

from daif_mav.core import AxisModel, ControllerConfig, PILaw, first_order_velocity, make_controller
from daif_mav.core.daif_plus import DAIFPlusConfig


def _const_target(state):
    state = np.asarray(state, dtype=float)
    return lambda t: state if np.ndim(t) == 0 else np.broadcast_to(state, (len(t), len(state))).copy()


@pytest.mark.parametrize("name", ["daif", "smith", "daif+"])
def test_a_long_flight_keeps_a_bounded_command_history(name):
    """20 s at 100 Hz with a 0.1 s delay: the predictor keeps what the next steps can ask for
    (the horizon plus keep_s), not one entry per command ever sent."""
    model = first_order_velocity(2, 0.4)
    ctrl = make_controller(name, model, ControllerConfig(k1=1.0, k2=3.0))
    target = _const_target([1.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(3)
    x, sent = np.zeros(4), [np.zeros(2)] * 10          # the plant: the model, commands 10 steps late
    for i in range(2000):
        t = 0.01 * i
        sent.append(ctrl.step(t, x + rng.normal(scale=0.01, size=4), t + 0.1, target))
        x = model.propagate(x, sent[-11], 0.01)
    assert np.abs(x - [1.0, 0.0, 0.0, 0.0]).max() < 0.1  # it flew to the target
    assert len(ctrl.predictor) < 64
    # ... and still answers for the window the next step needs
    ctrl.predictor.shadow(19.99 - ctrl.predictor.keep_s)


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_a_batchs_saturation_flags_are_a_row_mask(name):
    """``internals.saturated`` selects the clamped rows of a batch (none before any clamp)."""
    model = AxisModel(2, 0.4)
    cfg = (DAIFPlusConfig if name == "daif+" else ControllerConfig)(max_command=0.5)
    ctrl = make_controller(name, model, cfg, batch=3)
    target = _const_target(np.zeros(4))
    y = np.zeros((3, 4))
    ctrl.step(np.zeros(3), y, np.full(3, 0.1), target)          # at the target: nothing clamped
    sat = ctrl.internals.saturated
    assert sat.dtype == bool and sat.shape == (3,)
    assert ctrl.internals.command[sat].shape == (0, 2) and ctrl.internals.command[~sat].shape == (3, 2)
    y[1, :2] = 50.0                                             # row 1 far off: clamped
    ctrl.step(np.full(3, 0.01), y, np.full(3, 0.11), target)
    sat = ctrl.internals.saturated
    assert sat.dtype == bool and sat.tolist() == [False, True, False]
    np.testing.assert_allclose(np.linalg.norm(ctrl.internals.command[sat], axis=1), [0.5])


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_integer_measurements_fly_as_the_floats_they_are(name):
    model = AxisModel(2, 0.4)
    as_int, as_float = make_controller(name, model), make_controller(name, model)
    target = _const_target([1.0, -2.0, 0.5, 0.0])
    for i, y in enumerate(([0, 0, 0, 0], [1, -1, 2, 0], [3, 2, -1, 1])):
        t = 0.01 * i
        u_int = as_int.step(t, y, t + 0.1, target)
        u_float = as_float.step(t, np.array(y, dtype=float), t + 0.1, target)
        assert np.array_equal(u_int, u_float)
        assert as_int.internals.y.dtype == np.float64 and as_int.internals.y.tolist() == [float(v) for v in y]


@pytest.mark.parametrize("field, value", [("disturbance_bias_z", -1.0), ("disturbance_calm_time_s", float("nan")),
                                          ("delay_max_s", float("inf")), ("disturbance_flip_window_s", -4.0)])
def test_a_subclass_configs_numbers_are_checked_after_its_flags_too(field, value):
    """Every numeric field is finite and >= 0, also those that follow a flag or a None default."""
    with pytest.raises(ValueError, match=rf"^{field} must be a finite number >= 0, got {value!r}$"):
        DAIFPlusConfig(**{field: value})


def test_the_pi_laws_no_saturation_mask_is_shared_read_only():
    """Before any command nothing is saturated; the all-False mask a step hands out cannot be
    written into (it is the one every unsaturated step returns); the counts are integers."""
    law = PILaw(1, "acceleration", k1=1.0, k2=0.0, max_command=2.0, batch=2)
    assert law.saturated.dtype == bool and law.saturated.tolist() == [False, False]
    law(np.zeros((2, 2)), np.zeros((2, 2)), 0.1)
    mask = law.saturated
    with pytest.raises(ValueError, match="read-only"):
        mask[:] = True
    law(np.array([[-1.0, 0.0], [-5.0, 0.0]]), np.zeros((2, 2)), 0.1)
    law(np.zeros((2, 2)), np.zeros((2, 2)), 0.1)
    assert law.saturated.tolist() == [False, False]
    assert np.issubdtype(law.saturations.dtype, np.integer) and law.saturations.tolist() == [0, 1]


@pytest.mark.parametrize("name", ["daif", "aifc", "pi", "smith", "ppd", "daif+"])
def test_internals_before_the_first_step_are_empty_not_missing(name):
    """A dashboard may read a controller's internals before it has stepped (daif+'s used to raise
    AttributeError: its subclass' __slots__ hid the base fields from Internals.__init__)."""
    it = make_controller(name, AxisModel(2, 0.4)).internals
    assert it.belief is None and it.command is None and it.free_energy is None and it.eps_obs is None
    d = it.as_dict()
    assert {"t_s", "belief", "command", "free_energy"} <= set(d) and all(v is None for v in d.values())
