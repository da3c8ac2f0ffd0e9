"""The link fallback: when the measured link is beyond what the active controller can fly, the
aircraft goes to the autopilot's own loops, and back to the controller once the link is inside.

:class:`LinkFallback` owns the link's figures at each control step (the prediction's horizon,
the spread of the telemetry's age, the gap since the previous sample, recent telemetry loss), the
:class:`~daif_mav.core.envelope.EnvelopeWatch` over them, and what is flown meanwhile:

* ``onboard`` (default): the target's position and velocity where it will be when the setpoint
  arrives (the path is known ahead), which the autopilot's local loop tracks whatever the delay;
* ``hold``: zero velocity, stop where it is;
* ``off``: the watch only reports.

It never overrides the operator: it sends only what the control step would have sent, through
the same sender, which stops for good at a takeover. The switches are events (terminal and
dashboard) and, with the time spent on each side, in the metrics (``link_envelope``).
"""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np

from daif_mav.core.envelope import BEYOND, INSIDE, Envelope, EnvelopeWatch, LinkFigures

from .config import FALLBACKS
from .flight import MASK_POS_VEL

#: memory of the age spread and of the loss share, s of autopilot time
FIGURES_TIME_S = 0.5


class LinkFallback:
    """The fallback of one vehicle's control step (``vehicle``: its parts)."""

    def __init__(self, vehicle, envelope: Envelope, mode: str = "onboard"):
        if mode not in FALLBACKS:
            raise ValueError(f"fallback must be one of {', '.join(FALLBACKS)}, got {mode!r}")
        self.v, self.envelope, self.mode = vehicle, envelope, mode
        self.watch = EnvelopeWatch(envelope)
        self._t_prev: float | None = None
        self._age_mean: float | None = None
        self._age_dev = 0.0
        self._loss = 0.0
        self._counts: tuple[int, int] | None = None

    @property
    def engaged(self) -> bool:
        """The fallback flies this step (beyond the envelope, and a fallback chosen)."""
        return self.mode != "off" and self.watch.state == BEYOND

    def figures(self, t_s: float, age_s: float | None, horizon_s: float) -> LinkFigures:
        """This step's link figures; running estimates move with the autopilot's time."""
        gap = 0.0 if self._t_prev is None else max(0.0, t_s - self._t_prev)
        self._t_prev = t_s
        w = 1.0 - math.exp(-min(gap, FIGURES_TIME_S) / FIGURES_TIME_S)
        if age_s is not None:
            if self._age_mean is None:
                self._age_mean = age_s
            self._age_dev += w * (abs(age_s - self._age_mean) - self._age_dev)
            self._age_mean += w * (age_s - self._age_mean)
        m = self.v.metrics
        counts = (m.frames_lost, m.received)
        if self._counts is not None:
            lost, got = counts[0] - self._counts[0], counts[1] - self._counts[1]
            if lost + got > 0:
                self._loss += w * (lost / (lost + got) - self._loss)
        self._counts = counts
        return LinkFigures(horizon_s, 2.0 * self._age_dev, gap, self._loss)

    def update(self, t_s: float, age_s: float | None, horizon_s: float) -> bool:
        """The watch on this step's figures (a switch is said and recorded); True while the
        fallback flies."""
        event = self.watch.update(t_s, self.figures(t_s, age_s, horizon_s))
        if event is not None and self.mode != "off":
            state, reason = event
            v = self.v
            if state == BEYOND:
                what = ("the autopilot tracks the target (onboard)" if self.mode == "onboard"
                        else "holding (zero velocity)")
                v.say(f"link beyond the envelope ({reason}): {what}", "fallback", "WARN")
            else:
                v.flight.reset()   # the commands in flight were the fallback's: start again
                v.say(f"link back inside the envelope ({reason}): {v.flight.name} again", "fallback")
        elif event is not None:
            self.v.say(f"link {'beyond' if event[0] == BEYOND else 'back inside'} the envelope "
                       f"({event[1]}; --fallback off)", "fallback", "WARN" if event[0] == BEYOND else "INFO")
        return self.engaged

    def command(self, t_act: float) -> None:
        """The fallback's setpoint for a command acting at ``t_act``."""
        v = self.v
        if self.mode == "onboard":
            v.offboard.send(MASK_POS_VEL, np.asarray(v.flight.target(t_act), dtype=float))
        else:
            v.offboard.stop()

    def document(self) -> dict:
        """For the metrics: the envelope, the fallback, time on each side and every switch."""
        w = self.watch
        return {"fallback": self.mode, "envelope": asdict(self.envelope),
                "seconds_inside": round(w.seconds[INSIDE], 3), "seconds_beyond": round(w.seconds[BEYOND], 3),
                "switches": list(w.switches)}
