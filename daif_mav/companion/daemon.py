"""The companion daemon: a :class:`Companion` owns the link, a
:class:`~daif_mav.companion.vehicle.Vehicle` per autopilot flies behind it (one without
``--fleet``: the single-vehicle companion is a fleet of one); :func:`fly` runs it with Ctrl-C
and SIGTERM as a clean stop. The companion owns the endpoints, the tlog, the metrics document
and every vehicle's run:

* reader - every message from the link(s), as the endpoint receives it (its datagram callback:
  no queue between the socket and the controller), handed to the vehicle of its source system
  (an autopilot's first HEARTBEAT adds it); once the datagram is read (the endpoint's
  ``on_batch_end``), each vehicle it carried steps on its fresh sample at once;
* ticker - 20 Hz: every vehicle's health check; our HEARTBEAT at 1 Hz and TIMESYNC requests at
  10 Hz once per peer address; the separation watch; the live status line;
* the flight - wait for the autopilot(s), run every vehicle until done or stopped, then write
  the metrics document and close the link on every exit path. With ``--serve`` the vehicle's
  run goes on across flights (:mod:`~daif_mav.companion.serve`) and the first HEARTBEAT is
  waited for as long as it takes: only ``stop()`` ends it.
"""

from __future__ import annotations

import asyncio
import functools
import json
import signal
import sys
import time
from collections import Counter

from daif_mav.errors import CompanionError, UsageError
from daif_mav.link import TlogWriter, mavlink as mav, open_endpoint
from daif_mav.link import timebase
from daif_mav.link.connection import expand_connection
from daif_mav.link.transports import UDP_DRAIN_MAX
from daif_mav.link.signing import key_id, load_signing_key

from .config import CompanionConfig
from .fleet import FleetSpec, SeparationWatch, fleet_document, vehicle_documents
from .flight import WAITING, FlightMetrics
from .report import say
from .notify import Notifier
from .ticker import Ticker
from .vehicle import Forward, Vehicle, VehicleLink

#: exit status of `daif-mav companion` when the operator took the vehicle over
EXIT_TAKEOVER = 3
#: a fleet's UDP receive buffer (the kernel caps it at net.core.rmem_max): 50 vehicles' bursts
FLEET_RCVBUF_BYTES = 4 << 20


