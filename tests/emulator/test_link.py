"""The emulator's link model through real loopback sockets: delay accuracy, TIMESYNC, loss,
jitter and order. A pymavlink-codec client (daif_mav.link) talks to an in-process emulator."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from daif_mav.link import RemoteClock, timesync_request
from tests.emulator_fixture import collect, running
from daif_mav.link.linkmodel import LinkDirection, LinkParams, SimClock

# timing: these measure the link model to the millisecond, so README runs them on their own,
# after the parallel run (a second test process on a 2-core machine delays both event loops)
pytestmark = [pytest.mark.timeout(60), pytest.mark.timing, pytest.mark.wallclock]




def p95_abs(x) -> float:
    return float(np.percentile(np.abs(np.asarray(x)), 95))


async def _measure_delays(up_s: float, down_s: float):
    """Per-message delay errors (s): downlink (telemetry age), uplink (TIMESYNC stamp and the
    moment the autopilot really got it), and the round trips."""
    async with running(link=LinkParams(latency_up_s=up_s, latency_down_s=down_s),
                       position_rate_hz=50) as (emu, cli):
        await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)  # peer known
        ages, ups, rtts, actual_ups = [], [], [], []
        inner = emu.uplink.deliver

        def spy(msg, t):  # when the autopilot really gets an uplink message (wall clock)
            if msg.get_type() == "TIMESYNC":
                actual_ups.append(emu.clock.now() - emu.clock.from_mono_ns(msg.ts1))
            inner(msg, t)

        emu.uplink.deliver = spy
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:
            cli.send(timesync_request(time.monotonic_ns()))
            for rx in await collect(cli, 0.05, {"LOCAL_POSITION_NED", "TIMESYNC"}):
                m = rx.msg
                if m.get_type() == "LOCAL_POSITION_NED":  # sampled at tick times: exact ms
                    ages.append(emu.clock.from_mono_ns(rx.rx_ns) - m.time_boot_ms / 1e3)
                elif m.tc1 != 0:  # our reply: tc1 = emulator clock when the request arrived
                    ups.append(m.tc1 / 1e9 - emu.clock.from_mono_ns(m.ts1))
                    rtts.append((rx.rx_ns - m.ts1) / 1e9)
    return (np.asarray(ages) - down_s, np.asarray(ups) - up_s, np.asarray(actual_ups) - up_s,
            np.asarray(rtts))


async def test_delivered_delay_within_2ms_at_p95_each_direction():
    """p95 of |delivered delay - configured| < 2 ms each way, measured on real sockets.

    Timer accuracy needs a CPU: on a machine saturated by other jobs a measurement may miss,
    so up to three are taken (all printed); the bound itself is never relaxed."""
    up_s, down_s = 0.120, 0.060
    report = []
    for attempt in range(3):
        err_down, err_up, err_up_actual, rtts = await _measure_delays(up_s, down_s)
        figures = (p95_abs(err_down), p95_abs(err_up), p95_abs(err_up_actual))
        rtt_err = abs(float(np.median(rtts)) - (up_s + down_s))
        report.append("p95 |error| down %.3f ms, up (stamp) %.3f ms, up (actual) %.3f ms; "
                      "median RTT error %.3f ms" % (*(f * 1e3 for f in figures), rtt_err * 1e3))
        print(report[-1])
        assert len(err_down) > 80 and len(err_up) > 30
        assert err_down.min() > -0.001 and err_up.min() > -0.001  # at most the timer lead early
        if max(figures) < 0.002 and rtt_err < 0.003:
            return
    raise AssertionError("delay error p95 >= 2 ms three times: " + "; ".join(report))


async def test_timesync_rtt_and_telemetry_age_seen_by_client():
    """Client side only: RTT ~ 2 x latency; telemetry age (via the TIMESYNC offset) ~ latency."""
    lat = 0.1
    async with running(link=LinkParams(latency_up_s=lat, latency_down_s=lat),
                       position_rate_hz=50) as (emu, cli):
        await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)
        clock = RemoteClock()
        rtts, lpn = [], []
        for _ in range(20):
            cli.send(timesync_request(clock.request(time.monotonic_ns())))
            for rx in await collect(cli, 0.1, {"TIMESYNC", "LOCAL_POSITION_NED"}):
                if rx.msg.get_type() == "TIMESYNC":
                    if clock.add(rx.msg.ts1, rx.msg.tc1, rx.rx_ns):
                        rtts.append(rx.rx_ns - rx.msg.ts1)
                else:
                    lpn.append(rx)
    assert len(rtts) >= 15
    rtt = np.median(rtts) / 1e9
    assert rtt == pytest.approx(2 * lat, abs=0.004)
    assert clock.rtt_s == pytest.approx(2 * lat, abs=0.004)
    # the age of each sample: our clock at arrival, in the autopilot's clock, minus its stamp
    ages = [clock.to_remote_s(rx.rx_ns) - rx.msg.time_boot_ms / 1e3 for rx in lpn]
    assert np.median(ages) == pytest.approx(lat, abs=0.004)


async def test_asymmetric_latency_split_and_speedup_timestamps():
    """--speedup: latencies and time_boot_ms are simulated time."""
    k = 5.0
    async with running(link=LinkParams(latency_down_s=0.5), speedup=k,
                       position_rate_hz=25) as (emu, cli):
        first = await cli.recv_match(lambda m: m.get_type() == "LOCAL_POSITION_NED", 3)
        t0 = time.monotonic()
        await asyncio.sleep(0.6)
        last = (await collect(cli, 0.1, {"LOCAL_POSITION_NED"}))[-1]
        wall = (last.rx_ns - first.rx_ns) / 1e9
        sim = (last.msg.time_boot_ms - first.msg.time_boot_ms) / 1e3
        assert sim / wall == pytest.approx(k, rel=0.1)
        age = emu.clock.from_mono_ns(last.rx_ns) - last.msg.time_boot_ms / 1e3
        assert age == pytest.approx(0.5, abs=0.01)  # 0.5 simulated s = 0.1 wall s
        assert time.monotonic() - t0 < 2


async def _offered_up(emu, n: int, timeout_s: float = 2.0) -> None:
    """Wait (bounded) until the emulator's link has been offered n uplink frames."""
    deadline = time.monotonic() + timeout_s
    while emu.counters().get("link.up.offered", 0) < n and time.monotonic() < deadline:
        await asyncio.sleep(0.002)


