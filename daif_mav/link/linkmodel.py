"""Simulated time and the per-direction link model (latency, jitter, loss) on the event loop."""

from __future__ import annotations

import asyncio
import collections
import heapq
import itertools
import logging
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import timebase
from .trace import DelayTrace


#: Timers are set this much (wall s) before an item is due: epoll wakes up to 1 ms late (it
#: rounds timeouts up to whole ms), so this centres the delivery error on zero (+-0.5 ms).
TIMER_LEAD_S = 0.0005
#: (a lockstep loop has no such error: its timers fire at their instant, with no lead)


class SimClock:
    """Simulated seconds since boot, running ``speedup`` times as fast as the monotonic clock
    (the clock of ``asyncio`` loop.time() and of ``Received.rx_ns``: :mod:`timebase`'s, the host's
    or a lockstep loop's). ``lead_s``: how early (loop s) timers are set, :data:`TIMER_LEAD_S`
    on the host's clock, 0 on a lockstep loop's; ``slack_s``: how early an item counts as due."""

    def __init__(self, speedup: float = 1.0, start_mono_s: float | None = None):
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        self.speedup = float(speedup)
        self.start_mono_s = timebase.monotonic() if start_mono_s is None else start_mono_s
        virtual = timebase.is_virtual()
        self.lead_s = 0.0 if virtual else TIMER_LEAD_S
        #: what counts as due (loop s ahead of now): the timer lead, or on a lockstep loop 1 us,
        #: the float error between a timer's instant and the simulated time computed from it
        self.slack_s = 1e-6 if virtual else TIMER_LEAD_S

    def now(self) -> float:
        return (timebase.monotonic() - self.start_mono_s) * self.speedup

    def from_mono_ns(self, mono_ns: int) -> float:
        """Simulated time of a :func:`timebase.monotonic_ns` reading."""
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
    #: recorded delay per direction (:class:`daif_mav.link.trace.DelayTrace`): replaces the
    #: latency (jitter and loss still add)
    trace_up: DelayTrace | None = None
    trace_down: DelayTrace | None = None

    def validate(self) -> None:
        for name in ("latency_up_s", "latency_down_s", "jitter_s"):
            v = getattr(self, name)
            if not (v >= 0 and v < 3600):
                raise ValueError(f"{name} must be between 0 and 3600 s, got {v}")
        for name in ("loss_up", "loss_down"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be between 0 and 1, got {v}")


class DeliveryQueue:
    """One heap and one event-loop timer for the items in flight on one or many
    :class:`LinkDirection` s (a fleet shares one: a wake-up per due instant, not per link).

    Ties keep pushing order. Items are delivered at their nominal times even if the loop wakes
    up a little late or early (|error| ~ 0.5 ms)."""

    def __init__(self, clock: SimClock):
        self.clock = clock
        self._heap: list = []  # (t_deliver, seq, direction, item)
        self._seq = itertools.count()
        self._timer: asyncio.TimerHandle | None = None
        self._timer_t: float | None = None
        self._loop = asyncio.get_running_loop()

    def push(self, t_deliver: float, direction: "LinkDirection", item) -> None:
        heapq.heappush(self._heap, (t_deliver, next(self._seq), direction, item))
        if self._timer_t is None or t_deliver < self._timer_t:
            self._arm(t_deliver)

    def _arm(self, t: float) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer_t = t
        self._timer = self._loop.call_at(self.clock.to_mono_s(t) - self.clock.lead_s, self._fire)

    def _fire(self) -> None:
        self._timer = None
        due = max(self._timer_t or 0.0, self.clock.now() + self.clock.slack_s * self.clock.speedup)
        self._timer_t = None
        heap = self._heap
        while heap and heap[0][0] <= due:
            t, _, direction, item = heapq.heappop(heap)
            direction._in_flight -= 1
            if not direction._closed:
                direction._deliver(item, t)
        if heap:
            self._arm(heap[0][0])

    def items(self, direction: "LinkDirection") -> list:
        """The items of ``direction`` in flight, in delivery order."""
        return [e[3] for e in sorted(self._heap) if e[2] is direction]

    def discard(self, direction: "LinkDirection") -> None:
        """Forget the items of a closed direction (all of them when none other is left)."""
        self._heap = [e for e in self._heap if e[2] is not direction]
        heapq.heapify(self._heap)
        if not self._heap and self._timer is not None:
            self._timer.cancel()
            self._timer = self._timer_t = None


class LinkDirection:
    """Delays, jitters and drops items between a sender and ``deliver(item, t_deliver)``.

    ``offer(item, t_send)`` (simulated time of sending) draws the loss and the delay and
    schedules delivery at ``t_send + delay`` on a :class:`DeliveryQueue` (its own, or
    ``queue`` shared with other directions; ties keep sending order, so order is kept unless
    jitter reorders). ``outages``: (start_s, end_s) windows in which everything offered is
    dropped (a dead link; counted ``link.<name>.outage``). ``trace``: a recorded delay replayed
    instead of ``latency_s`` (:mod:`daif_mav.link.trace`; its loss bursts counted
    ``link.<name>.trace_lost``; first-in first-out unless the trace allows reordering).
    """

    def __init__(self, name: str, latency_s: float, jitter_s: float, loss: float,
                 rng: np.random.Generator, clock: SimClock,
                 deliver: Callable[[object, float], None], counters: collections.Counter,
                 queue: DeliveryQueue | None = None, trace: DelayTrace | None = None):
        self.name = name
        self.trace = trace
        self._last_t_deliver = -math.inf   # a FIFO trace's previous delivery
        self.latency_s, self.jitter_s, self.loss = latency_s, jitter_s, loss
        self.rng, self.clock, self.deliver, self.counters = rng, clock, deliver, counters
        self.outages: list[tuple[float, float]] = []
        self._queue = queue if queue is not None else DeliveryQueue(clock)
        self._own_queue = queue is None
        self._in_flight = 0
        self._closed = False
        self._keys = tuple(f"link.{name}.{k}" for k in ("offered", "dropped", "outage",
                                                        "delivered"))

    def offer(self, item, t_send: float) -> None:
        c = self.counters
        offered, dropped, outage, _ = self._keys
        c[offered] += 1
        if self.outages and any(a <= t_send < b for a, b in self.outages):
            c[outage] += 1
            return
        if self.loss > 0 and self.rng.random() < self.loss:
            c[dropped] += 1
            return
        trace = self.trace
        if trace is not None and trace.lost_at(t_send):
            c[f"link.{self.name}.trace_lost"] += 1
            return
        delay = self.latency_s if trace is None else trace.delay_at(t_send)
        if self.jitter_s > 0:
            delay = max(0.0, delay + self.rng.uniform(-self.jitter_s, self.jitter_s))
        t_deliver = t_send + delay
        if trace is not None and trace.fifo:   # a queue: never before the frame sent before it
            t_deliver = max(t_deliver, self._last_t_deliver)
            self._last_t_deliver = t_deliver
            delay = t_deliver - t_send
        if delay == 0.0 and not self._in_flight:
            self._deliver(item, t_deliver)
            return
        self._in_flight += 1
        self._queue.push(t_deliver, self, item)

    def _deliver(self, item, t: float) -> None:
        self.counters[self._keys[3]] += 1
        try:
            self.deliver(item, t)
        except Exception:  # keep the link alive, but say what broke
            self.counters[f"link.{self.name}.deliver_errors"] += 1
            logging.getLogger(__name__).exception("delivery on the %s link failed", self.name)

    @property
    def in_flight(self) -> int:
        return self._in_flight

    def in_flight_items(self) -> list:
        """What is on the way, in delivery order."""
        return self._queue.items(self)

    def close(self) -> None:
        self._closed = True
        self._queue.discard(self)
        self._in_flight = 0
