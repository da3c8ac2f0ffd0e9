"""TIMESYNC as PX4 and ArduPilot do it.

A request has ``tc1 = 0`` and ``ts1 = sender's clock (ns)``; the reply echoes ``ts1`` and puts
the replier's clock (ns; the same clock its ``time_boot_ms`` comes from) in ``tc1``. On receiving
the reply at local time ``now``: ``rtt = now - ts1``, remote clock - local clock
``offset = (2 tc1 - ts1 - now) / 2`` (assumes a symmetric link; asymmetry is unobservable).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink


def timesync_request(local_ns: int) -> mavlink.MAVLink_timesync_message:
    """A TIMESYNC request stamped with our clock (ns)."""
    return mavlink.MAVLink_timesync_message(0, int(local_ns))


def is_timesync_request(msg) -> bool:
    """True for a request (``tc1 == 0``), False for a reply."""
    return msg.tc1 == 0


def timesync_reply(request, own_clock_ns: int) -> mavlink.MAVLink_timesync_message:
    """The answer to ``request``: our clock in ``tc1``, its ``ts1`` echoed."""
    return mavlink.MAVLink_timesync_message(int(own_clock_ns), int(request.ts1))


@dataclass(frozen=True)
class TimesyncSample:
    """One round trip: ``rtt_ns`` and ``offset_ns`` = remote clock - local clock."""

    rtt_ns: int
    offset_ns: float
    local_ns: int

    @property
    def one_way_s(self) -> float:
        return self.rtt_ns / 2e9


def timesync_sample(reply, now_ns: int) -> TimesyncSample:
    """Evaluate a reply to one of our requests received at local time ``now_ns``."""
    ts1, tc1 = int(reply.ts1), int(reply.tc1)
    return TimesyncSample(now_ns - ts1, (2 * tc1 - ts1 - now_ns) / 2.0, now_ns)
