"""`daif-mav proxy`: the emulator's link model (latency, jitter, loss per direction, seeded) as a
standalone MAVLink proxy between any two endpoints.

Put a cellular-like link between a GCS or the companion (side A) and any real autopilot or bench
(side B)::

    daif-mav proxy udpin:127.0.0.1:14551 tcp:127.0.0.1:5760 --latency 0.15

Frames are forwarded byte for byte (sequence numbers and signatures kept) once each has been
parsed as MAVLink (malformed input is counted and dropped, as the companion would). "up" is A to
B, "down" is B to A.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import math
import signal
import sys
from dataclasses import dataclass

import numpy as np

from daif_mav.errors import UsageError

from .connection import parse_connection
from .endpoint import open_endpoint
from .linkmodel import LinkDirection, LinkParams, SimClock
from .trace import bundled_traces, load_trace


def _number(opt: str, value, lo: float, hi: float) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise UsageError(f"{opt} must be a number, got {value!r}") from None
    if not (math.isfinite(x) and lo <= x <= hi):
        raise UsageError(f"{opt} must be between {lo:g} and {hi:g}, got {value}")
    return x


def add_link_arguments(p: argparse.ArgumentParser, up: str = "client->autopilot",
                       down: str = "autopilot->client") -> None:
    """--latency, --latency-up/-down, --jitter, --loss, --loss-up/-down (the emulator and the proxy)."""
    a = p.add_argument
    a("--latency", default=None, help="one-way latency both ways, s (default 0)")
    a("--latency-up", default=None, help=f"{up} latency, s (overrides --latency)")
    a("--latency-down", default=None, help=f"{down} latency, s (overrides --latency)")
    a("--jitter", default="0", help="uniform +-jitter around the latency, s (may reorder)")
    a("--loss", default="0", help="loss probability per message, each direction (0..1)")
    a("--loss-up", default=None, help=f"{up} loss (overrides --loss)")
    a("--loss-down", default=None, help=f"{down} loss (overrides --loss)")
    names = ", ".join(bundled_traces())
    a("--trace", default=None, metavar="FILE|NAME",
      help=f"recorded delay both ways instead of --latency: a CSV of t_s and delay_s (one-way) or rtt_s "
           f"(halved each way), optional lost column; or a bundled trace: {names}")
    a("--trace-up", default=None, metavar="FILE|NAME", help=f"{up} recorded delay (overrides --trace)")
    a("--trace-down", default=None, metavar="FILE|NAME", help=f"{down} recorded delay (overrides --trace)")
    a("--trace-stretch", default="1", help="play the traces K times slower (default 1)")
    a("--trace-once", action="store_true", help="hold a trace's last delay instead of looping it")
    a("--trace-reorder", action="store_true",
      help="let a trace's delays reorder frames (default: first-in first-out, as a path's queue)")


def link_params_from_args(args) -> LinkParams:
    """The LinkParams those options give (UsageError naming the option on a bad value)."""
    lat = _number("--latency", args.latency, 0, 60) if args.latency is not None else 0.0
    loss = _number("--loss", args.loss, 0, 1)

    def pick(opt, value, default, hi):
        return _number(opt, value, 0, hi) if value is not None else default

    stretch = _number("--trace-stretch", getattr(args, "trace_stretch", "1"), 0.01, 100)

    def trace(spec):
        if spec is None:
            return None
        return load_trace(spec, loop=not getattr(args, "trace_once", False), stretch=stretch,
                          fifo=not getattr(args, "trace_reorder", False))

    both = getattr(args, "trace", None)
    up_spec, down_spec = getattr(args, "trace_up", None) or both, getattr(args, "trace_down", None) or both
    return LinkParams(latency_up_s=pick("--latency-up", args.latency_up, lat, 60),
                      latency_down_s=pick("--latency-down", args.latency_down, lat, 60),
                      jitter_s=_number("--jitter", args.jitter, 0, 60),
                      loss_up=pick("--loss-up", args.loss_up, loss, 1),
                      loss_down=pick("--loss-down", args.loss_down, loss, 1),
                      trace_up=trace(up_spec), trace_down=trace(down_spec))


def describe_delay(latency_s: float, trace) -> str:
    """One direction's delay for a start-up line: the latency, or the trace and its figures."""
    if trace is None:
        return f"{latency_s:g} s"
    f = trace.summary()
    return (f"trace {f['trace']} ({f['min_s']:.3f}-{f['max_s']:.3f} s, median {f['median_s']:.3f}, "
            f"{'looped' if trace.loop else 'once'} every {f['span_s']:g} s)")


