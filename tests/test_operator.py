"""The operator is in command (issue 10), on the emulator: a mode change, a landing or a disarm
from a second MAVLink client ends the companion's flight at once; without --arm it tracks only
once the operator has the vehicle airborne; a cold boot is waited for; nothing unbounded leaves.

The operator is a real MAVLink client on the emulator's GCS port (as MAVProxy on PX4 SITL's 14550
or Copter's SERIAL1), the companion's tlog is read back with pymavlink.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink import mavutil

from daif_mav.companion import CompanionConfig
from daif_mav.errors import CompanionError
from daif_mav.companion.flight import MASK_ACCELERATION, MASK_POS_VEL, MASK_VELOCITY, bound_setpoint
from daif_mav.link import mavlink as mav
from daif_mav.link import modes, open_endpoint
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sitl import fly_sitl
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.link import lockstep

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)


async def _operator():
    return await open_endpoint("udpin:127.0.0.1:0", source_system=255, source_component=190)


def _emulator(autopilot, gcs, speedup=4.0, latency_s=0.15, **kw):
    kw.setdefault("arm_delay_s", 1.0)
    return EmulatorConfig(autopilot=autopilot, speedup=speedup, seed=3, sensor_noise=(0.01, 0.01),
                          link=LinkParams(latency_up_s=latency_s, latency_down_s=latency_s),
                          gcs_connect=f"udpout:127.0.0.1:{gcs.local_address[1]}", **kw)


async def _sim_sleep(emu, seconds):
    t0 = emu.now()
    await emu.wait_for(lambda e: e.now() >= t0 + seconds, timeout_s=30)


def _set_mode(op, flavour, name):
    op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                             *modes.set_mode_params(flavour, name), 0, 0, 0, 0))


def _sent_after(tlog, flavour, mode):
    """(messages the companion sent after the first HEARTBEAT showing ``mode``, whether it came)."""
    want = modes.custom_mode(flavour, mode)
    seen, after = False, []
    log = mavutil.mavlink_connection(str(tlog))
    while (m := log.recv_match()) is not None:
        if m.get_type() == "BAD_DATA":
            continue
        if m.get_srcSystem() == 1 and m.get_type() == "HEARTBEAT" and m.custom_mode == want:
            seen = True
        elif seen and m.get_srcSystem() == 245 and m.get_type() in (
                "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "COMMAND_INT"):
            after.append(m.get_type())
    return after, seen


@pytest.mark.parametrize("autopilot,mode", [("px4", "RTL"), ("ardupilot", "LAND")])
def test_operator_mode_change_is_a_takeover(tmp_path, autopilot, mode):
    async def main():
        op = await _operator()
        took = {}

        async def operator(companion, emu):
            while companion.phase != "tracking":
                await asyncio.sleep(0.01)
            await _sim_sleep(emu, 4.0)
            took["hb_interval_s"] = emu.autopilot.streams[mav.MAVLINK_MSG_ID_HEARTBEAT][0]
            _set_mode(op, autopilot, mode)

        cfg = CompanionConfig(arm=True, duration=30.0, quiet=True, tlog=str(tmp_path / "f.tlog")).validate()
        try:
            # 2x: at 4x a host's 0.25 s stall is PX4's 1 s offboard-loss Hold before the operator acts
            f = await asyncio.wait_for(fly_sitl(cfg, _emulator(autopilot, op, speedup=2.0), during=operator), 80)
        finally:
            await op.close()
        return f, took

    f, took = lockstep.run(main())
    m = f.metrics
    assert m["operator_takeover"] is not None, m
    assert m["operator_takeover"]["reason"] == f"mode changed to {mode}", m["operator_takeover"]
    assert 3.5 < m["operator_takeover"]["flight_time_s"] < 5.0, m  # ended there, not at 30 s
    assert m["duration_s"] < 5.0, m
    assert f.companion.phase == "done"
    after, seen = _sent_after(tmp_path / "f.tlog", autopilot, mode)
    assert seen and after == [], after  # not one setpoint, mode or hold command after it
    assert f.emulator.truth().mode == mode  # the operator's mode stands
    # the takeover shows within a telemetry period: HEARTBEAT streams at the telemetry rate
    assert took["hb_interval_s"] == pytest.approx(1.0 / CompanionConfig().rate)


def test_operator_disarm_is_a_takeover(tmp_path):
    async def main():
        op = await _operator()

        async def operator(companion, emu):
            while companion.phase != "tracking":
                await asyncio.sleep(0.01)
            await _sim_sleep(emu, 2.0)
            # force-disarm in the air (21196), as a pilot's kill switch
            op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))

        cfg = CompanionConfig(arm=True, duration=30.0, quiet=True).validate()
        try:
            return await asyncio.wait_for(fly_sitl(cfg, _emulator("px4", op, speedup=2.0), during=operator), 80)
        finally:
            await op.close()

    f = lockstep.run(main())
    assert f.metrics["operator_takeover"]["reason"] == "disarmed", f.metrics
    assert not f.emulator.truth().armed


def test_without_arm_it_tracks_only_once_the_operator_has_it_airborne():
    """ArduPilot: the operator switches to GUIDED and arms; on the ground the companion waits
    (Copter would ignore its setpoints anyway); after the operator's takeoff it tracks."""
    async def main():
        op = await _operator()
        log = {}

        async def operator(companion, emu):
            await _sim_sleep(emu, 2.0)
            _set_mode(op, "ardupilot", "GUIDED")
            await _sim_sleep(emu, 1.0)
            op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            await emu.wait_for(lambda e: e.truth().armed, 10)
            await _sim_sleep(emu, 3.0)
            log["phase_on_ground"] = companion.phase
            log["setpoints_on_ground"] = companion.metrics.setpoints
            op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5.0))
            while companion.phase != "tracking":
                await asyncio.sleep(0.005)
            log["alt_at_start"] = -emu.truth().position[2]

        cfg = CompanionConfig(arm=False, duration=8.0, quiet=True).validate()
        try:
            return await asyncio.wait_for(fly_sitl(cfg, _emulator("ardupilot", op), during=operator), 80), log
        finally:
            await op.close()

    f, log = lockstep.run(main())
    assert log["phase_on_ground"] == "preparing" and log["setpoints_on_ground"] == 0, log
    assert log["alt_at_start"] > 0.5, log
    assert f.metrics["operator_takeover"] is None and f.metrics["duration_s"] > 7.5, f.metrics
    assert f.metrics["rms_cross_track_m"] < 0.35, f.metrics


