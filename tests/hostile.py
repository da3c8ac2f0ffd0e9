"""Hostile MAVLink input for the hardening tests: hypothesis strategies of datagrams, a flood
injector, and a spy on the companion's controller."""

from __future__ import annotations

import asyncio
import math
import socket

import numpy as np
from hypothesis import strategies as st

from daif_mav.link import mavlink as mav

ABSURD = [math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, 1e6, -1e6]
floats = st.one_of(st.sampled_from(ABSURD), st.floats(allow_nan=True, allow_infinity=True, width=32))
u32 = st.integers(0, 2**32 - 1)


def _encode(msg, sysid: int, compid: int, v1: bool = False) -> bytes:
    enc = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(msg.pack(enc, force_mavlink1=v1))


@st.composite
def valid_frame(draw, sysid: int, compid: int, other_sysid: int):
    """A well-formed frame (any message the link carries) with hostile field values, from the
    spoofed ids or another system's."""
    f = lambda: draw(floats)  # noqa: E731
    kind = draw(st.sampled_from(["pos", "pos", "setpoint", "setpoint", "command", "timesync",
                                 "heartbeat", "statustext", "ack", "attitude"]))
    if kind == "pos":   # non-finite / out of range (plausible spoofs are the signing test's)
        vals = [f() for _ in range(6)]
        i = draw(st.integers(0, 5))
        vals[i] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e30, 2e4, -150.0]))
        msg = mav.MAVLink_local_position_ned_message(draw(u32), *vals)
    elif kind == "setpoint":  # for the autopilot: a used field is non-finite; else anything
        target = draw(st.sampled_from([(1, 1), (0, 0), (draw(st.integers(0, 255)), draw(st.integers(0, 255)))]))
        vals = [f() for _ in range(11)]
        mask = draw(st.sampled_from([0x0DC7, 0x0C3F, 0x0DC0]))
        if target in ((1, 1), (0, 0)):
            used = [i for i in range(9) if not mask & (1 << i)]
            vals[draw(st.sampled_from(used))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        else:
            mask = draw(st.integers(0, 0xFFFF))
        msg = mav.MAVLink_set_position_target_local_ned_message(
            draw(u32), *target, draw(st.sampled_from([1, 8, 7, 9, 12, 0, 255])), mask, *vals)
    elif kind == "command":  # for the autopilot too, with only non-finite or absurd parameters
        # (not LAND / RTL / TAKEOFF: NaN parameters mean "defaults" there, so those are valid
        # commands whatever their values, spoofs that only signing can stop)
        absurd = st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38])
        msg = mav.MAVLink_command_long_message(
            *draw(st.sampled_from([(1, 1), (0, 0), (9, 9)])),
            draw(st.sampled_from([400, 176, 511, 512, 0, 65535])),
            draw(st.integers(0, 255)), *[draw(absurd) for _ in range(7)])
    elif kind == "timesync":
        msg = mav.MAVLink_timesync_message(draw(st.integers(-2**63, 2**63 - 1)),
                                           draw(st.integers(-2**63, 2**63 - 1)))
    elif kind == "heartbeat":
        msg = mav.MAVLink_heartbeat_message(draw(st.integers(0, 255)), draw(st.integers(0, 255)),
                                            draw(st.integers(0, 255)), draw(u32),
                                            draw(st.integers(0, 255)), 3)
    elif kind == "statustext":
        msg = mav.MAVLink_statustext_message(draw(st.integers(0, 255)),
                                             draw(st.binary(max_size=50)))
    elif kind == "ack":
        msg = mav.MAVLink_command_ack_message(draw(st.integers(0, 65535)), draw(st.integers(0, 255)))
    else:
        msg = mav.MAVLink_attitude_message(draw(u32), *[f() for _ in range(6)])
    src = draw(st.sampled_from([sysid, sysid, other_sysid]))
    return _encode(msg, src, compid, v1=draw(st.booleans()))


@st.composite
def datagram(draw, sysid: int = 1, compid: int = 1, other_sysid: int = 7):
    """One hostile datagram: random bytes, a valid frame with hostile values, or a valid frame
    truncated, oversized, with a bad CRC / length / magic, or several in one datagram."""
    how = draw(st.sampled_from(["random", "valid", "truncated", "oversized", "bad_crc",
                                "bad_length", "bad_magic", "several"]))
    if how == "random":
        return draw(st.binary(min_size=1, max_size=600))
    frame = bytearray(draw(valid_frame(sysid, compid, other_sysid)))
    if how == "truncated":
        return bytes(frame[: draw(st.integers(1, len(frame) - 1))])
    if how == "oversized":
        return bytes(frame + draw(st.binary(min_size=1, max_size=400)))
    if how == "bad_crc":
        i = draw(st.integers(1, len(frame) - 1))
        frame[i] ^= draw(st.integers(1, 255))
        return bytes(frame)
    if how == "bad_length":
        frame[1] = draw(st.integers(0, 255))
        return bytes(frame)
    if how == "bad_magic":
        frame[0] = draw(st.integers(0, 255).filter(lambda b: b not in (0xFD, 0xFE)))
        return bytes(frame)
    if how == "several":
        more = draw(st.lists(valid_frame(sysid, compid, other_sysid), min_size=1, max_size=3))
        return bytes(frame) + b"".join(more)
    return bytes(frame)


class Flood:
    """Sends a corpus of datagrams round-robin to a UDP port at ``rate_hz`` (simulated Hz,
    ``speedup`` times faster in wall time) from its own socket, until cancelled."""

    def __init__(self, corpus: list[bytes], port: int, rate_hz: float, speedup: float):
        self.corpus, self.port = corpus, port
        self.period_s = 1.0 / (rate_hz * speedup)
        self.sent = 0

    async def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        try:
            while True:
                now = loop.time()
                while next_t <= now:  # catch up in bursts, so the rate holds under load
                    try:
                        sock.sendto(self.corpus[self.sent % len(self.corpus)], ("127.0.0.1", self.port))
                    except BlockingIOError:
                        pass
                    self.sent += 1
                    next_t += self.period_s
                await asyncio.sleep(max(0.0, next_t - loop.time()))
        finally:
            sock.close()


class ControllerSpy:
    """Wraps the controller of a companion's FlightLoop: records every measurement it is given
    (``steps``: (t_s, y)) and its resets (``segments``: steps split at each reset)."""

    def __init__(self, ctrl):
        self.steps: list[tuple[float, np.ndarray]] = []
        self.segments: list[list[float]] = [[]]
        step, reset = ctrl.step, ctrl.reset

        def spy_step(t_s, y, *args, **kwargs):
            self.steps.append((t_s, np.array(y, dtype=float)))
            self.segments[-1].append(t_s)
            return step(t_s, y, *args, **kwargs)

        def spy_reset(*args, **kwargs):
            self.segments.append([])
            return reset(*args, **kwargs)

        ctrl.step, ctrl.reset = spy_step, spy_reset

    def check(self) -> None:
        """Every measurement finite; within a segment, sample times strictly increase."""
        assert self.steps, "the controller never ran"
        for t, y in self.steps:
            assert math.isfinite(t) and np.isfinite(y).all(), (t, y)
        for seg in self.segments:
            assert all(b > a for a, b in zip(seg, seg[1:])), seg


async def spy_when_ready(companion) -> ControllerSpy:
    """A ControllerSpy on the companion's controller as soon as its FlightLoop exists."""
    while companion.flight is None:
        await asyncio.sleep(0.005)
    return ControllerSpy(companion.flight.ctrl)
