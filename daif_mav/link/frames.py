"""MAVLink frames in and out, free of I/O: :class:`FrameParser` (bytes to messages, every
malformed or refused frame counted, never raising), :class:`Received` (a message with its
arrival time and source) and :func:`encode_message` (a message to bytes)."""

from __future__ import annotations

import collections
from typing import NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .fastpack import decode_datagram
from .signing import SigningMAVLink


class Received(NamedTuple):
    """A parsed message, ``rx_ns`` = ``timebase.monotonic_ns()`` when its bytes arrived."""

    msg: mavlink.MAVLink_message
    rx_ns: int
    source: tuple | None  # peer address (host, port) it came from, None for serial


def _bad_data_reason(reason: str) -> str:
    r = reason.lower()
    for key, name in (("crc", "bad_crc"), ("prefix", "bad_prefix"), ("length", "bad_length"),
                      ("signature", "bad_signature"), ("incompat", "bad_flags")):
        if key in r:
            return name
    return "decode_error"


class FrameParser:
    """Bytes in, messages out; never raises. Malformed input is counted in ``counters`` as
    ``malformed.<reason>`` (bad_prefix, bad_crc, bad_length, bad_signature, bad_flags,
    truncated, unknown_id, decode_error, parse_error). With a signing key, every refused frame
    is a ``malformed.bad_signature`` and also one of ``signing.unsigned``, ``signing.bad_mac``
    (wrong key, forged, corrupted) or ``signing.replayed`` (timestamp not newer than the
    stream's last one, or a new stream over 60 s behind our clock).

    ``datagram=True``: each ``feed`` is a whole datagram; bytes left over are a truncated frame
    and are dropped (so they cannot swallow the next datagram). A datagram that is one plain,
    unsigned, well-formed frame is decoded at once (:func:`decode_datagram`: the same message
    pymavlink returns); everything else goes through pymavlink. Otherwise a byte stream.
    """

    def __init__(self, signing: mavlink.MAVLinkSigning, counters: collections.Counter,
                 datagram: bool):
        self.mav = SigningMAVLink(None)
        self.mav.robust_parsing = True
        self.mav.signing = signing  # shared with the endpoint's encoder
        self.counters = counters
        self.datagram = datagram

    def _reset(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.rejects.clear()

    def feed(self, data: bytes) -> list:
        if self.datagram:
            msg = decode_datagram(data, self.mav)
            if msg is not None:
                return [msg]
        counters = self.counters
        out = []
        try:
            msgs = self.mav.parse_buffer(data) or ()
        except Exception:  # pymavlink raises a few non-MAVError exceptions on odd input
            counters["malformed.parse_error"] += 1
            self._reset()
            return out
        rejects = self.mav.rejects
        for m in msgs:
            mid = m.get_msgId()
            if mid == mavlink.MAVLINK_MSG_ID_BAD_DATA:
                reason = _bad_data_reason(m.reason)
                counters["malformed." + reason] += 1
                if reason == "bad_signature":
                    counters["signing." + (rejects.pop(0) if rejects else "bad_mac")] += 1
            elif mid == mavlink.MAVLINK_MSG_ID_UNKNOWN:
                counters["malformed.unknown_id"] += 1
            else:
                out.append(m)
        rejects.clear()
        if self.datagram and self.mav.buf_len() > 0:
            counters["malformed.truncated"] += 1
            self._reset()
        return out


def encode_message(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """Pack ``msg`` with ``mav``'s ids, next sequence number and signing (an endpoint's
    ``encode``; a second encoder lets one endpoint carry several systems, as a router does)."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    return bytes(buf)
