"""Link layer: connection strings, endpoints on loopback, malformed input, tlog, TIMESYNC."""

from __future__ import annotations

import asyncio
import os
import struct
import time

import numpy as np
import pytest
from pymavlink import mavutil

from daif_mav.link import (ConnectionSpec, RemoteClock, TlogWriter, is_timesync_request,
                           mavlink, open_endpoint, parse_connection, timesync_reply,
                           timesync_request, timesync_sample)


@pytest.mark.parametrize("s, want", [
    ("udpout:127.0.0.1:14540", ConnectionSpec("udpout", "127.0.0.1", 14540)),
    ("udpin:0.0.0.0:14550", ConnectionSpec("udpin", "0.0.0.0", 14550)),
    ("udp:127.0.0.1:14550", ConnectionSpec("udpin", "127.0.0.1", 14550)),
    ("tcpin:0.0.0.0:5760", ConnectionSpec("tcpin", "0.0.0.0", 5760)),
    ("tcp:127.0.0.1:5760", ConnectionSpec("tcpout", "127.0.0.1", 5760)),
    ("serial:/dev/ttyUSB0:921600", ConnectionSpec("serial", "/dev/ttyUSB0", 0, 921600)),
    ("udp://:14540", ConnectionSpec("udpin", "0.0.0.0", 14540)),
    ("udp://0.0.0.0:14540", ConnectionSpec("udpin", "0.0.0.0", 14540)),
    ("udpin://127.0.0.1:0", ConnectionSpec("udpin", "127.0.0.1", 0)),
    ("udpout://10.0.0.2:14550", ConnectionSpec("udpout", "10.0.0.2", 14550)),
    ("tcp://127.0.0.1:5760", ConnectionSpec("tcpout", "127.0.0.1", 5760)),
    ("tcpout://127.0.0.1:5760", ConnectionSpec("tcpout", "127.0.0.1", 5760)),
    ("tcpin://:5760", ConnectionSpec("tcpin", "0.0.0.0", 5760)),
    ("serial:///dev/ttyUSB0:57600", ConnectionSpec("serial", "/dev/ttyUSB0", 0, 57600)),
    ("udpin://[::1]:14540", ConnectionSpec("udpin", "::1", 14540)),
    # as pymavlink and MAVProxy users type them (issue 10)
    ("127.0.0.1:14550", ConnectionSpec("udpin", "127.0.0.1", 14550)),
    ("localhost:14550", ConnectionSpec("udpin", "localhost", 14550)),
    (":14550", ConnectionSpec("udpin", "0.0.0.0", 14550)),
    ("/dev/ttyACM0", ConnectionSpec("serial", "/dev/ttyACM0", 0, 115200)),
    ("/dev/ttyUSB0,57600", ConnectionSpec("serial", "/dev/ttyUSB0", 0, 57600)),
    ("/dev/serial/by-id/usb-Holybro_Pixhawk6C-if00,921600",
     ConnectionSpec("serial", "/dev/serial/by-id/usb-Holybro_Pixhawk6C-if00", 0, 921600)),
    ("COM3", ConnectionSpec("serial", "COM3", 0, 115200)),
    ("COM12,57600", ConnectionSpec("serial", "COM12", 0, 57600)),
])
def test_parse_connection(s, want):
    assert parse_connection(s) == want


@pytest.mark.parametrize("s, words", [
    ("", "empty"),
    ("foo:1.2.3.4:5", "unknown connection string"),
    ("http://x:1", "unknown connection scheme"),
    ("udpout:127.0.0.1", "missing :PORT"),
    ("udpout:127.0.0.1:abc", "bad port"),
    ("udpout:127.0.0.1:70000", "out of range"),
    ("udpout::14540", "missing host"),
    ("udpout://0.0.0.0:14540", "not a destination"),
    ("udpout:127.0.0.1:0", "must not be 0"),
    ("serial:/dev/ttyUSB0", "DEVICE:BAUD"),
    ("serial:///dev/ttyUSB0:0", "positive"),
    ("/dev/ttyUSB0,fast", "DEVICE:BAUD"),
    ("127.0.0.1", "unknown connection string"),
    ("udp:14550", "missing :PORT"),
])
def test_parse_connection_errors(s, words):
    with pytest.raises(ValueError) as e:
        parse_connection(s)
    msg = str(e.value)
    assert words in msg and "\n" not in msg


def _hb(mav):
    return mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)


