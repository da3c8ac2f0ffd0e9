"""The link fallback (daif_mav.companion.fallback): a link past the envelope hands the aircraft to
the autopilot's own loops and D-AIF comes back after it; without the fallback the same flight
leaves the 1 m band. Lockstep flights against the emulator's arducopter preset: deterministic."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from daif_mav.companion import CompanionConfig
from daif_mav.companion.flight import TRACKING
from daif_mav.link import lockstep
from daif_mav.link.linkmodel import LinkParams
from daif_mav.link.trace import DelayTrace, load_trace
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.sim.wind import Wind, WindStep, wind_from
from daif_mav.sitl import fly_sitl

pytestmark = pytest.mark.timeout(600)

#: the bundled trace's slow part: 10 s from 20 s of it, 0.5-2.5 s each way (horizon past the 1.5 s limit)
TRACE, SLOW_FROM_S, SLOW_FOR_S = "beyond-envelope", 20.0, 10.0
#: the wind that steps in while the link is slow, m/s
WIND_M_S = 10.0


def _slow_link_from(t0: float) -> tuple[DelayTrace, float]:
    """The bundled ``beyond-envelope`` trace with its slow part moved to start at ``t0`` (150 ms
    before it), and the one-way delay the slow part ends on."""
    tr = load_trace(TRACE, loop=False)
    keep = tr.t_s >= SLOW_FROM_S - 0.011
    t = np.concatenate(([0.0], t0 - SLOW_FROM_S + tr.t_s[keep]))
    d = np.concatenate(([0.15], tr.delay_s[keep]))
    end = float(tr.delay_s[tr.t_s < SLOW_FROM_S + SLOW_FOR_S][-1])
    return DelayTrace("beyond", t, d, loop=False), end


def _flight(fallback: str):
    """40 s of daif at 150 ms each way; 10 s into tracking the link becomes the bundled trace's
    congested queue for 10 s (0.5-2.5 s each way, first-in first-out), and a 10 m/s wind steps in
    meanwhile. The truth's worst cross-track over the 14 s from the link's change."""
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
        trace, seen["end_s"] = _slow_link_from(t0)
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
    return f.metrics, seen["t0"], float(window[:, 1].max()), seen["end_s"]


def test_beyond_the_envelope_the_autopilot_flies_and_daif_resumes_after():
    doc, t0, worst, end_s = _flight("onboard")
    env = doc["link_envelope"]
    assert env["fallback"] == "onboard"
    beyond, inside = env["switches"]
    assert beyond["to"] == "beyond" and beyond["reason"].startswith("horizon")
    assert t0 <= beyond["t_s"] < t0 + 1.0      # the first sample sent into the slow link
    # back: the queue drains (its last delay) after the link recovers, then 3 s inside before D-AIF flies
    assert inside["to"] == "inside" and t0 + SLOW_FOR_S + end_s < inside["t_s"] < t0 + SLOW_FOR_S + 6.0 + end_s
    assert env["seconds_beyond"] == pytest.approx(inside["t_s"] - beyond["t_s"], abs=0.05)
    assert worst < 1.0                          # the truth within 1 m of the path meanwhile
    assert doc["setpoints_nonfinite"] == 0 and doc["operator_takeover"] is None


def test_without_the_fallback_the_same_flight_leaves_the_1_m_band():
    """The same flight with ``--fallback off``: the watch still sees the link leave and come back,
    but D-AIF flies through the swinging queue on its own (its horizon estimate trailing the
    delay) and the wind pushes the vehicle out of the 1 m band (1.17 m; 0.81 m with the fallback)."""
    fell_back = _flight("onboard")[2]
    doc, _, worst, _ = _flight("off")
    assert [s["to"] for s in doc["link_envelope"]["switches"]] == ["beyond", "inside"]   # seen, not acted on
    assert fell_back < 1.0 < worst


def test_fallback_option_is_checked():
    with pytest.raises(ValueError, match="--fallback must be one of onboard, hold, off"):
        CompanionConfig(fallback="land").validate()
    with pytest.raises(ValueError, match="--max-horizon must be between"):
        CompanionConfig(max_horizon=0.0).validate()
