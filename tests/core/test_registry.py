"""The controller registry (daif_mav.core.registry): one name, one class, the config passed on,
and an unknown name answered with the choices."""

from __future__ import annotations

import re

import pytest

from daif_mav.core import CONTROLLERS, AxisModel, ControllerConfig, make_controller


def test_unknown_controller_lists_every_choice():
    choices = ", ".join(CONTROLLERS)
    assert "daif, " in choices   # the names, one by one
    with pytest.raises(ValueError, match=f"^{re.escape(f'unknown controller {chr(39)}lqr{chr(39)}; choose one of {choices}')}$"):
        make_controller("lqr", AxisModel(2))


@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_each_name_makes_its_class_with_the_given_config(name):
    ctrl = make_controller(name, AxisModel(2, 0.3), ControllerConfig(k1=3.0, k2=4.0))
    assert type(ctrl) is CONTROLLERS[name]
    assert (ctrl.config.k1, ctrl.config.k2) == (3.0, 4.0)


def test_daif_plus_on_the_autopilot_model_is_its_class_with_the_given_config():
    """On the autopilot as the model, ``daif+`` is the autopilot's own class, and the config
    given (and the batch) reach it too."""
    from daif_mav.core.autopilot import AutopilotModel, autopilot_params
    from daif_mav.core.autopilot_plus import AutopilotDAIFPlusController

    ctrl = make_controller("daif+", AutopilotModel(autopilot_params("ardupilot"), 2), ControllerConfig(k1=0.0, k2=2.5),
                           batch=3)
    assert type(ctrl) is AutopilotDAIFPlusController
    assert (ctrl.config.k1, ctrl.config.k2) == (0.0, 2.5) and ctrl.B == 3
