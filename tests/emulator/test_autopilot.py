"""Autopilot behaviour of the emulator, PX4 and ArduPilot flavours, seen by a pymavlink-codec
client on loopback; malformed input; the CLI."""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket

import numpy as np
import pytest

from daif_mav.cli import main as cli_main
from daif_mav.link import mavlink as mav
from daif_mav.link import open_endpoint
from daif_mav.sim.emulator.emulator import Emulator, EmulatorConfig
from daif_mav.sim.emulator.flavours import px4_custom_mode
from daif_mav.link.linkmodel import LinkParams
from tests.emulator_fixture import running as _running
from daif_mav.link import timebase
from tests.emulator_fixture import lockstep_test

pytestmark = pytest.mark.timeout(60)

VEL_MASK = 0x09C7  # MAVSDK's velocity-NED type_mask
ACC_MASK = 0x0C3F
POS_MASK = 0x0DF8  # position only



def running(**cfg):
    return _running(wait_heartbeat=True, **cfg)


async def command(cli, cmd, *params, target=(1, 1), timeout_s=3.0, seen=None) -> int:
    """Send a COMMAND_LONG, return the ACK's result; messages before the ACK go to ``seen``."""
    p = list(params) + [0.0] * (7 - len(params))
    cli.send(cli.mav.command_long_encode(target[0], target[1], cmd, 0, *p))
    seen = [] if seen is None else seen

    def is_ack(m):
        seen.append(m)
        return m.get_type() == "COMMAND_ACK" and m.command == cmd

    rx = await cli.recv_match(is_ack, timeout_s)
    return rx.msg.result


def setpoint(cli, mask, x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, ax=0.0, ay=0.0, az=0.0,
             frame=mav.MAV_FRAME_LOCAL_NED, yaw=0.0):
    cli.send(cli.mav.set_position_target_local_ned_encode(0, 1, 1, frame, mask, x, y, z, vx, vy,
                                                         vz, ax, ay, az, yaw, 0.0))


@contextlib.asynccontextmanager
async def streaming(cli, emu, mask, every_sim_s=0.05, **fields):
    """Stream a setpoint at 1/every_sim_s Hz of simulated time while the block runs."""
    async def pump():
        while True:
            setpoint(cli, mask, **fields)
            await asyncio.sleep(every_sim_s / emu.config.speedup)

    task = asyncio.ensure_future(pump())
    await asyncio.sleep(0)
    try:
        yield
    finally:
        task.cancel()


async def heartbeat(cli):
    return (await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)).msg


async def until(emu, pred, timeout_s=10.0):
    await emu.wait_for(lambda e: pred(e.truth()), timeout_s)
    return emu.truth()


# ----------------------------------------------------------------------------------- PX4
@lockstep_test
async def test_px4_heartbeat_modes_offboard_rules_and_failsafe():
    async with running(speedup=4, setpoint_timeout_s=0.5) as (emu, cli):
        hb = await heartbeat(cli)
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == px4_custom_mode(4, 3) == 50593792  # boots in Hold
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        # OFFBOARD without a setpoint stream is refused
        assert await command(cli, 176, 129, 6) == mav.MAV_RESULT_TEMPORARILY_REJECTED
        assert await command(cli, 400, 1) == mav.MAV_RESULT_ACCEPTED
        assert await command(cli, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
        tr = await until(emu, lambda t: t.mode == "HOLD" and t.position[2] < -2.3)
        assert tr.position[2] == pytest.approx(-2.5, abs=0.15)  # NaN altitude -> 2.5 m
        async with streaming(cli, emu, VEL_MASK, vx=1.0, vy=0.5):
            await asyncio.sleep(0.3 / 4)
            assert await command(cli, 176, 129, 6) == 0
            hb = await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT"
                                      and m.custom_mode == 393216, 3)
            assert hb.msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            tr = await until(emu, lambda t: t.velocity[0] > 0.95)
            assert tr.velocity[1] == pytest.approx(0.5, abs=0.05)
        # stream stops: Hold after COM_OF_LOSS_T = 0.5 s (simulated)
        t_stop = emu.now()
        tr = await until(emu, lambda t: t.mode == "HOLD")
        assert tr.t_s - t_stop == pytest.approx(0.5 + 0.05, abs=0.15)
        assert emu.counters()["failsafe.offboard_loss"] == 1
        await until(emu, lambda t: np.linalg.norm(t.velocity) < 0.05)


