"""Lockstep: an asyncio event loop whose clock is simulated, for loopback flights.

The emulator (vehicle, autopilot, link model) and the companion run on one
:class:`LockstepLoop`. Its clock (:class:`~daif_mav.link.timebase.VirtualClock`, read by
``loop.time()`` and by :func:`daif_mav.link.timebase.clock`) moves only when nothing is left to
run at the current instant: no ready callback, no datagram on its way. It then jumps straight to
the next scheduled timer. So a flight runs as fast as the CPU allows, and the same seed gives the
same flight, byte for byte, however busy the host is (PX4 SITL's lockstep, one process).

UDP on a lockstep loop is in-process (:class:`VirtualNetwork`): ``create_datagram_endpoint``
binds a virtual port (port 0: the next free one, counted from :data:`FIRST_FREE_PORT`), and a
datagram sent is handed to its receiver with ``call_soon`` at the same instant, in sending order.
Nothing is "in flight" outside the loop's ready queue, which is why the clock may advance as soon
as that queue is empty. The endpoint, parser and companion code above the transport are the
same as on real sockets. TCP, serial and executor threads have no place on it (their readiness
is the host's): TCP raises ``OSError``; ``getaddrinfo`` resolves at once.

Usage::

    from daif_mav.link import lockstep
    result = lockstep.run(main())          # main() sees a virtual loop.time()
"""

from __future__ import annotations

import asyncio
import math
import selectors
import socket

from .timebase import VirtualClock

#: the first port handed out for port 0 (deterministic: a run's ports are the same every run)
FIRST_FREE_PORT = 40000
_ANY = ("0.0.0.0", "::", "")


#: the real file descriptors are polled on one loop iteration in this many (a power of two)
POLL_EVERY = 16


class _IdleSkippingSelector(selectors.DefaultSelector):
    """The loop's selector: real file descriptors (the loop's self-pipe, a signal's wake-up)
    are polled without blocking, on one iteration in :data:`POLL_EVERY` (a system call each time;
    a flight's datagrams are in-process: nothing of the flight comes that way); when none is
    ready and the loop would sleep until its next timer, the virtual clock jumps to that timer
    instead."""

    loop: "LockstepLoop | None" = None
    _calls = 0

    def select(self, timeout=None):
        self._calls += 1
        if timeout is None or not self._calls & (POLL_EVERY - 1):
            events = super().select(0)
            if events:
                return events
        if timeout == 0:
            return []
        loop = self.loop
        if timeout is None or loop is None:  # nothing scheduled: only the outside can wake us
            return super().select(timeout)
        loop._skip_to_next_timer(timeout)
        return []


class _VirtualDatagramTransport(asyncio.DatagramTransport):
    """A bound virtual UDP port: ``sendto`` hands the datagram to the port it is addressed to
    (``call_soon``, in order), or drops it when nobody is bound there (as UDP does)."""

    def __init__(self, net: "VirtualNetwork", protocol, addr: tuple, remote: tuple | None):
        super().__init__()
        self._net, self._protocol, self._addr, self._remote = net, protocol, addr, remote
        self._closing = False

    def get_extra_info(self, name, default=None):
        if name == "sockname":
            return self._addr
        if name == "peername":
            return self._remote
        return default  # no "socket": there is none to tune or drain

    def sendto(self, data, addr=None):
        if self._closing:
            return
        addr = addr or self._remote
        if addr is None:
            raise ValueError("no address to send to")
        self._net._send(self, bytes(data), addr)

    def _deliver(self, data: bytes, source: tuple) -> None:
        if not self._closing:
            self._protocol.datagram_received(data, source)

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        self._net._unbind(self)
        self._net.loop.call_soon(self._protocol.connection_lost, None)

    def abort(self) -> None:
        self.close()

    def get_write_buffer_size(self) -> int:
        return 0


