"""The one clock the companion, the emulator and the link layer read.

Every time the flight path needs (loop timers, the monotonic stamp of a received frame,
TIMESYNC, tlog stamps, the emulator's boot time) comes from :func:`clock`: the clock of the
running event loop. A normal asyncio loop has none of its own, so that is :data:`REAL` (the
host's monotonic and Unix clocks, what ``loop.time()`` reads too): a real flight. A
:class:`daif_mav.link.lockstep.LockstepLoop` carries a :class:`VirtualClock` that only moves
when every party on the loop has nothing left to run (lockstep): a loopback flight whose result
depends on its seed, not on how busy the host is.

Host figures (a control step's CPU time, a process's CPU seconds) are not flight time and are
read from the host on purpose (``time.thread_time_ns``, ``time.process_time``).
"""

from __future__ import annotations

import asyncio
import time

#: a lockstep flight's clocks start here: monotonic 1000 s (0 means "never" to some checks),
#: Unix 2026-01-01T00:00:00Z (the tlog stamps and the autopilot's boot time of every run)
VIRTUAL_MONOTONIC_START_NS = 1_000_000_000_000
VIRTUAL_UNIX_START_NS = 1_767_225_600_000_000_000


class RealClock:
    """The host's clocks: monotonic (the asyncio loop's ``time()``) and Unix."""

    virtual = False

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def monotonic(self) -> float:
        return time.monotonic()

    def unix_ns(self) -> int:
        return time.time_ns()


class VirtualClock:
    """Simulated time: ``now_ns`` moves only when :meth:`advance_to` is called (by a lockstep
    loop, when nothing is left to run at the current instant). Monotonic and Unix readings move
    together, from :data:`VIRTUAL_MONOTONIC_START_NS` and :data:`VIRTUAL_UNIX_START_NS`."""

    virtual = True

    def __init__(self, start_ns: int = VIRTUAL_MONOTONIC_START_NS,
                 unix_start_ns: int = VIRTUAL_UNIX_START_NS):
        self.start_ns = int(start_ns)
        self.now_ns = int(start_ns)
        self._unix_offset_ns = int(unix_start_ns) - int(start_ns)

    def monotonic_ns(self) -> int:
        return self.now_ns

    def monotonic(self) -> float:
        return self.now_ns / 1e9

    def unix_ns(self) -> int:
        return self.now_ns + self._unix_offset_ns

    @property
    def elapsed_s(self) -> float:
        """Simulated seconds since the clock started."""
        return (self.now_ns - self.start_ns) / 1e9

    def advance_to(self, t_ns: int) -> None:
        if t_ns > self.now_ns:
            self.now_ns = int(t_ns)


REAL = RealClock()


def clock():
    """The running loop's clock (:data:`REAL` outside a lockstep loop, or outside any loop)."""
    loop = asyncio._get_running_loop()
    return REAL if loop is None else getattr(loop, "clock", REAL)


def monotonic_ns() -> int:
    """Monotonic ns on the running loop's clock (what a received frame is stamped with)."""
    return clock().monotonic_ns()


def monotonic() -> float:
    """Monotonic seconds on the running loop's clock (= ``loop.time()``)."""
    return clock().monotonic()


def unix_ns() -> int:
    """Unix ns on the running loop's clock (tlog stamps, signing timestamps, boot times)."""
    return clock().unix_ns()


def is_virtual() -> bool:
    """True on a lockstep loop (host figures are then measured as CPU time, not clock time)."""
    return clock().virtual