@lockstep_test
async def test_px4_commands_params_streams_duplicates():
    async with running(speedup=2) as (emu, cli):
        assert await command(cli, 31999) == mav.MAV_RESULT_UNSUPPORTED
        # not addressed to us: no answer
        cli.send(cli.mav.command_long_encode(1, 100, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        # a retried arm (same params) is answered twice but acted on once
        for _ in range(2):
            cli.send(cli.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        acks = [await cli.recv_match(lambda m: m.get_type() == "COMMAND_ACK", 3) for _ in range(2)]
        assert [a.msg.result for a in acks] == [0, 0]
        assert all(a.msg.target_system == 255 and a.msg.target_component == 190 for a in acks)
        c = emu.counters()
        assert c["arms"] == 1 and c["commands_duplicate"] == 1 and c["ignored.not_for_us"] == 1
        # AUTOPILOT_VERSION on request (MAVSDK asks on connect)
        assert await command(cli, 512, 148) == 0
        av = (await cli.recv_match(lambda m: m.get_type() == "AUTOPILOT_VERSION", 3)).msg
        assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert await command(cli, 512, 242) == 0
        await cli.recv_match(lambda m: m.get_type() == "HOME_POSITION", 3)
        # parameters
        cli.send(cli.mav.param_request_list_encode(1, 1))
        first = (await cli.recv_match(lambda m: m.get_type() == "PARAM_VALUE", 3)).msg
        names = {first.param_id}
        for _ in range(first.param_count - 1):
            names.add((await cli.recv_match(lambda m: m.get_type() == "PARAM_VALUE", 3)).msg.param_id)
        assert "COM_OF_LOSS_T" in names and len(names) == first.param_count
        cli.send(cli.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.0, mav.MAV_PARAM_TYPE_REAL32))
        pv = (await cli.recv_match(lambda m: m.get_type() == "PARAM_VALUE", 3)).msg
        assert pv.param_id == "COM_OF_LOSS_T" and pv.param_value == 2.0
        assert emu.autopilot.setpoint_timeout_s == 2.0
        cli.send(cli.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
        pv = (await cli.recv_match(lambda m: m.get_type() == "PARAM_VALUE", 3)).msg
        assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_value == pytest.approx(2.5)
        # SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED at 50 Hz (simulated)
        assert await command(cli, 511, 32, 20000) == 0
        await cli.recv_match(lambda m: m.get_type() == "LOCAL_POSITION_NED", 3)
        stamps = []
        while len(stamps) < 40:
            m = (await cli.recv_match(lambda m: m.get_type() == "LOCAL_POSITION_NED", 3)).msg
            stamps.append(m.time_boot_ms)
        assert np.median(np.diff(stamps)) == pytest.approx(20, abs=1)
        assert await command(cli, 511, 32, -1) == 0  # disable
        assert await command(cli, 511, 9999, 1000) == mav.MAV_RESULT_DENIED
        # TIMESYNC request answered with the boot clock; PING answered
        cli.send(cli.mav.timesync_encode(0, 42))
        ts = (await cli.recv_match(lambda m: m.get_type() == "TIMESYNC" and m.ts1 == 42, 3)).msg
        assert ts.tc1 == pytest.approx(emu.now() * 1e9, abs=0.2e9)
        cli.send(cli.mav.ping_encode(123, 7, 0, 0))
        ping = (await cli.recv_match(lambda m: m.get_type() == "PING", 3)).msg
        assert ping.seq == 7 and ping.target_system == 255
        # EXTENDED_SYS_STATE and GLOBAL_POSITION_INT around the home
        es = (await cli.recv_match(lambda m: m.get_type() == "EXTENDED_SYS_STATE", 3)).msg
        assert es.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        gp = (await cli.recv_match(lambda m: m.get_type() == "GLOBAL_POSITION_INT", 3)).msg
        assert gp.lat == round(47.397742e7) and gp.alt == 488000 and gp.relative_alt == 0
        ss = (await cli.recv_match(lambda m: m.get_type() == "SYS_STATUS", 3)).msg
        assert ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
        assert not ss.onboard_control_sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK


@lockstep_test
async def test_px4_body_frame_velocity_yaw_and_land():
    async with running(speedup=5) as (emu, cli):
        assert await command(cli, 400, 1) == 0
        assert await command(cli, 22, 0, 0, 0, 0, 0, 0, 488.0 + 4.0) == 0  # AMSL: 4 m up
        await until(emu, lambda t: t.mode == "HOLD" and t.position[2] < -3.9)
        async with streaming(cli, emu, VEL_MASK, yaw=math.pi / 2):  # hover, turn to face east
            await asyncio.sleep(0.1 / 5)
            assert await command(cli, 176, 1, 6) == 0
            await until(emu, lambda t: abs(t.yaw_rad - math.pi / 2) < 0.01)
        async with streaming(cli, emu, VEL_MASK, vx=1.5, yaw=math.pi / 2,
                             frame=mav.MAV_FRAME_BODY_NED):  # forward = east
            tr = await until(emu, lambda t: t.velocity[1] > 1.45)
        assert abs(tr.velocity[0]) < 0.05 and abs(tr.velocity[2]) < 0.05
        assert await command(cli, 21) == 0
        tr = await until(emu, lambda t: t.on_ground, 15)
        assert tr.mode == "LAND"
        await cli.recv_match(lambda m: m.get_type() == "EXTENDED_SYS_STATE"
                             and m.landed_state == mav.MAV_LANDED_STATE_LANDING, 3)
        await cli.recv_match(lambda m: m.get_type() == "EXTENDED_SYS_STATE"
                             and m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, 3)
        await until(emu, lambda t: not t.armed, 10)  # auto-disarm after touchdown


# ------------------------------------------------------------------------------ ArduPilot
@lockstep_test
async def test_ardupilot_streams_arming_guided_and_timeout():
    async with running(autopilot="ardupilot", arm_delay_s=6.0, speedup=4) as (emu, cli):
        hb = await heartbeat(cli)
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0
        got = {rx.msg.get_type() for rx in await _collect(cli, 0.5)}
        assert got <= {"HEARTBEAT", "TIMESYNC"}, got  # nothing else until asked
        assert await command(cli, 511, 32, 20000) == 0
        await cli.recv_match(lambda m: m.get_type() == "LOCAL_POSITION_NED", 3)
        # arming refused with a reason until arm_delay_s of simulated time
        assert emu.now() < 6.0
        seen = []
        assert await command(cli, 400, 1, seen=seen) == mav.MAV_RESULT_FAILED
        texts = [m.text for m in seen if m.get_type() == "STATUSTEXT"]
        assert texts == ["PreArm: Need Position Estimate"]
        # setpoints outside GUIDED are silently ignored
        setpoint(cli, VEL_MASK, vx=1.0)
        assert await command(cli, 176, 1, 4) == 0  # GUIDED (accepted while disarmed)
        hb = await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == 4, 3)
        assert emu.counters()["ignored.setpoint_wrong_mode"] >= 1
        assert await command(cli, 22, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_FAILED  # disarmed
        await emu.wait_for(lambda e: e.now() > 6.0, 5)
        assert await command(cli, 400, 1) == 0
        assert await command(cli, 22, 0, 0, 0, 0, 0, 0, 3.0) == 0
        await until(emu, lambda t: t.position[2] < -2.9, 15)
        # a velocity step: ~0.28 s dead time + 0.4 s lag after delivery
        t_send = emu.now()
        async with streaming(cli, emu, 0x0DC7, vx=1.0):
            await until(emu, lambda t: t.t_s > t_send + 2.0)
        tr = emu.truth()
        assert tr.velocity[0] == pytest.approx(1.0, abs=0.05)
        # stream stopped: the last velocity keeps acting for GUID_TIMEOUT = 3 s, then stop
        t_stop = emu.now()
        await until(emu, lambda t: t.t_s > t_stop + 2.5)
        assert emu.truth().velocity[0] == pytest.approx(1.0, abs=0.05)
        tr = await until(emu, lambda t: abs(t.velocity[0]) < 0.05, 10)
        assert emu.counters()["setpoint_timeouts"] == 1 and tr.mode == "GUIDED"
        assert tr.t_s - t_stop < 3.0 + 2.0


@lockstep_test
async def test_ardupilot_velocity_step_response_matches_field_notes():
    """1 m/s step: 63% at ~0.68 s, 90% at ~1.2 s after the setpoint reached the autopilot."""
    async with running(autopilot="ardupilot", arm_delay_s=0, speedup=4) as (emu, cli):
        assert await command(cli, 176, 1, 4) == 0
        assert await command(cli, 400, 1) == 0
        assert await command(cli, 22, 0, 0, 0, 0, 0, 0, 2.0) == 0
        await until(emu, lambda t: t.position[2] < -1.95 and abs(t.velocity[2]) < 0.05, 15)
        rec = []

        def record(e):  # called after every main-loop wake-up; never done
            rec.append(e.truth())
            return False

        recorder = asyncio.ensure_future(emu.wait_for(record, timeout_s=None))
        t0 = emu.now()  # no link delay: the first setpoint reaches the autopilot now
        async with streaming(cli, emu, 0x0DC7, vx=1.0):
            await until(emu, lambda t: t.t_s > t0 + 2.0)
        recorder.cancel()
        ts = np.array([r.t_s for r in rec]) - t0
        v = np.array([r.velocity[0] for r in rec])

        def time_to(frac):
            return ts[np.argmax(v >= frac)]

        assert time_to(0.63) == pytest.approx(0.28 + 0.4, abs=0.06)
        assert time_to(0.90) == pytest.approx(0.28 + 0.4 * math.log(10), abs=0.06)
        assert v.max() < 1.03


# --------------------------------------------------------------------------- robustness
async def _collect(cli, seconds):
    out, deadline = [], timebase.monotonic() + seconds
    while (left := deadline - timebase.monotonic()) > 0:
        try:
            out.append(await cli.recv(left))
        except asyncio.TimeoutError:
            break
    return out


@lockstep_test
async def test_malformed_input_counted_and_ignored():
    async with running(speedup=4) as (emu, cli):
        assert await command(cli, 400, 1) == 0
        assert await command(cli, 22) == 0
        await until(emu, lambda t: t.mode == "HOLD" and t.position[2] < -2.3)
        async with streaming(cli, emu, VEL_MASK, vx=0.5):
            await asyncio.sleep(0.1)
            assert await command(cli, 176, 1, 6) == 0
            raw, dest = cli._transport, cli.peer_address
            good = cli.encode(cli.mav.set_position_target_local_ned_encode(
                0, 1, 1, 1, VEL_MASK, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0))
            bad_crc = bytearray(good)
            bad_crc[-2] ^= 0x55
            unknown = bytearray(good)
            unknown[7:10] = (0xEE, 0xEE, 0x00)
            rng = np.random.default_rng(5)
            for i in range(20):
                junk = rng.integers(0, 256, 40, dtype=np.uint8).tobytes()
                raw.sendto(junk.replace(b"\xfd", b"\x01").replace(b"\xfe", b"\x01"), dest)
                raw.sendto(good[: 5 + i % 20], dest)
                raw.sendto(bytes(bad_crc), dest)
                raw.sendto(bytes(unknown), dest)
            for bad in (math.nan, math.inf, -math.inf):
                setpoint(cli, VEL_MASK, vx=bad)
                setpoint(cli, 0x0DF8, x=bad)
                setpoint(cli, ACC_MASK, ax=bad)
            setpoint(cli, VEL_MASK, vx=1e30)  # absurd but finite: clipped to the speed limit
            setpoint(cli, VEL_MASK | 1024, vx=0.5, yaw=math.nan)  # NaN yaw in an unused field
            setpoint(cli, VEL_MASK, vx=0.5, frame=mav.MAV_FRAME_GLOBAL)  # unsupported frame
            await asyncio.sleep(0.3)
            tr = emu.truth()
            # the emulator still answers and flies
            assert await command(cli, 512, 148) == 0
        c = emu.counters()
        assert c["malformed.bad_prefix"] >= 20
        assert c["malformed.truncated"] >= 20
        assert c["malformed.bad_crc"] == 20
        assert c["malformed.unknown_id"] == 20
        assert c["ignored.setpoint_nonfinite"] == 9
        assert c["ignored.setpoint_bad_frame"] == 1
        assert tr.mode == "OFFBOARD"
        assert np.all(np.isfinite(tr.position)) and np.all(np.isfinite(tr.velocity))
        assert np.linalg.norm(tr.velocity[:2]) <= emu.params.max_speed_xy_m_s + 1e-6
        assert np.isfinite(emu.vehicle.yaw)


# ----------------------------------------------------------------------------- CLI, TCP
def test_cli_rejects_bad_values_with_one_line(capsys):
    cases = [
        (["--loss", "1.5"], "--loss must be between 0 and 1"),
        (["--latency", "-1"], "--latency"),
        (["--speedup", "0"], "--speedup"),
        (["--autopilot", "inav"], "--autopilot"),
        (["--sysid", "300"], "--sysid"),
        (["--connect", "bogus:1"], "--connect"),
        (["--plant", "rocket"], "--plant"),
        (["--rate", "abc"], "--rate must be a number"),
        (["--disturbance", "1:2"], "--disturbance"),
        (["--home", "100,0,0"], "--home"),
    ]
    for argv, words in cases:
        assert cli_main(["sim", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and "\n" not in err, err


@pytest.mark.wallclock
def test_cli_runs_for_duration_and_writes_truth(tmp_path, capsys):
    truth = tmp_path / "truth.csv"
    tlog = tmp_path / "link.tlog"
    rc = cli_main(["sim", "--connect", "udpin:127.0.0.1:0", "--duration", "2", "--speedup", "8",
                   "--truth", str(truth), "--tlog", str(tlog), "--wind", "0.5,0",
                   "--plant", "paper-uav", "--noise", "0.01", "--seed", "3"])
    assert rc == 0
    lines = truth.read_text().splitlines()
    assert lines[0].startswith("t_s,x_m,y_m,z_m")
    assert 90 <= len(lines) - 1 <= 105  # 50 Hz for 2 simulated s
    assert "stopped at t=2." in capsys.readouterr().err
    assert os.path.exists(tlog)


@pytest.mark.wallclock
@pytest.mark.timeout(300)
async def test_tcp_server_connection_and_plants():
    """TCP (real sockets, wall clock: not lockstep), so generous timeouts for a busy host."""
    for plant in ("double-integrator", "paper-uav", "velocity-loop"):
        emu = Emulator(EmulatorConfig(connect="tcpin:127.0.0.1:0", plant=plant, speedup=2,
                                      link=LinkParams(latency_down_s=0.05)))
        await emu.start()
        cli = await open_endpoint(f"tcp:127.0.0.1:{emu.local_address[1]}")
        try:
            await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 15)
            assert await command(cli, 400, 1, timeout_s=15) == 0
            assert await command(cli, 22, timeout_s=15) == 0
            await until(emu, lambda t: t.mode == "HOLD" and t.position[2] < -2.3, 30)
            async with streaming(cli, emu, VEL_MASK, vx=2.0):
                await asyncio.sleep(0.05)
                assert await command(cli, 176, 1, 6, timeout_s=15) == 0
                tr = await until(emu, lambda t: t.velocity[0] > 1.9, 30)
            assert np.all(np.isfinite(tr.position))
        finally:
            await cli.close()
            await emu.stop()


@pytest.mark.wallclock
async def test_plain_pymavlink_mavutil_client():
    """pymavlink's own mavutil connection (as MAVProxy uses) talks to the emulator."""
    from pymavlink import mavutil

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    emu = Emulator(EmulatorConfig(connect=f"udpout:127.0.0.1:{port}",
                                  link=LinkParams(latency_up_s=0.05, latency_down_s=0.05)))
    await emu.start()
    try:
        def session():
            hb = conn.wait_heartbeat(timeout=5)
            assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_PX4
            t0 = timebase.monotonic_ns()
            conn.mav.timesync_send(0, t0)
            rep = conn.recv_match(type="TIMESYNC", blocking=True, timeout=3,
                                  condition=f"TIMESYNC.ts1=={t0}")
            rtt = (timebase.monotonic_ns() - t0) / 1e9
            conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3)
            return rep, rtt, ack

        rep, rtt, ack = await asyncio.to_thread(session)
        assert rep is not None and rep.tc1 > 0
        # real sockets, a thread and the wall clock (not lockstep): a generous margin for a busy host
        assert 0.09 <= rtt < 0.3
        assert ack is not None and ack.command == 400 and ack.result == 0
        assert emu.truth().armed
    finally:
        await emu.stop()
        conn.close()
