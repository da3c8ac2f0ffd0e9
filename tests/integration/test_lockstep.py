"""Lockstep (issue 21): one simulated clock for a loopback flight, shared by the emulator and
the companion; the same seed gives the same flight, byte for byte, whatever the host's load."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import subprocess
import sys
import time

import pytest

from daif_mav.companion import CompanionConfig
from daif_mav.link import lockstep, open_endpoint, timebase
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sim.plants import Disturbance
from daif_mav.sitl import fly_sitl

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo: the script imports tests.*
#: a document's host figures: the only keys two runs of one seed may differ in
HOST_WORDS = ("latency", "cpu", "host")


def without_host_figures(doc):
    if isinstance(doc, dict):
        return {k: without_host_figures(v) for k, v in doc.items() if not any(w in k for w in HOST_WORDS)}
    if isinstance(doc, list):
        return [without_host_figures(v) for v in doc]
    return doc


# -- the loop ------------------------------------------------------------------------------
def test_clock_jumps_to_the_next_timer_and_keeps_order():
    order = []

    async def main():
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        loop.call_later(2.0, order.append, "b")
        loop.call_later(1.0, order.append, "a")
        loop.call_soon(order.append, "now")
        await asyncio.sleep(3600.0)  # an hour of simulated time
        return loop.time() - t0, timebase.monotonic_ns(), timebase.unix_ns(), loop.clock.elapsed_s

    wall0 = time.perf_counter()
    dt, mono_ns, unix_ns, elapsed = lockstep.run(main())
    assert time.perf_counter() - wall0 < 5.0
    assert dt == pytest.approx(3600.0, abs=1e-6) and elapsed == pytest.approx(3600.0, abs=1e-6)
    assert order == ["now", "a", "b"]
    assert mono_ns == timebase.VIRTUAL_MONOTONIC_START_NS + 3600 * 10**9
    assert unix_ns == timebase.VIRTUAL_UNIX_START_NS + 3600 * 10**9
    assert timebase.clock() is timebase.REAL  # outside the loop: the host's clock


def test_udp_is_in_process_ordered_and_its_ports_are_the_same_every_run():
    async def main():
        a = await open_endpoint("udpin:127.0.0.1:0")
        b = await open_endpoint(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=7)
        from daif_mav.link import mavlink as mav
        for i in range(5):
            b.send(mav.MAVLink_timesync_message(0, i + 1))
        got = [await a.recv(1.0) for _ in range(5)]
        with pytest.raises(OSError, match="in use"):
            await open_endpoint(f"udpin:127.0.0.1:{a.local_address[1]}")
        with pytest.raises(OSError, match="UDP only"):
            await open_endpoint("tcpin:127.0.0.1:0")
        ports = (a.local_address[1], b.local_address[1])
        await a.close()
        await b.close()
        return [rx.msg.ts1 for rx in got], {rx.rx_ns for rx in got}, ports

    first = lockstep.run(main())
    second = lockstep.run(main())
    ts, stamps, ports = first
    assert ts == [1, 2, 3, 4, 5]       # sending order
    assert len(stamps) == 1            # all received at the instant they were sent
    assert first == second             # ports and stamps too: nothing of the host's


# -- flights -------------------------------------------------------------------------------
def _flight(tlog: str, seed: int = 3, duration_s: float = 8.0):
    cfg = CompanionConfig(controller="daif", setpoint="velocity", arm=True, duration=duration_s,
                          quiet=True, autopilot="px4", tlog=tlog).validate()
    emu = EmulatorConfig(autopilot="px4", seed=seed, sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                         link=LinkParams(latency_up_s=0.12, latency_down_s=0.12, jitter_s=0.02,
                                         loss_up=0.02, loss_down=0.02),
                         disturbances=[Disturbance(12.0, 13.0, (-1.0, 1.0, 0.0))])
    return lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu), 300.0))


_SCRIPT = """
import json, sys
from tests.integration.test_lockstep import _flight
f = _flight(sys.argv[1])
print(json.dumps(f.metrics))
"""


def test_same_seed_same_flight_byte_for_byte(tmp_path):
    """Twice here, once in another process (another hash seed) with a busy loop beside it: the
    same tlog bytes and the same metrics, host figures aside; another seed differs."""
    docs, digests = [], []
    for k in range(2):
        path = tmp_path / f"f{k}.tlog"
        docs.append(_flight(str(path)).metrics)
        digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        path = tmp_path / "other.tlog"
        env = dict(os.environ, PYTHONHASHSEED="12345")
        out = subprocess.run([sys.executable, "-c", _SCRIPT, str(path)], cwd=ROOT,
                             capture_output=True, text=True, env=env, timeout=300)
    finally:
        busy.kill()
        busy.wait()
    assert out.returncode == 0, out.stderr[-2000:]
    docs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
    assert digests[0] == digests[1] == digests[2]
    assert without_host_figures(docs[0]) == without_host_figures(docs[1]) == without_host_figures(docs[2])
    assert docs[0]["rms_cross_track_m"] is not None and docs[0]["telemetry_received"] > 300
    # the host figures are measured (a step's CPU time), never a fake 0
    assert all(d["loop_latency_ms_p50"] > 0 for d in docs)
    other = tmp_path / "seed4.tlog"
    doc4 = _flight(str(other), seed=4).metrics
    assert other.read_bytes() != (tmp_path / "f0.tlog").read_bytes()
    assert doc4["rms_cross_track_m"] != docs[0]["rms_cross_track_m"]


def test_nothing_on_the_flight_path_reads_the_host_clock(monkeypatch, tmp_path):
    """During a lockstep flight no daif_mav code reads the host's wall or monotonic clock (or
    sleeps): every time source goes through the loop's clock. Host figures (CPU time) may."""
    readers: dict = {}

    def spy(name, real):
        def read(*args):
            mod = sys._getframe(1).f_globals.get("__name__", "")
            if mod.startswith("daif_mav") and mod != "daif_mav.link.timebase":
                readers.setdefault(f"{mod}: time.{name}", 0)
                readers[f"{mod}: time.{name}"] += 1
            return real(*args)
        return read

    for name in ("time", "time_ns", "monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns", "sleep"):
        monkeypatch.setattr(time, name, spy(name, getattr(time, name)))
    flight = _flight(str(tmp_path / "spy.tlog"), duration_s=4.0)
    assert flight.metrics["telemetry_received"] > 100  # a flight did run
    assert readers == {}


