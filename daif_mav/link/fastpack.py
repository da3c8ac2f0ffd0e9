"""Pre-compiled MAVLink 2 encoding and decoding of plain-number messages, for the hot path.

pymavlink builds a message object, a header object and several intermediate buffers for every
frame it packs. :class:`FramePacker` packs header and payload with one ``struct`` call and
appends the CRC (and, when signing, the signature): the same bytes as ``msg.pack(mav)``, with
the same side effects on the encoder (sequence number, packet count, signing timestamp).
Only messages without array or string fields (plain numbers) can be packed this way; fields
are passed in wire order (``msg_class.ordered_fieldnames``), not in constructor order.

pymavlink's parser walks a datagram byte state machine in Python before it decodes a frame.
:func:`decode_datagram` takes the common case at once: a datagram that is exactly one unsigned
MAVLink 2 frame of a plain-number message with a good CRC becomes the message object
pymavlink's parser would have returned (same fields, header, buffers and parser counters).
Anything else (signed, several frames, bad CRC, unknown id, arrays, strings, a payload longer
than the message) is left to pymavlink (``None``), so malformed input is judged by it alone.
"""

from __future__ import annotations

import hashlib
import operator
import struct

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_MAGIC_V2 = 253
_crc16 = getattr(mavlink, "mcrf4xx", None)  # fastcrc's CRC-16/MCRF4XX, when installed


def _crc(data: bytes) -> int:
    """MAVLink's X.25 CRC of ``data`` (which ends with the message's CRC extra byte)."""
    if _crc16 is not None:
        return _crc16(data, 0xFFFF)
    return mavlink.x25crc(data).crc


class FramePacker:
    """Encodes ``msg_class`` frames: ``pack(mav, *fields)`` == ``msg_class(...).pack(mav)``
    followed by the sequence bump of :meth:`MavEndpoint.encode`.

    Args:
        msg_class: a ``mavlink.MAVLink_*_message`` class with scalar fields only.
    """

    def __init__(self, msg_class):
        if any(n > 0 for n in msg_class.array_lengths) or any(t == "char" for t in msg_class.fieldtypes):
            raise ValueError(f"{msg_class.msgname} has array or string fields: not supported")
        fmt = msg_class.unpacker.format
        fmt = fmt[1:] if fmt[:1] in ("<", "=", ">", "!", "@") else fmt
        self.msg_class = msg_class
        self.msgid = msg_class.id
        self.crc_extra = msg_class.crc_extra
        self.fieldnames = list(msg_class.ordered_fieldnames)
        self.payload_len = struct.calcsize("<" + fmt)
        # header (magic, len, incompat, compat, seq, sysid, compid, msgid low 16, msgid high 8),
        # payload, then the CRC extra byte the checksum is computed over
        self._frame = struct.Struct("<BBBBBBBHB" + fmt + "B")
        self._payload = struct.Struct("<" + fmt)
        self._crc_out = struct.Struct("<H")

    def pack(self, mav: mavlink.MAVLink, *fields) -> bytes:
        """One frame from ``fields`` (wire order) with ``mav``'s ids, sequence number and
        signing; advances ``mav.seq`` and ``mav.total_packets_sent`` as the endpoint's
        ``encode`` does."""
        signing = mav.signing
        signed = signing.sign_outgoing
        seq = mav.seq
        buf = self._frame.pack(_MAGIC_V2, self.payload_len, 1 if signed else 0, 0, seq, mav.srcSystem,
                               mav.srcComponent, self.msgid & 0xFFFF, self.msgid >> 16, *fields,
                               self.crc_extra)
        if buf[-2] == 0:  # MAVLink 2 drops trailing zero bytes of the payload: rebuild the header
            payload = buf[10:-1].rstrip(b"\x00") or b"\x00"
            buf = (struct.pack("<BBBBBBBHB", _MAGIC_V2, len(payload), 1 if signed else 0, 0, seq,
                               mav.srcSystem, mav.srcComponent, self.msgid & 0xFFFF, self.msgid >> 16)
                   + payload + bytes((self.crc_extra,)))
        frame = buf[:-1] + self._crc_out.pack(_crc(buf[1:]))
        if signed:
            frame += struct.pack("<BQ", signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        mav.seq = (seq + 1) % 256
        mav.total_packets_sent += 1
        return frame


#: SET_POSITION_TARGET_LOCAL_NED, the companion's setpoint, in wire order: time_boot_ms, x, y, z,
#: vx, vy, vz, afx, afy, afz, yaw, yaw_rate, type_mask, target_system, target_component,
#: coordinate_frame
SET_POSITION_TARGET_LOCAL_NED = FramePacker(mavlink.MAVLink_set_position_target_local_ned_message)


class _Decoder:
    __slots__ = ("cls", "crc_extra", "unpack", "size", "order")

    def __init__(self, cls):
        self.cls = cls
        self.crc_extra = bytes((cls.crc_extra,))
        self.unpack = cls.unpacker.unpack
        self.size = cls.unpacker.size
        orders = cls.orders  # constructor argument i is wire field orders[i]
        self.order = (operator.itemgetter(*orders) if len(orders) > 1
                      else (lambda t, i=orders[0]: (t[i],)))


_decoders: dict[int, _Decoder | None] = {}


def _decoder(msgid: int) -> _Decoder | None:
    cls = mavlink.mavlink_map.get(msgid)
    plain = (cls is not None and not any(n > 0 for n in cls.array_lengths)
             and "char" not in cls.fieldtypes)
    dec = _decoders[msgid] = _Decoder(cls) if plain else None
    return dec


def decode_datagram(data: bytes, mav: mavlink.MAVLink) -> mavlink.MAVLink_message | None:
    """The message of a datagram that is exactly one unsigned MAVLink 2 frame of a plain-number
    message with a valid CRC, as ``mav.parse_buffer(data)`` would return it (and counting it in
    ``mav``'s totals); ``None`` for anything else, and when ``mav`` requires signatures."""
    n = len(data)
    if n < 12 or data[0] != 253 or data[2] != 0 or data[1] + 12 != n or mav.signing.secret_key is not None:
        return None
    msgid = data[7] | (data[8] << 8) | (data[9] << 16)
    try:
        dec = _decoders[msgid]
    except KeyError:
        dec = _decoder(msgid)
    if dec is None:
        return None
    crc = data[-2] | (data[-1] << 8)
    if _crc(data[1:-2] + dec.crc_extra) != crc:
        return None
    mlen, size = n - 12, dec.size
    if mlen > size:
        return None
    # MAVLink 2 drops the payload's trailing zero bytes: put them back
    payload = data[10:-2] if mlen == size else data[10:-2] + bytes(size - mlen)
    msg = dec.cls(*dec.order(dec.unpack(payload)))
    buf = bytearray(data)
    msg._msgbuf = buf
    msg._payload = buf[6:-2]  # (sic: pymavlink's own slice)
    msg._crc = crc
    msg._header = mavlink.MAVLink_header(msgid, 0, data[3], mlen, data[4], data[5], data[6])
    mav.total_bytes_received += n
    mav.total_packets_received += 1
    mav.have_prefix_error = False
    return msg
