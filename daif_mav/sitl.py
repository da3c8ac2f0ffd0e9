"""One SITL flight on loopback: the bundled emulator and the companion in one asyncio loop.

Used by ``daif-mav demo`` and the SITL tests. The companion binds a free UDP port first, the
emulator then sends to it (as PX4 SITL sends to 14540), so flights can run side by side.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

from daif_mav.companion import Companion, CompanionConfig
from daif_mav.companion.cli import fly


@dataclass
class Flight:
    metrics: dict
    companion: Companion
    emulator: object


async def fly_sitl(cfg: CompanionConfig, emulator_config, sink=None, during=None,
                   companion_class=Companion) -> Flight:
    """Fly ``cfg`` (its ``connect`` is replaced by a free loopback port) against an emulator
    built from ``emulator_config`` (an ``EmulatorConfig`` whose ``connect`` is filled in).

    ``during(companion, emulator)``, if given, is a coroutine run alongside the flight (to change
    the link mid-flight, say). Ground truth and the configured latency go to the dashboard.
    ``companion_class``: a :class:`Companion` subclass to fly instead (e.g. identification's).
    """
    from daif_mav.sim.emulator.emulator import Emulator

    cfg.connect = "udpin://127.0.0.1:0"
    link = emulator_config.link
    holder = {}
    companion = companion_class(cfg, sink=sink, truth=lambda: holder["emu"].truth(),
                          configured_delay_s=link.latency_up_s + link.latency_down_s)
    task = asyncio.create_task(fly(companion))
    while companion.ep is None:
        if task.done():
            task.result()  # raises what went wrong
            raise RuntimeError("the companion stopped before opening its port")
        await asyncio.sleep(0.005)
    emulator_config.connect = f"udpout:127.0.0.1:{companion.ep.local_address[1]}"
    emu = Emulator(emulator_config)
    holder["emu"] = emu
    await emu.start()
    side = asyncio.create_task(during(companion, emu)) if during is not None else None
    try:
        metrics = await task
    finally:
        if side is not None:
            side.cancel()
            await asyncio.gather(side, return_exceptions=True)
        await emu.stop()
    return Flight(metrics, companion, emu)
