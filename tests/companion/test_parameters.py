"""The companion reads the parameters that define the autopilot's response over the MAVLink
parameter protocol (real UDP loopback, the emulator answering as the autopilot would)."""

import asyncio
import contextlib

import pytest

from daif_mav.companion.parameters import ParameterReader, model_from_parameters
from daif_mav.core.autopilot import MODEL_PARAMS
from daif_mav.link.linkmodel import LinkParams

from tests.emulator_fixture import running


@contextlib.asynccontextmanager
async def reader_on(cli):
    """A ParameterReader fed by everything the client receives."""
    reader = ParameterReader(1, 1)

    async def pump():
        while True:
            rx = await cli.recv()
            if rx.msg.get_type() == "PARAM_VALUE":
                reader.heard(rx.msg)

    task = asyncio.create_task(pump())
    try:
        yield reader
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_reads_the_model_parameters_of_the_preset_flown():
    async with running(wait_heartbeat=True, autopilot="ardupilot", airframe="heavy-lift") as (emu, cli):
        async with reader_on(cli) as reader:
            read = await reader.read(cli.send, MODEL_PARAMS["ardupilot"], timeout_s=5.0)
    assert set(read) == set(MODEL_PARAMS["ardupilot"])
    assert read["PSC_JERK_XY"] == pytest.approx(2.0) and read["WPNAV_ACCEL"] == pytest.approx(200.0)
    params, missing = model_from_parameters("ardupilot", read)
    assert missing == [] and params.horizontal.jerk_max_m_s3 == pytest.approx(2.0)
    assert params.horizontal.accel_max_m_s2 == pytest.approx(2.0)


async def test_a_lossy_link_is_retried_until_every_parameter_came():
    link = LinkParams(loss_up=0.4, loss_down=0.4)
    async with running(autopilot="px4", link=link, seed=5) as (emu, cli):
        async with reader_on(cli) as reader:
            read = await reader.read(cli.send, MODEL_PARAMS["px4"], timeout_s=8.0, retry_s=0.2)
    assert set(read) == set(MODEL_PARAMS["px4"])
    assert read["MPC_XY_VEL_P_ACC"] == pytest.approx(1.8)


async def test_parameters_the_autopilot_does_not_have_fall_back_to_the_built_in_values():
    async with running(wait_heartbeat=True, autopilot="px4") as (emu, cli):
        async with reader_on(cli) as reader:
            read = await reader.read(cli.send, ["MPC_XY_VEL_P_ACC", "NO_SUCH_PARAM"], timeout_s=1.0, retry_s=0.3)
    assert read == {"MPC_XY_VEL_P_ACC": pytest.approx(1.8)}
    params, missing = model_from_parameters("ardupilot", {})
    assert missing == list(MODEL_PARAMS["ardupilot"])
    assert params.horizontal.jerk_max_m_s3 == 5.0      # ArduCopter's default
