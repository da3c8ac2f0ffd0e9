"""SITL flights on loopback: the bundled emulator(s) and the companion in one asyncio loop.

Used by ``daif-mav demo`` and the SITL tests. The companion binds free UDP ports first, the
emulators then send to them (as PX4 SITL sends to 14540), so flights can run side by side.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field

from daif_mav.companion import Companion, CompanionConfig
from daif_mav.companion.cli import fly

WIRINGS = ("shared", "per-port")


@dataclass
class Flight:
    metrics: dict
    companion: Companion
    emulator: object                                # the (first) emulator
    emulators: dict = field(default_factory=dict)   # system id -> emulator


async def fly_sitl(cfg: CompanionConfig, emulator_config, sink=None, during=None) -> Flight:
    """Fly ``cfg`` (its ``connect`` is replaced by a free loopback port) against an emulator
    built from ``emulator_config`` (an ``EmulatorConfig`` whose ``connect`` is filled in).

    ``during(companion, emulator)``, if given, is a coroutine run alongside the flight (to change
    the link mid-flight, say). Ground truth and the configured latency go to the dashboard.
    """
    side = (lambda companion, emus: during(companion, next(iter(emus.values())))) if during else None
    return await fly_emulated(cfg, [emulator_config], sink=sink, during=side)


async def fly_emulated(cfg: CompanionConfig, emulator_configs: list, wiring: str = "shared",
                       sink=None, during=None) -> Flight:
    """Fly ``cfg`` against one in-process emulator per config (each its own vehicle, link
    model and system id). ``wiring``: ``shared`` - every emulator sends to one companion port
    (a MAVLink router's view); ``per-port`` - each to a port of its own. ``cfg.connect`` is
    replaced by free loopback ports; ``during(companion, {sysid: emulator})`` runs alongside."""
    from daif_mav.sim.emulator.emulator import Emulator

    if wiring not in WIRINGS:
        raise ValueError(f"wiring must be one of {', '.join(WIRINGS)}, got {wiring!r}")
    n_ports = 1 if wiring == "shared" else len(emulator_configs)
    cfg.connect = " ".join(["udpin://127.0.0.1:0"] * n_ports)
    link = emulator_configs[0].link
    emus: dict = {}
    companion = Companion(cfg, sink=sink, truth=lambda sysid: emus[sysid].truth(),
                          configured_delay_s=link.latency_up_s + link.latency_down_s)
    task = asyncio.create_task(fly(companion))
    while len(companion.endpoints) < n_ports or None in companion.endpoints:
        if task.done():
            task.result()  # raises what went wrong
            raise RuntimeError("the companion stopped before opening its ports")
        await asyncio.sleep(0.005)
    for k, ecfg in enumerate(emulator_configs):
        ecfg.connect = f"udpout:127.0.0.1:{companion.endpoints[k % n_ports].local_address[1]}"
        emu = Emulator(ecfg)
        emus[ecfg.sysid] = emu
        await emu.start()
    side = asyncio.create_task(during(companion, emus)) if during is not None else None
    try:
        metrics = await task
    finally:
        if side is not None:
            side.cancel()
            await asyncio.gather(side, return_exceptions=True)
        for emu in emus.values():
            await emu.stop()
    return Flight(metrics, companion, next(iter(emus.values())), emus)
