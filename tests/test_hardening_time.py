"""Telemetry time: jumps back (autopilot reboot), reordering, repeats, stray old frames.

The companion's telemetry handler is fed sequences of LOCAL_POSITION_NED timestamps; what it
passes on (``_sample``, the controller's input) must move forward in time, except right after a
confirmed reboot, when the controller and the clock fit are reset first.
"""

import io

import pytest

from hypothesis import given, settings, strategies as st

from daif_mav.companion import CompanionConfig, Vehicle
from daif_mav.link import mavlink as mav


class FlightStub:
    class Target:
        t0_s = 0.0

    def __init__(self):
        self.resets = 0
        self.target = self.Target()

    def shift_time(self, jump_s):  # the flight loop's interface: its clock origin moves
        self.target.t0_s += jump_s

    def reset(self):
        self.resets += 1


def _companion():
    c = Vehicle(CompanionConfig(quiet=True).validate(), out=io.StringIO())
    c.flight = FlightStub()
    c.t_track0 = 0.0
    return c


def _feed(c, times_ms):
    """Feed samples; returns [(t_s, reset_before)] of those passed on to the controller."""
    out = []
    for i, ms in enumerate(times_ms):
        resets = c.flight.resets
        before = c.telemetry.sample
        c.on_position(mav.MAVLink_local_position_ned_message(ms, 1.0, 2.0, -5.0, 0.1, 0, 0), i)
        if c.telemetry.sample is not before:
            out.append((c.telemetry.sample[0], c.flight.resets > resets))
    return out


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.lists(st.integers(-6000, 300), min_size=1, max_size=200), st.integers(0, 2**31))
def test_the_controller_never_sees_time_step_back(steps_ms, start_ms):
    t, times = start_ms, []
    for d in steps_ms:
        t = max(0, min(2**32 - 1, t + d))
        times.append(t)
    c = _companion()
    passed = _feed(c, times)
    for (a, _), (b, reset) in zip(passed, passed[1:]):
        assert b > a or reset, (a, b)
    assert c.metrics.rejected == len(times) - len(passed)


def test_a_reboot_resets_once_and_flight_time_carries_on():
    c = _companion()
    c.t_track0 = c.flight.target.t0_s = 100.0
    before = [100_000 + 20 * i for i in range(100)]          # 100.00 .. 101.98 s
    after = [300 + 20 * i for i in range(100)]               # the new boot: 0.3 s ..
    passed = _feed(c, before + after)
    assert c.counters["reboots"] == 1 and c.flight.resets == 1 and c.clock.resets == 1
    assert len(passed) == 200 - 2                           # 2 samples confirm the reboot
    t_reboot = passed[100][0]
    assert passed[100][1] and t_reboot == 0.34
    # flight time carries on: the first sample after the reboot is at 1.98 s of flight, as
    # the last one before it (the outage itself is not flight time)
    assert t_reboot - c.t_track0 == pytest.approx(1.98)
    assert c.flight.target.t0_s == pytest.approx(c.t_track0)


def test_one_stale_frame_does_not_reset_the_flight():
    c = _companion()
    times = [50_000 + 20 * i for i in range(50)]
    times[25] = 10_000                                       # a replayed / stale frame
    times.insert(40, 45_000)
    passed = _feed(c, times)
    assert c.counters.get("reboots", 0) == 0 and c.flight.resets == 0
    assert len(passed) == len(times) - 2
    assert c.counters["rejected: out of order or repeated timestamp"] == 2


def test_reordered_samples_are_dropped_not_fed_back():
    c = _companion()
    times = [1000, 1040, 1020, 1060, 1060, 1100, 1080, 1120]
    passed = _feed(c, times)
    assert [t for t, _ in passed] == [1.0, 1.04, 1.06, 1.1, 1.12]
    assert c.metrics.rejected == 3 and c.flight.resets == 0
