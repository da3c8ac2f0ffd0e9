"""Simulated time and the per-direction link model (latency, jitter, loss) on the event loop."""

from __future__ import annotations

import asyncio
import collections
import heapq
import itertools
import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np


#: Timers are set this much (wall s) before an item is due: epoll wakes up to 1 ms late (it
#: rounds timeouts up to whole ms), so this centres the delivery error on zero (+-0.5 ms).
TIMER_LEAD_S = 0.0005


class SimClock:
    """Simulated seconds since boot, running ``speedup`` times as fast as the monotonic clock
    (the clock of ``asyncio`` loop.time() and of ``Received.rx_ns``)."""

    def __init__(self, speedup: float = 1.0, start_mono_s: float | None = None):
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)
        self.start_mono_s = time.monotonic() if start_mono_s is None else start_mono_s

    def now(self) -> float:
        return (time.monotonic() - self.start_mono_s) * self.speedup

    def from_mono_ns(self, mono_ns: int) -> float:
        """Simulated time of a ``time.monotonic_ns()`` reading."""
        return (mono_ns * 1e-9 - self.start_mono_s) * self.speedup

    def to_mono_s(self, sim_t: float) -> float:
        """Monotonic (loop) time at which simulated time ``sim_t`` is reached."""
        return self.start_mono_s + sim_t / self.speedup


@dataclass
class LinkParams:
    """One-way latency (simulated s) per direction, uniform jitter +-``jitter_s`` around it
    (delay clipped at 0), independent loss probability per message and direction."""

    latency_up_s: float = 0.0
    latency_down_s: float = 0.0
    jitter_s: float = 0.0
    loss_up: float = 0.0
    loss_down: float = 0.0

    def validate(self) -> None:
        for name in ("latency_up_s", "latency_down_s", "jitter_s"):
            v = getattr(self, name)
            if not (v >= 0 and v < 3600):
                raise ValueError(f"{name} must be between 0 and 3600 s, got {v}")
        for name in ("loss_up", "loss_down"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be between 0 and 1, got {v}")


class LinkDirection:
    """Delays, jitters and drops items between a sender and ``deliver(item, t_deliver)``.

    ``offer(item, t_send)`` (simulated time of sending) draws the loss and the delay and
    schedules delivery at ``t_send + delay`` on the event loop (one timer for the earliest item
    of a heap; ties keep sending order, so order is kept unless jitter reorders). Delivery times
    are the nominal ones even if the loop wakes up a little late or early (|error| ~ 0.5 ms).
    """

    def __init__(self, name: str, latency_s: float, jitter_s: float, loss: float,
                 rng: np.random.Generator, clock: SimClock,
                 deliver: Callable[[object, float], None], counters: collections.Counter):
        self.name = name
        self.latency_s, self.jitter_s, self.loss = latency_s, jitter_s, loss
        self.rng, self.clock, self.deliver, self.counters = rng, clock, deliver, counters
        self._heap: list = []
        self._seq = itertools.count()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_t: float | None = None
        self._loop = asyncio.get_running_loop()
        self._closed = False

    def offer(self, item, t_send: float) -> None:
        c = self.counters
        c[f"link.{self.name}.offered"] += 1
        if self.loss > 0 and self.rng.random() < self.loss:
            c[f"link.{self.name}.dropped"] += 1
            return
        delay = self.latency_s
        if self.jitter_s > 0:
            delay = max(0.0, delay + self.rng.uniform(-self.jitter_s, self.jitter_s))
        t_deliver = t_send + delay
        if delay == 0.0 and not self._heap:
            self._deliver(item, t_deliver)
            return
        heapq.heappush(self._heap, (t_deliver, next(self._seq), item))
        if self._timer_t is None or t_deliver < self._timer_t:
            self._arm(t_deliver)

    def _arm(self, t: float) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer_t = t
        self._timer = self._loop.call_at(self.clock.to_mono_s(t) - TIMER_LEAD_S, self._fire)

    def _fire(self) -> None:
        self._timer = None
        due = max(self._timer_t or 0.0, self.clock.now() + TIMER_LEAD_S * self.clock.speedup)
        self._timer_t = None
        heap = self._heap
        while heap and heap[0][0] <= due and not self._closed:
            t, _, item = heapq.heappop(heap)
            self._deliver(item, t)
        if heap and not self._closed:
            self._arm(heap[0][0])

    def _deliver(self, item, t: float) -> None:
        self.counters[f"link.{self.name}.delivered"] += 1
        try:
            self.deliver(item, t)
        except Exception:  # keep the link alive, but say what broke
            self.counters[f"link.{self.name}.deliver_errors"] += 1
            logging.getLogger(__name__).exception("delivery on the %s link failed", self.name)

    @property
    def in_flight(self) -> int:
        return len(self._heap)

    def close(self) -> None:
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
        self._heap.clear()
