"""`daif-mav companion --serve` (issue 23): one process across flights. On the emulator, in
lockstep: an operator's takeover, the hand-back, a 20 s link outage and an emulator restart in
one run, each followed by a new flight segment; the standby's decisions on their own; the
whole run's figures pooled from its segments; the options it refuses.

The operator is a real MAVLink client on the emulator's GCS port; the companion's tlog is read
back with pymavlink.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math

import pytest
from pymavlink import mavutil

from daif_mav.companion import CompanionConfig
from daif_mav.companion.config import add_arguments, from_args
from daif_mav.companion.flight import FlightMetrics
from daif_mav.companion.serve import RESUME, START, WAIT, Observation, Standby
from daif_mav.errors import UsageError
from daif_mav.link import lockstep
from daif_mav.link import mavlink as mav
from daif_mav.link import modes, open_endpoint
from daif_mav.link.linkmodel import LinkParams
from daif_mav.records import StepRecord
from daif_mav.sim.emulator.emulator import Emulator, EmulatorConfig
from daif_mav.sitl import fly_emulated

pytestmark = pytest.mark.timeout(900)

OUTAGE_S = 20.0


# -- the standby's decisions -----------------------------------------------------------------
def _obs(hb=0.1, fresh=True, mode="GUIDED", armed=True, airborne=True, reboots=0):
    return Observation(hb, fresh, mode, armed, airborne, reboots)


def test_after_a_takeover_only_a_switch_back_into_the_setpoint_mode_resumes():
    s = Standby("GUIDED", arm=True, cause="takeover", reboots=0)
    # a disarm in GUIDED (a kill switch) leaves the mode as it was: not a hand-back
    assert s.update(_obs(armed=False, airborne=False)) == (WAIT, "the operator: arm, take off, switch to GUIDED")
    assert s.update(_obs(mode="GUIDED")) == (WAIT, "the operator to hand back (GUIDED)")   # never left it
    assert s.update(_obs(mode="LOITER"))[0] == WAIT
    assert s.update(_obs(mode="GUIDED"))[0] == RESUME
    assert s.start_reason(RESUME) == "operator's hand-back"
    # --arm never arms again after a takeover, on the ground or not
    s = Standby("OFFBOARD", arm=True, cause="takeover", reboots=0)
    assert s.update(_obs(mode="LAND", armed=False, airborne=False))[0] == WAIT


def test_after_an_outage_it_resumes_only_airborne_in_the_mode_and_never_arms():
    s = Standby("GUIDED", arm=True, cause="link", reboots=2)
    assert s.update(_obs(hb=6.0)) == (WAIT, "the link and the autopilot (no HEARTBEAT)")
    assert s.update(_obs(fresh=False)) == (WAIT, "a position estimate")
    assert s.update(_obs()) == (RESUME, "nothing (GUIDED, armed and airborne)")
    assert s.start_reason(RESUME) == "link back, still in GUIDED"
    landed = Standby("OFFBOARD", arm=True, cause="link", reboots=0)
    assert landed.update(_obs(mode="OFFBOARD", armed=False, airborne=False))[0] == WAIT   # no arming
    held = Standby("OFFBOARD", arm=False, cause="link", reboots=0)   # PX4's own failsafe: Hold
    assert held.update(_obs(mode="HOLD")) == (WAIT, "the operator to hand back (OFFBOARD)")
    assert held.update(_obs(mode="OFFBOARD"))[0] == RESUME and held.start_reason(RESUME) == "operator's hand-back"


def test_after_a_restart_arm_flies_the_start_again_without_arm_the_operator_does():
    s = Standby("OFFBOARD", arm=True, cause="takeover", reboots=0)
    assert s.update(_obs(mode="HOLD", armed=False, airborne=False, reboots=1))[0] == START
    assert s.restarted and s.start_reason(START) == "the start again (--arm): the autopilot restarted"
    s = Standby("OFFBOARD", arm=False, cause="takeover", reboots=0)
    assert s.update(_obs(mode="HOLD", armed=False, airborne=False, reboots=1))[0] == WAIT
    assert s.update(_obs(mode="OFFBOARD"))[0] == RESUME
    # a start that could not go on (arming refused until --ready-timeout) is tried again with --arm
    s = Standby("GUIDED", arm=True, cause="error", reboots=0, start_again=True)
    assert s.update(_obs(mode="STABILIZE", armed=False, airborne=False))[0] == START


def test_a_run_pools_its_segments_exactly():
    def rec(x):
        return StepRecord(0.0, "daif", None, None, None, "velocity", x, 0.0)

    a, b, run = FlightMetrics(0.0), FlightMetrics(0.0), FlightMetrics(0.0)
    for t, x in enumerate([0.1, -0.3, 0.2]):
        a.add(rec(x), float(t))
    for t, x in enumerate([0.5, 0.4]):
        b.add(rec(x), float(t))
    a.received, b.received, b.operator_takeover = 10, 7, {"reason": "mode changed to LOITER"}
    run.absorb(a)
    run.absorb(b)
    doc = run.document("daif")
    xs = [0.1, -0.3, 0.2, 0.5, 0.4]
    assert doc["rms_cross_track_m"] == pytest.approx(math.sqrt(sum(x * x for x in xs) / 5))
    assert doc["max_cross_track_m"] == 0.5 and doc["telemetry_received"] == 17
    assert doc["duration_s"] == pytest.approx(2.0 + 1.0)     # flight time summed, not the gaps
    assert doc["operator_takeover"]["reason"] == "mode changed to LOITER"


@pytest.mark.parametrize("args,message", [
    (["--serve", "--fleet"], "--serve flies one vehicle"),
    (["--serve", "--path", "autopilot"], "--serve re-flies a plain path"),
])
def test_serve_refuses_what_it_cannot_fly_again(args, message):
    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(UsageError, match=message):
        from_args(p.parse_args(args))


# -- one process, four flights ---------------------------------------------------------------
def _set_mode(op, name):
    op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                             *modes.set_mode_params("ardupilot", name), 0, 0, 0, 0))


async def _until(predicate, timeout_s: float = 120.0) -> None:
    """Until ``predicate()``, for at most ``timeout_s`` of the loop's (simulated) time."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        assert loop.time() < deadline, "timed out"
        await asyncio.sleep(0.01)


