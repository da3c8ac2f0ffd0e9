"""The emulator as a GCS (MAVProxy, QGC) and an operator see it: what issue 10 found missing,
each behaviour as the real autopilots' sources and SITL builds do it (see AUTOPILOTS.md)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from daif_mav.link import mavlink as mav
from tests.emulator_fixture import running as _running
from tests.emulator.test_autopilot import command, heartbeat, setpoint, streaming, until
from tests.emulator_fixture import lockstep_test

pytestmark = pytest.mark.timeout(60)

VEL_MASK = 0x0DC7                        # the companion's velocity mask
MAVPROXY_VELOCITY_MASK = 0b0000111111000111  # MAVProxy's `velocity` command: force bit set, accel ignored
ACC_FORCE_MASK = 0x0C3F | 512            # accelerations used, with the force bit


def running(**cfg):
    return _running(wait_heartbeat=True, **cfg)


async def armed_guided(cli, emu):
    assert await command(cli, mav.MAV_CMD_DO_SET_MODE, 1, 4) == mav.MAV_RESULT_ACCEPTED
    assert await command(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED


@lockstep_test
async def test_ardupilot_request_data_stream_sets_group_rates_px4_ignores_it():
    for autopilot, want in (("ardupilot", True), ("px4", False)):
        async with running(autopilot=autopilot, speedup=5.0, position_rate_hz=0.0) as (emu, cli):
            cli.send(cli.mav.request_data_stream_encode(1, 1, mav.MAV_DATA_STREAM_POSITION, 10, 1))
            got = []
            try:
                await cli.recv_match(lambda m: got.append(m.get_type()) or m.get_type() == "LOCAL_POSITION_NED", 1.0)
            except asyncio.TimeoutError:
                pass
            assert ("LOCAL_POSITION_NED" in got) == want, (autopilot, set(got))
            if want:  # and stop_stop=0 stops the group again
                cli.send(cli.mav.request_data_stream_encode(1, 1, mav.MAV_DATA_STREAM_POSITION, 0, 0))
                await asyncio.sleep(0.1)
                assert mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED not in emu.autopilot.streams


@lockstep_test
async def test_empty_mission_is_answered():
    for autopilot, count in (("ardupilot", 1), ("px4", 0)):  # Copter's item 0 is home
        async with running(autopilot=autopilot, speedup=5.0) as (emu, cli):
            cli.send(cli.mav.mission_request_list_encode(1, 1, mav.MAV_MISSION_TYPE_MISSION))
            rx = await cli.recv_match(lambda m: m.get_type() == "MISSION_COUNT", 2.0)
            assert rx.msg.count == count, autopilot
            if count:
                cli.send(cli.mav.mission_request_int_encode(1, 1, 0, mav.MAV_MISSION_TYPE_MISSION))
                item = (await cli.recv_match(lambda m: m.get_type() == "MISSION_ITEM_INT", 2.0)).msg
                assert item.seq == 0 and item.x == round(emu.config.home.lat_deg * 1e7)


@lockstep_test
async def test_mavftp_is_refused_at_once():
    async with running(autopilot="ardupilot", speedup=5.0) as (emu, cli):
        req = bytearray(251)
        req[0:2] = (7).to_bytes(2, "little")
        req[3] = 4  # OpenFileRO
        req[12:12 + 15] = b"@PARAM/param.pck"[:15]
        cli.send(cli.mav.file_transfer_protocol_encode(0, 1, 1, list(req)))
        rx = await cli.recv_match(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL", 1.0)
        p = bytes(rx.msg.payload)
        assert int.from_bytes(p[0:2], "little") == 8 and p[3] == 129 and p[5] == 4 and p[12] != 0


@lockstep_test
async def test_rtl_stays_rtl_until_landed_and_disarmed():
    async with running(autopilot="px4", speedup=20.0) as (emu, cli):
        assert await command(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert await command(cli, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"),
                             float("nan"), emu.config.home.alt_m + 3.0) == mav.MAV_RESULT_ACCEPTED
        await until(emu, lambda tr: -tr.position[2] > 2.8 and tr.mode == "HOLD", 20)
        assert await command(cli, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == mav.MAV_RESULT_ACCEPTED
        modes = set()
        await emu.wait_for(lambda e: modes.add(e.truth().mode) or not e.truth().armed, 40)
        assert modes == {"RTL"}, modes  # PX4 lands inside RTL: never reported as LAND


@lockstep_test
async def test_sys_status_reports_no_fence_breach():
    """As the real Copter SITL: fence present and healthy but not enabled; pre-arm healthy once armable."""
    async with running(autopilot="ardupilot", speedup=5.0, arm_delay_s=0.0) as (emu, cli):
        cli.send(cli.mav.command_long_encode(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 1, 1e5, 0, 0, 0, 0, 0))
        st = (await cli.recv_match(lambda m: m.get_type() == "SYS_STATUS", 2.0)).msg
        fence = mav.MAV_SYS_STATUS_GEOFENCE
        # MAVProxy shows a breach for a fence that is present and enabled but unhealthy
        assert not (st.onboard_control_sensors_enabled & fence and not st.onboard_control_sensors_health & fence)
        assert st.onboard_control_sensors_health & st.onboard_control_sensors_enabled == st.onboard_control_sensors_enabled
        assert st.onboard_control_sensors_present & fence and st.onboard_control_sensors_health & fence
        assert st.onboard_control_sensors_enabled & mav.MAV_SYS_STATUS_PREARM_CHECK


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
@lockstep_test
async def test_force_bit_as_the_autopilots_treat_it(autopilot):
    """With accelerations ignored the bit is moot (MAVProxy's `velocity`); with accelerations
    in use the setpoint is refused (Copter's handler; PX4's mavlink_receiver). Speedup 4: PX4's
    1 s offboard-loss timeout is 0.25 s of wall time, which a loaded machine does not miss."""
    async with running(autopilot=autopilot, speedup=4.0, arm_delay_s=0.0) as (emu, cli):
        if autopilot == "ardupilot":
            await armed_guided(cli, emu)
            assert await command(cli, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
            await until(emu, lambda tr: -tr.position[2] > 2.7, 20)
        else:
            async with streaming(cli, emu, VEL_MASK, vz=-1.0):
                await asyncio.sleep(0.05)
                assert await command(cli, mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_ACCEPTED
                assert await command(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
                await until(emu, lambda tr: -tr.position[2] > 2.0, 20)
        before = emu.counters().get("setpoints_valid", 0)
        async with streaming(cli, emu, MAVPROXY_VELOCITY_MASK, vx=1.0):
            tr = await until(emu, lambda tr: tr.velocity[0] > 0.8, 10)
        assert emu.counters().get("setpoints_valid", 0) > before
        refused = emu.counters().get("ignored.setpoint_force", 0)
        setpoint(cli, ACC_FORCE_MASK, ax=1.0)
        await emu.wait_for(lambda e: e.counters().get("ignored.setpoint_force", 0) > refused, 2)


@lockstep_test
async def test_ardupilot_guided_on_the_ground_ignores_setpoints_until_takeoff():
    """Real Copter: armed in GUIDED on the ground, vx = 1, vz = -1 did not move it for 4 s."""
    async with running(autopilot="ardupilot", speedup=10.0, arm_delay_s=0.0) as (emu, cli):
        await armed_guided(cli, emu)
        t0 = emu.now()
        async with streaming(cli, emu, VEL_MASK, vx=1.0, vz=-1.0):
            await emu.wait_for(lambda e: e.now() > t0 + 4.0, 5)
        tr = emu.truth()
        assert tr.armed and np.allclose(tr.position, 0.0, atol=1e-6), tr
        assert emu.counters()["ignored.setpoint_landed"] > 10
        assert await command(cli, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == mav.MAV_RESULT_ACCEPTED
        await until(emu, lambda tr: -tr.position[2] > 2.7, 20)


@lockstep_test
async def test_px4_offboard_on_the_ground_lifts_off_only_on_a_climb():
    """Real PX4 SIH: armed in OFFBOARD, vx = 2, vz = 0 did not move it; vz = -1.5 lifted off."""
    async with running(autopilot="px4", speedup=4.0) as (emu, cli):
        async with streaming(cli, emu, VEL_MASK, vx=2.0):
            await asyncio.sleep(0.05)
            assert await command(cli, mav.MAV_CMD_DO_SET_MODE, 1, 6) == mav.MAV_RESULT_ACCEPTED
            assert await command(cli, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
            t0 = emu.now()
            await emu.wait_for(lambda e: e.now() > t0 + 4.0, 5)
        assert np.allclose(emu.truth().position, 0.0, atol=1e-6), emu.truth()
        async with streaming(cli, emu, VEL_MASK, vz=-1.5):
            await until(emu, lambda tr: -tr.position[2] > 1.0, 10)


@lockstep_test
async def test_gcs_port_beside_the_link():
    """A second, direct port hears the autopilot and commands it (the operator's MAVProxy)."""
    from daif_mav.link import open_endpoint
    gcs = await open_endpoint("udpin:127.0.0.1:0")
    try:
        async with running(autopilot="px4", speedup=5.0,
                           gcs_connect=f"udpout:127.0.0.1:{gcs.local_address[1]}") as (emu, cli):
            hb = await heartbeat(gcs)
            assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
            assert await command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
            assert emu.truth().armed
    finally:
        await gcs.close()
