"""Companion + emulator on loopback, in lockstep: real MAVLink bytes through the endpoints, on
one simulated clock (:mod:`daif_mav.link.lockstep`), so a flight is the same however busy the
host is. Delays and durations below are simulated seconds.
"""

import asyncio

import numpy as np
import pytest

from daif_mav.companion import CompanionConfig
from daif_mav.link import lockstep
from daif_mav.sitl import fly_sitl
from daif_mav.sim.emulator.emulator import EmulatorConfig
from daif_mav.link.linkmodel import LinkParams
from daif_mav.sim.plants import Disturbance

# lockstep flights are CPU-bound: on a host at load 10 a flight's wall time grows, not its result
pytestmark = pytest.mark.timeout(600)

GUST = Disturbance(20.0, 22.0, (-1.0, 1.0, 0.0))  # across the paper's line, during tracking


def flight(controller="daif", latency_s=0.15, autopilot="px4", setpoint="velocity",
           duration_s=20.0, speedup=1.0, during=None, seed=1, gust=True, **companion):
    cfg = CompanionConfig(controller=controller, setpoint=setpoint, arm=True, duration=duration_s,
                          quiet=True, autopilot="auto", **companion).validate()
    emu = EmulatorConfig(autopilot=autopilot, speedup=speedup, seed=seed,
                         link=LinkParams(latency_up_s=latency_s, latency_down_s=latency_s),
                         sensor_noise=(0.02, 0.02), arm_delay_s=1.0,
                         disturbances=[GUST] if gust else [])
    return lockstep.run(asyncio.wait_for(fly_sitl(cfg, emu, during=during), 120.0))


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("setpoint", ["velocity", "acceleration"])
def test_takes_off_and_tracks_the_line(autopilot, setpoint):
    f = flight(autopilot=autopilot, setpoint=setpoint)
    m = f.metrics
    truth = f.emulator.truth()
    assert truth.armed and -truth.position[2] > 4.0          # airborne at the 5 m altitude
    assert m["duration_s"] == pytest.approx(20.0, abs=0.2)
    # Bound, RMS after 5 s of settling: 0.35 m with velocity setpoints, 0.8 m with acceleration.
    # The gust (1.4 m/s^2 across the path for 2 s) pushes the aircraft for the ~0.6-0.9 s the
    # link (2 x 0.15 s) and the autopilot (dead time 0.05/0.28 s) take to answer: d t^2 / 2 is
    # 0.3-0.6 m of peak; the acceleration law (a PD, no integral) also keeps d/k1 of offset while
    # the gust blows. Measured: 0.1-0.2 m (velocity), 0.3-0.5 m (acceleration); a controller
    # that the delay destabilises goes far beyond (AIFC and PI at 500 ms: 2-5 m).
    bound = 0.35 if setpoint == "velocity" else 0.8
    assert m["rms_cross_track_m"] < bound, m
    assert m["telemetry_rejected"] == 0
    assert m["setpoints_sent"] >= m["telemetry_received"] * 0.5
    # the link delay is measured (150 ms each way); the horizon is telemetry age + uplink + the
    # modelled dead time, never shorter than the link's 2 x 150 ms + dead time. (In lockstep a
    # busy host adds no age: the margins are the telemetry's and the autopilot loop's periods.)
    assert f.companion.clock.one_way_s == pytest.approx(0.15, abs=0.01)
    # the dead time of the model flown: the autopilot's own (ArduPilot velocity: its parameter
    # model's 0.09 s) or the profile's (PX4 0.05 s, ArduPilot acceleration 0.28 s)
    model = m["autopilot_model"]
    dead = model["dead_time_s"]
    assert model["model"] == ("autopilot" if (autopilot, setpoint) == ("ardupilot", "velocity") else "lag")
    assert dead == {"px4": 0.05, "ardupilot": 0.28 if setpoint == "acceleration" else 0.09}[autopilot]
    if model["model"] == "autopilot":   # read over the parameter protocol from the emulator
        assert model["parameters"]["PSC_JERK_XY"] == 5.0 and model["missing"] == []
    assert 0.30 + dead - 0.02 <= m["delay_estimate_s"] <= 0.30 + dead + 0.05


@pytest.mark.parametrize("latency_s", [0.1, 0.3, 0.5])
def test_daif_beats_aifc_and_pi_at_each_latency(latency_s):
    # in lockstep a host's stalls are no time of the flight's: daif's lead over pi at 0.1 s
    # (~10 %) is the same on a busy machine
    rms = {c: flight(controller=c, latency_s=latency_s, duration_s=25.0).metrics["rms_cross_track_m"]
           for c in ("daif", "aifc", "pi")}
    assert rms["daif"] < rms["aifc"] and rms["daif"] < rms["pi"], rms


def test_delay_estimate_follows_a_step_in_link_latency():
    samples = []

    async def step_latency(companion, emu):
        while companion.phase != "tracking":
            await asyncio.sleep(0.01)
        t0 = emu.now()
        await asyncio.sleep(0)
        while emu.now() < t0 + 4.0:
            await asyncio.sleep(0.02)
        emu.uplink.latency_s = emu.downlink.latency_s = 0.4
        t_step = emu.now()
        while True:
            samples.append((emu.now() - t_step, companion.clock.one_way_s))
            await asyncio.sleep(0.01)

    f = flight(latency_s=0.1, duration_s=14.0, during=step_latency)
    after = [(t, d) for t, d in samples if d is not None and t >= 0]
    settled = [d for t, d in after if t >= 2.0]
    assert settled and all(abs(d - 0.4) < 0.06 for d in settled), [(round(t, 2), round(d, 3)) for t, d in after if t >= 2.0 and abs(d - 0.4) >= 0.04]
    before = [d for t, d in samples if t < 0 and d is not None]
    assert not before or abs(before[-1] - 0.1) < 0.03
    assert f.metrics["max_cross_track_m"] < 1.0  # tracking stays bounded through the change


def test_telemetry_blackout_holds_then_recovers():
    events = []

    async def blackout(companion, emu):
        while companion.phase != "tracking":
            await asyncio.sleep(0.01)
        t0 = emu.now()
        while emu.now() < t0 + 5.0:
            await asyncio.sleep(0.02)
        emu.downlink.loss = 1.0
        t1 = emu.now()
        while emu.now() < t1 + 3.0:
            events.append(("dark", companion.vehicle.failsafe))
            await asyncio.sleep(0.02)
        emu.downlink.loss = 0.0
        while True:
            events.append(("lit", companion.vehicle.failsafe))
            await asyncio.sleep(0.02)

    f = flight(duration_s=16.0, during=blackout, gust=False)
    dark = [fs for kind, fs in events if kind == "dark"]
    lit = [fs for kind, fs in events if kind == "lit"]
    assert any(dark), "the companion never noticed the blackout"
    assert lit and not lit[-1], "the companion did not resume"
    v = f.emulator.truth().velocity
    assert np.all(np.isfinite(v))
    assert f.metrics["rms_cross_track_m"] < 0.5