class VirtualNetwork:
    """The lockstep loop's UDP: one virtual host, ports bound by number. ``sent`` and
    ``dropped`` count datagrams (dropped: to a port nobody is bound to)."""

    def __init__(self, loop: "LockstepLoop"):
        self.loop = loop
        self._ports: dict[int, _VirtualDatagramTransport] = {}
        self._next_port = FIRST_FREE_PORT
        self.sent = 0
        self.dropped = 0

    def bind(self, protocol, local_addr: tuple | None, remote: tuple | None) -> _VirtualDatagramTransport:
        host, port = (local_addr or ("127.0.0.1", 0))[:2]
        port = int(port)
        if port == 0:
            while self._next_port in self._ports:
                self._next_port += 1
            port = self._next_port
            self._next_port += 1
        elif port in self._ports:
            raise OSError(98, f"[lockstep] address already in use: port {port}")
        if not 0 < port < 65536:
            raise OSError(22, f"[lockstep] bad port {port}")
        tr = _VirtualDatagramTransport(self, protocol, (host, port), remote)
        self._ports[port] = tr
        return tr

    def _unbind(self, tr: _VirtualDatagramTransport) -> None:
        port = tr._addr[1]
        if self._ports.get(port) is tr:
            del self._ports[port]

    def _send(self, tr: _VirtualDatagramTransport, data: bytes, addr: tuple) -> None:
        self.sent += 1
        dest = self._ports.get(int(addr[1]))
        if dest is None:
            self.dropped += 1
            return
        host = tr._addr[0]
        source = ("127.0.0.1" if host in _ANY else host, tr._addr[1])
        self.loop.call_soon(dest._deliver, data, source)


class LockstepLoop(asyncio.SelectorEventLoop):
    """An event loop on a :class:`VirtualClock` (``clock``) with in-process UDP (``network``).

    ``loop.time()`` is the virtual clock; when the loop has nothing ready it does not sleep but
    moves the clock to its next timer. ``loop.clock.elapsed_s`` is the simulated time flown."""

    def __init__(self, clock: VirtualClock | None = None):
        selector = _IdleSkippingSelector()
        super().__init__(selector)
        selector.loop = self
        self.clock = clock or VirtualClock()
        self.network = VirtualNetwork(self)
        self.skips = 0  # how many times the clock jumped ahead

    def time(self) -> float:
        return self.clock.now_ns / 1e9

    def _skip_to_next_timer(self, timeout: float) -> None:
        clock = self.clock
        scheduled = self._scheduled  # the base loop's timer heap (its head is not cancelled)
        if scheduled:
            target = math.ceil(scheduled[0]._when * 1e9)
        else:
            target = clock.now_ns + math.ceil(timeout * 1e9)
        clock.advance_to(target)
        self.skips += 1

    async def create_datagram_endpoint(self, protocol_factory, local_addr=None, remote_addr=None, *,
                                       family=0, proto=0, flags=0, reuse_port=None,
                                       allow_broadcast=None, sock=None):
        if sock is not None:
            raise OSError("[lockstep] UDP is in-process: no real sockets")
        protocol = protocol_factory()
        remote = tuple(remote_addr[:2]) if remote_addr else None
        transport = self.network.bind(protocol, tuple(local_addr[:2]) if local_addr else None, remote)
        self.call_soon(protocol.connection_made, transport)
        await asyncio.sleep(0)  # connection_made runs before the caller goes on, as on sockets
        return transport, protocol

    async def getaddrinfo(self, host, port, *, family=0, type=0, proto=0, flags=0):
        # at once, on this thread: an executor thread's finishing time is the host's, not ours
        return socket.getaddrinfo(host, port, family, type, proto, flags | socket.AI_NUMERICSERV)

    async def create_connection(self, *args, **kwargs):
        raise OSError("[lockstep] a lockstep flight carries UDP only (TCP's readiness is the host's)")

    async def create_server(self, *args, **kwargs):
        raise OSError("[lockstep] a lockstep flight carries UDP only (TCP's readiness is the host's)")


def new_loop() -> LockstepLoop:
    """A fresh lockstep loop (a ``loop_factory`` for ``asyncio.Runner``)."""
    return LockstepLoop()


def run(coro, *, debug: bool | None = None):
    """Run ``coro`` to completion on a fresh :class:`LockstepLoop` (like ``asyncio.run``)."""
    with asyncio.Runner(loop_factory=new_loop, debug=debug) as runner:
        return runner.run(coro)


class LockstepPolicy(asyncio.DefaultEventLoopPolicy):
    """An event loop policy whose new loops are lockstep loops (pytest-asyncio's
    ``event_loop_policy`` fixture takes one)."""

    def new_event_loop(self):
        return LockstepLoop()


__all__ = ["LockstepLoop", "LockstepPolicy", "VirtualNetwork", "new_loop", "run"]
