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
import socket

import pytest
from pymavlink import mavutil

from daif_mav.companion import CompanionConfig
from daif_mav.companion.config import add_arguments, from_args
from daif_mav.companion.flight import STANDBY, FlightMetrics
from daif_mav.companion.supervisor import Health, Supervisor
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
    # --duration's hold: the vehicle stays in the setpoint mode if the hold was refused; only the
    # operator's switch out and back hands it over again
    held = Standby("GUIDED", arm=False, cause="duration", reboots=0)
    assert held.update(_obs())[0] == WAIT and held.update(_obs(mode="LOITER"))[0] == WAIT
    assert held.update(_obs())[0] == RESUME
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


def test_standby_streams_zero_velocity_to_px4_only_and_watches_nothing():
    sup = Supervisor()
    sup.phase, sup.in_command, sup.expected_modes, sup.failsafe = "tracking", True, {"OFFBOARD"}, True
    sup.new_segment()
    assert sup.phase == STANDBY and not sup.in_command and not sup.failsafe
    assert sup.on_mode("POSCTL") is None and sup.on_armed(False) is None     # nobody's command watched
    assert sup.health(stale=False, streams_to_prepare=True) is Health.STREAM  # PX4: OFFBOARD needs it
    assert sup.health(stale=False, streams_to_prepare=False) is None          # ArduPilot: nothing
    assert sup.may_stream and sup.may_command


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
#: the operator's mode, and the setpoint mode, per autopilot
OPERATOR_MODE = {"ardupilot": "LOITER", "px4": "POSCTL"}


def _set_mode(op, flavour, name):
    op.send(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                             *modes.set_mode_params(flavour, name), 0, 0, 0, 0))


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