def test_cold_boot_is_waited_for_beyond_the_connect_timeout():
    """Copter sends no local position until its EKF origin is set (30-40 s after a cold boot):
    --connect-timeout bounds only the wait for the HEARTBEAT; --ready-timeout the rest."""
    async def main():
        op = await _operator()
        cfg = CompanionConfig(arm=True, duration=6.0, quiet=True, connect_timeout=1.0).validate()
        try:
            return await asyncio.wait_for(fly_sitl(cfg, _emulator("ardupilot", op, speedup=6.0, ekf_origin_s=35.0,
                                                                  arm_delay_s=36.0)), 80)
        finally:
            await op.close()

    f = lockstep.run(main())
    assert f.metrics["duration_s"] > 5.5 and f.metrics["operator_takeover"] is None, f.metrics
    assert f.metrics["rms_cross_track_m"] < 0.35, f.metrics


def test_not_ready_in_time_says_what_the_autopilot_waits_for():
    async def main():
        op = await _operator()
        cfg = CompanionConfig(arm=True, duration=6.0, quiet=True, ready_timeout=1.0).validate()
        try:
            await asyncio.wait_for(fly_sitl(cfg, _emulator("ardupilot", op, speedup=1.0, ekf_origin_s=60.0)), 30)
        finally:
            await op.close()

    with pytest.raises(CompanionError, match=r"not ready after --ready-timeout 1 s: still waiting for a position estimate"):
        lockstep.run(main())


@pytest.mark.parametrize("mask,values,limit", [
    (MASK_VELOCITY, [30.0, -40.0, 0.0], 5.0), (MASK_ACCELERATION, [0.0, 9.0, 12.0], 2.5),
    (MASK_POS_VEL, [1.0, 2.0, -5.0, 3.0, 4.0, 12.0], 5.0)])
def test_bound_setpoint_scales_into_the_limit_keeping_direction(mask, values, limit):
    out_mask, out, why = bound_setpoint(mask, np.array(values), 5.0, 2.5)
    part = slice(3, 6) if mask == MASK_POS_VEL else slice(0, 3)
    assert out_mask == mask and why == "clamped"
    assert np.linalg.norm(out[part]) == pytest.approx(limit)
    assert np.allclose(out[part] / np.linalg.norm(out[part]), np.array(values)[part] / np.linalg.norm(values[part]))
    assert bound_setpoint(mask, out, 5.0, 2.5)[2] is None  # within: unchanged


@pytest.mark.parametrize("bad", [[math.nan, 0, 0], [0, math.inf, 0]])
def test_bound_setpoint_turns_non_finite_into_stop(bad):
    assert bound_setpoint(MASK_VELOCITY, np.array(bad), 5.0, 2.5)[2] == "non-finite"
    m, v, _ = bound_setpoint(MASK_POS_VEL, np.array([math.nan, 0, 0, 1, 0, 0]), 5.0, 2.5)
    assert m == MASK_VELOCITY and not v.any()


