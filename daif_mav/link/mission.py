"""The MAVLink mission protocol, client side: download and upload a mission, fence or rally list.

Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT per item ->
MISSION_ITEM_INT (a MISSION_ITEM in float is taken too), then MISSION_ACK. Upload: MISSION_COUNT
-> the autopilot asks for each item (MISSION_REQUEST_INT, or ArduPilot's MISSION_REQUEST) ->
MISSION_ITEM_INT, until its MISSION_ACK. Every request is repeated on a timeout (a lossy link
drops requests and answers); a transfer that gets no answer after ``retries`` tries fails with
:class:`MissionTransferError`. Independent of how messages arrive: ``send(msg)`` puts one on
the link and :meth:`MissionClient.feed` is handed every mission message from the autopilot.

ArduPilot's mission (type 0) has home as item 0: :func:`download` returns it like any item, and
the caller (which knows the flavour) drops it.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

from . import mavlink as mav
from daif_mav.core.mission import fence_to_items

MISSION, FENCE, RALLY = mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY
TYPE_NAMES = {MISSION: "mission", FENCE: "fence", RALLY: "rally"}
_MISSION_MSGS = {"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_REQUEST",
                 "MISSION_REQUEST_INT"}
_GLOBAL_INT_FRAMES = {mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_INT,
                      mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                      mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}


class MissionTransferError(Exception):
    """A mission transfer that failed: one line (what, which item, why)."""


@dataclass(frozen=True)
class RawItem:
    """One item as the protocol carries it; lat/lon in degrees (x, y / 1e7 in the INT form)."""

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float]
    lat: float
    lon: float
    alt: float
    autocontinue: int = 1


def is_mission_message(msg) -> bool:
    return msg.get_type() in _MISSION_MSGS


def _from_msg(msg) -> RawItem:
    p = (msg.param1, msg.param2, msg.param3, msg.param4)
    if msg.get_type() == "MISSION_ITEM_INT" and msg.frame in _GLOBAL_INT_FRAMES:
        lat, lon = msg.x / 1e7, msg.y / 1e7
    else:
        lat, lon = float(msg.x), float(msg.y)
    return RawItem(msg.seq, msg.frame, msg.command, p, lat, lon, float(msg.z), msg.autocontinue)


def item_message(target_system: int, target_component: int, item: RawItem, mission_type: int):
    """The MISSION_ITEM_INT of an item (lat/lon as degrees x 1e7 in global frames)."""
    if item.frame in _GLOBAL_INT_FRAMES:
        x = int(round(item.lat * 1e7)) if math.isfinite(item.lat) else 0
        y = int(round(item.lon * 1e7)) if math.isfinite(item.lon) else 0
    else:
        x, y = int(item.lat), int(item.lon)
    return mav.MAVLink_mission_item_int_message(
        target_system, target_component, item.seq, item.frame, item.command, 0, item.autocontinue,
        *[float(v) for v in item.params], x, y, float(item.alt), mission_type)


class MissionClient:
    """Mission transfers with one autopilot. ``send(msg)``: put a message on the link;
    ``timeout_s()``: the per-request timeout now (e.g. from the measured round trip)."""

    def __init__(self, send, target_system: int, target_component: int = 1, timeout_s=lambda: 1.0,
                 retries: int = 8):
        self.send, self.target_system, self.target_component = send, target_system, target_component
        self.timeout_s, self.retries = timeout_s, retries
        self._queue: asyncio.Queue | None = None
        self.counters = {"requests": 0, "retries": 0}

    def feed(self, msg) -> None:
        """Every mission message from the autopilot (ignored when no transfer runs)."""
        if self._queue is not None and is_mission_message(msg):
            self._queue.put_nowait(msg)

    async def _expect(self, accept, resend, what: str):
        """Send (``resend()``) until a message ``accept(msg)`` is true for arrives; returns it."""
        for attempt in range(self.retries + 1):
            resend()
            self.counters["requests"] += 1
            if attempt:
                self.counters["retries"] += 1
            deadline = asyncio.get_running_loop().time() + self.timeout_s()
            while True:
                left = deadline - asyncio.get_running_loop().time()
                if left <= 0:
                    break
                try:
                    msg = await asyncio.wait_for(self._queue.get(), left)
                except asyncio.TimeoutError:
                    break
                result = accept(msg)
                if result is not None:
                    return result
        raise MissionTransferError(f"no answer to {what} after {self.retries + 1} tries")

    async def download(self, mission_type: int = MISSION) -> list[RawItem]:
        """The autopilot's list of ``mission_type`` (0 mission, 1 fence, 2 rally)."""
        name = TYPE_NAMES.get(mission_type, str(mission_type))
        ts, tc = self.target_system, self.target_component
        self._queue = asyncio.Queue()
        try:
            def count_of(msg):
                if msg.get_type() == "MISSION_COUNT" and getattr(msg, "mission_type", 0) == mission_type:
                    return msg.count
                if msg.get_type() == "MISSION_ACK" and getattr(msg, "mission_type", 0) == mission_type \
                        and msg.type != mav.MAV_MISSION_ACCEPTED:
                    raise MissionTransferError(f"{name} download refused (MISSION_ACK {msg.type})")
                return None

            count = await self._expect(count_of, lambda: self.send(
                mav.MAVLink_mission_request_list_message(ts, tc, mission_type)), f"the {name} list request")
            items = []
            for seq in range(count):
                def item_of(msg, seq=seq):
                    if msg.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM") and msg.seq == seq and \
                            getattr(msg, "mission_type", 0) == mission_type:
                        return _from_msg(msg)
                    if msg.get_type() == "MISSION_ACK" and getattr(msg, "mission_type", 0) == mission_type \
                            and msg.type != mav.MAV_MISSION_ACCEPTED:
                        raise MissionTransferError(f"{name} item {seq} refused (MISSION_ACK {msg.type})")
                    return None

                items.append(await self._expect(item_of, lambda seq=seq: self.send(
                    mav.MAVLink_mission_request_int_message(ts, tc, seq, mission_type)),
                    f"the request for {name} item {seq} of {count}"))
            self.send(mav.MAVLink_mission_ack_message(ts, tc, mav.MAV_MISSION_ACCEPTED, mission_type))
            return items
        finally:
            self._queue = None

    async def upload(self, items: list[RawItem], mission_type: int = MISSION) -> None:
        """Replace the autopilot's ``mission_type`` list with ``items`` (their seq 0..n-1)."""
        name = TYPE_NAMES.get(mission_type, str(mission_type))
        ts, tc = self.target_system, self.target_component
        self._queue = asyncio.Queue()
        count_msg = mav.MAVLink_mission_count_message(ts, tc, len(items), mission_type)
        try:
            last = [lambda: self.send(count_msg)]
            sent: set[int] = set()
            while True:
                def step(msg):
                    t = msg.get_type()
                    if getattr(msg, "mission_type", 0) != mission_type:
                        return None
                    if t in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and 0 <= msg.seq < len(items):
                        return ("item", msg.seq)
                    if t == "MISSION_ACK":
                        if msg.type == mav.MAV_MISSION_ACCEPTED and (len(sent) == len(items)):
                            return ("done", None)
                        if msg.type == mav.MAV_MISSION_INVALID_SEQUENCE:
                            return None  # a repeated item (its request crossed our repeat): go on
                        if msg.type != mav.MAV_MISSION_ACCEPTED:
                            raise MissionTransferError(f"{name} upload refused (MISSION_ACK {msg.type})")
                    return None

                kind, seq = await self._expect(step, last[0], f"the {name} upload")
                if kind == "done":
                    return
                msg = item_message(ts, tc, items[seq], mission_type)
                sent.add(seq)
                last[0] = (lambda m=msg: self.send(m))  # sent by the next _expect (and repeated)
        finally:
            self._queue = None


