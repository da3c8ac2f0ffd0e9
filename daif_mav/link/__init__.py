"""The MAVLink link layer shared by the SITL emulator and the companion daemon.

API summary
-----------
``parse_connection(s) -> ConnectionSpec(kind, host, port, baud)``
    pymavlink ``udpout:H:P``, ``udpin:H:P`` (``udp:`` = udpin), ``tcpin:H:P``, ``tcp:H:P``
    (client), ``serial:/dev/ttyUSB0:921600``; MAVSDK ``udp://[H]:P`` (listens, as MAVSDK),
    ``udpin://``, ``udpout://``, ``tcp://`` (client), ``tcpout://``, ``tcpin://``,
    ``serial:///dev/ttyUSB0:57600``. ``kind`` is one of udpin, udpout, tcpin, tcpout, serial.
    Bad strings raise ``ValueError`` (one line).

``await open_endpoint(spec_or_str, source_system=255, source_component=190, on_message=None,
queue_size=10000, tlog=None, on_batch_end=None) -> MavEndpoint``
    Real sockets on the running asyncio loop, pymavlink ``ardupilotmega`` (MAVLink 2) codec.
    udpin: binds, replies to the last peer; udpout: sends to host:port and receives on the same
    socket; tcpin: server (sends to every client); tcpout: client, reconnects every 1 s;
    serial: needs pyserial. Port 0 works: ``ep.local_address`` is the bound (host, port).

``MavEndpoint``
    ``send(msg) -> bool``; ``encode(msg) -> bytes`` + ``send_bytes(frame) -> bool`` (to put a
    delay in between); ``send_packed(packer, *fields) -> bool`` (a ``FramePacker``: the same
    bytes without a message object); ``await recv(timeout_s)``, ``await recv_match(pred, timeout_s)``,
    ``async for rx in ep`` -> ``Received(msg, rx_ns, source)`` where ``rx_ns`` is
    ``timebase.monotonic_ns()`` (the loop's clock) at datagram/bytes arrival; or ``on_message(Received)`` callback
    (no queue), then ``on_batch_end()`` once per datagram / stream chunk. ``mav`` (the bare
    pymavlink ``MAVLink`` encoder: ids, seq, signing),
    ``counters`` (Counter: rx_chunks, rx_bytes, rx_messages, tx_messages, tx_no_peer,
    tx_errors, malformed.<bad_prefix|bad_crc|bad_length|truncated|unknown_id|bad_signature|
    bad_flags|decode_error|parse_error>, signing.<unsigned|bad_mac|replayed>), ``peer_address``
    (last address a valid frame came from), ``peer_system`` (udpin: reply to that system's
    address), ``local_address``, ``connected``
    (asyncio.Event), ``setup_signing(key32, link_id=, sign_outgoing=, timestamp=,
    allow_unsigned=)`` (MAVLink 2 signing hook via pymavlink), ``await close()``.
    Malformed input is counted and skipped, never raised.

``daif_mav.link.signing``: ``load_signing_key(hex_or_0600_file) -> bytes`` (``SigningKeyError``,
one line, never shows the key), ``key_id(key)``, ``SigningMAVLink`` (MAC checked before the
replay timestamp: pymavlink 2.4.50 lets one forged frame poison a stream's timestamp).

``FramePacker(msg_class)`` (``fastpack.py``): ``pack(mav, *fields_in_wire_order) -> bytes``,
the bytes pymavlink packs for a message of plain-number fields, in one ``struct`` call;
``SET_POSITION_TARGET_LOCAL_NED`` is the companion's setpoint. ``decode_datagram(data, mav)``:
the message pymavlink's parser returns for a datagram that is one unsigned, well-formed frame of
such a message, else None (the UDP parsers try it first, then pymavlink).

``TlogWriter(path, flush_interval_s=0.5)``: ``write(frame_or_msg, unix_usec=None)``,
``flush()``, ``close()``; records ``struct.pack('>Q', unix_usec) + frame``. Pass ``tlog=`` to
``open_endpoint`` to log both directions.

TIMESYNC: ``timesync_request(local_ns)`` (tc1=0), ``timesync_reply(request, own_clock_ns)``,
``is_timesync_request(msg)``, ``timesync_sample(reply, now_ns) -> TimesyncSample(rtt_ns,
offset_ns, local_ns)``. offset = remote - local = (2 tc1 - ts1 - now) / 2.
``RemoteClock`` (``clock.py``): the autopilot's clock and the link delay from our own round
trips: ``request(now_ns) -> ts1``, ``add(ts1, tc1, now_ns)``, ``to_remote_s(local_ns)``,
``rate``, ``rtt_s``, ``one_way_s``, ``synced``, ``reset()``.

``mavlink``: the pymavlink dialect module (message classes, MAV_* constants).
``daif_mav.link.modes``: PX4 / ArduPilot Copter flight-mode encodings (companion side).
"""

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .connection import ConnectionSpec, expand_connection, free_udp_port, parse_connection
from .endpoint import MavEndpoint, open_endpoint
from .frames import FrameParser, Received
from .fastpack import FramePacker
from .clock import RemoteClock
from .timesync import (TimesyncSample, is_timesync_request, timesync_reply,
                       timesync_request, timesync_sample)
from .tlog import TlogWriter

__all__ = [
    "mavlink", "ConnectionSpec", "expand_connection", "free_udp_port", "parse_connection", "MavEndpoint", "Received", "FrameParser",
    "open_endpoint", "FramePacker", "TlogWriter", "RemoteClock", "TimesyncSample", "is_timesync_request",
    "timesync_reply", "timesync_request", "timesync_sample",
]
