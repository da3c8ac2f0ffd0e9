"""The pure math of daif-mav: models, the delay predictor, free energy and the controllers.

numpy, scipy and numba kernels (cached on disk): no I/O, no asyncio, no MAVLink. Step a controller in a loop::

    from daif_mav.core import double_integrator, make_controller, paper_line
    model = double_integrator(2)
    ctrl = make_controller("daif", model)
    u = ctrl.step(t_s, y, t_act, paper_line().state)
"""

from .classical import AIFController, PIController, SmithController
from .controllers import Controller, ControllerConfig, DAIFController, Internals, PILaw
from .registry import CONTROLLERS, make_controller
from .free_energy import (BeliefFlow, FreeEnergyTerms, Precisions, aifc_free_energy,
                          aifc_gradient, control_flow_step, daif_free_energy, daif_gradients,
                          gaussian_term)
from .models import AxisModel, LTIModel, double_integrator, first_order_velocity
from .paths import WaypointPath, line_path, paper_line
from .predictor import DelayPredictor, gamma_phi_sum

__all__ = [
    "AIFController", "AxisModel", "BeliefFlow", "CONTROLLERS", "Controller", "ControllerConfig",
    "DAIFController", "DelayPredictor", "FreeEnergyTerms", "Internals", "LTIModel",
    "PIController", "PILaw", "Precisions", "SmithController", "WaypointPath",
    "aifc_free_energy", "aifc_gradient", "control_flow_step", "daif_free_energy",
    "daif_gradients", "double_integrator", "first_order_velocity", "gamma_phi_sum",
    "gaussian_term", "line_path", "make_controller", "paper_line",
]
