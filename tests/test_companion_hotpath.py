"""The companion's hot path (telemetry in -> setpoint out, run by the reader itself): one step
per datagram on its newest sample, none outside tracking, a failed step ends the run with its
exception, the setpoint leaves bounded, and the float versions of the checks agree with the
NumPy ones they replace."""

from __future__ import annotations

import asyncio
import io
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from daif_mav.companion import CompanionConfig, Vehicle
from daif_mav.core.profiles import PROFILES
from daif_mav.companion.flight import (MASK_ACCELERATION, MASK_POS_VEL, MASK_VELOCITY, MAX_ABS_POSITION_M,
                                       MAX_ABS_VELOCITY_M_S, FlightLoop, bound_setpoint,
                                       bound_values, validate_sample)
from daif_mav.link import mavlink as mav


class EndpointStub:
    """Collects what the companion sends, encoded with a real encoder."""

    def __init__(self):
        self.mav = mav.MAVLink(None, srcSystem=245, srcComponent=mav.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.frames: list[bytes] = []

    def send_packed(self, packer, *fields):
        self.frames.append(packer.pack(self.mav, *fields))
        return True

    def send(self, msg):
        self.frames.append(bytes(msg.pack(self.mav)))
        return True

    def decoded(self):
        dec = mav.MAVLink(None)
        return [dec.parse_char(f) for f in self.frames]


def _tracking_companion(**cfg):
    c = Vehicle(CompanionConfig(quiet=True, delay="0.1", **cfg).validate(), out=io.StringIO())
    c.ep = EndpointStub()
    c.target_sysid = 1
    c.flavour = "px4"
    prof = PROFILES[("px4", "velocity")]
    c.flight = FlightLoop("daif", prof, c.cfg.make_path(), c.cfg.altitude, c.cfg.max_speed, c.cfg.max_accel)
    c.offboard.mask = MASK_VELOCITY
    c.t_track0 = 1.0
    c.flight.begin(1.0)
    c.phase = "tracking"
    return c


def _position(ms, x=1.0, vx=0.1):
    return mav.MAVLink_local_position_ned_message(ms, x, 2.0, -5.0, vx, 0.0, 0.0)


def test_one_step_per_datagram_on_its_newest_sample():
    c = _tracking_companion()
    steps = []
    command = c.flight.command_state
    c.flight.command_state = lambda t_s, y, t_act: steps.append((t_s, y.copy())) or command(t_s, y, t_act)
    c.on_position(_position(1000), 11)
    c.on_position(_position(1020, x=1.5), 12)  # two samples read from one chunk
    c.on_batch_end()
    assert [t for t, _ in steps] == [1.02] and steps[0][1][0] == 1.5
    c.on_batch_end()  # nothing new: no step
    assert len(steps) == 1 and len(c.ep.frames) == 1 and c.metrics.setpoints == 1
    c.on_position(_position(1040), 13)
    c.on_batch_end()
    assert [t for t, _ in steps] == [1.02, 1.04] and len(c.ep.frames) == 2
    sp = c.ep.decoded()[-1]
    assert sp.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and sp.type_mask == MASK_VELOCITY
    assert (sp.target_system, sp.target_component, sp.coordinate_frame) == (1, 1, mav.MAV_FRAME_LOCAL_NED)
    cmd = c.flight._cmd
    assert np.allclose([sp.vx, sp.vy, sp.vz], cmd, atol=1e-6)
    rec = c.metrics
    assert rec.t_last == pytest.approx(0.04)  # the bookkeeping after the send ran


@pytest.mark.parametrize("why", ["waiting", "holding", "taken over", "failsafe", "shutting down"])
def test_no_step_outside_tracking(why):
    c = _tracking_companion()
    if why == "failsafe":
        c.supervisor.failsafe = True
    elif why == "shutting down":
        c.control.active = False
    else:
        c.phase = why
    c.on_position(_position(1000), 1)
    c.on_batch_end()
    assert c.ep.frames == [] and c.metrics.setpoints == 0
    assert c.telemetry.sample[0] == 1.0  # the sample itself is kept (freshness, position)


async def test_a_failing_step_ends_the_run_with_its_exception():
    c = _tracking_companion()
    c.control.fault = asyncio.get_running_loop().create_future()

    def broken(*args):
        raise RuntimeError("controller bug")

    c.flight.command_state = broken
    c.on_position(_position(1000), 1)
    c.on_batch_end()  # does not raise into the endpoint (which would only count it)
    with pytest.raises(RuntimeError, match="controller bug"):
        await asyncio.wait_for(c.control.failed(), 1.0)
    c.on_position(_position(1020), 2)
    c.on_batch_end()
    assert c.ep.frames == []  # no step after the fault


def test_a_sample_the_controller_refuses_is_dropped_and_the_controller_restarted():
    c = _tracking_companion()
    resets = []
    c.flight.reset = lambda: resets.append(1)

    def refuse(*args):
        raise ValueError("bad sample")

    c.flight.command_state = refuse
    c.on_position(_position(1000), 1)
    c.on_batch_end()
    assert c.metrics.rejected == 1 and resets == [1] and c.ep.frames == []
    assert c.counters["controller: bad sample"] == 1


def test_setpoints_leave_bounded_and_never_after_a_takeover():
    c = _tracking_companion()
    c.offboard.send(MASK_VELOCITY, np.array([30.0, -40.0, 0.0]))
    c.offboard.send(MASK_ACCELERATION, np.array([0.0, 9.0, 12.0]))
    c.offboard.send(MASK_VELOCITY, np.array([math.nan, 0.0, 0.0]))
    c.offboard.send(MASK_POS_VEL, [1.0, 2.0, -5.0, 0.5, 0.0, 0.0])
    vel, acc, stop, posvel = c.ep.decoded()
    assert vel.type_mask == MASK_VELOCITY and np.allclose([vel.vx, vel.vy, vel.vz], [3.0, -4.0, 0.0])
    assert acc.type_mask == MASK_ACCELERATION and np.allclose([acc.afx, acc.afy, acc.afz], [0.0, 1.5, 2.0])
    assert stop.type_mask == MASK_VELOCITY and (stop.vx, stop.vy, stop.vz) == (0.0, 0.0, 0.0)
    assert posvel.type_mask == MASK_POS_VEL and (posvel.x, posvel.y, posvel.z, posvel.vx) == (1.0, 2.0, -5.0, 0.5)
    assert (c.metrics.setpoints, c.metrics.setpoints_clamped, c.metrics.setpoints_nonfinite) == (4, 2, 1)
    assert [m.get_seq() for m in (vel, acc, stop, posvel)] == [0, 1, 2, 3]
    c.take_over("test")
    c.offboard.send(MASK_VELOCITY, np.zeros(3))
    assert len(c.ep.frames) == 4


# -- the float checks against the NumPy versions they replace ---------------------------------
def _bound_numpy(mask, values, max_speed, max_accel):
    values = np.asarray(values, dtype=float)
    if not np.isfinite(values).all() or (mask == MASK_POS_VEL and np.abs(values[:3]).max() > MAX_ABS_POSITION_M):
        return MASK_VELOCITY, np.zeros(3), "non-finite"
    limit, part = ((max_accel, slice(0, 3)) if mask == MASK_ACCELERATION else
                   (max_speed, slice(3, 6) if mask == MASK_POS_VEL else slice(0, 3)))
    norm = float(np.linalg.norm(values[part]))
    if norm <= limit:
        return mask, values, None
    values = values.copy()
    values[part] *= limit / norm
    return mask, values, "clamped"


value = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 5.0, -2.5]))


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.sampled_from([MASK_VELOCITY, MASK_ACCELERATION, MASK_POS_VEL]), st.lists(value, min_size=6, max_size=6),
       st.floats(0.1, 20.0), st.floats(0.1, 20.0))
