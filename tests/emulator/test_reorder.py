"""A late, overtaken setpoint on the emulator, as measured on real ArduCopter and PX4 SITL with
tools/check_reorder.py: setpoints act in arrival order whatever their time_boot_ms, and
POSITION_TARGET_LOCAL_NED (asked for with SET_MESSAGE_INTERVAL) shows the one acting from its
arrival on."""

from __future__ import annotations

import math

import pytest

from daif_mav.link import mavlink as mav
from tests.emulator_fixture import running
from tests.emulator_fixture import lockstep_test

pytestmark = pytest.mark.timeout(60)

VEL_MASK = 0x0DC7


async def command(cli, cmd, *params) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    cli.send(cli.mav.command_long_encode(1, 1, cmd, 0, *p))
    rx = await cli.recv_match(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 3)
    return rx.msg.result


def setpoint(cli, vx: float, stamp_ms: int) -> None:
    cli.send(cli.mav.set_position_target_local_ned_encode(
        stamp_ms, 1, 1, mav.MAV_FRAME_LOCAL_NED, VEL_MASK, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0))


async def target(cli, pred):
    rx = await cli.recv_match(lambda m: m.get_type() == "POSITION_TARGET_LOCAL_NED" and pred(m), 3)
    return rx.msg


@lockstep_test
async def test_ardupilot_flavour_acts_on_setpoints_in_arrival_order():
    async with running(wait_heartbeat=True, autopilot="ardupilot", arm_delay_s=0, speedup=4) as (emu, cli):
        assert await command(cli, 511, 85, 20000) == mav.MAV_RESULT_ACCEPTED  # as both real ones
        assert await command(cli, 176, 1, 4) == 0
        assert await command(cli, 400, 1) == 0
        assert await command(cli, 22, 0, 0, 0, 0, 0, 0, 2.0) == 0
        await emu.wait_for(lambda e: e.truth().position[2] < -1.9, 15)
        now_ms = int(emu.now() * 1000)
        # the newer setpoint first, then an older one (stamped 1 s before) overtaken on the link
        setpoint(cli, 0.7, now_ms)
        setpoint(cli, -0.3, now_ms - 1000)
        t_sent = emu.now()
        late = await target(cli, lambda m: abs(m.vx + 0.3) < 1e-6)
        assert late.type_mask & 0x3F == 0x07  # velocity used, position ignored
        # shown from its arrival on, before the 0.28 s dead time lets it act on the body
        assert late.time_boot_ms / 1000 - t_sent < emu.autopilot.vehicle.params.dead_time_s
        for _ in range(5):  # and it stays: the newer 0.7 is not restored
            assert (await target(cli, lambda m: True)).vx == pytest.approx(-0.3)
        await emu.wait_for(lambda e: e.truth().velocity[0] < -0.25, 10)
        # time_boot_ms gates nothing: a far-future stamp does not block the next ones
        setpoint(cli, 0.2, now_ms + 1_000_000)
        await target(cli, lambda m: abs(m.vx - 0.2) < 1e-6)
        setpoint(cli, 0.4, 0)
        await target(cli, lambda m: abs(m.vx - 0.4) < 1e-6)


@lockstep_test
async def test_px4_flavour_reports_target_only_when_asked():
    async with running(wait_heartbeat=True, autopilot="px4", speedup=4) as (emu, cli):
        assert await command(cli, 511, 85, 100000) == mav.MAV_RESULT_ACCEPTED
        m = await target(cli, lambda m: True)  # boots in Hold: a position target on the ground
        assert m.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
        assert m.type_mask & 0x07 == 0 and math.isfinite(m.x)
        assert await command(cli, 511, 85, -1) == mav.MAV_RESULT_ACCEPTED
        assert 85 not in emu.autopilot.streams