async def _pair():
    """A udpin listener on a free port and a udpout sender aimed at it."""
    a = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=1)
    b = await open_endpoint(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=255,
                            source_component=190)
    return a, b


async def test_udp_roundtrip_and_reply_to_last_peer():
    a, b = await _pair()
    try:
        assert a.local_address[1] != 0
        assert not a.send(_hb(a.mav))  # no peer yet
        assert a.counters["tx_no_peer"] == 1
        t0 = time.monotonic_ns()
        assert b.send(_hb(b.mav))
        rx = await a.recv(timeout_s=2)
        assert rx.msg.get_type() == "HEARTBEAT" and rx.msg.get_srcSystem() == 255
        assert t0 <= rx.rx_ns <= time.monotonic_ns()
        assert rx.source == b.local_address or rx.source[1] == b.local_address[1]
        assert a.send(a.mav.timesync_encode(0, 123))  # goes back to b
        rx = await b.recv(timeout_s=2)
        assert rx.msg.get_type() == "TIMESYNC" and rx.msg.ts1 == 123
        assert rx.msg.get_srcSystem() == 1
    finally:
        await a.close()
        await b.close()


async def test_malformed_input_counted_never_raised():
    a, b = await _pair()
    try:
        good = b.encode(_hb(b.mav))
        raw = b._transport  # send raw datagrams through b's socket
        target = (b.spec.host, b.spec.port)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        unknown = bytearray(b.encode(_hb(b.mav)))
        unknown[7:10] = (0xEE, 0xEE, 0x00)  # message id 61166: not in the dialect
        rnd = bytes(os.urandom(50)).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
        for d in (rnd, good[:7], bytes(bad_crc), bytes(unknown), b"\xfd", good):
            raw.sendto(d, target)
        rx = await a.recv(timeout_s=2)  # the good frame after the junk still parses
        assert rx.msg.get_type() == "HEARTBEAT"
        c = a.counters
        assert c["rx_chunks"] == 6 and c["rx_messages"] == 1
        assert c["malformed.bad_prefix"] >= 1
        assert c["malformed.truncated"] == 2
        assert c["malformed.bad_crc"] == 1
        assert c["malformed.unknown_id"] == 1
    finally:
        await a.close()
        await b.close()


async def test_tcp_server_and_client():
    srv = await open_endpoint("tcpin:127.0.0.1:0", source_system=1, source_component=1)
    cli = await open_endpoint(f"tcp:127.0.0.1:{srv.local_address[1]}")
    try:
        await asyncio.wait_for(srv.connected.wait(), 2)
        # two frames in one write and one frame split in two: the stream parser copes
        f1, f2, f3 = (cli.encode(_hb(cli.mav)) for _ in range(3))
        cli._tcp[0].transport.write(f1 + f2 + f3[:5])
        await asyncio.sleep(0.05)
        cli._tcp[0].transport.write(f3[5:])
        for _ in range(3):
            assert (await srv.recv(timeout_s=2)).msg.get_type() == "HEARTBEAT"
        srv.send(srv.mav.timesync_encode(0, 5))
        assert (await cli.recv(timeout_s=2)).msg.ts1 == 5
    finally:
        await cli.close()
        await srv.close()


async def test_serial_without_pyserial_is_a_clear_error():
    try:
        import serial  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="pyserial"):
            await open_endpoint("serial:/dev/ttyDOESNOTEXIST:57600")
    else:
        with pytest.raises(Exception):
            await open_endpoint("serial:/dev/ttyDOESNOTEXIST:57600")


async def test_signing_hook():
    a, b = await _pair()
    key = bytes(range(32))
    try:
        a.setup_signing(key, sign_outgoing=True)
        b.send(_hb(b.mav))  # unsigned: rejected by a
        b.setup_signing(key, link_id=1)
        b.send(b.mav.timesync_encode(0, 7))  # signed: accepted
        rx = await a.recv(timeout_s=2)
        assert rx.msg.get_type() == "TIMESYNC" and rx.msg._signed
        assert a.counters["malformed.bad_signature"] == 1
    finally:
        await a.close()
        await b.close()