@dataclass
class ProxyConfig:
    a: str
    b: str
    link: LinkParams
    seed: int = 0


class Proxy:
    """Two endpoints and one seeded :class:`LinkDirection` each way (real time, speedup 1)."""

    def __init__(self, config: ProxyConfig):
        config.link.validate()
        self.config = config
        self.counters: collections.Counter = collections.Counter()
        self.a = self.b = None

    async def start(self) -> None:
        cfg, link = self.config, self.config.link
        clock = SimClock(1.0)
        rng_up, rng_down = (np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(2))
        # the far side's send_bytes is looked up at delivery: both endpoints exist by then
        up = LinkDirection("up", link.latency_up_s, link.jitter_s, link.loss_up, rng_up, clock,
                           lambda frame, t: self.b.send_bytes(frame), self.counters, trace=link.trace_up)
        down = LinkDirection("down", link.latency_down_s, link.jitter_s, link.loss_down, rng_down,
                             clock, lambda frame, t: self.a.send_bytes(frame), self.counters,
                             trace=link.trace_down)
        self._directions = (up, down)
        self.a = await open_endpoint(parse_connection(cfg.a),
                                     on_message=lambda rx: up.offer(rx.msg.get_msgbuf(), clock.from_mono_ns(rx.rx_ns)))
        self.b = await open_endpoint(parse_connection(cfg.b),
                                     on_message=lambda rx: down.offer(rx.msg.get_msgbuf(), clock.from_mono_ns(rx.rx_ns)))

    async def stop(self) -> None:
        for d in getattr(self, "_directions", ()):
            d.close()
        for ep in (self.a, self.b):
            if ep is not None:
                await ep.close()


async def _serve(proxy: Proxy, duration_s: float | None) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):
            pass
    await proxy.start()
    L = proxy.config.link
    print(f"daif-mav proxy: {proxy.config.a} (bound {proxy.a.local_address}) <-> {proxy.config.b}; "
          f"up {describe_delay(L.latency_up_s, L.trace_up)}, down {describe_delay(L.latency_down_s, L.trace_down)}, "
          f"jitter {L.jitter_s:g} s, loss {L.loss_up:g}/{L.loss_down:g}", file=sys.stderr, flush=True)
    try:
        await asyncio.wait_for(stop.wait(), duration_s)
    except asyncio.TimeoutError:
        pass
    finally:
        await proxy.stop()
    c = proxy.counters
    print(f"daif-mav proxy: up {c['link.up.delivered']} delivered / {c['link.up.dropped']} dropped, "
          f"down {c['link.down.delivered']} / {c['link.down.dropped']}", file=sys.stderr)


def run(args) -> int:
    for side in (args.a, args.b):
        try:
            parse_connection(side)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    duration = _number("--duration", args.duration, 0, 1e9) if args.duration is not None else None
    seed = int(_number("--seed", args.seed, 0, 2**32 - 1))
    proxy = Proxy(ProxyConfig(args.a, args.b, link_params_from_args(args), seed))
    try:
        asyncio.run(_serve(proxy, duration))
    except OSError as exc:
        raise UsageError(f"cannot open an endpoint: {exc.strerror or exc}") from None
    return 0


def register(sub) -> None:
    p = sub.add_parser("proxy", help="a laggy, lossy MAVLink link between two endpoints (the emulator's link model)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="side A (GCS/companion side), e.g. udpin:127.0.0.1:14551")
    p.add_argument("b", help="side B (autopilot side), e.g. tcp:127.0.0.1:5760 or udpin:0.0.0.0:14540")
    add_link_arguments(p, up="A->B", down="B->A")
    p.add_argument("--seed", default="0", help="seed of the jitter and loss draws (default 0)")
    p.add_argument("--duration", default=None, help="stop after this many seconds (default: until Ctrl-C)")
    p.set_defaults(func=run)
