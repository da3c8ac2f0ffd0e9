"""The emulator tests' shared fixture: an emulator sending to a fresh udpin client; and
:func:`lockstep_test`, which runs an ``async def`` test on a lockstep loop."""

import asyncio
import contextlib
import functools

from daif_mav.link import lockstep, open_endpoint, timebase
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
    """Every message received within ``seconds`` of the loop's time (wall time, or simulated on a
    lockstep loop; optionally only types in want)."""
    out = []
    deadline = timebase.monotonic() + seconds
    while (left := deadline - timebase.monotonic()) > 0:
        try:
            rx = await cli.recv(left)
        except asyncio.TimeoutError:
            break
        if want is None or rx.msg.get_type() in want:
            out.append(rx)
    return out


#: a lockstep test's guard, simulated seconds (pytest-timeout guards the wall time)
LOCKSTEP_GUARD_S = 600.0


def lockstep_test(fn):
    """``async def test_...`` run on a fresh :class:`daif_mav.link.lockstep.LockstepLoop`: its
    clock is simulated (it jumps to the next timer when nothing is left to run), its UDP
    in-process, so the test's result does not depend on how busy the host is. Fixtures are the
    test's own (the wrapper has its signature)."""

    @functools.wraps(fn)
    def run(*args, **kwargs):
        return lockstep.run(asyncio.wait_for(fn(*args, **kwargs), LOCKSTEP_GUARD_S))

    return run
