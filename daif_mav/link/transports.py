"""How an endpoint's connection is opened, by kind (UDP in / out, TCP server / client with
reconnection, serial), and the asyncio protocols that hand its bytes to the endpoint
(``MavEndpoint._on_bytes``): the transport side of :mod:`daif_mav.link.endpoint`."""

from __future__ import annotations

import asyncio
import socket

from . import timebase
from .frames import FrameParser


#: UDP, ``udp_drain``: datagrams read per wake-up beyond the one asyncio hands over (it reads
#: one per loop iteration, too few for a fleet's bursts: the rest overflow the socket's buffer)
UDP_DRAIN_MAX = 256


class UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, ep):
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


class TcpProtocol(asyncio.Protocol):
    def __init__(self, ep):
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


def family_of(host: str) -> int:
    return socket.AF_INET6 if ":" in host else socket.AF_INET


async def open_transport(ep) -> None:
    """Open ``self`` (a :class:`~daif_mav.link.endpoint.MavEndpoint`)'s connection, by its kind."""
    loop = asyncio.get_running_loop()
    spec = ep.spec
    if spec.kind == "udpin":
        ep._transport, _ = await loop.create_datagram_endpoint(
            lambda: UdpProtocol(ep), local_addr=(spec.host, spec.port), family=family_of(spec.host))
    elif spec.kind == "udpout":
        infos = await loop.getaddrinfo(spec.host, spec.port, type=socket.SOCK_DGRAM)
        if not infos:
            raise OSError(f"cannot resolve {spec.host}")
        family, _, _, _, addr = infos[0]
        bind = "::" if family == socket.AF_INET6 else "0.0.0.0"
        ep._transport, _ = await loop.create_datagram_endpoint(
            lambda: UdpProtocol(ep), local_addr=(bind, 0), family=family)
        ep._target = addr[:2]
        ep.connected.set()
    elif spec.kind == "tcpin":
        ep._server = await loop.create_server(lambda: TcpProtocol(ep), spec.host, spec.port,
                                                reuse_address=True)
        ep.local_address = ep._server.sockets[0].getsockname()[:2]
        return
    elif spec.kind == "tcpout":
        await connect_tcp(ep)
        ep._reconnect_task = loop.create_task(keep_tcp_connected(ep))
    elif spec.kind == "serial":
        open_serial(ep, loop)
        ep.local_address = (spec.host, 0)
        ep.connected.set()
        return
    else:
        raise ValueError(f"unknown connection kind {spec.kind!r}")
    if ep._transport is not None:
        ep.local_address = ep._transport.get_extra_info("sockname")[:2]

async def connect_tcp(ep) -> bool:
    loop = asyncio.get_running_loop()
    try:
        transport, proto = await loop.create_connection(lambda: TcpProtocol(ep), ep.spec.host,
                                                        ep.spec.port)
    except OSError:
        ep.counters["tcp_connect_failures"] += 1
        return False
    ep.local_address = transport.get_extra_info("sockname")[:2]
    return True

async def keep_tcp_connected(ep, retry_s: float = 1.0) -> None:
    while not ep._closed:
        if not ep._tcp:
            await connect_tcp(ep)
        await asyncio.sleep(retry_s)

def open_serial(ep, loop) -> None:
    try:
        import serial  # pyserial, optional
    except ImportError:
        raise ValueError("serial connections need pyserial (pip install pyserial)") from None
    ep._serial = serial.Serial(ep.spec.host, ep.spec.baud, timeout=0, write_timeout=0)
    ep._serial_parser = FrameParser(ep.mav.signing, ep.counters, datagram=False)

    def readable():
        try:
            data = ep._serial.read(4096)
        except Exception:
            ep.counters["rx_errors"] += 1
            return
        if data:
            ep._on_bytes(timebase.monotonic_ns(), data, None, ep._serial_parser)

    loop.add_reader(ep._serial.fileno(), readable)
