"""What a flight produces, one record per control step plus events: the schema shared by the
companion (producer), the rerun dashboard, tlog replay and the offline paper recordings.

Vectors are NED (north, east, down) for the companion and (x, y) for the paper's planar runs;
states are ``[positions..., velocities...]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StepRecord:
    """One control step."""

    t_flight_s: float                  # flight time of the telemetry sample (its own timestamp)
    controller: str                    # daif | aifc | pi | smith | onboard | ...
    measured: np.ndarray               # measured (delayed) state [p, v]
    target: np.ndarray                 # target state at the instant the command takes effect
    setpoint: np.ndarray               # the command sent (velocity m/s or acceleration m/s^2)
    setpoint_kind: str                 # "velocity" | "acceleration" | "position"
    cross_track_m: float               # of the measured position (the paper's D(t))
    along_track_m: float               # ahead (+) / behind (-) the moving target point
    belief: np.ndarray | None = None   # the controller's state belief (None: no belief)
    predicted: np.ndarray | None = None  # state predicted at the delay horizon
    spe: float | None = None           # |y - C x|
    free_energy: float | None = None
    free_energy_state: float | None = None
    free_energy_sensory: float | None = None
    free_energy_control: float | None = None
    delay_estimate_s: float | None = None   # predictor horizon used (telemetry age + uplink)
    telemetry_age_s: float | None = None
    loop_latency_ms: float | None = None    # telemetry datagram received -> setpoint sent
    saturated: bool = False
    truth: np.ndarray | None = None    # ground-truth state from the emulator, when available
    configured_delay_s: float | None = None  # the emulator's configured one-way latency sum


@dataclass
class Event:
    """Something a user wants to see in the log: mode change, arming, failsafe, rejection..."""

    t_flight_s: float
    kind: str        # "mode" | "arm" | "failsafe" | "reject" | "delay" | "link" | "info"
    text: str
    level: str = "INFO"   # rerun TextLog level: "INFO" | "WARN" | "ERROR"