def test_tlog_roundtrip(tmp_path):
    path = tmp_path / "x.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stamps = [1_700_000_000_000_000 + i * 20_000 for i in range(5)]
    with TlogWriter(path) as w:
        for i, t in enumerate(stamps):
            msg = mav.local_position_ned_encode(i, float(i), 2.0, -3.0, 0.1, 0.2, 0.3)
            msg.pack(mav)
            w.write(msg, unix_usec=t)
    assert path.stat().st_size == 5 * (8 + len(msg.get_msgbuf()))
    assert struct.unpack(">Q", path.read_bytes()[:8])[0] == stamps[0]
    conn = mavutil.mavlink_connection(str(path))
    got = []
    while (m := conn.recv_match(type="LOCAL_POSITION_NED")) is not None:
        got.append((m.time_boot_ms, m.x, round(m._timestamp * 1e6)))
    assert got == [(i, float(i), t) for i, t in enumerate(stamps)]


async def test_endpoint_tlog_logs_both_directions(tmp_path):
    path = tmp_path / "ep.tlog"
    a = await open_endpoint("udpin:127.0.0.1:0", tlog=str(path))
    b = await open_endpoint(f"udpout:127.0.0.1:{a.local_address[1]}")
    try:
        b.send(_hb(b.mav))
        await a.recv(timeout_s=2)
        a.send(a.mav.timesync_encode(0, 1))
        await b.recv(timeout_s=2)
    finally:
        await a.close()
        await b.close()
    conn = mavutil.mavlink_connection(str(path))
    types = [conn.recv_msg().get_type() for _ in range(2)]
    assert types == ["HEARTBEAT", "TIMESYNC"]


def test_timesync_rules():
    req = timesync_request(1000)
    assert req.tc1 == 0 and req.ts1 == 1000 and is_timesync_request(req)
    rep = timesync_reply(req, own_clock_ns=5_000_000)
    assert rep.tc1 == 5_000_000 and rep.ts1 == 1000 and not is_timesync_request(rep)
    # remote clock = local + 4_999_500 with 400 ns each way: sent at 1000, answered at remote
    # time (1400 + off), received at 1800
    off = 4_999_000
    rep = timesync_reply(req, own_clock_ns=1400 + off)
    s = timesync_sample(rep, 1800)
    assert s.rtt_ns == 800 and s.offset_ns == off
    clock = RemoteClock()
    assert not clock.add(1000, 1400 + off, 1800)  # a reply to no request of ours is not a sample
    for k in range(8):  # round trips of 800 ns, every 0.1 s: offset and RTT follow
        t = k * 100_000_000
        ts1 = clock.request(t + 1000)
        assert clock.add(ts1, t + 1400 + off, t + 1800)
    assert clock.synced and clock.rtt_s == pytest.approx(800e-9)
    assert clock.rate == pytest.approx(1.0, abs=1e-9)
    assert clock.to_remote_s(10) * 1e9 == pytest.approx(10 + off, abs=1.0)


async def test_async_iteration_ends_on_close():
    a, b = await _pair()
    got = []

    async def reader():
        async for rx in a:
            got.append(rx.msg.get_type())

    task = asyncio.ensure_future(reader())
    b.send(_hb(b.mav))
    b.send(b.mav.timesync_encode(0, 1))
    async def two():
        while len(got) < 2:
            await asyncio.sleep(0.01)

    await asyncio.wait_for(two(), 2)
    await a.close()
    await asyncio.wait_for(task, 2)
    await b.close()
    assert got == ["HEARTBEAT", "TIMESYNC"]


def test_clock_rate_and_horizon_survive_a_stray_reply():
    """A reply that is off (a stale frame, a stalled exchange) must not tilt the clock rate (the
    rate scales both the telemetry age and the uplink delay of the horizon). 150 ms each way,
    10 Hz, one reply 2 s off in tc1: the median-of-slopes fit stays within 2e-4, least squares
    over the same window is tilted 1.3e-3."""
    clock = RemoteClock()
    off, rtt = 7_000_000_000, 300_000_000
    rng = np.random.default_rng(0)
    for k in range(300):
        t = k * 100_000_000
        ts1 = clock.request(t)
        jitter = int(rng.uniform(-2e6, 2e6))
        tc1 = t + rtt // 2 + off + jitter + (2_000_000_000 if k == 299 else 0)
        assert clock.add(ts1, tc1, t + rtt)
    assert clock.rate == pytest.approx(1.0, abs=2e-4), clock.rate
    assert clock.one_way_s == pytest.approx(0.15, abs=0.005)
    # least squares over the same window would have been tilted by the stray reply
    t_ns = np.arange(300) * 100_000_000 + rtt // 2
    tc = t_ns + off
    tc[-1] += 2_000_000_000
    assert abs(np.polyfit(t_ns, tc, 1)[0] - 1.0) > 1e-3
