"""Recorded link delay (daif_mav.link.trace): the CSV formats, interpolation, looping and
stretching, first-in first-out delivery, loss bursts, the bundled traces, and a lockstep emulator
whose telemetry ages follow a trace exactly."""

from __future__ import annotations

import argparse
import asyncio
import collections
import subprocess
import sys

import numpy as np
import pytest

from daif_mav.errors import UsageError
from daif_mav.link import lockstep, timebase
from daif_mav.link.linkmodel import LinkDirection, LinkParams, SimClock
from daif_mav.link.proxy import add_link_arguments, link_params_from_args
from daif_mav.link.trace import DelayTrace, bundled_traces, load_trace
from emulator_fixture import collect, running


def _write(tmp_path, text: str, name: str = "t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_rtt_is_halved_ms_scaled_and_comments_skipped(tmp_path):
    tr = load_trace(_write(tmp_path, "# a ping log\nt_ms,rtt_ms\n0,100\n1000,300\n"), loop=False)
    assert tr.delay_at(0.0) == pytest.approx(0.05) and tr.delay_at(1.0) == pytest.approx(0.15)
    assert tr.delay_at(0.5) == pytest.approx(0.10)                      # linear between samples
    one_way = load_trace(_write(tmp_path, "t_s,delay_s\n0,0.2\n2,0.4\n", "o.csv"))
    assert one_way.delay_at(1.0) == pytest.approx(0.3)


def test_loops_holds_and_stretches(tmp_path):
    path = _write(tmp_path, "t_s,delay_s\n0,0.1\n10,0.5\n")
    looped = load_trace(path)
    assert looped.delay_at(15.0) == pytest.approx(looped.delay_at(5.0))   # period 10 s
    once = load_trace(path, loop=False)
    assert once.delay_at(15.0) == pytest.approx(0.5)                      # the last value held
    slow = load_trace(path, stretch=2.0)
    assert slow.delay_at(10.0) == pytest.approx(looped.delay_at(5.0)) and slow.span_s == 20.0


def test_lost_column_drops_what_is_sent_in_its_samples(tmp_path):
    tr = load_trace(_write(tmp_path, "t_s,delay_s,lost\n0,0.1,0\n1,0.1,1\n2,0.1,0\n3,0.1,0\n"))
    assert [tr.lost_at(t) for t in (0.5, 1.0, 1.5, 2.0, 2.5)] == [False, True, True, False, False]


@pytest.mark.parametrize("text, words", [
    ("time,lag\n0,1\n1,2\n", "the header needs one time column"),
    ("t_s,delay_s\n0,0.1\nx,0.2\n", ":3: expected numbers"),
    ("t_s,delay_s\n0,0.1\n0,0.2\n", "strictly increasing"),
    ("t_s,delay_s\n0,0.1\n1,-0.2\n", "delays must be between 0"),
    ("t_s,delay_s\n0,0.1\n", "at least two samples"),
])
def test_bad_traces_are_refused_naming_the_problem(tmp_path, text, words):
    with pytest.raises(ValueError, match=words):
        load_trace(_write(tmp_path, text))
    with pytest.raises(ValueError, match="no such file, and not a bundled trace"):
        load_trace(str(tmp_path / "missing.csv"))


def test_bundled_traces_load_and_are_what_their_generator_makes():
    assert {"starlink-like", "lte-handover-like", "beyond-envelope"} <= set(bundled_traces())
    rtt = load_trace("starlink-like").delay_s * 2.0
    # shaped after the published window: 106-388 ms, median ~151, p99 ~217
    assert 0.10 < rtt.min() < 0.12 and 0.14 < np.median(rtt) < 0.16 and 0.19 < np.percentile(rtt, 99) < 0.23
    assert rtt.max() == pytest.approx(0.388)
    out = subprocess.run([sys.executable, "tools/make_link_traces.py", "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


async def _deliveries(trace: DelayTrace, sends):
    """(item, t_deliver) in delivery-heap order for items offered at the given simulated times."""
    clock = SimClock(1.0, start_mono_s=timebase.monotonic())
    got = []
    d = LinkDirection("down", 0.0, 0.0, 0.0, np.random.default_rng(0), clock,
                      lambda item, t: got.append((item, t)), collections.Counter(), trace=trace)
    for i, t in enumerate(sends):
        d.offer(i, t)
    heap = sorted(d._queue._heap)
    d.close()
    return [(e[3], e[0]) for e in heap]


async def test_a_falling_delay_queues_frames_first_in_first_out():
    """The delay falls from 1 s to 0.1 s within 0.1 s: the second frame would overtake the first;
    in a queue it waits behind it, and with reordering allowed it does overtake."""
    tr = DelayTrace("fall", np.array([0.0, 0.1, 5.0]), np.array([1.0, 0.1, 0.1]), loop=False)
    fifo = await _deliveries(tr, [0.0, 0.1])
    assert [i for i, _ in fifo] == [0, 1] and fifo[1][1] == pytest.approx(1.0)
    free = await _deliveries(tr.with_(fifo=False), [0.0, 0.1])
    assert [i for i, _ in free] == [1, 0] and free[0][1] == pytest.approx(0.2)


def test_link_options_build_traces_both_ways_or_per_direction(tmp_path):
    p = argparse.ArgumentParser()
    add_link_arguments(p)
    link = link_params_from_args(p.parse_args(["--trace", "starlink-like", "--trace-stretch", "2"]))
    assert link.trace_up.name == link.trace_down.name == "starlink-like" and link.trace_up.stretch == 2.0
    own = _write(tmp_path, "t_s,delay_s\n0,0.3\n1,0.3\n")
    link = link_params_from_args(p.parse_args(["--trace", "starlink-like", "--trace-down", own, "--trace-once"]))
    assert link.trace_down.delay_at(0.5) == pytest.approx(0.3) and not link.trace_down.loop
    with pytest.raises(UsageError, match="--trace-stretch must be between"):
        link_params_from_args(p.parse_args(["--trace", "starlink-like", "--trace-stretch", "0"]))


def test_proxy_refuses_a_bad_trace_with_one_line():
    out = subprocess.run([sys.executable, "-m", "daif_mav", "proxy", "udpin:127.0.0.1:0", "udpout:127.0.0.1:9",
                          "--trace", "no-such-trace", "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no-such-trace" in out.stderr and "Traceback" not in out.stderr


def test_lockstep_telemetry_ages_follow_the_trace_exactly():
    """On one simulated clock, every LOCAL_POSITION_NED arrives trace.delay_at(its stamp) after
    it was sampled (within the 1 us float slack), through a step from 50 to 400 ms."""
    tr = DelayTrace("step", np.array([0.0, 1.5, 1.6, 10.0]), np.array([0.05, 0.05, 0.4, 0.4]), loop=False)

    async def fly():
        async with running(link=LinkParams(trace_down=tr), position_rate_hz=50) as (emu, cli):
            got = await collect(cli, 3.0, {"LOCAL_POSITION_NED"})
            return [(rx.msg.time_boot_ms / 1e3, emu.clock.from_mono_ns(rx.rx_ns)) for rx in got]

    rows = lockstep.run(fly())
    stamps = np.array([r[0] for r in rows])
    ages = np.array([r[1] - r[0] for r in rows])
    assert len(rows) > 100 and stamps.min() < 1.4 and stamps.max() > 2.0
    want = np.maximum.accumulate(stamps + np.array([tr.delay_at(s) for s in stamps])) - stamps
    np.testing.assert_allclose(ages, want, atol=2e-3)   # stamps are whole ms of the tick time
    assert ages[stamps < 1.4].max() < 0.06 and ages[stamps > 1.7].min() > 0.39
