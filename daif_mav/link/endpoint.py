"""An asyncio MAVLink 2 endpoint over UDP, TCP or serial, on a bare pymavlink parser/encoder."""

from __future__ import annotations

import asyncio
import collections
import socket
from typing import Callable, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .connection import ConnectionSpec, parse_connection
from .fastpack import FramePacker, decode_datagram
from .signing import SigningMAVLink
from . import timebase
from .tlog import TlogWriter

#: udpin: a system's address changes only after the known one is this silent (wall s)
PEER_SWITCH_S = 1.0
PEER_SWITCH_NS = int(PEER_SWITCH_S * 1e9)
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink signing timestamps start here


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


#: UDP, ``udp_drain``: datagrams read per wake-up beyond the one asyncio hands over (it reads
#: one per loop iteration, too few for a fleet's bursts: the rest overflow the socket's buffer)
UDP_DRAIN_MAX = 256


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, ep: "MavEndpoint"):
        self.ep = ep
        self._sock = None  # a second handle on the transport's socket, to drain what waits

    def connection_made(self, transport):
        ts = transport.get_extra_info("socket")
        if ts is not None:
            self._sock = socket.fromfd(ts.fileno(), ts.family, ts.type)
            self._sock.setblocking(False)

    def datagram_received(self, data, addr):
        ep = self.ep
        ep._on_bytes(timebase.monotonic_ns(), data, addr, ep._udp_parser)
        sock = self._sock
        for _ in range(ep.udp_drain if sock is not None else 0):
            if ep._closed:
                return
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a udpout socket
                ep.counters["rx_errors"] += 1
                return
            ep._on_bytes(timebase.monotonic_ns(), data, addr, ep._udp_parser)

    def error_received(self, exc):
        self.ep.counters["tx_errors"] += 1

    def connection_lost(self, exc):
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class _Tcp(asyncio.Protocol):
    def __init__(self, ep: "MavEndpoint"):
        self.ep = ep
        self.transport = None
        self.parser = FrameParser(ep.mav.signing, ep.counters, datagram=False)
        self.addr = None

    def connection_made(self, transport):
        self.transport = transport
        self.addr = transport.get_extra_info("peername")
        self.ep._tcp_up(self)

    def data_received(self, data):
        self.ep._on_bytes(timebase.monotonic_ns(), data, self.addr, self.parser)

    def connection_lost(self, exc):
        self.ep._tcp_down(self)


