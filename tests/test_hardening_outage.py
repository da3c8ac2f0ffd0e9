"""Outages with real processes: the emulator killed and restarted under a running companion,
and the companion SIGKILLed under a running emulator."""

import asyncio
import io
import sys

import numpy as np
import pytest
from pymavlink import mavutil

from daif_mav.companion import Companion, CompanionConfig
from daif_mav.link import free_udp_port
from hostile import spy_when_ready
from daif_mav.sim.emulator.emulator import Emulator, EmulatorConfig

# real sockets / processes: not lockstep; wall timeouts generous for a busy host (load 10 seen)
pytestmark = [pytest.mark.wallclock, pytest.mark.timeout(300)]

SPEEDUP = 4.0


async def _until(predicate, timeout_s: float, what: str, poll_s: float = 0.01) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        assert loop.time() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        await asyncio.sleep(poll_s)


async def _spawn(*args):
    return await asyncio.create_subprocess_exec(sys.executable, "-m", "daif_mav", *args,
                                                stdout=asyncio.subprocess.DEVNULL,
                                                stderr=asyncio.subprocess.PIPE)


async def _kill(proc):
    if proc.returncode is None:
        proc.kill()
    await proc.wait()


async def test_emulator_killed_and_restarted_the_companion_holds_then_yields_to_the_new_boot():
    port = free_udp_port()
    sim_args = ("sim", "--connect", f"udpout:127.0.0.1:{port}", "--speedup", str(SPEEDUP),
                "--arm-delay", "1", "--latency", "0.05", "--quiet")
    cfg = CompanionConfig(connect=f"udpin://127.0.0.1:{port}", arm=True, duration=300.0,
                          quiet=True).validate()
    out = io.StringIO()
    comp = Companion(cfg, out=out)
    task = asyncio.create_task(comp.run())
    sim = await _spawn(*sim_args)
    try:
        spy = await asyncio.wait_for(spy_when_ready(comp), 30)
        v = comp.vehicle
        await _until(lambda: v.phase == "tracking" and v.telemetry.last_t_s - v.t_track0 > 5.0,
                     30, "5 s of tracking")
        await _kill(sim)                                          # SIGKILL
        await _until(lambda: v.failsafe, 5, "the companion's no-telemetry failsafe")
        sent = comp.metrics.setpoints
        await asyncio.sleep(0.3)
        assert comp.metrics.setpoints > sent + 3                 # still streaming zero velocity
        sim = await _spawn(*sim_args)                            # a new boot, same port
        # the new boot is disarmed, in HOLD: the flight is over and the companion must not fight
        # it (nor arm it again): it ends the run as a takeover and sends nothing more
        await asyncio.wait_for(task, 30)
        m = task.result()
        assert m["operator_takeover"] is not None, m
        assert m["operator_takeover"]["reason"] in ("disarmed", "mode changed to HOLD", "landed"), m
        assert comp.phase == "done"
        log = out.getvalue()
        assert "no telemetry" in log and "operator takeover" in log, log
        spy.check()
    finally:
        if not task.done():
            task.cancel()
        await _kill(sim)


async def test_companion_sigkilled_the_emulator_holds_and_the_tlog_is_readable(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "companion.tlog"
    proc = await _spawn("companion", "--connect", f"udpin://127.0.0.1:{port}", "--arm",
                        "--duration", "300", "--quiet", "--tlog", str(tlog))
    emu = Emulator(EmulatorConfig(connect=f"udpout:127.0.0.1:{port}", speedup=SPEEDUP,
                                  arm_delay_s=1.0))
    await emu.start()
    try:
        await emu.wait_for(lambda e: e.truth().mode == "OFFBOARD", 120)
        t_off = emu.now()
        await emu.wait_for(lambda e: e.now() > t_off + 4.0, 30)
        await _kill(proc)
        t_kill = emu.now()
        await emu.wait_for(lambda e: e.truth().mode != "OFFBOARD", 15)
        t_failsafe = emu.now()
        tr = emu.truth()
        assert tr.mode == "HOLD" and tr.armed
        assert emu.counters()["failsafe.offboard_loss"] >= 1
        assert 0.9 <= t_failsafe - t_kill <= 1.2                # COM_OF_LOSS_T = 1 s
        await emu.wait_for(lambda e: e.now() > t_failsafe + 3.0, 15)
        tr = emu.truth()
        assert tr.mode == "HOLD" and not tr.on_ground and -tr.position[2] > 4.0
        assert np.linalg.norm(tr.velocity) < 0.3               # holding position
    finally:
        await _kill(proc)
        await emu.stop()
    log = mavutil.mavlink_connection(str(tlog))
    types = {}
    while (m := log.recv_msg()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    assert types.get("SET_POSITION_TARGET_LOCAL_NED", 0) > 50, types
    assert types.get("LOCAL_POSITION_NED", 0) > 100 and types.get("HEARTBEAT", 0) > 3, types
