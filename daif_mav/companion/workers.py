"""``--workers K``: one link, the fleet's vehicles sharded over K worker processes.

The parent owns the socket(s) (``--connect``: one port, a range, a list) and only moves bytes:
it reads each datagram, takes the source system id from the MAVLink header (v2 byte 5, v1 byte
3), and forwards ``(endpoint, source address, receive time, datagram)`` over a Unix datagram
socket to the worker of that system (``sysid % K``; a datagram of several frames goes by its
first), length-prefixed on a Unix stream socket (a datagram pipe would hold only
``net.unix.max_dgram_qlen`` datagrams: 10 by default). A worker is an ordinary fleet :class:`Companion` whose endpoints are fed by that pipe
and send through the parent's own sockets (inherited): replies leave from the port the vehicles
talk to, and no reply waits on the parent. The receive time is the parent's
(``CLOCK_MONOTONIC`` is one clock for every process): the hop to the worker (its wake-up
included) is reported apart (``fleet.link.hop_ms_p50/p99``), and a worker's loop latency starts
at its own read, as a single process's starts at its own. The parent never waits on a
pipe: what a busy worker's pipe does not take is kept (up to 8 MiB, then dropped, counted), so
one slow worker never holds up the others.

Output: each worker writes its vehicles' documents; the parent merges them into one fleet
document (CPU: the parent's and every worker's). Not sharded: the separation watch (it needs
every vehicle's prediction in one place), the dashboard and the tlog (one writer each): the
options are refused with ``--workers``.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import selectors
import signal
import socket
import struct
import sys
import tempfile
import time  # host CPU figures only
from dataclasses import replace
from pathlib import Path

import numpy as np

from daif_mav.link import expand_connection, parse_connection, timebase
from daif_mav.errors import CompanionError
from daif_mav.link.endpoint import MavEndpoint

from .config import CompanionConfig, ConfigError
from .daemon import Companion, fly
from .fleet import fleet_document, vehicle_documents
from .flight import Reservoir

_HEADER = struct.Struct("<BqH")  # endpoint index, receive time (ns), address length
PIPE_BUFFER_BYTES = 4 << 20
#: bytes a worker reads from its pipe per callback before its other tasks get a turn
DRAIN_BYTES = 16384
#: a worker's backlog the parent keeps while its pipe is full; beyond it datagrams are dropped
BACKLOG_MAX_BYTES = 8 << 20


def source_system(data: bytes) -> int | None:
    """The system id of a datagram's first MAVLink frame (None: not MAVLink)."""
    if len(data) >= 6 and data[0] == 0xFD and len(data) >= 10:
        return data[5]
    if len(data) >= 4 and data[0] == 0xFE:
        return data[3]
    return None


class _SocketTransport:
    """What a worker's endpoint sends through: the parent's UDP socket, never blocking."""

    def __init__(self, sock: socket.socket, counters):
        self.sock, self.counters = sock, counters

    def sendto(self, frame: bytes, addr) -> None:
        try:
            self.sock.sendto(frame, addr)
        except BlockingIOError:
            self.counters["tx_dropped_full"] += 1

    def get_extra_info(self, name, default=None):
        if name == "sockname":
            return self.sock.getsockname()
        if name == "socket":
            return self.sock
        return default

    def close(self) -> None:
        pass  # the parent's socket


def _worker(k: int, cfg: CompanionConfig, socks: list[socket.socket], pipe: socket.socket, out: str,
            show: bool) -> None:
    """A worker process: a fleet companion fed by ``pipe``; its document to ``out``."""
    eps: list[MavEndpoint] = []
    hops = Reservoir(seed=k)  # parent's read -> this worker's read, ms

    async def factory(spec, **kw):
        i = len(eps)
        ep = MavEndpoint(parse_connection(spec), **kw)
        ep._transport = _SocketTransport(socks[i], ep.counters)
        ep.local_address = socks[i].getsockname()[:2]
        eps.append(ep)
        return ep

    async def main():
        loop = asyncio.get_running_loop()

        addresses: dict[bytes, tuple] = {}

        buf = bytearray()

        def frames():
            """Whole frames from the stream: [length u32][header][address][datagram]."""
            o = 0
            while len(buf) - o >= 4:
                n = int.from_bytes(buf[o:o + 4], "little")
                if len(buf) - o - 4 < n:
                    break
                yield bytes(buf[o + 4:o + 4 + n])
                o += 4 + n
            del buf[:o]

        def readable():
            try:
                chunk = pipe.recv(DRAIN_BYTES)  # then back to the loop: the ticker and sequences run too
            except BlockingIOError:
                return
            if not chunk:
                loop.remove_reader(pipe.fileno())
                return
            buf.extend(chunk)
            for msg in frames():
                i, rx_ns, alen = _HEADER.unpack_from(msg)
                o = _HEADER.size
                key = msg[o:o + alen]
                if key not in addresses:
                    addresses[key] = tuple(json.loads(key))
                host, port = addresses[key]
                if i < len(eps):
                    now = timebase.monotonic_ns()
                    hops.append((now - rx_ns) / 1e6)
                    ep = eps[i]
                    ep._on_bytes(now, msg[o + alen:], (host, port), ep._udp_parser)

        pipe.setblocking(False)
        loop.add_reader(pipe.fileno(), readable)
        if os.environ.get("DAIF_WORKER_DEBUG"):
            loop.set_debug(True)
            loop.slow_callback_duration = 0.05
        companion = Companion(cfg, out=sys.stderr if show else open(os.devnull, "w"),
                              endpoint_factory=factory)
        try:
            await fly(companion)
        except CompanionError as exc:  # e.g. no vehicle of this shard: the others may fly
            return companion, str(exc)
        return companion, None

    companion, error = asyncio.run(main())
    ru = resource.getrusage(resource.RUSAGE_SELF)
    Path(out).write_text(json.dumps({"vehicles": vehicle_documents(companion.vehicles),
                                     "cpu_s": ru.ru_utime + ru.ru_stime,
                                     "hop_ms": hops.values,
                                     "ignored_other_address": companion.counters["ignored_other_address"],
                                     "error": error}))


