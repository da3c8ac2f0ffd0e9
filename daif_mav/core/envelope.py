"""The controller's envelope: the link a delay-feedback law can fly through, and a watch that says
when the measured link leaves it and when it is back (with hysteresis). Pure: no I/O, no clock.

Two limits come from the law and its model, the others from what the prediction needs:

* the **delay margin** (:func:`delay_margin_s`): eq. 10 removes the delay the companion knows; an
  error in that delay (the link's jitter, a delay that moves faster than it is measured) is an
  uncompensated delay in the loop of eq. 13's PI law, which stays stable while it is below the
  phase margin over the crossover frequency. The envelope allows a share of it;
* the **trusted horizon**: eq. 10's prediction is only as good as the model over the horizon; a
  disturbance the model does not know moves the real vehicle away from it by ~ a h^2 / 2, so the
  horizon is capped (1.5 s by default: ~1.1 m for 1 m/s^2 unexplained);
* telemetry **gaps** (an outage) and **loss** beyond which the belief runs on prediction alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def delay_margin_s(k2: float, k1: float = 0.0, lag_s: float = 0.0, input_kind: str = "velocity") -> float:
    """The largest uncompensated delay (s) eq. 13's law tolerates: phase margin / crossover
    frequency of its loop. Velocity input (command = -k2 e - k1 int e, the velocity following it
    with a first-order lag): L(s) = (k2 + k1 / s) / (s (1 + lag_s s)); acceleration input (the
    law differentiated, a PD: -k1 e - k2 e'): L(s) = (k1 + k2 s) / s^2."""
    if not (k2 > 0 and k1 >= 0 and lag_s >= 0) or input_kind not in ("velocity", "acceleration"):
        raise ValueError(f"delay_margin_s needs k2 > 0, k1 >= 0, lag_s >= 0 and a velocity or acceleration "
                         f"input, got {k2}, {k1}, {lag_s}, {input_kind!r}")

    def loop(w: float) -> complex:
        s = 1j * w
        if input_kind == "acceleration":
            return (k1 + k2 * s) / (s * s)
        return (k2 + k1 / s) / (s * (1.0 + lag_s * s))

    lo, hi = 1e-6, 1e6            # |L| falls monotonically in w: bisect on log w for |L| = 1
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if abs(loop(mid)) > 1.0 else (lo, mid)
    wc = math.sqrt(lo * hi)
    phase_margin = math.pi + float(np.angle(loop(wc)))
    return max(0.0, phase_margin) / wc


@dataclass(frozen=True)
class LinkFigures:
    """What the companion measures of its link at a control step (s, s, s, fraction)."""

    horizon_s: float     # the prediction's horizon: the command's delay to the autopilot and its dead time
    jitter_s: float      # the spread of the measured delay (its uncertainty)
    gap_s: float         # time since the last telemetry sample
    loss: float          # share of telemetry lost recently


@dataclass(frozen=True)
class Envelope:
    """Limits on :class:`LinkFigures` inside which the active controller flies."""

    max_horizon_s: float = 1.5
    max_jitter_s: float = 0.2
    max_gap_s: float = 0.5
    max_loss: float = 0.5

    @classmethod
    def for_law(cls, k2: float, k1: float = 0.0, lag_s: float = 0.0, input_kind: str = "velocity",
                share: float = 0.5, **limits) -> "Envelope":
        """The envelope of eq. 13's law: jitter up to ``share`` of its delay margin."""
        return cls(max_jitter_s=share * delay_margin_s(k2, k1, lag_s, input_kind), **limits)

    def breach(self, f: LinkFigures, scale: float = 1.0) -> str | None:
        """The first figure past ``scale`` x its limit, said in words (None: all inside)."""
        for value, limit, what in ((f.horizon_s, self.max_horizon_s, "horizon"), (f.jitter_s, self.max_jitter_s, "jitter"),
                                   (f.gap_s, self.max_gap_s, "telemetry gap"), (f.loss, self.max_loss, "loss")):
            if not value <= scale * limit:     # NaN counts as past it
                unit = "" if what == "loss" else " s"
                return f"{what} {value:.3f}{unit} > {scale * limit:.3f}{unit}"
        return None


INSIDE, BEYOND = "inside", "beyond"


class EnvelopeWatch:
    """Inside -> beyond on the first sample past a limit; beyond -> inside once every figure has
    stayed within ``resume_share`` of its limit for ``resume_s`` (hysteresis, so a link at the
    edge does not toggle). ``update`` returns (new state, reason) on a change, else None; the
    time spent in each state and the switches are kept for the metrics."""

    def __init__(self, envelope: Envelope, resume_s: float = 3.0, resume_share: float = 0.8):
        if not (resume_s >= 0 and 0 < resume_share <= 1):
            raise ValueError(f"resume_s must be >= 0 and resume_share in (0, 1], got {resume_s}, {resume_share}")
        self.envelope, self.resume_s, self.resume_share = envelope, resume_s, resume_share
        self.state = INSIDE
        self.seconds = {INSIDE: 0.0, BEYOND: 0.0}
        self.switches: list[dict] = []
        self._t_prev: float | None = None
        self._clear_since: float | None = None

    def update(self, t_s: float, figures: LinkFigures) -> tuple[str, str] | None:
        if self._t_prev is not None:
            self.seconds[self.state] += max(0.0, t_s - self._t_prev)
        self._t_prev = t_s
        if self.state == INSIDE:
            reason = self.envelope.breach(figures)
            if reason is not None:
                return self._switch(t_s, BEYOND, reason)
            return None
        if self.envelope.breach(figures, self.resume_share) is not None:
            self._clear_since = None
            return None
        if self._clear_since is None:
            self._clear_since = t_s
        if t_s - self._clear_since >= self.resume_s:
            return self._switch(t_s, INSIDE, f"back within {self.resume_share:g} of every limit for {self.resume_s:g} s")
        return None

    def _switch(self, t_s: float, state: str, reason: str) -> tuple[str, str]:
        self.state, self._clear_since = state, None
        self.switches.append({"t_s": t_s, "to": state, "reason": reason})
        return state, reason
