"""The companion's pure parts, without asyncio or sockets: the supervisor's state machine
(takeover, failsafe, hold stream) and the telemetry state (HEARTBEAT, reordered frames, the
autopilot's timeline and its reboot), fed with real MAVLink frames."""

from __future__ import annotations

from collections import Counter

import pytest

from daif_mav.companion.flight import (DONE, HOLDING, PREPARING, TAKEN_OVER, TRACKING, WAITING,
                                       FlightMetrics)
from daif_mav.companion.offboard import mask_for
from daif_mav.companion.flight import MASK_ACCELERATION, MASK_POS_VEL, MASK_VELOCITY
from daif_mav.companion.supervisor import Health, Supervisor
from daif_mav.companion.telemetry import REBOOT_CONFIRMATIONS, Telemetry
from daif_mav.link import mavlink as mav
from daif_mav.link.frames import FrameParser

AP = mav.MAVLink(None, srcSystem=1, srcComponent=1)
PX4_OFFBOARD = 393216   # custom_mode of PX4's OFFBOARD
PX4_POSCTL = 196608


def _wire(msg, sender=AP):
    """The message as the companion receives it: packed, then parsed back from its bytes."""
    parser = FrameParser(mav.MAVLinkSigning(), Counter(), datagram=True)
    (parsed,) = parser.feed(bytes(msg.pack(sender)))
    return parsed


def _heartbeat(custom_mode=PX4_OFFBOARD, armed=True, sender=AP):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return _wire(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                               custom_mode, mav.MAV_STATE_ACTIVE, 3), sender)


def _position(ms, x=0.0):
    return _wire(mav.MAVLink_local_position_ned_message(ms, x, 0.0, -5.0, 0.5, 0.0, 0.0))


def _telemetry():
    return Telemetry(1, 1, None, Counter(), FlightMetrics(5.0))


# -- the supervisor ---------------------------------------------------------------------------
def test_a_mode_not_asked_for_or_a_disarm_is_a_takeover_only_in_command():
    s = Supervisor()
    assert s.phase == WAITING and s.on_mode("POSCTL") is None and s.on_armed(False) is None
    s.in_command, s.expected_modes = True, {"OFFBOARD"}
    assert s.on_mode("OFFBOARD") is None
    assert s.on_mode("POSCTL") == "mode changed to POSCTL"
    assert s.on_armed(False) == "disarmed" and s.on_armed(True) is None


def test_landing_is_a_takeover_while_tracking_and_only_on_a_change():
    s = Supervisor()
    s.in_command, s.phase = True, PREPARING
    assert s.on_landed(None, mav.MAV_LANDED_STATE_ON_GROUND) is None   # still on the ground before
    s.phase = TRACKING
    assert s.on_landed(mav.MAV_LANDED_STATE_IN_AIR, mav.MAV_LANDED_STATE_LANDING) == "landing"
    assert s.on_landed(mav.MAV_LANDED_STATE_IN_AIR, mav.MAV_LANDED_STATE_ON_GROUND) == "landed"
    assert s.on_landed(mav.MAV_LANDED_STATE_LANDING, mav.MAV_LANDED_STATE_LANDING) is None


def test_after_a_takeover_nothing_is_sent_and_it_happens_once():
    s = Supervisor()
    s.phase, s.in_command = TRACKING, True
    assert s.may_command and s.may_stream and s.steps
    assert s.take_over() is True
    assert (s.phase, s.in_command, s.may_command, s.may_stream, s.steps) == (TAKEN_OVER, False, False, False, False)
    assert s.take_over() is False          # already taken over: no second report
    s.phase = DONE
    assert s.take_over() is False and s.may_command and not s.may_stream


def test_failsafe_stops_motion_while_telemetry_is_stale_then_resumes():
    s = Supervisor()
    s.phase = TRACKING
    assert [s.health(stale, False) for stale in (False, True, True, True, False, False)] == [
        None, Health.FAILSAFE, Health.STOP, Health.STOP, Health.RESUME, None]
    assert not s.failsafe and s.steps


@pytest.mark.parametrize("phase, px4, action", [
    (PREPARING, True, Health.STREAM), (HOLDING, True, Health.STREAM), (PREPARING, False, None),
    (WAITING, True, None), (TAKEN_OVER, True, None), (DONE, True, None)])
def test_px4_gets_a_zero_velocity_stream_while_preparing_and_holding(phase, px4, action):
    s = Supervisor()
    s.phase = phase
    assert s.health(True, px4) is action and not s.failsafe


# -- the telemetry state ----------------------------------------------------------------------
def test_heartbeat_says_what_changed_and_ignores_other_systems():
    tel = _telemetry()
    first = tel.heartbeat(_heartbeat(), 1)
    assert first.first and first.mode == "OFFBOARD" and first.armed is True and tel.flavour == "px4"
    assert tel.heartbeat(_heartbeat(), 2) == (None, "OFFBOARD", None, False)   # nothing new
    change = tel.heartbeat(_heartbeat(PX4_POSCTL, armed=False), 3)
    assert (change.mode_before, change.mode, change.armed) == ("OFFBOARD", "POSCTL", False)
    assert tel.heartbeat(_heartbeat(sender=mav.MAVLink(None, srcSystem=7, srcComponent=1)), 4) is None
    assert tel.counters["ignored_other_system"] == 1 and tel.last_heartbeat_ns == 3


def test_a_late_frame_is_reordered_and_gaps_count_as_lost():
    tel = _telemetry()
    frames = []
    for seq in range(6):  # sequence numbers 0..5
        sender = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        sender.seq = seq
        frames.append(_heartbeat(sender=sender))
    now = 10_000_000_000
    assert not tel.reordered(frames[0], now) and not tel.reordered(frames[3], now + 1)
    assert tel.reordered(frames[1], now + 2)                # older than 3: a late HEARTBEAT
    assert tel.counters["reordered_heartbeats"] == 1 and tel.metrics.frames_lost == 2
    assert not tel.reordered(frames[2], now + 2_000_000_000)  # after a second's silence: taken


def test_samples_stay_on_the_autopilots_timeline_until_a_reboot_is_confirmed():
    tel = _telemetry()
    assert tel.position_sample(_position(5000), 1).rejected is None and tel.sample_fresh
    assert tel.position_sample(_position(5000), 2).rejected == "out of order or repeated timestamp"
    results = [tel.position_sample(_position(100 + 20 * k), 3 + k) for k in range(REBOOT_CONFIRMATIONS)]
    assert [r.rejected for r in results[:-1]] == ["out of order or repeated timestamp"] * (REBOOT_CONFIRMATIONS - 1)
    assert results[-1].rejected is None and results[-1].reboot_jump_s == pytest.approx(0.14 - 5.0)
    assert tel.counters["reboots"] == 1 and tel.last_t_s == pytest.approx(0.14)
    assert tel.metrics.received == 2 + REBOOT_CONFIRMATIONS and tel.metrics.rejected == REBOOT_CONFIRMATIONS


def test_the_flights_setpoint_type_picks_its_mask():
    assert (mask_for("velocity"), mask_for("acceleration"), mask_for("position")) == (
        MASK_VELOCITY, MASK_ACCELERATION, MASK_POS_VEL)