async def test_loss_20_percent_each_direction():
    """Delivered fraction 0.8 within 4 binomial standard deviations (p(miss) < 1e-4)."""
    n_up = 1500
    async with running(link=LinkParams(loss_up=0.2, loss_down=0.2), speedup=4,
                       position_rate_hz=250, seed=7) as (emu, cli):
        await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)
        for i in range(n_up):
            cli.send(timesync_request(i + 1))
            if i % 50 == 49:  # paced by the emulator: the next 50 once it has read these
                await _offered_up(emu, i + 1)
        got = await collect(cli, 1.0)
        c = emu.counters()
    for d in ("up", "down"):
        n = c[f"link.{d}.offered"]
        frac = c[f"link.{d}.delivered"] / n
        sigma = math.sqrt(0.2 * 0.8 / n)
        assert abs(frac - 0.8) < 4 * sigma, f"{d}: delivered {frac:.3f} of {n}"
        assert c[f"link.{d}.dropped"] + c[f"link.{d}.delivered"] == n
    assert c["link.up.offered"] >= 0.95 * n_up  # loopback under load may still lose a few
    assert c["link.down.offered"] > 2000
    # the client gets what the link delivered (nothing more; loopback may lose a few under load)
    assert 0.8 * c["link.down.delivered"] - 100 <= len(got) <= c["link.down.delivered"]


async def test_loss_pattern_is_seeded():
    async def answered(seed):
        async with running(link=LinkParams(loss_up=0.3), seed=seed, position_rate_hz=0) as (emu, cli):
            await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)
            for i in range(200):
                cli.send(timesync_request(i + 1))
                await asyncio.sleep(0)
            replies = await collect(cli, 0.5, {"TIMESYNC"})
        return {rx.msg.ts1 for rx in replies if rx.msg.tc1 != 0}

    a, b, c = await answered(3), await answered(3), await answered(4)
    assert a == b and a != c
    assert 100 < len(a) < 180


async def test_link_direction_order_and_jitter():
    """Constant latency keeps order; jitter spreads delays over latency +- jitter."""
    loop = asyncio.get_running_loop()
    clock = SimClock(1.0)
    import collections
    got = []

    def deliver(item, t):
        got.append((item, t, clock.now()))

    counters = collections.Counter()
    rng = np.random.default_rng(1)
    plain = LinkDirection("a", 0.02, 0.0, 0.0, rng, clock, deliver, counters)
    for i in range(50):
        plain.offer(i, clock.now())
        await asyncio.sleep(0.0005)
    done = loop.create_future()
    loop.call_later(0.1, done.set_result, None)
    await done
    assert [g[0] for g in got] == list(range(50))
    assert all(abs(actual - t) < 0.003 for _, t, actual in got)

    got.clear()
    jit = LinkDirection("b", 0.05, 0.03, 0.0, rng, clock, deliver, counters)
    sent = {}
    for i in range(200):
        sent[i] = clock.now()
        jit.offer(i, sent[i])
        await asyncio.sleep(0.0002)
    await asyncio.sleep(0.2)
    delays = np.array([t - sent[i] for i, t, _ in got])
    assert len(got) == 200
    assert delays.min() >= 0.02 - 1e-9 and delays.max() <= 0.08 + 1e-9
    assert delays.std() > 0.01
    order = [g[0] for g in got]
    assert order != sorted(order)  # reordered by jitter ...
    assert all(got[i][1] <= got[i + 1][1] for i in range(len(got) - 1))  # ... in delivery order


async def test_speedup_keeps_the_trajectory():
    """The benchmark's scripted flight (subprocess `daif-mav sim`, setpoints timed in simulated
    time from the telemetry stamps) at speedup 1 and 10: same ground truth within 15 cm."""
    import importlib.util
    import os

    path = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(__file__))), "benchmarks", "bench_emulator.py")
    spec = importlib.util.spec_from_file_location("bench_emulator", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    res = await bench.bench_speedup(flight_s=7.0)
    print(res)
    # the residual is the harness's timing noise: 1 ms wall late = 10 simulated ms at speedup 10
    assert res["max_position_deviation_m"] < 0.15
    assert res["path_length_m"] > 5.0  # it took off (2.5 m) and flew the 2 m/s leg
    assert res["wall_s_speedup_10"] < 0.7 + 1.0
    assert res["setpoints_applied"][0] > 40 and res["setpoints_applied"][1] > 40
