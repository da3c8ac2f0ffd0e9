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


# -- the datagram decoder: what pymavlink's parser returns, or nothing --------------------------
import collections  # noqa: E402

from daif_mav.link import FrameParser  # noqa: E402
from daif_mav.link import frames as endpoint_module  # noqa: E402  (the parser's module)
from daif_mav.link.fastpack import decode_datagram  # noqa: E402


def _frames(draw_values, sysid, compid, seq):
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enc.seq = seq
    v = draw_values
    return [
        bytes(mavlink.MAVLink_local_position_ned_message(int(abs(v[0]) * 1000) % 2**32, *v[1:7]).pack(enc)),
        bytes(mavlink.MAVLink_set_position_target_local_ned_message(
            5, 1, 1, 1, 0x0DC7, *v[:11]).pack(enc)),
        bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(enc)),        # trailing zeros
        bytes(mavlink.MAVLink_timesync_message(0, 123456789).pack(enc)),
        bytes(mavlink.MAVLink_command_ack_message(511, 0).pack(enc)),                 # extensions
        bytes(mavlink.MAVLink_statustext_message(4, b"hello").pack(enc)),             # a string
        bytes(mavlink.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0).pack(enc)),      # all zero
    ]


def _messages_state(msgs):
    out = []
    for m in msgs:
        d = dict(vars(m))
        d["_header"] = vars(d["_header"])
        out.append(d)
    return out


def _parse_both(datagrams, key=None):
    """(fast-path parser, pymavlink-only parser) results: messages, counters, parser totals."""
    results = []
    for fast in (True, False):
        enc = mavlink.MAVLink(None)
        if key is not None:
            enc.signing.secret_key = key
        parser = FrameParser(enc.signing, collections.Counter(), datagram=True)
        real = endpoint_module.decode_datagram
        if not fast:
            endpoint_module.decode_datagram = lambda data, mav: None
        try:
            msgs = [_messages_state(parser.feed(d)) for d in datagrams]
        finally:
            endpoint_module.decode_datagram = real
        m = parser.mav
        results.append((msgs, dict(parser.counters), m.total_bytes_received, m.total_packets_received,
                        m.total_receive_errors))
    return results


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.floats(-1e4, 1e4, width=32), min_size=11, max_size=11), st.integers(1, 255),
       st.integers(0, 255), st.integers(0, 255), st.integers(0, 6), st.integers(0, 80), st.integers(0, 255))
def test_datagram_decoder_returns_what_pymavlink_returns(values, sysid, compid, seq, pick, cut, flip):
    frames = _frames(values, sysid, compid, seq)
    f = frames[pick]
    corrupt = bytearray(f)
    corrupt[cut % len(f)] ^= flip or 1
    datagrams = [f, bytes(corrupt), f[: cut % len(f)], f + frames[(pick + 1) % len(frames)], f + b"\x00", *frames]
    fast, slow = _parse_both(datagrams)
    assert fast == slow


def test_datagram_decoder_takes_only_the_plain_case():
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    pos = bytes(mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -5.0, 0.5, 0.5, 0.0).pack(enc))
    mav = mavlink.MAVLink(None)
    msg = decode_datagram(pos, mav)
    assert msg.get_type() == "LOCAL_POSITION_NED" and (msg.x, msg.vz, msg.get_seq()) == (1.0, 0.0, 0)
    assert mav.total_packets_received == 1
    text = bytes(mavlink.MAVLink_statustext_message(4, b"hi").pack(enc))
    assert decode_datagram(text, mav) is None                       # a string field
    assert decode_datagram(pos + pos, mav) is None                  # two frames
    assert decode_datagram(pos[:-1] + bytes([pos[-1] ^ 1]), mav) is None  # bad CRC
    mav.signing.secret_key = bytes(32)
    assert decode_datagram(pos, mav) is None                        # signatures required
    signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    signed = bytes(mavlink.MAVLink_local_position_ned_message(1, 1, 1, 1, 1, 1, 1).pack(signer))
    assert decode_datagram(signed, mavlink.MAVLink(None)) is None   # signed


def test_datagram_decoder_with_a_signing_key_leaves_everything_to_pymavlink():
    key = bytes(range(32))
    signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.timestamp = key, True, 10**9
    plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    datagrams = [bytes(mavlink.MAVLink_local_position_ned_message(i, 1, 2, 3, 4, 5, 6).pack(m))
                 for i, m in enumerate((signer, plain, signer))]
    fast, slow = _parse_both(datagrams, key=key)
    assert fast == slow
    assert [len(m) for m in fast[0]] == [1, 0, 1]  # the unsigned one refused
