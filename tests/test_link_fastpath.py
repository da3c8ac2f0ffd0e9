"""The link layer's hot path: the pre-compiled setpoint encoder packs exactly what pymavlink
packs (ids, sequence numbers, trailing-zero truncation, signing), and ``on_batch_end`` runs once
per datagram, after all of its messages."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given, settings, strategies as st

from daif_mav.link import FramePacker, mavlink, open_endpoint
from daif_mav.link.fastpack import SET_POSITION_TARGET_LOCAL_NED

SP = mavlink.MAVLink_set_position_target_local_ned_message
floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


def _pymavlink_frame(mav, fields):
    """What MavEndpoint.encode does with a pymavlink message built from wire-order fields."""
    wire = dict(zip(SP.ordered_fieldnames, fields))
    frame = bytes(SP(*(wire[n] for n in SP.fieldnames)).pack(mav))
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    return frame


def _pair_of_encoders(signed: bool, link_id: int = 3):
    a = mavlink.MAVLink(None, srcSystem=7, srcComponent=191)
    b = mavlink.MAVLink(None, srcSystem=7, srcComponent=191)
    if signed:
        for m in (a, b):
            m.signing.secret_key = bytes(range(32))
            m.signing.link_id = link_id
            m.signing.sign_outgoing = True
            m.signing.timestamp = 123456789
    return a, b


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.lists(floats, min_size=11, max_size=11), st.integers(0, 0xFFFF),
       st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.booleans(), st.integers(0, 300))
def test_setpoint_frames_are_byte_identical_to_pymavlink(ms, values, mask, sysid, compid, frame, signed, seq0):
    a, b = _pair_of_encoders(signed)
    a.seq = b.seq = seq0 % 256
    fields = (ms, *values, mask, sysid, compid, frame)
    for _ in range(2):  # and the state after it: sequence, packet count, signing timestamp
        assert SET_POSITION_TARGET_LOCAL_NED.pack(b, *fields) == _pymavlink_frame(a, fields)
        assert (b.seq, b.total_packets_sent, b.signing.timestamp) == (a.seq, a.total_packets_sent,
                                                                       a.signing.timestamp)


def test_truncated_payloads_and_sequence_wrap():
    a, b = _pair_of_encoders(False)
    a.seq = b.seq = 255
    zeros = (0,) * 16  # every byte zero: MAVLink 2 keeps one payload byte
    tail = (5, *([0.0] * 11), 0, 0, 0, 0)
    for fields in (zeros, tail, (1, 1.0, *([0.0] * 10), 0x0DC7, 1, 1, 0)):
        ours = SET_POSITION_TARGET_LOCAL_NED.pack(b, *fields)
        assert ours == _pymavlink_frame(a, fields)
        assert b.seq == a.seq
    assert b.seq == 2  # 255 -> 0 -> 1 -> 2


def test_frames_decode_as_the_message_they_encode():
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    dec = mavlink.MAVLink(None)
    frame = SET_POSITION_TARGET_LOCAL_NED.pack(enc, 4242, 1.0, 2.0, -3.0, 0.5, -0.25, 0.125, 0, 0, 0,
                                               0, 0, 0x0DC7, 1, 1, mavlink.MAV_FRAME_LOCAL_NED)
    msg = dec.parse_char(frame)
    assert msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (msg.time_boot_ms, msg.vx, msg.vy, msg.vz, msg.type_mask, msg.coordinate_frame) == (
        4242, 0.5, -0.25, 0.125, 0x0DC7, mavlink.MAV_FRAME_LOCAL_NED)
    assert (msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq()) == (1, 191, 0)


def test_packer_refuses_messages_with_arrays_or_strings():
    with pytest.raises(ValueError):
        FramePacker(mavlink.MAVLink_statustext_message)
    with pytest.raises(ValueError):
        FramePacker(mavlink.MAVLink_autopilot_version_message)
    FramePacker(mavlink.MAVLink_local_position_ned_message)


async def test_send_packed_and_batch_end_once_per_datagram():
    events = []
    a = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=1,
                            on_message=lambda rx: events.append(rx.msg.get_type()),
                            on_batch_end=lambda: events.append("end"))
    b = await open_endpoint(f"udpout:127.0.0.1:{a.local_address[1]}", source_system=255, source_component=190)
    try:
        hb = b.encode(b.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        assert b.send_packed(SET_POSITION_TARGET_LOCAL_NED, 1, *([0.0] * 11), 0x0DC7, 1, 1, 1)
        assert b.send_bytes(hb + hb)  # two frames in one datagram: one batch
        assert b.send_bytes(b"\x00garbage")  # nothing decoded: no batch
        assert b.send_bytes(hb)
        for _ in range(200):
            if events.count("end") >= 3:
                break
            await asyncio.sleep(0.005)
        await asyncio.sleep(0.02)
        assert events == ["SET_POSITION_TARGET_LOCAL_NED", "end", "HEARTBEAT", "HEARTBEAT", "end", "HEARTBEAT", "end"]
        assert b.counters["tx_messages"] == 4 and b.mav.seq == 2  # send_packed moved the sequence
    finally:
        await a.close()
        await b.close()