def plan_items(mission, home: tuple[float, float, float] | None = None, ardupilot: bool = False):
    """A :class:`daif_mav.core.mission.Mission` as the lists to upload: (mission items, fence
    items) as RawItem with seq 0.. (ArduPilot: the mission's item 0 is ``home``). A plan's
    hoverSpeed, which QGroundControl keeps in the file only, goes first as a DO_CHANGE_SPEED,
    so the autopilot's copy flies at the plan's speeds."""
    items = []
    if ardupilot:
        la, lo, al = home if home is not None else (0.0, 0.0, 0.0)
        items.append(RawItem(0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0, 0.0), la, lo, al))
    if mission.hover_speed_mps:  # the plan's speed (a QGC plan's hoverSpeed) as its first item
        items.append(RawItem(len(items), mav.MAV_FRAME_MISSION, mav.MAV_CMD_DO_CHANGE_SPEED,
                             (1.0, float(mission.hover_speed_mps), -1.0, 0.0), 0.0, 0.0, 0.0))
    for it in mission.items:
        items.append(RawItem(len(items), it.frame, it.command,
                             tuple(0.0 if not math.isfinite(p) else float(p) for p in it.params),
                             it.lat if math.isfinite(it.lat) else 0.0, it.lon if math.isfinite(it.lon) else 0.0,
                             it.alt if math.isfinite(it.alt) else 0.0))
    fence = [RawItem(k, mav.MAV_FRAME_GLOBAL, cmd, (p1, 0.0, 0.0, 0.0), la, lo, 0.0)
             for k, (cmd, p1, la, lo) in enumerate(fence_to_items(mission.fence))]
    return items, fence
