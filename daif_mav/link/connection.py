"""Connection strings, pymavlink and MAVSDK styles alike, parsed into a :class:`ConnectionSpec`."""

from __future__ import annotations

import re
from dataclasses import dataclass

#: baud rate of a serial device named without one (pymavlink's default)
DEFAULT_BAUD = 115200
_SERIAL_DEVICE = re.compile(r"(/dev/\S+|COM\d+|\\\\\.\\COM\d+)", re.IGNORECASE)
_HOST_PORT = re.compile(r"(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.-]*):\d+")

#: transport kinds of a :class:`ConnectionSpec`
KINDS = ("udpin", "udpout", "tcpin", "tcpout", "serial")

_PYMAVLINK_PREFIXES = {
    "udpin": "udpin", "udp": "udpin",  # pymavlink's "udp:" listens, like "udpin:"
    "udpout": "udpout",
    "tcpin": "tcpin",
    "tcp": "tcpout", "tcpout": "tcpout",  # pymavlink's "tcp:" is a client
    "serial": "serial",
}
_MAVSDK_SCHEMES = {
    "udp": "udpin",  # MAVSDK: udp:// (deprecated) = udpin://, it listens
    "udpin": "udpin",
    "udpout": "udpout",
    "tcp": "tcpout",  # MAVSDK: tcp:// (deprecated) = tcpout://, a client
    "tcpout": "tcpout",
    "tcpin": "tcpin",
    "serial": "serial",
}


@dataclass(frozen=True)
class ConnectionSpec:
    """Where and how to talk MAVLink.

    ``kind``: ``udpin`` (bind host:port, reply to the last peer), ``udpout`` (send to host:port,
    receive on the same socket), ``tcpin`` (server), ``tcpout`` (client) or ``serial``
    (``host`` holds the device path, ``baud`` the rate; ``port`` is 0).
    """

    kind: str
    host: str
    port: int
    baud: int | None = None

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.host}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"

    @property
    def is_listener(self) -> bool:
        """True if this side waits for the peer (udpin, tcpin)."""
        return self.kind in ("udpin", "tcpin")


def _port(text: str, s: str) -> int:
    if not text.isdigit():
        raise ValueError(f"bad port {text!r} in connection string {s!r}")
    port = int(text)
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} out of range 0..65535 in connection string {s!r}")
    return port


def _host_port(rest: str, s: str, kind: str) -> tuple[str, int]:
    if rest.startswith("["):  # [ipv6]:port
        host, sep, tail = rest[1:].partition("]")
        if not sep or not tail.startswith(":"):
            raise ValueError(f"expected [HOST]:PORT in connection string {s!r}")
        return host, _port(tail[1:], s)
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise ValueError(f"missing :PORT in connection string {s!r}")
    if not host:
        host = "0.0.0.0" if kind in ("udpin", "tcpin") else ""
    if not host:
        raise ValueError(f"missing host in connection string {s!r}")
    if kind in ("udpout", "tcpout") and host == "0.0.0.0":
        raise ValueError(f"0.0.0.0 is not a destination address in connection string {s!r}")
    return host, _port(port, s)


def _serial(rest: str, s: str) -> ConnectionSpec:
    for sep in (":", ","):  # /dev/ttyUSB0:57600 or pymavlink-ish /dev/ttyUSB0,57600
        dev, found, baud = rest.rpartition(sep)
        if found and baud.isdigit():
            break
    else:
        raise ValueError(f"serial connection needs DEVICE:BAUD, got {s!r}")
    if not dev:
        raise ValueError(f"missing serial device in connection string {s!r}")
    if int(baud) <= 0:
        raise ValueError(f"baud rate must be positive in connection string {s!r}")
    return ConnectionSpec("serial", dev, 0, int(baud))


def parse_connection(s: str) -> ConnectionSpec:
    """Parse ``udpout:HOST:PORT``, ``udpin:``, ``udp:``, ``tcpin:``, ``tcp:``, ``serial:DEV:BAUD``,
    a bare ``HOST:PORT`` (UDP, listening), ``/dev/ttyACM0``, ``/dev/ttyUSB0,57600``, ``COM3``
    (pymavlink / MAVProxy; a serial device without a rate gets 115200) or ``udp://``, ``udpin://``, ``udpout://``, ``tcp://``, ``tcpin://``,
    ``tcpout://``, ``serial:///dev/tty..:BAUD`` (MAVSDK; ``udp://`` listens, as in MAVSDK).

    An empty host of a listener means all interfaces (``udp://:14540``). Raises ``ValueError``
    with a one-line message on a bad string.
    """
    if not isinstance(s, str) or not s.strip():
        raise ValueError("empty connection string")
    s = s.strip()
    dev, comma, baud = s.partition(",")
    if _SERIAL_DEVICE.fullmatch(dev):  # MAVProxy/pymavlink: /dev/ttyACM0, /dev/ttyUSB0,57600, COM3
        return _serial(f"{dev}:{baud if comma else DEFAULT_BAUD}", s)
    if "://" in s:
        scheme, _, rest = s.partition("://")
        kind = _MAVSDK_SCHEMES.get(scheme.lower())
        if kind is None:
            raise ValueError(f"unknown connection scheme {scheme!r}:// in {s!r}; "
                             f"use one of {', '.join(s_ + '://' for s_ in _MAVSDK_SCHEMES)}")
    else:
        prefix, sep, rest = s.partition(":")
        kind = _PYMAVLINK_PREFIXES.get(prefix.lower()) if sep else None
        if kind is None and _HOST_PORT.fullmatch(s):  # pymavlink/MAVProxy: bare HOST:PORT listens (UDP)
            kind, rest = "udpin", s
        if kind is None:
            raise ValueError(f"unknown connection string {s!r}; expected e.g. udpout:127.0.0.1:14540, "
                             "udpin:0.0.0.0:14550, tcp:HOST:PORT, tcpin:HOST:PORT, udp://:14540")
    if kind == "serial":
        return _serial(rest, s)
    host, port = _host_port(rest, s, kind)
    if port == 0 and kind in ("udpout", "tcpout"):
        raise ValueError(f"destination port must not be 0 in connection string {s!r}")
    return ConnectionSpec(kind, host, port)


def expand_connection(text: str) -> list[str]:
    """``--connect``, one connection string per endpoint: several separated by spaces, and a UDP
    port range ``udpin://HOST:A-B`` (one port per vehicle, as PX4's multi-instance 14540 + i)
    is one endpoint per port."""
    parts = text.split()
    if len(parts) > 1:
        return [c for p in parts for c in expand_connection(p)]
    head, sep, ports = text.rpartition(":")
    if sep and "-" in ports and not text.startswith(("/", "serial:", "COM")):
        a, _, b = ports.partition("-")
        try:
            lo, hi = int(a), int(b)
        except ValueError:
            raise ValueError(f"--connect: bad port range {ports!r} in {text!r}") from None
        if not 0 < lo <= hi < 65536 or hi - lo >= 1024:
            raise ValueError(f"--connect: port range {ports!r} must be 1..65535, at most 1024 ports")
        out = [f"{head}:{p}" for p in range(lo, hi + 1)]
        if parse_connection(out[0]).kind != "udpin":
            raise ValueError(f"--connect: a port range is for listening UDP (udpin), got {text!r}")
        return out
    return [text]


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` right now (for tests and tools that start two processes)."""
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
