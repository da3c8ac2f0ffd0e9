"""Every controller by its one name (CLI, metrics, dashboard): ``make_controller(name, ...)``.

Its own module so that the controllers' modules import nothing of each other's but what they
subclass (daif+ subclasses D-AIF; nothing imports daif+ but this registry)."""

from __future__ import annotations

from .classical import AIFController, PIController, PredictivePDController, SmithController
from .controllers import Controller, ControllerConfig, DAIFController
from .autopilot import AutopilotModel
from .autopilot_plus import AutopilotDAIFPlusController
from .daif_plus import DAIFPlusController
from .models import AxisModel

CONTROLLERS: dict[str, type[Controller]] = {
    "daif": DAIFController,
    "aifc": AIFController,
    "pi": PIController,
    "smith": SmithController,
    "ppd": PredictivePDController,
    "daif+": DAIFPlusController,
}


def make_controller(name: str, model: AxisModel | AutopilotModel, config: ControllerConfig | None = None,
                    batch: int = 1) -> Controller:
    """A controller by name: one of ``daif``, ``daif+``, ``aifc``, ``pi``, ``smith``, ``ppd``;
    ``batch`` flights stepped together (see :mod:`daif_mav.core.controllers`)."""
    if name == "daif+" and isinstance(model, AutopilotModel):   # the hidden cause is the model's d
        return AutopilotDAIFPlusController(model, config, batch=batch)
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}") from None
    return cls(model, config, batch=batch)
