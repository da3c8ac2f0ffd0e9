"""The aircraft model the companion flies per autopilot and setpoint type (:class:`Profile`),
and the controller configuration it implies: pure, shared by the companion and the offline
closed loop (:mod:`daif_mav.sim.closed_loop`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

from .autopilot import AUTOPILOT_DISTURBANCE_RW, AutopilotParams
from .controllers import ControllerConfig
from .daif_plus import DAIFPlusConfig, model_error_config
from .models import AxisModel


@dataclass(frozen=True)
class Profile:
    """How the companion models the aircraft behind a setpoint type.

    * velocity setpoints: the autopilot's velocity loop is a ``dead_time_s`` delay plus a
      first-order lag ``lag_s`` (the model's input is the velocity setpoint);
    * acceleration setpoints: a double integrator behind ``dead_time_s``.

    The dead time is added to the predictor's horizon (it is a delay like the link's); the lag
    is in the model, so it is predicted, not waited for. Gains: ``k2`` proportional, ``k1``
    integral (velocity: PI on position error, eq. 13 read at velocity level; acceleration: the
    same law differentiated, a PD on the predicted position and velocity errors).
    """

    setpoint: str
    lag_s: float
    dead_time_s: float
    k1: float
    k2: float
    kappa_u: float
    #: daif+: base random-walk density of the hidden cause, (m/s^2)^2/s. Small: at rest the
    #: disturbance estimate is slow beside the loop (a real autopilot's model error must not
    #: look like one); it speeds up only while the innovations say something the model cannot
    #: explain (:func:`daif_mav.core.daif_plus.model_error_config`).
    disturbance_rw: float = 1e-4
    #: the autopilot itself (its shaper and loops, read from its parameters): the model of the
    #: model-based controllers (:data:`AUTOPILOT_MODEL_CONTROLLERS`) for velocity setpoints,
    #: with the gains below; None: dead time + lag for every controller
    autopilot: AutopilotParams | None = None
    autopilot_k1: float = 0.0     # the autopilot's own integral takes out steady errors
    autopilot_k2: float = 2.0     # chosen on real ArduCopter SITL gust flights (docs: tools/gust_flights.py)
    autopilot_disturbance_rw: float = AUTOPILOT_DISTURBANCE_RW

    def model(self) -> AxisModel:
        return AxisModel(3, self.lag_s if self.setpoint == "velocity" else 0.0)

    def flies_autopilot(self, controller: str) -> bool:
        """Whether ``controller`` flies this profile's autopilot model."""
        return (self.autopilot is not None and self.setpoint == "velocity"
                and controller in AUTOPILOT_MODEL_CONTROLLERS)


#: the controllers whose prediction is a model's (the others extrapolate the measurement)
AUTOPILOT_MODEL_CONTROLLERS = ("daif", "daif+", "smith")


def flies_autopilot_model(model: str, autopilot: str, setpoint: str, mission: bool = False) -> bool:
    """``--model``: ``autopilot``, ``lag``, or ``auto`` = the model measured better on the real
    autopilot (velocity setpoints), dead time + lag elsewhere (docs/missions.md):

    * ArduPilot, a line: the autopilot's model (the gust flights: daif+ lowest with it);
    * ArduPilot, a mission: the lag (its 3 m/s legs 0.013-0.058 m RMS on real SITL, 0.09-0.15 m
      with the autopilot's model, which sits to one side on the straight legs);
    * PX4, a mission: the autopilot's model (its speed changes need the velocity integral's slow
      creep against the drag: legs 0.02-0.07 m against 0.12-0.33 m with the lag);
    * PX4, a line: the lag."""
    if model == "auto":
        model = "autopilot" if (autopilot == "ardupilot") != mission else "lag"
    return model == "autopilot" and setpoint == "velocity"


# Defaults per (autopilot, setpoint). ArduPilot: measured in SITL (AUTOPILOTS.md): 0.28 s dead
# time, 0.4 s lag. PX4: the emulator's PX4 flavour (0.05 s, 0.25 s). Gains chosen on the
# offline simulator (README "Flying it"): stable with margin up to 1 s of total delay.
PROFILES = {
    ("px4", "velocity"): Profile("velocity", 0.25, 0.05, k1=0.4, k2=1.5, kappa_u=1.5),
    ("ardupilot", "velocity"): Profile("velocity", 0.40, 0.28, k1=1.0, k2=1.6, kappa_u=1.2),
    ("px4", "acceleration"): Profile("acceleration", 0.0, 0.05, k1=4.0, k2=3.2, kappa_u=3.2),
    ("ardupilot", "acceleration"): Profile("acceleration", 0.0, 0.28, k1=2.5, k2=2.5, kappa_u=2.5),
}

def profile_config(controller: str, profile: Profile, limit: float,
                   config: ControllerConfig | None = None) -> ControllerConfig:
    """The controller configuration the companion flies with a profile: its gains (daif+: the
    hidden cause for a model that is not the aircraft, :func:`model_error_config`; on the
    autopilot's own model, its disturbance state) and ``limit`` as the command clamp."""
    if config is None and profile.flies_autopilot(controller):
        cls = DAIFPlusConfig if controller == "daif+" else ControllerConfig
        extra = {"disturbance_rw": profile.autopilot_disturbance_rw} if controller == "daif+" else {}
        config = cls(k1=profile.autopilot_k1, k2=profile.autopilot_k2, kappa_u=profile.kappa_u, **extra)
    if config is None and controller == "daif+":
        config = model_error_config(k1=profile.k1, k2=profile.k2, kappa_u=profile.kappa_u,
                                    disturbance_rw=profile.disturbance_rw)
    config = config or ControllerConfig(k1=profile.k1, k2=profile.k2, kappa_u=profile.kappa_u)
    return replace(config, max_command=limit)