def test_no_setpoint_leaves_unbounded_whatever_the_controller_says(tmp_path):
    """A controller gone wrong mid-flight (huge, NaN commands): what reaches the link is within
    --max-speed (read back from the tlog), and each case is counted."""
    async def main():
        async def hostile(companion, emu):
            while companion.phase != "tracking":
                await asyncio.sleep(0.01)
            await _sim_sleep(emu, 1.0)
            ctrl, n = companion.flight.ctrl, [0]
            honest = ctrl.step

            def step(*a):
                n[0] += 1
                u = honest(*a)
                return [u * 1e3, np.full(3, np.nan), u][n[0] % 3]

            ctrl.step = step

        cfg = CompanionConfig(arm=True, duration=6.0, quiet=True, controller="daif+", max_speed=2.0,
                              tlog=str(tmp_path / "f.tlog")).validate()
        op = await _operator()
        try:
            return await asyncio.wait_for(fly_sitl(cfg, _emulator("px4", op, speedup=2.0), during=hostile), 80)
        finally:
            await op.close()

    f = lockstep.run(main())
    m = f.metrics
    assert m["setpoints_clamped"] > 50 and m["setpoints_nonfinite"] > 50, m
    log = mavutil.mavlink_connection(str(tmp_path / "f.tlog"))
    speeds = []
    while (msg := log.recv_match(type="SET_POSITION_TARGET_LOCAL_NED")) is not None:
        speeds.append(math.sqrt(msg.vx ** 2 + msg.vy ** 2 + msg.vz ** 2))
    assert len(speeds) > 200 and max(speeds) <= 2.0 + 1e-5, max(speeds)


def test_horizon_never_below_the_round_trip_and_jumps_are_events(monkeypatch):
    """The predictor's horizon (age + uplink) cannot fall below the measured round trip, whatever
    the clock fit says of a sample's age; a sudden change is logged as an event."""
    import io
    import time as _time
    import types

    from daif_mav.companion import control
    from daif_mav.companion.vehicle import Vehicle

    now = _time.monotonic_ns()
    monkeypatch.setattr(control, "timebase", types.SimpleNamespace(monotonic_ns=lambda: now,
                                                                  monotonic=lambda: now / 1e9,
                                                                  is_virtual=lambda: False))
    out = io.StringIO()
    c = Vehicle(CompanionConfig(quiet=True).validate(), out=out)
    off = 5_000_000_000
    for k in range(20):  # 300 ms round trips, remote clock = local + 5 s
        t = now - (20 - k) * 100_000_000
        ts1 = c.clock.request(t)
        assert c.clock.add(ts1, t + 150_000_000 + off, t + 300_000_000)
    t_remote_now = (now + off) / 1e9
    age, h = c.control.horizon(t_remote_now - 0.17)          # a sample 170 ms old: 170 + 150 ms
    assert h == pytest.approx(0.32, abs=1e-6) and c.counters["horizon_floored"] == 0
    age, h = c.control.horizon(t_remote_now + 1.0)           # "from the future": a broken fit
    assert age == 0.0 and h == pytest.approx(c.clock.rtt_s) and c.counters["horizon_floored"] == 1
    assert "delay estimate jumped" not in out.getvalue()  # 300 ms floor: no change worth an event
    age, h = c.control.horizon(t_remote_now - 1.0)           # 1 s old: the horizon jumps up
    assert h == pytest.approx(1.15, abs=1e-6)
    assert "delay estimate jumped: horizon 320 -> 1150 ms" in out.getvalue()


def test_operator_mode_change_while_the_companion_is_still_arming_is_a_takeover():
    """With --arm the companion commands the vehicle from its first command: the operator's
    LOITER while Copter still refuses to arm ends the run; no arm command follows it."""
    async def main():
        op = await _operator()

        async def operator(companion, emu):
            await emu.wait_for(lambda e: e.counters().get("arm_refused", 0) >= 2, 20)
            _set_mode(op, "ardupilot", "LOITER")

        cfg = CompanionConfig(arm=True, duration=10.0, quiet=True).validate()
        try:
            f = await asyncio.wait_for(fly_sitl(cfg, _emulator("ardupilot", op, arm_delay_s=30.0), during=operator), 60)
        finally:
            await op.close()
        return f

    f = lockstep.run(main())
    assert f.metrics["operator_takeover"]["reason"] == "mode changed to LOITER", f.metrics
    assert f.metrics["operator_takeover"]["flight_time_s"] is None
    refused = f.emulator.counters()["arm_refused"]
    assert not f.emulator.truth().armed and f.emulator.truth().mode == "LOITER"
    assert refused >= 2