class MavEndpoint:
    """One MAVLink link. Create with :func:`open_endpoint`.

    udpin replies to ``peer_address``, the last address a valid frame came from, or, once
    ``peer_system`` is set, to that system's address (a second vehicle on the port does not
    divert the stream; a datagram from another address claiming the same system id is counted
    as ``rx_peer_conflicts`` and only taken as the new address once the known one has been
    silent for ``PEER_SWITCH_S``, as after a restart).

    Receiving: pass ``on_message(Received)`` (called on the event loop as bytes arrive) or
    iterate / ``await recv()`` (a bounded queue; the oldest is dropped when full, counted as
    ``rx_queue_overflow``). ``on_batch_end()``, if given, is called once the messages of one
    datagram (or one chunk of a stream) have all been handed to ``on_message``: the place to act
    on the newest of them at once, without a hop through the event loop. Sending: ``send(msg)``;
    ``send_packed(packer, *fields)`` (a :class:`FramePacker`, the hot path: no message object);
    or ``encode(msg)`` now and ``send_bytes(frame)`` later (a link model in between). Nothing
    blocks the loop.

    ``mav`` is the encoder (source ids, sequence, signing): build messages with its
    ``*_encode`` methods or the ``mavlink.MAVLink_*_message`` classes.
    """

    def __init__(self, spec: ConnectionSpec, *, source_system: int = 255,
                 source_component: int = 190, on_message: Callable[[Received], None] | None = None,
                 queue_size: int = 10000, tlog: TlogWriter | str | None = None,
                 on_batch_end: Callable[[], None] | None = None, udp_drain: int = 0):
        self.spec = spec
        self.udp_drain = int(udp_drain)
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.counters: collections.Counter = collections.Counter()
        self.on_message = on_message
        self.on_batch_end = on_batch_end
        self._queue: asyncio.Queue | None = None if on_message else asyncio.Queue(queue_size)
        self.tlog = TlogWriter(tlog) if isinstance(tlog, str) else tlog
        self._udp_parser = FrameParser(self.mav.signing, self.counters, datagram=True)
        self._transport = None  # UDP transport
        self._tcp: list[_Tcp] = []
        self._server: asyncio.base_events.Server | None = None
        self._reconnect_task: asyncio.Task | None = None
        self._serial = None
        self._serial_parser: FrameParser | None = None
        self._target: tuple | None = None  # where UDP datagrams go
        self.peer_address: tuple | None = None  # last address a valid frame came from
        self.peer_system: int | None = None  # udpin: send where this system's frames come from
        self._system_peers: dict[int, tuple] = {}  # sysid -> (address, last rx_ns)
        self.local_address: tuple | None = None  # bound (host, port)
        self.connected = asyncio.Event()
        self._closed = False

    # -- opening ---------------------------------------------------------------------------
    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        spec = self.spec
        if spec.kind == "udpin":
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), local_addr=(spec.host, spec.port), family=_family(spec.host))
        elif spec.kind == "udpout":
            infos = await loop.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM)
            if not infos:
                raise OSError(f"cannot resolve {spec.host}")
            family, _, _, _, addr = infos[0]
            bind = "::" if family == socket.AF_INET6 else "0.0.0.0"
            self._transport, _ = await loop.create_datagram_endpoint(
                lambda: _Udp(self), local_addr=(bind, 0), family=family)
            self._target = addr[:2]
            self.connected.set()
        elif spec.kind == "tcpin":
            self._server = await loop.create_server(lambda: _Tcp(self), spec.host, spec.port,
                                                    reuse_address=True)
            self.local_address = self._server.sockets[0].getsockname()[:2]
            return
        elif spec.kind == "tcpout":
            await self._connect_tcp()
            self._reconnect_task = loop.create_task(self._keep_tcp_connected())
        elif spec.kind == "serial":
            self._open_serial(loop)
            self.local_address = (spec.host, 0)
            self.connected.set()
            return
        else:
            raise ValueError(f"unknown connection kind {spec.kind!r}")
        if self._transport is not None:
            self.local_address = self._transport.get_extra_info("sockname")[:2]

    async def _connect_tcp(self) -> bool:
        loop = asyncio.get_running_loop()
        try:
            transport, proto = await loop.create_connection(lambda: _Tcp(self), self.spec.host,
                                                            self.spec.port)
        except OSError:
            self.counters["tcp_connect_failures"] += 1
            return False
        self.local_address = transport.get_extra_info("sockname")[:2]
        return True

    async def _keep_tcp_connected(self, retry_s: float = 1.0) -> None:
        while not self._closed:
            if not self._tcp:
                await self._connect_tcp()
            await asyncio.sleep(retry_s)

    def _open_serial(self, loop) -> None:
        try:
            import serial  # pyserial, optional
        except ImportError:
            raise ValueError("serial connections need pyserial (pip install pyserial)") from None
        self._serial = serial.Serial(self.spec.host, self.spec.baud, timeout=0, write_timeout=0)
        self._serial_parser = FrameParser(self.mav.signing, self.counters, datagram=False)

        def readable():
            try:
                data = self._serial.read(4096)
            except Exception:
                self.counters["rx_errors"] += 1
                return
            if data:
                self._on_bytes(timebase.monotonic_ns(), data, None, self._serial_parser)

        loop.add_reader(self._serial.fileno(), readable)

    # -- TCP bookkeeping ---------------------------------------------------------------------
    def _tcp_up(self, conn: _Tcp) -> None:
        self._tcp.append(conn)
        self.peer_address = conn.addr
        self.connected.set()

    def _tcp_down(self, conn: _Tcp) -> None:
        if conn in self._tcp:
            self._tcp.remove(conn)
        if not self._tcp:
            self.connected.clear()

    # -- receiving -------------------------------------------------------------------------
    def _on_bytes(self, rx_ns: int, data: bytes, addr, parser: FrameParser) -> None:
        c = self.counters
        c["rx_chunks"] += 1
        c["rx_bytes"] += len(data)
        msgs = parser.feed(data)
        # only a datagram with a valid (and, when signing, authentic) frame makes its sender the
        # peer: garbage or a forged frame must not redirect what we send
        if msgs and addr is not None and self.spec.kind in ("udpin", "udpout"):
            self.peer_address = addr
            if self.spec.kind == "udpin":
                peers = self._system_peers
                for m in msgs:
                    sysid = m.get_srcSystem()
                    known = peers.get(sysid)
                    # a system's address is sticky: another address claiming its id takes over
                    # only once the known one has been silent for PEER_SWITCH_S (a restart)
                    if known is None or known[0] == addr or rx_ns - known[1] > PEER_SWITCH_NS:
                        peers[sysid] = (addr, rx_ns)
                    else:
                        c["rx_peer_conflicts"] += 1
                self.connected.set()
        tlog = self.tlog
        for m in msgs:
            c["rx_messages"] += 1
            if tlog is not None:
                tlog.write(m.get_msgbuf())
            rx = Received(m, rx_ns, addr)
            if self.on_message is not None:
                try:
                    self.on_message(rx)
                except Exception:
                    c["rx_callback_errors"] += 1
            else:
                q = self._queue
                if q.full():
                    q.get_nowait()
                    c["rx_queue_overflow"] += 1
                q.put_nowait(rx)
        if msgs and self.on_batch_end is not None:
            try:
                self.on_batch_end()
            except Exception:
                c["rx_callback_errors"] += 1

    async def recv(self, timeout_s: float | None = None) -> Received:
        """The next received message (raises ``asyncio.TimeoutError`` after ``timeout_s``)."""
        if self._queue is None:
            raise RuntimeError("this endpoint delivers messages to on_message")
        if timeout_s is None:
            return await self._queue.get()
        return await asyncio.wait_for(self._queue.get(), timeout_s)

    async def recv_match(self, predicate: Callable[[mavlink.MAVLink_message], bool],
                         timeout_s: float) -> Received:
        """The next message satisfying ``predicate`` (others are discarded)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            rx = await self.recv(max(0.0, deadline - loop.time()))
            if predicate(rx.msg):
                return rx

    def __aiter__(self):
        return self

    async def __anext__(self) -> Received:
        """Ends (StopAsyncIteration) once the endpoint is closed and the queue drained.

        Waits on the queue itself (no polling timeout): cancelling the iterating task is then
        always honoured, and ``close()`` wakes it with a sentinel.
        """
        if self._queue is None:
            raise RuntimeError("this endpoint delivers messages to on_message")
        if self._closed and self._queue.empty():
            raise StopAsyncIteration
        rx = await self._queue.get()
        if rx is None:  # close()'s wake-up
            raise StopAsyncIteration
        return rx

    def set_receive_buffer(self, size_bytes: int) -> int | None:
        """UDP: ask the kernel for a receive buffer of ``size_bytes`` (it caps it at
        net.core.rmem_max); returns the size granted (None: not a UDP endpoint). A fleet's
        datagrams come in bursts: a bigger buffer rides out a stall of the reader."""
        sock = self._transport.get_extra_info("socket") if self._transport is not None else None
        if sock is None:
            return None
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(size_bytes))
        except OSError:
            self.counters["rcvbuf_refused"] += 1
        return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def address_of(self, sysid: int | None) -> tuple | None:
        """udpin: the address a system's frames come from (sticky, see ``_on_bytes``); None if unknown."""
        known = self._system_peers.get(sysid)
        return known[0] if known else None

    # -- sending ---------------------------------------------------------------------------
    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack ``msg`` with our ids, next sequence number and (if enabled) a signature."""
        return encode_message(self.mav, msg)

    def send(self, msg: mavlink.MAVLink_message, system: int | None = None) -> bool:
        """Encode and transmit now; False if there is nowhere to send yet (counted)."""
        return self.send_bytes(self.encode(msg), system)

    def send_packed(self, packer: FramePacker, *fields, system: int | None = None) -> bool:
        """Encode one ``packer`` frame from ``fields`` (wire order) and transmit it now: the
        same bytes and sequence numbers as ``send(msg)``, without building a message object."""
        return self.send_bytes(packer.pack(self.mav, *fields), system)

    def send_bytes(self, frame: bytes, system: int | None = None) -> bool:
        """Transmit an encoded frame; False if there is no peer yet or the link is closed.
        udpin: to ``system``'s address when given and known (a fleet on one port: each
        vehicle's frames go where its own come from), else to ``peer_system``'s, else to the
        last peer heard."""
        c = self.counters
        if self._closed:
            c["tx_closed"] += 1
            return False
        try:
            if self._transport is not None:
                peer = self._system_peers.get(self.peer_system if system is None else system)
                target = self._target or (peer[0] if peer else self.peer_address)
                if target is None:
                    c["tx_no_peer"] += 1
                    return False
                self._transport.sendto(frame, target)
            elif self._tcp:
                for conn in self._tcp:
                    conn.transport.write(frame)
            elif self._serial is not None:
                self._serial.write(frame)
            else:
                c["tx_no_peer"] += 1
                return False
        except OSError:
            c["tx_errors"] += 1
            return False
        c["tx_messages"] += 1
        c["tx_bytes"] += len(frame)
        if self.tlog is not None:
            self.tlog.write(frame)
        return True

    def set_socket_buffers(self, size_bytes: int) -> None:
        """UDP: ask the kernel for ``size_bytes`` receive and send buffers (capped by its
        rmem_max / wmem_max), for bursts of many systems' datagrams; no-op otherwise."""
        sock = self._transport.get_extra_info("socket") if self._transport is not None else None
        if sock is None:
            return
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, int(size_bytes))
            except OSError:
                self.counters["socket_buffer_refused"] += 1

    # -- signing hook ----------------------------------------------------------------------
    def setup_signing(self, secret_key: bytes, *, link_id: int = 0, sign_outgoing: bool = True,
                      timestamp: int | None = None,
                      allow_unsigned: Callable[[mavlink.MAVLink, int], bool] | None = None) -> None:
        """Enable MAVLink 2 signing (32-byte key). ``timestamp`` is in 10 us units since 2015
        (default: now); ``allow_unsigned(mav, msg_id)`` may accept unsigned frames. Rejected
        frames are counted as ``malformed.bad_signature`` and ``signing.<unsigned|bad_mac|
        replayed>``. The key is kept only in the signing state (never logged)."""
        if len(secret_key) != 32:
            raise ValueError(f"a MAVLink signing key has 32 bytes, got {len(secret_key)}")
        s = self.mav.signing  # the parsers share this object
        s.secret_key = bytes(secret_key)
        s.link_id = int(link_id)
        s.sign_outgoing = bool(sign_outgoing)
        s.allow_unsigned_callback = allow_unsigned
        if timestamp is None:
            timestamp = int((timebase.unix_ns() / 1e9 - _SIGNING_EPOCH_UNIX_S) * 1e5)
        s.timestamp = max(s.timestamp, int(timestamp))

    # -- closing ---------------------------------------------------------------------------
    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._queue is not None:
            try:
                self._queue.put_nowait(None)  # wakes an `async for` over the endpoint
            except asyncio.QueueFull:
                pass
        if self._reconnect_task is not None:
            self._reconnect_task.cancel()
            try:
                await self._reconnect_task
            except (asyncio.CancelledError, Exception):
                pass
        if self._transport is not None:
            self._transport.close()
        for conn in list(self._tcp):
            conn.transport.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._serial is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._serial.fileno())
            finally:
                self._serial.close()
        if self.tlog is not None:
            self.tlog.close()

    async def __aenter__(self) -> "MavEndpoint":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