# -- the commands ----------------------------------------------------------------------------
@pytest.mark.parametrize("argv, words", [
    (["demo", "--lockstep", "--speedup", "2"], "--speedup and --lockstep exclude each other"),
    (["demo", "--lockstep", "--viewer", "spawn"], "not with --lockstep"),
    (["sweep", "--companion", "--mismatch", "0.5", "--out", "x"], "--mismatch is for the batched sweep"),
    (["sweep", "--companion", "--delays", "0.1,abc", "--out", "x"], "--delays must be comma-separated numbers"),
    (["sweep", "--companion", "--seeds", "0", "--out", "x"], "--seeds must be a count >= 1"),
    (["sweep", "--companion", "--controllers", "daif,nope", "--out", "x"], "--controllers must be from"),
])
def test_bad_lockstep_options_are_one_line_errors(argv, words, capsys):
    from daif_mav.cli import main
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and "\n" not in err, err


def test_companion_sweep_flies_the_grid_in_parallel_processes(tmp_path, capsys):
    """2 controllers x 1 latency x 2 seeds of 7 s (5 s of settling), on 2 processes: a row per flight, the table,
    and the same seed the same figures in a process of its own (lockstep)."""
    from daif_mav.cli import main
    from daif_mav.sim.companion_sweep import Run, fly

    assert main(["sweep", "--companion", "--controllers", "daif,pi", "--delays", "0.2", "--seeds", "2",
                 "--duration", "7", "--workers", "2", "--no-progress", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "200 ms each way" in text and "4 companion flights" in text and "0 failed" in text, text
    doc = json.loads((tmp_path / "companion_sweep.json").read_text())
    rows = {(r["controller"], r["seed"]): r for r in doc["runs"]}
    assert set(rows) == {("daif", 0), ("daif", 1), ("pi", 0), ("pi", 1)}
    assert all(r["error"] is None and r["rms_cross_track_m"] is not None for r in rows.values())
    assert rows[("daif", 0)]["rms_cross_track_m"] != rows[("daif", 1)]["rms_cross_track_m"]
    again = fly(Run("daif", 0.2, 1, 7.0))
    assert again == rows[("daif", 1)]
    assert doc["host_sim_s_per_wall_s"] > 0
