"""The MAVLink parameter protocol, as the companion uses it: read the parameters that define the
autopilot's response (PARAM_REQUEST_READ by name, PARAM_VALUE back), with retries on a lossy
link, and build the autopilot model from what came back (the built-in defaults for the rest).

Owns: the pending reads and the values heard. Nothing here sends on its own: the caller gives
a ``send`` for the requests and feeds every PARAM_VALUE it receives to :meth:`ParameterReader.heard`.
"""

from __future__ import annotations

import asyncio
import math

from daif_mav.core.autopilot import MODEL_PARAMS, AutopilotParams, autopilot_params
from daif_mav.link import mavlink as mav, timebase


def _name(param_id) -> str:
    text = param_id.decode(errors="replace") if isinstance(param_id, bytes) else str(param_id)
    return text.rstrip("\x00")


class ParameterReader:
    """Reads named parameters of one autopilot (system ``sysid``, component ``compid``)."""

    def __init__(self, sysid: int, compid: int = 1):
        self.sysid, self.compid = sysid, compid
        self.values: dict[str, float] = {}
        self._changed = asyncio.Event()

    def heard(self, msg) -> None:
        """A PARAM_VALUE from the autopilot."""
        value = float(msg.param_value)
        if math.isfinite(value):
            self.values[_name(msg.param_id)] = value
            self._changed.set()

    async def read(self, send, names, timeout_s: float = 3.0, retry_s: float = 0.5) -> dict[str, float]:
        """The values of ``names`` heard within ``timeout_s`` (those missing are left out): every
        missing one is requested again each ``retry_s`` (a lossy link drops requests and replies)."""
        deadline = timebase.monotonic() + timeout_s
        names = list(names)
        while True:
            missing = [n for n in names if n not in self.values]
            if not missing:
                break
            left = deadline - timebase.monotonic()
            if left <= 0:
                break
            for name in missing:
                send(mav.MAVLink_param_request_read_message(self.sysid, self.compid, name.encode(), -1))
            until = timebase.monotonic() + min(retry_s, left)
            while any(n not in self.values for n in missing) and (wait := until - timebase.monotonic()) > 0:
                self._changed.clear()
                try:
                    await asyncio.wait_for(self._changed.wait(), wait)
                except asyncio.TimeoutError:
                    break
        return {n: self.values[n] for n in names if n in self.values}


def model_from_parameters(autopilot: str, read: dict[str, float]) -> tuple[AutopilotParams, list[str]]:
    """(the autopilot model from what was read over its defaults, the names that were missing)."""
    names = MODEL_PARAMS[autopilot]
    return autopilot_params(autopilot, read), [n for n in names if n not in read]
