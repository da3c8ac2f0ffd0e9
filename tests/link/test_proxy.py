"""`daif-mav proxy`: the link model between two real endpoints (issue 10)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

import numpy as np
import pytest

from daif_mav.link import mavlink as mav
from daif_mav.link import free_udp_port, open_endpoint
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link.proxy import Proxy, ProxyConfig
from daif_mav.link.signing import load_signing_key

pytestmark = pytest.mark.timeout(60)


async def _pair_through(link: LinkParams, seed: int = 0):
    """client (udpout) -> [A udpin] proxy [B udpout] -> server (udpin); (client, server, proxy).
    The client speaks first (as a GCS does); then both directions flow."""
    server = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=1)
    proxy = Proxy(ProxyConfig("udpin:127.0.0.1:0", f"udpout:127.0.0.1:{server.local_address[1]}", link, seed))
    await proxy.start()
    client = await open_endpoint(f"udpout:127.0.0.1:{proxy.a.local_address[1]}", source_system=245)
    client.send(mav.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3))
    await server.recv_match(lambda m: m.get_type() == "HEARTBEAT", 2)
    return client, server, proxy


async def _close(*eps):
    for ep in eps:
        await (ep.stop() if isinstance(ep, Proxy) else ep.close())


async def test_round_trip_is_twice_the_latency_and_frames_pass_unchanged():
    client, server, proxy = await _pair_through(LinkParams(latency_up_s=0.08, latency_down_s=0.04))
    try:
        rtts = []
        for _ in range(10):
            t0 = time.monotonic()
            server.send(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))  # B -> A: 40 ms
            await client.recv_match(lambda m: m.get_type() == "HEARTBEAT", 2)
            frame = client.encode(mav.MAVLink_timesync_message(0, 42))
            client.send_bytes(frame)                                       # A -> B: 80 ms
            rx = await server.recv_match(lambda m: m.get_type() == "TIMESYNC", 2)
            rtts.append(time.monotonic() - t0)
            assert bytes(rx.msg.get_msgbuf()) == frame  # byte for byte, sequence number included
        assert np.median(rtts) == pytest.approx(0.12, abs=0.01), rtts
        c = proxy.counters
        assert c["link.up.delivered"] >= 10 and c["link.down.delivered"] >= 10
    finally:
        await _close(proxy, client, server)


async def test_signed_frames_pass_and_loss_is_seeded():
    key = load_signing_key("11" * 32)
    lost = []
    for _ in range(2):  # the same seed drops the same frames
        client, server, proxy = await _pair_through(LinkParams(loss_up=0.3), seed=7)
        client.setup_signing(key, sign_outgoing=True)
        server.setup_signing(key, sign_outgoing=False)
        try:
            for i in range(200):
                client.send(mav.MAVLink_timesync_message(0, i + 1))
            got = []
            try:
                while True:
                    rx = await server.recv_match(lambda m: m.get_type() == "TIMESYNC", 0.3)
                    got.append(rx.msg.ts1)
            except asyncio.TimeoutError:
                pass
            assert server.counters["signing.bad_mac"] == 0 and server.counters["signing.unsigned"] == 0
            lost.append(sorted(set(range(1, 201)) - set(got)))
        finally:
            await _close(proxy, client, server)
    assert lost[0] == lost[1] and 40 < len(lost[0]) < 80, len(lost[0])


def test_cli_bad_endpoint_is_one_line():
    proc = subprocess.run([sys.executable, "-m", "daif_mav", "proxy", "udpout:127.0.0.1:14550", "bogus"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "unknown connection string 'bogus'" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_cli_runs_and_reports_on_exit():
    a, b = free_udp_port(), free_udp_port()
    proc = subprocess.run([sys.executable, "-m", "daif_mav", "proxy", f"udpin:127.0.0.1:{a}",
                           f"udpout:127.0.0.1:{b}", "--latency", "0.1", "--duration", "0.5"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert "up 0.1 s, down 0.1 s" in proc.stderr and "delivered" in proc.stderr