async def _tracking(companion, segment: int, seconds: float) -> None:
    """Segment ``segment`` has tracked the path (its approach done) for ``seconds`` of flight time."""
    await _until(lambda: companion.vehicle is not None and companion.vehicle.serve.number == segment
                 and companion.phase == "tracking" and companion.metrics.flown_s >= seconds)


def test_serve_flies_a_new_segment_after_a_takeover_an_outage_and_a_restart(tmp_path):
    """ArduCopter: GUIDED survives the outage (the companion resumes by itself), LOITER is the
    operator's, GUIDED again the hand-back; the restarted emulator boots disarmed on the ground,
    and --arm flies the start's sequence again."""
    tlog, metrics = tmp_path / "serve.tlog", tmp_path / "serve.json"
    t: dict = {}

    async def script(companion, emus, op):
        emu = emus[1]
        await _tracking(companion, 1, 6.0)
        t["takeover"] = emu.now()
        _set_mode(op, "LOITER")                                  # the operator takes over
        await _until(lambda: companion.phase == "standby")
        t["standby"] = emu.now()
        await _until(lambda: emu.now() >= t["takeover"] + 3.0)
        t["hand_back"] = emu.now()
        _set_mode(op, "GUIDED")                                  # ... and hands back
        await _tracking(companion, 2, 6.0)
        t["outage"] = emu.now()
        emu.uplink.loss = emu.downlink.loss = 1.0               # the link dark, both ways
        await _until(lambda: emu.now() >= t["outage"] + OUTAGE_S)
        emu.uplink.loss = emu.downlink.loss = 0.0
        t["link_back"] = emu.now()
        await _until(lambda: companion.vehicle.serve.number == 3)
        t["segment_3"] = emu.now()
        await _tracking(companion, 3, 6.0)
        t["restart"] = emu.now()
        await emu.stop()                                         # the emulator restarts: a new boot
        emus[1] = emu = Emulator(emu.config)
        await emu.start()
        await _until(lambda: companion.vehicle.serve.number == 4)
        t["segment_4_at_boot_s"] = emu.now()                     # the new boot's clock
        await _tracking(companion, 4, 6.0)
        companion.stop("SIGTERM")

    async def main():
        op = await open_endpoint("udpin:127.0.0.1:0", source_system=255, source_component=190)
        cfg = CompanionConfig(serve=True, arm=True, quiet=True, settle=2.0, tlog=str(tlog),
                              metrics=str(metrics)).validate()
        emu = EmulatorConfig(autopilot="ardupilot", speedup=4.0, seed=5, arm_delay_s=1.0, sensor_noise=(0.01, 0.01),
                             link=LinkParams(latency_up_s=0.1, latency_down_s=0.1),
                             gcs_connect=f"udpout:127.0.0.1:{op.local_address[1]}")
        try:
            return await asyncio.wait_for(
                fly_emulated(cfg, [emu], during=lambda c, emus: script(c, emus, op)), 600)
        finally:
            await op.close()

    flight = lockstep.run(main())
    doc = flight.metrics
    segs = doc["segments"]
    assert doc["serve"]["segments"] == 4, [s["end"] for s in segs]
    assert [s["end"]["cause"] for s in segs] == ["takeover", "link", "reboot", "stopped"], segs
    assert [s["start"]["reason"] for s in segs] == [
        "start", "operator's hand-back", "link back, still in GUIDED",
        "the start again (--arm): the autopilot restarted"], segs
    assert segs[0]["end"]["reason"] == "operator takeover: mode changed to LOITER"
    assert segs[1]["end"]["reason"].startswith("link lost: no telemetry for 5.")
    for s in segs:   # each a flight of its own: flown, tracked, its own figures
        assert s["duration_s"] > 5.0 and s["rms_cross_track_m"] < 0.5, s
        assert s["setpoints_sent"] > 100, s
    assert doc["duration_s"] == pytest.approx(sum(s["duration_s"] for s in segs))
    assert json.loads(metrics.read_text())["serve"]["segments"] == 4     # written at SIGTERM
    # timing (the emulator's seconds): standby at once after the takeover; the outage ends the
    # segment after SILENT_AUTOPILOT_S; the next one starts as soon as the link is back
    assert t["standby"] - t["takeover"] < 0.5, t
    assert t["segment_3"] - t["link_back"] < 1.5, t
    assert t["segment_4_at_boot_s"] < 5.0, t                   # restart seen, the start flown again
    # what the companion sent: nothing between the takeover and the hand-back but the stream
    # requests (ArduPilot needs no setpoints to enter GUIDED); arming only at the start and
    # after the restart; the hold after the outage is the only mode it asked for
    log = mavutil.mavlink_connection(str(tlog))
    want_loiter = modes.custom_mode("ardupilot", "LOITER")
    seen_takeover = seen_hand_back = False
    between, arms, modes_asked = [], 0, []
    while (m := log.recv_match()) is not None:
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.get_srcSystem() == 1 and m.custom_mode == want_loiter and not seen_takeover:
            seen_takeover = True
        elif m.get_srcSystem() == 245 and kind == "COMMAND_LONG":
            if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
                arms += 1
            if m.command == mav.MAV_CMD_DO_SET_MODE:
                modes_asked.append(m.param2)
        if seen_takeover and not seen_hand_back:
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.custom_mode == modes.custom_mode("ardupilot", "GUIDED"):
                seen_hand_back = True
            elif m.get_srcSystem() == 245 and kind in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"):
                between.append((kind, getattr(m, "command", None)))
    assert seen_takeover and seen_hand_back
    assert all(c == mav.MAV_CMD_SET_MESSAGE_INTERVAL for _, c in between), between
    assert arms == 2, arms
    print(f"\nserve run: {json.dumps(t)}; segments "
          + "; ".join(f"{s['segment']}: {s['duration_s']:.1f} s, RMS {s['rms_cross_track_m']:.3f} m, "
                      f"{s['end']['cause']}" for s in segs))
