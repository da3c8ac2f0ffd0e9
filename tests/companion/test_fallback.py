"""The link fallback (daif_mav.companion.fallback): a link past the envelope hands the aircraft to
the autopilot's own loops and D-AIF comes back after it; without the fallback the same flight
strays further. Lockstep flights against the emulator's arducopter preset: deterministic."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from daif_mav.companion import CompanionConfig
from daif_mav.companion.flight import TRACKING
from daif_mav.link import lockstep
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link.trace import DelayTrace
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sim.wind import Wind, WindStep, wind_from
from daif_mav.sitl import fly_sitl

pytestmark = pytest.mark.timeout(600)

#: the slow link, s each way (horizon ~2 x this: past the 1.5 s limit)
BEYOND_S = 1.5
#: the wind that steps in while the link is slow, m/s
WIND_M_S = 8.0


def _flight(fallback: str):
    """40 s of daif at 150 ms each way; 10 s into tracking the link goes to 1.5 s each way for
    10 s (a recorded trace, first-in first-out), and an 8 m/s wind steps in meanwhile."""
    cfg = CompanionConfig(controller="daif", arm=True, duration=40.0, quiet=True, autopilot="ardupilot",
                          fallback=fallback).validate()
    emu = EmulatorConfig(autopilot="ardupilot", seed=1, sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                         link=LinkParams(latency_up_s=0.15, latency_down_s=0.15), airframe="arducopter",
                         wind=Wind(steps=(WindStep(19.0, wind_from(WIND_M_S, 135.0)),)))
    seen: dict = {"truth": []}

    async def during(companion, emulator):
        while companion.vehicle is None or companion.vehicle.phase != TRACKING:
            await asyncio.sleep(0.1)
        await asyncio.sleep(10.0)
        t0 = emulator.clock.now()
        trace = DelayTrace("beyond", np.array([0.0, t0, t0 + 1e-3, t0 + 10.0, t0 + 10.001, t0 + 1e4]),
                           np.array([0.15, 0.15, BEYOND_S, BEYOND_S, 0.15, 0.15]), loop=False)
        for ac in emulator.aircraft:
            ac.uplink.trace = ac.downlink.trace = trace
        seen["t0"] = t0
        v = companion.vehicle
        while v.phase == TRACKING:
            p = np.asarray(emulator.truth().position)[:2]
            seen["truth"].append((emulator.clock.now(), abs(float(v.flight.path.cross_track(p)))))
            await asyncio.sleep(0.1)

    f = lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu, during=during), 600.0))
    truth = np.array(seen["truth"])
    window = truth[(truth[:, 0] >= seen["t0"]) & (truth[:, 0] < seen["t0"] + 14.0)]
    return f.metrics, seen["t0"], float(window[:, 1].max())


def test_beyond_the_envelope_the_autopilot_flies_and_daif_resumes_after():
    doc, t0, worst = _flight("onboard")
    env = doc["link_envelope"]
    assert env["fallback"] == "onboard"
    beyond, inside = env["switches"]
    assert beyond["to"] == "beyond" and beyond["reason"].startswith("horizon")
    assert t0 <= beyond["t_s"] < t0 + 1.0      # the first sample sent into the slow link
    # back: the queue drains 1.5 s after the link recovers, then 3 s inside before D-AIF flies
    assert inside["to"] == "inside" and t0 + 10.0 + BEYOND_S < inside["t_s"] < t0 + 16.0 + BEYOND_S
    assert env["seconds_beyond"] == pytest.approx(inside["t_s"] - beyond["t_s"], abs=0.05)
    assert worst < 1.0                          # the truth within 1 m of the path meanwhile
    assert doc["setpoints_nonfinite"] == 0 and doc["operator_takeover"] is None


def test_without_the_fallback_the_same_flight_strays_further():
    """The same flight with ``--fallback off``: the watch still sees the link leave and come back,
    and D-AIF's own prediction over a 3 s horizon lets the wind push it further (on this preset
    it does not leave the 1 m band: 0.93 m against 0.65 m with the fallback)."""
    fell_back = _flight("onboard")[2]
    doc, _, worst = _flight("off")
    assert [s["to"] for s in doc["link_envelope"]["switches"]] == ["beyond", "inside"]   # seen, not acted on
    assert worst > 1.3 * fell_back


def test_fallback_option_is_checked():
    with pytest.raises(ValueError, match="--fallback must be one of onboard, hold, off"):
        CompanionConfig(fallback="land").validate()
    with pytest.raises(ValueError, match="--max-horizon must be between"):
        CompanionConfig(max_horizon=0.0).validate()
