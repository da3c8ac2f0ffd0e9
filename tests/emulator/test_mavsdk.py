"""A real MAVSDK v4 client flies `daif-mav sim` (a subprocess) on loopback."""

from __future__ import annotations

import asyncio
import csv
import os
import signal
import subprocess
import sys
import time

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from daif_mav.link import free_udp_port

pytestmark = [pytest.mark.timeout(60), pytest.mark.wallclock]



async def poll(fn, pred, timeout_s: float, every_s: float = 0.05):
    """Call the async ``fn`` until ``pred(value)``; return the value (bounded wait)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = await fn()
        if pred(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s; last value {value}")
        await asyncio.sleep(every_s)


async def poll_held(fn, pred, hold_s: float, timeout_s: float, every_s: float = 0.05):
    """Like ``poll``, but ``pred`` must hold on every sample for ``hold_s`` running: a braking
    aircraft's speed passes through zero before Hold pulls it back to the hold point."""
    deadline, since = time.monotonic() + timeout_s, None
    while True:
        value = await fn()
        now = time.monotonic()
        since = (since or now) if pred(value) else None
        if since is not None and now - since >= hold_s:
            return value
        if now > deadline:
            raise AssertionError(f"timed out after {timeout_s} s; last value {value}")
        await asyncio.sleep(every_s)


def read_truth(path):
    with open(path) as f:
        return [row for row in csv.DictReader(f)]


@pytest.mark.parametrize("latency_s", [0.0, 0.15])
async def test_mavsdk_offboard_velocity_flight(tmp_path, latency_s):
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "daif_mav", "sim", "--connect", f"udpout:127.0.0.1:{port}",
         "--latency", str(latency_s), "--truth", str(truth), "--quiet", "--duration", "50"],
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    try:
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None, "MAVSDK found no autopilot"
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            pv = await poll(tel.position_velocity_ned, lambda v: v.position.north_m == v.position.north_m, 5)
            assert abs(pv.position.north_m) < 0.01 and abs(pv.velocity.north_m_s) < 0.01
            await poll(tel.flight_mode, lambda m: m == FlightMode.HOLD, 5)
            health = await poll(tel.health, lambda h: h.is_armable, 5)  # SYS_STATUS bits
            assert health.is_local_position_ok and health.is_gyrometer_calibration_ok

            await act.arm()
            await act.takeoff()
            await poll(tel.position_velocity_ned, lambda v: v.position.down_m < -2.2, 15)
            await poll(tel.flight_mode, lambda m: m == FlightMode.HOLD, 5)  # takeoff done

            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.start()
            start = await tel.position_velocity_ned()
            t0 = time.monotonic()
            await off.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0))
            await poll(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, 3)
            await asyncio.sleep(max(0.0, 3.0 - (time.monotonic() - t0)))
            end = await tel.position_velocity_ned()
            dn = end.position.north_m - start.position.north_m
            de = end.position.east_m - start.position.east_m
            # 3 s at (2, -1) m/s, less what the link (2 x latency) and the loop (0.05 s dead
            # time + 0.25 s lag) eat: the expected seen displacement is v * (3 - 2L - 0.3)
            lost_s = 2 * latency_s + 0.3
            assert dn == pytest.approx(2.0 * (3.0 - lost_s), abs=0.5)
            assert de == pytest.approx(-1.0 * (3.0 - lost_s), abs=0.3)
            assert end.velocity.north_m_s == pytest.approx(2.0, abs=0.15)
            assert end.velocity.east_m_s == pytest.approx(-1.0, abs=0.15)
            assert abs(end.position.down_m - start.position.down_m) < 0.2

            await off.stop()  # MAVSDK switches to Hold
            await poll(tel.flight_mode, lambda m: m == FlightMode.HOLD, 5)
            await poll_held(tel.position_velocity_ned,
                            lambda v: abs(v.velocity.north_m_s) < 0.2 and abs(v.velocity.east_m_s) < 0.2,
                            1.0, 10)
            assert await tel.armed()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert rc == 0  # SIGTERM: a clean stop
    rows = read_truth(truth)
    assert rows[-1]["mode"] == "HOLD" and rows[-1]["armed"] == "1"
    offboard = [r for r in rows if r["mode"] == "OFFBOARD"]
    assert offboard, "the truth never saw OFFBOARD"
    vmax = max(float(r["vx_m_s"]) for r in offboard)
    assert vmax == pytest.approx(2.0, abs=0.1)
    last = rows[-1]
    assert abs(float(last["vx_m_s"])) < 0.2 and abs(float(last["vy_m_s"])) < 0.2


async def test_mavsdk_ardupilot_flavour_guided_flight():
    """ArduPilot flavour, in process: arming refused until the arm delay, GUIDED takeoff,
    MAVSDK offboard (= GUIDED velocity), stop -> BRAKE; telemetry only once asked for."""
    from daif_mav.sim.emulator import Emulator, EmulatorConfig

    port = free_udp_port()
    emu = Emulator(EmulatorConfig(connect=f"udpout:127.0.0.1:{port}", autopilot="ardupilot",
                                  arm_delay_s=4.0, speedup=2.0))  # MAVSDK copes with 2x
    await emu.start()
    try:
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=10.0)
            assert system is not None
            tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            await tel.set_rate_position_velocity_ned(20.0)  # SET_MESSAGE_INTERVAL
            await poll(tel.position_velocity_ned, lambda v: v.position.down_m == 0.0, 5)
            assert emu.now() < 4.0
            with pytest.raises(ActionError):
                await act.arm()
            assert emu.counters()["arm_refused"] >= 1

            async def try_arm():
                try:
                    await act.arm()
                    return True
                except ActionError:
                    return False

            await poll(try_arm, bool, 8, every_s=0.5)
            assert emu.now() >= 4.0
            await act.set_takeoff_altitude(3.0)
            await act.takeoff()
            await emu.wait_for(lambda e: e.truth().position[2] < -2.9, 10)
            await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await off.start()
            await off.set_velocity_ned(VelocityNedYaw(0.0, 1.5, 0.0, 90.0))
            await emu.wait_for(lambda e: e.truth().velocity[1] > 1.45, 6)
            tr = emu.truth()
            assert tr.mode == "GUIDED" and abs(tr.velocity[0]) < 0.05
            await off.stop()
            await emu.wait_for(lambda e: e.truth().mode == "BRAKE", 5)
            await emu.wait_for(lambda e: abs(e.truth().velocity[1]) < 0.1, 6)
    finally:
        await emu.stop()
