"""Hostile bytes: the frame parser, then live SITL flights with both ends flooded.

Parser: any datagram is decoded or counted as malformed, never raised. Flights: while the
companion tracks, a flood at 10x the normal rate (300 datagrams/s of simulated time to each
end) of random bytes, truncated / oversized / bad-CRC / bad-length frames and valid frames with
NaN, Inf or absurd values or other system ids, spoofing the other end's ids. Neither side
crashes or stalls, the controller only ever sees finite measurements in increasing time, the
counters account for the drops, and the aircraft keeps tracking.
"""

import asyncio
import collections

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from daif_mav.companion import CompanionConfig
from daif_mav.link import FrameParser, mavlink as mav
from daif_mav.sitl import fly_sitl
from tests.hostile import Flood, datagram, spy_when_ready
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.link.linkmodel import LinkParams


def _malformed(c):
    return sum(v for k, v in c.items() if k.startswith("malformed."))


def _kernel_drops(port: int) -> int:
    """Datagrams the kernel dropped for the UDP socket bound to ``port`` (its receive buffer
    full: /proc/net/udp's last column), 0 where the table is not there."""
    drops = 0
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as fh:
                rows = fh.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            fields = row.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port:
                drops += int(fields[-1])
    return drops


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.lists(datagram(), min_size=1, max_size=8), st.booleans())
def test_parser_decodes_or_counts_every_datagram(datagrams, signed):
    signing = mav.MAVLinkSigning()
    if signed:
        signing.secret_key = bytes(32)
    p = FrameParser(signing, collections.Counter(), datagram=True)
    for d in datagrams:
        before = _malformed(p.counters)
        msgs = p.feed(d)
        assert msgs or _malformed(p.counters) > before, d
        assert not (signed and msgs), "an unsigned frame got through a signing parser"
        for m in msgs:
            m.to_dict()  # every field readable


@settings(max_examples=4, deadline=None, derandomize=True, phases=[Phase.generate],
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(to_companion=st.lists(datagram(sysid=1, compid=1, other_sysid=7), min_size=60, max_size=60),
       to_emulator=st.lists(datagram(sysid=245, compid=191, other_sysid=9), min_size=60, max_size=60))
@pytest.mark.wallclock
@pytest.mark.timeout(600)
def test_flooded_flight_keeps_tracking(to_companion, to_emulator):
    speedup = 5.0
    state = {}

    async def attack(companion, emu):
        state["spy"] = await spy_when_ready(companion)
        while companion.phase != "tracking":
            await asyncio.sleep(0.01)
        floods = [Flood(to_companion, companion.ep.local_address[1], 300.0, speedup),
                  Flood(to_emulator, emu.local_address[1], 300.0, speedup)]
        state["floods"] = floods
        state["t0"] = emu.now()
        ports = (companion.ep.local_address[1], emu.local_address[1])
        state["drops"] = [0, 0]

        async def count_drops():   # while the sockets are open (the flight's end cancels this)
            while True:
                state["drops"] = [_kernel_drops(p) for p in ports]
                await asyncio.sleep(0.1)

        await asyncio.gather(count_drops(), *(f.run() for f in floods))

    cfg = CompanionConfig(arm=True, duration=12.0, quiet=True).validate()
    emu = EmulatorConfig(autopilot="px4", speedup=speedup, seed=5, arm_delay_s=1.0,
                         link=LinkParams(latency_up_s=0.05, latency_down_s=0.05))
    f = asyncio.run(asyncio.wait_for(fly_sitl(cfg, emu, during=attack), 180.0))  # wall: generous
    m, ec, cc = f.metrics, f.emulator.counters(), f.companion.ep.counters
    sent = [fl.sent for fl in state["floods"]]
    print("flood sent", sent, "companion", dict(cc), dict(f.companion.counters), "emulator",  # -s
          {k: v for k, v in ec.items() if not k.startswith(("link", "tx", "rx"))}, f.emulator.truth().mode)
    assert min(sent) > 300 * 6, sent           # >= 6 simulated s of flood at 300/s
    state["spy"].check()                        # finite measurements, time never steps back
    assert m["duration_s"] >= 11.5, m           # the flight went on to the end
    # a clean flight at this latency stays under 0.35 m; the flood may cost a few dropped
    # samples (kernel buffers), never control
    assert m["rms_cross_track_m"] < 0.35, m
    assert np.isfinite(f.emulator.truth().position).all()
    # still armed and at altitude (the final hold itself may be lost: the kernel drops part of a
    # flood, and a spoofed COMMAND_ACK can answer for it; PX4's own failsafe then holds)
    tr = f.emulator.truth()
    assert tr.armed and tr.mode in ("OFFBOARD", "HOLD") and -tr.position[2] > 4.0, tr
    # what was dropped is counted: each end's malformed counter grows by the corpus's share of
    # the undecodable datagrams the kernel delivered (half of it at least; a busy host's full
    # receive buffer drops part of a flood, and that the kernel counts itself)
    for corpus, n, drops, counters in ((to_companion, sent[0], state["drops"][0], cc),
                                       (to_emulator, sent[1], state["drops"][1], ec)):
        bad, foreign = _expected(corpus, own_sysid=1 if corpus is to_companion else 245)
        assert _malformed(counters) >= 0.5 * max(n - drops, 0) * bad / len(corpus), (bad, drops, counters)
    bad, foreign = _expected(to_companion, own_sysid=1)
    if foreign:
        assert f.companion.counters["ignored_other_system"] > 0, f.companion.counters


def _expected(corpus, own_sysid):
    """(datagrams that decode to nothing, datagrams with a frame from another system)."""
    p = FrameParser(mav.MAVLinkSigning(), collections.Counter(), datagram=True)
    bad = foreign = 0
    for d in corpus:
        msgs = p.feed(d)
        bad += not msgs
        foreign += any(m.get_srcSystem() != own_sysid for m in msgs)
    return bad, foreign
