"""An asyncio MAVLink 2 endpoint over UDP, TCP or serial, on a bare pymavlink parser/encoder."""

from __future__ import annotations

import asyncio
import collections
import socket
from typing import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from . import timebase
from .connection import ConnectionSpec, parse_connection
from .fastpack import FramePacker
from .frames import FrameParser, Received, encode_message
from .tlog import TlogWriter
from .transports import TcpProtocol, open_transport

#: udpin: a system's address changes only after the known one is this silent (wall s)
PEER_SWITCH_S = 1.0
PEER_SWITCH_NS = int(PEER_SWITCH_S * 1e9)
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink signing timestamps start here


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
        self._tcp: list[TcpProtocol] = []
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

    # -- TCP bookkeeping ---------------------------------------------------------------------
    def _tcp_up(self, conn: TcpProtocol) -> None:
        self._tcp.append(conn)
        self.peer_address = conn.addr
        self.connected.set()

    def _tcp_down(self, conn: TcpProtocol) -> None:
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
    await open_transport(ep)
    return ep