def test_bound_values_agrees_with_numpy(mask, values, max_speed, max_accel):
    values = values if mask == MASK_POS_VEL else values[:3]
    want_mask, want, want_why = _bound_numpy(mask, values, max_speed, max_accel)
    got_mask, got, got_why = bound_values(mask, list(values), max_speed, max_accel)
    assert (got_mask, got_why) == (want_mask, want_why)
    # the same command up to the last bit of float64, the same in the frame's float32
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)
    assert np.array_equal(np.array(got, dtype=np.float32), want.astype(np.float32))
    if got_why == "clamped":  # within the limit: bounding again changes nothing
        assert bound_values(got_mask, got, max_speed, max_accel)[2] is None
    np_mask, np_values, np_why = bound_setpoint(mask, np.array(values), max_speed, max_accel)
    assert (np_mask, np_why) == (got_mask, got_why) and np.array_equal(np_values, np.array(got, dtype=float))


def _validate_reference(pos, vel):
    for v in (*pos, *vel):
        if not math.isfinite(v):
            return "non-finite value"
    if max(abs(v) for v in pos) > MAX_ABS_POSITION_M:
        return "position out of range"
    if max(abs(v) for v in vel) > MAX_ABS_VELOCITY_M_S:
        return "velocity out of range"
    return None


big = st.one_of(st.floats(-2e4, 2e4), st.sampled_from([math.nan, math.inf, 1e4, 1e4 + 1, 100.0, 100.5]))


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.tuples(big, big, big), st.tuples(big, big, big))
def test_validate_sample_agrees_with_the_reference(pos, vel):
    assert validate_sample(pos, vel) == _validate_reference(pos, vel)
