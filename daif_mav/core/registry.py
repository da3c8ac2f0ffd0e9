"""Every controller by its one name (CLI, metrics, dashboard): ``make_controller(name, ...)``.

Its own module so that the controllers' modules import nothing of each other's but what they
subclass (daif+ subclasses D-AIF; nothing imports daif+ but this registry)."""

from __future__ import annotations

import numpy as np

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


#: the samples a warm-up flies: past daif+'s delay warm-up and its gates' first flips
WARM_UP_STEPS = 12


_WARMED: set = set()


def warm_up(name: str, model: AxisModel | AutopilotModel, config: ControllerConfig | None = None) -> None:
    """Fly a throwaway controller ``name`` on ``model`` for a few samples and read its free
    energy, so that every compiled kernel its flight calls is loaded now (from numba's disk
    cache, or compiled on the very first run), never on a sample in flight (issue 25). Once per
    process for each controller and kind of model: the kernels stay loaded."""
    key = (name, type(model), model.n_axes, getattr(getattr(model, "params", None), "autopilot", None))
    if key in _WARMED:
        return
    _WARMED.add(key)
    ctrl = make_controller(name, model, config)
    target = np.zeros(2 * model.n_axes)
    y = np.zeros(model.p)
    for i in range(WARM_UP_STEPS):
        t = 0.02 * i
        ctrl.step(t, y, t + 0.35, lambda _t: target)
        it = ctrl.internals
        if it.free_energy is not None:   # computed on reading: the record's kernels
            _ = it.free_energy.total, it.eps_obs
