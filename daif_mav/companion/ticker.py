"""The companion's ticker: 20 Hz of the autopilots' clock, for every vehicle behind the link.

:class:`Ticker` owns what is periodic rather than driven by a message: each vehicle's health
check (telemetry freshness, the hold stream), the service manager's readiness and watchdog
(:mod:`~daif_mav.companion.notify`), our HEARTBEAT (1 Hz) and TIMESYNC requests
(10 Hz) once per peer address (a router's vehicles share one; each request is registered with
the clock of every vehicle behind it), the separation watch, the fleet map's homes and the live
status line.
"""

from __future__ import annotations

import asyncio
import sys

from daif_mav.link import mavlink as mav
from daif_mav.link import timebase

from .fleet import fleet_status_line, homes_ne
from .flight import DONE


class Ticker:
    """The ticker of ``companion`` (a :class:`~daif_mav.companion.daemon.Companion`)."""

    def __init__(self, companion):
        self.c = companion
        self._status_ns = 0

    def peers(self) -> list[tuple]:
        """``(endpoint, system to address it by, [vehicles])`` per peer address: one HEARTBEAT
        and one TIMESYNC request each, whatever the number of vehicles behind it (a router)."""
        c = self.c
        groups: dict = {}
        for sysid, v in c.vehicles.items():
            if v.phase == DONE:
                continue
            ep = v.ep.ep
            key = (id(ep), ep.address_of(sysid))
            if key not in groups:
                groups[key] = (ep, sysid, [])
            groups[key][2].append(v)
        return list(groups.values())

    async def run(self) -> None:
        """20 Hz of the autopilots' clock: every vehicle's health; TIMESYNC requests at 10 Hz
        and our HEARTBEAT at 1 Hz per peer address; the separation watch; the status line."""
        c = self.c
        cfg = c.cfg
        next_hb, tick = 0.0, 0
        while True:
            now_ns = timebase.monotonic_ns()
            rate = 1.0
            for v in list(c.vehicles.values()):
                rate = max(rate, v.clock.rate)
                if v.phase != DONE:
                    try:
                        v.health(now_ns)
                    except Exception:  # one vehicle's failing check must not stop the others'
                        c.counters["health_errors"] += 1
            peers = self.peers()
            if timebase.monotonic() >= next_hb:
                next_hb = timebase.monotonic() + 1.0
                hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                                   0, 0, mav.MAV_STATE_ACTIVE, 3)
                with_peers = {id(ep) for ep, _, _ in peers}
                for ep in c.endpoints:
                    if ep is not None and id(ep) not in with_peers:
                        ep.send(hb)  # nobody flown there yet: to whoever talks on it
                for ep, sysid, _ in peers:
                    ep.send(hb, system=sysid)
                if c.is_fleet and c.sink is not None:
                    self.place_on_map()
            if tick % 2 == 0:
                for ep, sysid, group in peers:
                    ts1 = now_ns
                    for v in group:
                        v.clock.request(ts1)
                    ep.send(mav.MAVLink_timesync_message(0, ts1), system=sysid)
            tick += 1
            if c.separation is not None:
                c.separation.check(c.vehicles, c.fleet)
            self.notify(c)
            if sys.stderr.isatty() and not cfg.quiet and now_ns - self._status_ns > 250_000_000:
                self._status_ns = now_ns
                line = fleet_status_line(c.vehicles) if c.is_fleet else (
                    c.vehicle.status_line() if c.vehicle is not None else "waiting")
                c.out.write(f"\r\033[K{line}")
                c.out.flush()
            await asyncio.sleep(0.05 / min(rate, 20.0))

    @staticmethod
    def notify(c) -> None:
        """The service manager: READY=1 once an autopilot is heard, WATCHDOG=1 while this ticks,
        STATUS= what the companion does or waits for, whenever that changes."""
        n = c.notifier
        if not n.enabled:
            return
        if not n.ready_sent and c.vehicles:
            v = next(iter(c.vehicles.values()))
            n.ready(f"autopilot system {v.target_sysid} heard ({v.flavour})")
        n.watchdog()
        if n.ready_sent:
            n.status(c.status())

    def place_on_map(self) -> None:
        """Each vehicle's local frame on the fleet map, at its home, once known."""
        c = self.c
        homes = None
        for sysid, v in c.vehicles.items():
            known = v.home_lat_lon is not None or (c.fleet is not None and sysid in c.fleet.homes_ne)
            if known and not v.on_map and hasattr(v.sink, "set_home"):
                homes = homes or homes_ne(c.vehicles, c.fleet)
                v.sink.set_home(homes[sysid])
                v.on_map = True
