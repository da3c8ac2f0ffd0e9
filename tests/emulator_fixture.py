"""The emulator tests' shared fixture: an emulator sending to a fresh udpin client."""

import asyncio
import contextlib
import time

from daif_mav.link import open_endpoint
from daif_mav.sim.emulator.emulator import Emulator, EmulatorConfig


@contextlib.asynccontextmanager
async def running(wait_heartbeat: bool = False, **cfg):
    """An emulator sending to a fresh udpin client on a free port; yields (emu, client).
    With ``wait_heartbeat`` it first waits (3 s at most) for the emulator's HEARTBEAT."""
    cli = await open_endpoint("udpin:127.0.0.1:0")
    emu = Emulator(EmulatorConfig(connect=f"udpout:127.0.0.1:{cli.local_address[1]}", **cfg))
    await emu.start()
    try:
        if wait_heartbeat:
            await cli.recv_match(lambda m: m.get_type() == "HEARTBEAT", 3)
        yield emu, cli
    finally:
        await emu.stop()
        await cli.close()


async def collect(cli, seconds: float, want=None):
    """Every message received within ``seconds`` wall time (optionally only types in want)."""
    out = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        try:
            rx = await cli.recv(left)
        except asyncio.TimeoutError:
            break
        if want is None or rx.msg.get_type() in want:
            out.append(rx)
    return out