def check(cfg: CompanionConfig) -> None:
    if cfg.min_separation:
        raise ConfigError("--min-separation needs every vehicle in one process: not with --workers")
    if cfg.rrd or cfg.viewer or cfg.tlog:
        raise ConfigError("--rrd, --viewer and --tlog have one writer: not with --workers")
    for text in expand_connection(cfg.connect):
        if parse_connection(text).kind != "udpin":
            raise ConfigError(f"--workers shards a listening UDP link (udpin), got --connect {text}")


def run_sharded(cfg: CompanionConfig) -> dict:
    """Fly ``cfg`` with ``cfg.workers`` worker processes; the merged fleet document."""
    check(cfg)
    t0, cpu0 = timebase.monotonic(), time.process_time()
    socks = []
    for text in expand_connection(cfg.connect):
        spec = parse_connection(text)
        s = socket.socket(socket.AF_INET6 if ":" in spec.host else socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((spec.host, spec.port))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PIPE_BUFFER_BYTES)
        s.setblocking(False)
        socks.append(s)
    tmp = tempfile.mkdtemp(prefix="daif-workers-")
    workers = []
    for k in range(cfg.workers):
        # a stream (a datagram pipe holds net.unix.max_dgram_qlen datagrams: 10 by default)
        parent_end, child_end = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        for end in (parent_end, child_end):
            end.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PIPE_BUFFER_BYTES)
            end.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PIPE_BUFFER_BYTES)
        out = os.path.join(tmp, f"worker-{k}.json")
        wcfg = replace(cfg, workers=1, metrics=None, quiet=True)
        pid = os.fork()
        if pid == 0:  # the worker
            code = 0
            try:
                parent_end.close()
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides (SIGTERM: a clean stop)
                _worker(k, wcfg, socks, child_end, out, show=not cfg.quiet)
            except BaseException:
                import traceback
                traceback.print_exc()
                code = 1
            finally:
                os._exit(code)
        child_end.close()
        parent_end.setblocking(False)
        workers.append((pid, parent_end, out))
    counters = {"forwarded": 0, "dropped_full": 0, "not_mavlink": 0}
    packed: dict = {}  # source address -> its bytes on the pipe
    backlog = [bytearray() for _ in workers]  # per worker: framed datagrams its pipe has not taken yet
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum
        for pid, _, _ in workers:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    alive = {pid for pid, _, _ in workers}
    try:
        while alive:
            for key, _ in sel.select(0.005 if any(backlog) else 0.2):
                sock, i = key.fileobj, key.data
                while True:
                    try:
                        data, addr = sock.recvfrom(65535)
                    except BlockingIOError:
                        break
                    rx_ns = timebase.monotonic_ns()
                    sysid = source_system(data)
                    if sysid is None:
                        counters["not_mavlink"] += 1
                        continue
                    a = packed.get(addr)
                    if a is None:
                        a = packed[addr] = json.dumps(list(addr[:2])).encode()
                    frame = _HEADER.pack(i, rx_ns, len(a)) + a + data
                    k = sysid % len(workers)
                    if len(backlog[k]) + len(frame) > BACKLOG_MAX_BYTES:
                        counters["dropped_full"] += 1
                        continue
                    backlog[k] += len(frame).to_bytes(4, "little") + frame
                    counters["forwarded"] += 1
            for k, (_, end, _) in enumerate(workers):  # what each pipe takes now, never waiting
                if backlog[k]:
                    try:
                        sent = end.send(backlog[k])
                        del backlog[k][:sent]
                    except BlockingIOError:
                        pass
                    except OSError:  # that worker is gone
                        backlog[k].clear()
            for pid in list(alive):
                done, _ = os.waitpid(pid, os.WNOHANG)
                if done:
                    alive.discard(pid)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for pid in alive:
            os.kill(pid, signal.SIGTERM)
            os.waitpid(pid, 0)
        for s in socks:
            s.close()
    docs, cpu_s, errors, hops, ignored = [], time.process_time() - cpu0, [], [], 0
    for _, end, out in workers:
        end.close()
        try:
            part = json.loads(Path(out).read_text())
        except (OSError, ValueError):
            errors.append("a worker ended without its document")
            continue
        docs += part["vehicles"]
        cpu_s += part["cpu_s"]
        hops += part["hop_ms"]
        ignored += part["ignored_other_address"]
        if part["error"]:
            errors.append(part["error"])
    if not docs:
        raise CompanionError(errors[0] if errors else "no vehicle flown")
    doc = fleet_document(docs, cpu_s, timebase.monotonic() - t0, workers=cfg.workers)
    if hops:
        counters["hop_ms_p50"], counters["hop_ms_p99"] = (float(v) for v in np.percentile(hops, [50, 99]))
    doc["fleet"]["link"] = counters
    doc["fleet"]["ignored_other_address"] = ignored
    if cfg.metrics:
        Path(cfg.metrics).write_text(json.dumps(doc, indent=2))
    return doc