def _sent_while_handed_over(tlog, flavour):
    """What the companion sent from the takeover's HEARTBEAT to the hand-back's, and how many
    arm commands it sent in all."""
    log = mavutil.mavlink_connection(str(tlog))
    taken, back = modes.custom_mode(flavour, OPERATOR_MODE[flavour]), modes.custom_mode(flavour, modes.SETPOINT_MODE[flavour])
    state, between, arms = "before", [], 0
    while (m := log.recv_match()) is not None:
        kind, ours = m.get_type(), m.get_srcSystem() == 245
        if kind == "HEARTBEAT" and m.get_srcSystem() == 1:
            if state == "before" and m.custom_mode == taken:
                state = "handed over"
            elif state == "handed over" and m.custom_mode == back:
                state = "after"
        elif ours and kind == "COMMAND_LONG" and m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
            arms += 1
        if state == "handed over" and ours and kind == "COMMAND_LONG":
            between.append(("command", m.command))
        elif state == "handed over" and ours and kind == "SET_POSITION_TARGET_LOCAL_NED":
            between.append(("setpoint", (m.vx, m.vy, m.vz, m.afx, m.afy, m.afz)))
    return state, between, arms


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_serve_flies_a_new_segment_after_a_takeover_an_outage_and_a_restart(tmp_path, monkeypatch, flavour):
    """One process: the operator's takeover (LOITER / POSCTL) and hand-back (GUIDED / OFFBOARD),
    a 20 s link outage (Copter's GUIDED survives it and the companion resumes by itself; PX4
    holds after its 1 s offboard loss and the operator hands back again), then the emulator
    restarted (a new boot, disarmed on the ground: --arm flies the start's sequence again).
    The service manager (a local NOTIFY_SOCKET) is told READY once, fed WATCHDOG while the
    companion waits, and told in STATUS= what it waits for."""
    tlog, metrics = tmp_path / "serve.tlog", tmp_path / "serve.json"
    want = modes.SETPOINT_MODE[flavour]
    t: dict = {}
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", sock_path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    told: list = []   # (emulator time, notification)

    async def drain(emu):   # as systemd does: read as it comes
        while True:
            while True:
                try:
                    told.append((emu.now(), sock.recv(4096).decode()))
                except BlockingIOError:
                    break
            await asyncio.sleep(0.05)

    async def script(companion, emus, op):
        emu = emus[1]
        reader = asyncio.ensure_future(drain(emu))
        await _tracking(companion, 1, 6.0)
        t["takeover"] = emu.now()
        _set_mode(op, flavour, OPERATOR_MODE[flavour])            # the operator takes over
        await _until(lambda: companion.phase == "standby")
        t["standby"] = emu.now()
        await _until(lambda: emu.now() >= t["takeover"] + 3.0)
        _set_mode(op, flavour, want)                              # ... and hands back
        await _tracking(companion, 2, 6.0)
        t["outage"] = emu.now()
        emu.uplink.loss = emu.downlink.loss = 1.0               # the link dark, both ways
        await _until(lambda: companion.vehicle.stopping)        # the segment ends (then its hold)
        t["segment_2_end"] = emu.now()
        await _until(lambda: emu.now() >= t["outage"] + OUTAGE_S)
        emu.uplink.loss = emu.downlink.loss = 0.0
        t["link_back"] = emu.now()
        if flavour == "px4":                                     # PX4 went to Hold on its own
            await _until(lambda: "hand back" in companion.vehicle.serve.waiting)
            _set_mode(op, flavour, want)
        await _until(lambda: companion.vehicle.serve.number == 3)
        t["segment_3"] = emu.now()
        await _tracking(companion, 3, 6.0)
        t["restart"] = emu.now()
        reader.cancel()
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
        emu = EmulatorConfig(autopilot=flavour, speedup=4.0, seed=5, arm_delay_s=1.0, sensor_noise=(0.01, 0.01),
                             link=LinkParams(latency_up_s=0.1, latency_down_s=0.1),
                             gcs_connect=f"udpout:127.0.0.1:{op.local_address[1]}")
        try:
            return await asyncio.wait_for(
                fly_emulated(cfg, [emu], during=lambda c, emus: script(c, emus, op)), 600)
        finally:
            await op.close()

    flight = lockstep.run(main())
    sock.close()
    doc = flight.metrics
    segs = doc["segments"]
    assert doc["serve"]["segments"] == 4, [s["end"] for s in segs]
    assert [s["end"]["cause"] for s in segs] == ["takeover", "link", "reboot", "stopped"], segs
    after_outage = f"link back, still in {want}" if flavour == "ardupilot" else "operator's hand-back"
    assert [s["start"]["reason"] for s in segs] == [
        "start", "operator's hand-back", after_outage, "the start again (--arm): the autopilot restarted"], segs
    assert segs[0]["end"]["reason"] == f"operator takeover: mode changed to {OPERATOR_MODE[flavour]}"
    assert segs[1]["end"]["reason"].startswith("link lost: no telemetry for 5.")
    for s in segs:   # each a flight of its own: flown, tracked, its own figures
        assert s["duration_s"] > 5.0 and s["rms_cross_track_m"] < 0.5, s
        assert s["setpoints_sent"] > 100, s
    assert doc["duration_s"] == pytest.approx(sum(s["duration_s"] for s in segs))
    assert json.loads(metrics.read_text())["serve"]["segments"] == 4     # written at SIGTERM
    # timing (the emulator's seconds): standby at once after the takeover; the outage ends the
    # segment after 5 s; the next one starts as soon as the link is back (Copter) and the
    # restart is seen and flown from the start within seconds of the new boot
    assert t["standby"] - t["takeover"] < 0.5, t
    assert 5.0 < t["segment_2_end"] - t["outage"] < 6.0, t
    assert flavour == "px4" or t["segment_3"] - t["link_back"] < 1.5, t
    assert t["segment_4_at_boot_s"] < 6.0, t
    # handed over, the companion sent no command but the stream requests, and (PX4, which needs
    # them to accept OFFBOARD again, ignoring them meanwhile) only zero-velocity setpoints;
    # it armed at the start and after the restart, never otherwise
    state, between, arms = _sent_while_handed_over(tlog, flavour)
    assert state == "after"
    assert {c for k, c in between if k == "command"} <= {mav.MAV_CMD_SET_MESSAGE_INTERVAL}, between
    setpoints = [v for k, v in between if k == "setpoint"]
    assert all(not any(v) for v in setpoints), setpoints[:3]
    assert (len(setpoints) > 20) == (flavour == "px4"), len(setpoints)
    assert arms == 2, arms
    # the service manager: ready once; fed through the outage (WATCHDOG every 0.5 s of the host's
    # clock: the emulator runs 4x); told what the companion waits for
    assert sum(m.startswith("READY=1") for _, m in told) == 1, told[:3]
    dogs = [x for x, m in told if m == "WATCHDOG=1" and t["outage"] < x < t["link_back"]]
    assert len(dogs) >= 0.8 * OUTAGE_S / 4.0 / 0.5, len(dogs)
    status = [m for _, m in told if m.startswith("STATUS=")]
    assert f"STATUS=standby after segment 1: waiting for the operator to hand back ({want})" in status, status
    assert "STATUS=standby after segment 2: waiting for the link and the autopilot (no HEARTBEAT)" in status, status
    assert "STATUS=tracking (segment 3)" in status, status
    print(f"\nserve run ({flavour}): {json.dumps({k: round(x, 2) for k, x in t.items()})}; segments "
          + "; ".join(f"{s['segment']}: {s['duration_s']:.1f} s, RMS {s['rms_cross_track_m']:.3f} m, "
                      f"{s['end']['cause']}" for s in segs))


def test_a_start_that_could_not_go_on_is_tried_again_once_the_autopilot_is_ready():
    """A cold-booted Copter sends no position until its EKF origin (here 30 s): past
    --ready-timeout the first segment ends as an error, not the process; the start is flown again
    once positions come (no sooner than RETRY_S after the failure)."""
    async def script(companion, emus):
        await _tracking(companion, 2, 3.0)
        companion.stop("SIGTERM")

    async def main():
        cfg = CompanionConfig(serve=True, arm=True, quiet=True, settle=1.0, ready_timeout=3.0).validate()
        emu = EmulatorConfig(autopilot="ardupilot", speedup=4.0, seed=6, arm_delay_s=1.0, ekf_origin_s=30.0,
                             link=LinkParams(latency_up_s=0.05, latency_down_s=0.05))
        return await asyncio.wait_for(fly_emulated(cfg, [emu], during=script), 300)

    flight = lockstep.run(main())
    segs = flight.metrics["segments"]
    assert [s["end"]["cause"] for s in segs] == ["error", "stopped"], [s["end"] for s in segs]
    assert segs[0]["end"]["reason"].startswith("autopilot not ready after --ready-timeout 3 s"), segs[0]["end"]
    assert segs[0]["duration_s"] == 0.0 and segs[0]["setpoints_sent"] == 0
    assert segs[1]["start"]["reason"] == "the start again (--arm)"
    assert segs[1]["duration_s"] > 2.5 and segs[1]["rms_cross_track_m"] < 0.5, segs[1]
    assert flight.emulator.truth().armed
