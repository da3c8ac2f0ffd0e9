"""A lossy, jittery, slow link, and a second autopilot on the companion's port."""

import asyncio
import statistics

import numpy as np
import pytest

from daif_mav.companion import CompanionConfig
from daif_mav.link import mavlink as mav, open_endpoint
from daif_mav.sitl import fly_sitl
from tests.hostile import spy_when_ready
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link import lockstep

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)


def test_lossy_jittery_link_stays_bounded_and_the_delay_estimate_right():
    """30% loss, +-50 ms jitter each way, 200 ms latency. Bound (RMS cross-track after the 5 s
    settle): 0.15 m (measured 0.025 m, seed 11; jitter reorders a third of the telemetry, which is
    dropped as out of order). Delay estimate within 20% of 0.2 s at every sample (measured
    0.18-0.22 s)."""
    estimates, state = [], {}

    async def watch(companion, emu):
        state["spy"] = await spy_when_ready(companion)
        while companion.phase != "tracking":
            await asyncio.sleep(0.01)
        while True:
            if companion.clock.one_way_s is not None:
                estimates.append(companion.clock.one_way_s)
            await asyncio.sleep(0.05)

    cfg = CompanionConfig(arm=True, duration=25.0, quiet=True).validate()
    emu = EmulatorConfig(autopilot="px4", speedup=6.0, seed=11, arm_delay_s=1.0, sensor_noise=(0.02, 0.02),
                         link=LinkParams(latency_up_s=0.2, latency_down_s=0.2, jitter_s=0.05,
                                         loss_up=0.3, loss_down=0.3))
    f = lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu, during=watch), 60.0))
    m, c = f.metrics, f.emulator.counters()
    state["spy"].check()
    assert m["duration_s"] >= 24.5
    assert m["rms_cross_track_m"] < 0.15, m
    assert m["telemetry_rejected"] < 0.5 * m["telemetry_received"], m
    assert len(estimates) > 50
    assert all(0.16 <= d <= 0.24 for d in estimates), (min(estimates), max(estimates))
    assert statistics.median(estimates) == pytest.approx(0.2, rel=0.1)
    for d in ("up", "down"):  # the loss really happened
        assert c[f"link.{d}.dropped"] / c[f"link.{d}.offered"] == pytest.approx(0.3, abs=0.03)


def test_a_second_autopilot_on_the_port_does_not_confuse_the_companion():
    """System 2 streams HEARTBEAT (another mode, disarmed) and LOCAL_POSITION_NED 40 m away to
    the companion's port; the companion keeps flying system 1, sends it nothing."""
    state = {"rx": 0, "setpoints_to_2": 0}

    async def second(companion, emu):
        state["spy"] = await spy_when_ready(companion)
        while companion.phase != "tracking":
            await asyncio.sleep(0.01)
        ep = await open_endpoint(f"udpout:127.0.0.1:{companion.ep.local_address[1]}",
                                 source_system=2, source_component=1)
        try:
            i = 0
            while True:
                if i % 30 == 0:
                    ep.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                                          1, 4 << 16 | 6 << 24, 4, 3))  # AUTO.LAND
                ep.send(mav.MAVLink_local_position_ned_message(int(emu.now() * 1000) + 5000,
                                                               40.0, -40.0, -20.0, 3.0, 0, 0))
                while True:
                    try:
                        rx = ep._queue.get_nowait()
                    except asyncio.QueueEmpty:
                        break
                    state["rx"] += 1
                    state["setpoints_to_2"] += rx.msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
                i += 1
                await asyncio.sleep(1 / 30 / emu.config.speedup)
        finally:
            await ep.close()

    cfg = CompanionConfig(arm=True, duration=15.0, quiet=True).validate()
    emu = EmulatorConfig(autopilot="px4", speedup=6.0, seed=2, arm_delay_s=1.0,
                         link=LinkParams(latency_up_s=0.1, latency_down_s=0.1))
    f = lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu, during=second), 60.0))
    m = f.metrics
    state["spy"].check()
    assert f.companion.vehicle.target_sysid == 1
    assert f.companion.counters["ignored_other_system"] > 200, f.companion.counters
    assert state["setpoints_to_2"] == 0, state      # the companion's stream stayed on system 1
    assert m["rms_cross_track_m"] < 0.35, m          # as without the second autopilot
    assert m["telemetry_rejected"] == 0
    ys = np.array([y for _, y in state["spy"].steps])
    assert np.abs(ys[:, :2]).max() < 30.0            # no sample of system 2 (at 40 m) reached it