def encode_message(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """Pack ``msg`` with ``mav``'s ids, next sequence number and signing (an endpoint's
    ``encode``; a second encoder lets one endpoint carry several systems, as a router does)."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    return bytes(buf)


def _family(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


async def open_endpoint(spec: ConnectionSpec | str, *, source_system: int = 255,
                        source_component: int = 190,
                        on_message: Callable[[Received], None] | None = None,
                        queue_size: int = 10000,
                        tlog: TlogWriter | str | None = None,
                        on_batch_end: Callable[[], None] | None = None,
                        udp_drain: int = 0) -> MavEndpoint:
    """Open a :class:`MavEndpoint` for a spec or connection string (port 0 binds a free port;
    read it from ``.local_address``). Raises ``ValueError`` for a bad string, ``OSError`` if the
    socket cannot be opened. A TCP client that cannot connect yet keeps retrying every second.
    ``udp_drain``: UDP, read up to that many more waiting datagrams per wake-up (0: one per
    event-loop iteration, asyncio's way; a fleet's bursts need more, see UDP_DRAIN_MAX).
    """
    if isinstance(spec, str):
        spec = parse_connection(spec)
    ep = MavEndpoint(spec, source_system=source_system, source_component=source_component,
                     on_message=on_message, queue_size=queue_size, tlog=tlog, on_batch_end=on_batch_end,
                     udp_drain=udp_drain)
    await ep._open()
    return ep