async def fly(companion: "Companion") -> dict:
    """Run a companion with Ctrl-C and SIGTERM turned into a clean stop (hold, flush, exit 0)."""
    loop = asyncio.get_running_loop()
    for sig, name in ((signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")):
        try:
            loop.add_signal_handler(sig, companion.stop, name)
        except (NotImplementedError, RuntimeError):
            pass
    return await companion.run()


class Companion:
    """The link, and a :class:`Vehicle` per autopilot flown behind it. ``await run()`` returns
    when every vehicle is done (its ``--duration``, a takeover; in a fleet also an error) or
    ``stop()`` is called; it returns the metrics document (also written to ``--metrics``).

    Without ``--fleet`` the companion is a fleet of one: the first autopilot heard (or
    ``--target-sysid``), and the document is that vehicle's. With ``--fleet``: every autopilot
    heard (or those of ``--target-sysid 1,2,5``), each with its own clock, sequence, controller,
    failsafe and metrics (options per vehicle from ``--fleet-file``); the document is
    ``{"vehicles": [...], "fleet": {...}}`` (:func:`fleet_document`).

    One reader serves every vehicle: each message goes to the vehicle of its source system
    (from the endpoint and address that system is known at), and each vehicle's fresh sample is
    stepped once its datagram is read. One ticker (20 Hz) runs every vehicle's health check and
    sends our HEARTBEAT (1 Hz) and TIMESYNC requests (10 Hz) once per peer address, each request
    registered with the clock of every vehicle behind that address (a router answers with one
    reply per vehicle). Nothing a vehicle does waits on another: its sequence is its own task,
    and nothing on the socket path blocks.

    Args:
        config: validated options (``connect`` may name a port range: one endpoint per port).
        sink: dashboard sink; in a fleet, each vehicle logs through ``sink.vehicle(sysid)``.
        truth: optional ``truth(sysid)`` returning the emulator's ground truth (dashboard only).
        configured_delay_s: the emulator's configured up + down latency, for the dashboard.
        fleet: a :class:`FleetSpec` (default: from ``config.fleet_file`` when ``--fleet``).
        endpoint_factory: ``await factory(connection, **open_endpoint options)`` instead of
            :func:`open_endpoint` (a ``--workers`` shard's endpoints, fed by its parent).
        vehicle_class: builds each vehicle (a :class:`Vehicle` subclass, or a callable with its
            arguments: a vehicle that flies something else than the path).
    """

    def __init__(self, config: CompanionConfig, sink=None, truth=None,
                 configured_delay_s: float | None = None, out=None, fleet: FleetSpec | None = None,
                 endpoint_factory=None, vehicle_class=None):
        self.cfg = config
        self.vehicle_class = vehicle_class or Vehicle
        self._open_endpoint = endpoint_factory or open_endpoint
        self.sink = sink
        self.truth = truth
        self.configured_delay_s = configured_delay_s
        self.out = out or sys.stderr
        self.is_fleet = bool(config.fleet)
        self.fleet = fleet or (FleetSpec.load(config) if self.is_fleet else None)
        self.counters: Counter = Counter()
        self.vehicles: dict[int, Vehicle] = {}
        self._runs: dict[int, asyncio.Task] = {}
        self.endpoints: list = []
        self.tlog: TlogWriter | None = None
        self.separation = (SeparationWatch(config.min_separation, config.separation_hold, self.say)
                           if config.min_separation else None)
        self._touched: list[Vehicle] = []  # vehicles with messages in the datagram being read
        self._stop = asyncio.Event()
        self._changed = asyncio.Event()   # a vehicle was added
        self._cpu0 = self._wall0 = None
        self._exit_reason = ""
        self.notifier = Notifier()   # systemd's NOTIFY_SOCKET, when run as a Type=notify service

    # -- the single vehicle (a fleet of one) -------------------------------------------------
    @property
    def vehicle(self) -> Vehicle | None:
        """The first vehicle flown (the only one without ``--fleet``); None before its HEARTBEAT."""
        return next(iter(self.vehicles.values()), None)

    @property
    def ep(self):
        """The (first) endpoint, once open."""
        return self.endpoints[0] if self.endpoints else None

    phase = Forward("vehicle", WAITING)   # the single vehicle's, read through
    flight = Forward("vehicle")
    metrics = Forward("vehicle")
    clock = Forward("vehicle")
    flavour = Forward("vehicle")

    @property
    def exit_reason(self) -> str:
        v = self.vehicle
        if self._exit_reason or self.is_fleet or v is None:
            return self._exit_reason
        return v.exit_reason

    # -- public ----------------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            self._exit_reason = reason
            self._stop.set()

    async def run(self) -> dict:
        cfg = self.cfg
        self._cpu0, self._wall0 = time.process_time(), timebase.monotonic()
        if cfg.tlog:
            self.tlog = TlogWriter(cfg.tlog)
        try:
            for i, spec in enumerate(expand_connection(cfg.connect)):
                self.endpoints.append(None)  # a datagram may come before open_endpoint returns
                # a fleet drains what waits at each wake-up (each datagram still handed over, and
                # its vehicle stepped, as it is read): its bursts would overflow the socket
                drain = {"udp_drain": UDP_DRAIN_MAX} if self.is_fleet else {}
                ep = await self._open_endpoint(spec, source_system=cfg.sysid,
                                               source_component=mav.MAV_COMP_ID_ONBOARD_COMPUTER, tlog=self.tlog,
                                               on_message=functools.partial(self._on_message, i),
                                               on_batch_end=self._on_batch_end, **drain)
                self.endpoints[i] = ep
                if self.is_fleet:
                    ep.set_receive_buffer(FLEET_RCVBUF_BYTES)
                if cfg.signing_key:  # sign everything sent; unsigned / replayed input is dropped, counted
                    key = load_signing_key(cfg.signing_key)
                    ep.setup_signing(key, sign_outgoing=True)
                    if i == 0:
                        self.say(f"MAVLink 2 signing on (key id {key_id(key)})")
            ticker = asyncio.create_task(Ticker(self).run(), name="ticker")
            try:
                await self._fly()
            finally:
                ticker.cancel()
                await asyncio.gather(ticker, return_exceptions=True)
        finally:
            self.notifier.stopping()
            await self._shutdown()
            self.notifier.close()
        return self.document()

    def document(self) -> dict:
        """Without ``--fleet`` the vehicle's metrics document, else :func:`fleet_document`."""
        ignored = self.counters["ignored_other_address"]  # a flown system's id from another address
        if not self.is_fleet:
            v = self.vehicle
            doc = v.document() if v is not None else FlightMetrics(self.cfg.settle).document(self.cfg.controller)
            doc["ignored_other_address"] = ignored
            return doc
        cpu_s = time.process_time() - self._cpu0 if self._cpu0 is not None else 0.0
        wall_s = timebase.monotonic() - self._wall0 if self._wall0 is not None else 0.0
        doc = fleet_document(vehicle_documents(self.vehicles), cpu_s, wall_s, self.separation)
        doc["fleet"]["ignored_other_address"] = ignored
        return doc

    def status(self) -> str:
        """What the companion does or waits for, in one line (the service manager's STATUS=)."""
        v = self.vehicle
        if v is None or self.is_fleet:
            return f"{len(self.vehicles)} vehicles" if v else f"waiting for an autopilot on {self.cfg.connect}"
        return v.serve.status if v.serve is not None else v.phase

    # -- logging ---------------------------------------------------------------------------
    def say(self, text: str, kind: str = "info", level: str = "INFO") -> None:
        say(self.out, self.cfg, self.sink, "companion", text, kind, level, 0.0)

    # -- the reader --------------------------------------------------------------------------
    def _on_message(self, i: int, rx) -> None:
        """Every message of endpoint ``i``: to the vehicle of its source system; an autopilot's
        first HEARTBEAT adds its vehicle (all of them with ``--fleet``, else the first)."""
        ep = self.endpoints[i]
        msg = rx.msg
        src = msg.get_srcSystem()
        v = self.vehicles.get(src)
        if v is None:
            if ep is None or msg.get_msgId() != mav.MAVLINK_MSG_ID_HEARTBEAT or not self._accepts(msg):
                self.counters["ignored_other_system"] += 1
                return
            v = self._add_vehicle(src, ep)
        elif v.ep.ep is not ep or (rx.source is not None and ep.address_of(src) not in (None, rx.source)):
            self.counters["ignored_other_address"] += 1  # a vehicle's id from elsewhere: spoofed
            return
        v.on_message(rx)
        if v not in self._touched:
            self._touched.append(v)

    def _on_batch_end(self) -> None:
        """A datagram read: each vehicle it carried steps on its fresh sample, at once."""
        touched = self._touched
        for v in touched:
            try:
                v.on_batch_end()
            except Exception:  # that vehicle's fault is its own (its run ends with it)
                self.counters["control_errors"] += 1
        touched.clear()

    def _accepts(self, msg) -> bool:
        """An autopilot's HEARTBEAT that adds a vehicle: the component flown, one of
        ``--target-sysid`` if given, and (without ``--fleet``) only while none is flown."""
        if msg.autopilot == mav.MAV_AUTOPILOT_INVALID or msg.type == mav.MAV_TYPE_GCS:
            return False
        if msg.get_srcComponent() != self.cfg.target_compid:
            return False
        wanted = self.cfg.target_sysids
        if wanted is not None and msg.get_srcSystem() not in wanted:
            return False
        return self.is_fleet or not self.vehicles

    def _add_vehicle(self, sysid: int, ep) -> Vehicle:
        cfg = self.fleet.config_for(sysid) if self.fleet is not None else self.cfg
        sink = self.sink
        if self.is_fleet and sink is not None:
            sink = sink.vehicle(sysid) if hasattr(sink, "vehicle") else None
        truth = (lambda: self.truth(sysid)) if self.truth is not None else None
        v = self.vehicle_class(cfg, sysid, sink=sink, truth=truth, configured_delay_s=self.configured_delay_s,
                               out=self.out, tag=f"vehicle {sysid}" if self.is_fleet else "companion")
        v.ep = VehicleLink(ep, sysid)
        if not self.is_fleet:
            ep.peer_system = sysid  # what is sent without a system goes to this one's address
        self.vehicles[sysid] = v
        self._runs[sysid] = asyncio.get_running_loop().create_task(v.run(), name=v.tag)
        self._changed.set()
        return v

    # -- the flight ------------------------------------------------------------------------
    async def _until(self, event: asyncio.Event, timeout_s: float | None) -> bool:
        """Wait for ``event`` or ``stop()``; True if ``event`` came (False on stop or timeout)."""
        waits = [asyncio.ensure_future(event.wait()), asyncio.ensure_future(self._stop.wait())]
        try:
            await asyncio.wait(waits, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()
        return event.is_set() and not self._stop.is_set()

    async def _fly(self) -> None:
        cfg = self.cfg
        wanted = cfg.target_sysids
        who = "autopilots" if self.is_fleet else "an autopilot"
        self.say(f"waiting for {who} on {cfg.connect}"
                 + (f" (systems {', '.join(map(str, wanted))})" if wanted and self.is_fleet else ""))
        connect_timeout = None if cfg.serve else cfg.connect_timeout   # a service waits as long as it runs
        deadline = timebase.monotonic() + cfg.connect_timeout
        self._changed.clear()
        if not self.vehicles and not await self._until(self._changed, connect_timeout):
            if self._stop.is_set():
                return
            refused = sum(ep.counters[k] for ep in self.endpoints if ep is not None
                          for k in ("signing.unsigned", "signing.bad_mac", "signing.replayed"))
            hint = (f" ({refused} frames refused by signing: unsigned or another key?)" if refused else "")
            raise CompanionError(f"no autopilot HEARTBEAT on {cfg.connect} within {cfg.connect_timeout:g} s{hint}")
        missing_said = False
        while True:
            missing = [s for s in (wanted or ()) if s not in self.vehicles] if self.is_fleet else []
            if missing and not missing_said and timebase.monotonic() > deadline:
                missing_said = True
                self.say(f"no HEARTBEAT from system{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(map(str, missing))} within --connect-timeout {cfg.connect_timeout:g} s: "
                         f"flying the others", "info", "WARN")
            running = [t for t in self._runs.values() if not t.done()]
            if not running and (not missing or missing_said):
                break
            self._changed.clear()
            waits = running + [asyncio.ensure_future(self._changed.wait()),
                               asyncio.ensure_future(self._stop.wait())]
            timeout = max(0.0, deadline - timebase.monotonic()) if missing and not missing_said else None
            done, _ = await asyncio.wait(waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            for w in waits[-2:]:
                w.cancel()
            for task in done:
                if task in running:
                    self._vehicle_ended(task)
            if self._stop.is_set():
                break
        for v in self.vehicles.values():
            v.shut_down(self._exit_reason or "companion stopping")
        results = await asyncio.gather(*self._runs.values(), return_exceptions=True)
        if not self.is_fleet:
            for r in results:
                if isinstance(r, BaseException) and not isinstance(r, asyncio.CancelledError):
                    raise r

    def _vehicle_ended(self, task: asyncio.Task) -> None:
        """A vehicle's run ended. Without ``--fleet`` its error is the companion's (raised by
        :meth:`_fly`); in a fleet it is that vehicle's alone: said, kept in its document."""
        exc = task.exception()
        if exc is None or not self.is_fleet:
            return
        sysid = next(s for s, t in self._runs.items() if t is task)
        v = self.vehicles[sysid]
        if v.error is None:
            v.error = f"{type(exc).__name__}: {exc}"
        self.say(f"vehicle {sysid} stopped: {v.error}", "info", "WARN")

    async def _shutdown(self) -> None:
        """Write the metrics, close the sink and the link: on every exit path."""
        for task in self._runs.values():
            task.cancel()
        await asyncio.gather(*self._runs.values(), return_exceptions=True)
        if sys.stderr.isatty() and not self.cfg.quiet:
            self.out.write("\n")
        doc = self.document()
        unwritten = None
        if self.cfg.metrics:
            try:
                with open(self.cfg.metrics, "w") as fh:
                    json.dump(doc, fh, indent=2)
            except OSError as exc:  # said once everything else is closed
                unwritten = UsageError(f"--metrics {self.cfg.metrics}: {exc.strerror or exc}")
        if self.sink is not None:
            self.sink.close()
        for ep in self.endpoints:
            if ep is not None:
                await ep.close()
        if self.tlog is not None:
            self.tlog.close()
        if unwritten is not None:
            raise unwritten
