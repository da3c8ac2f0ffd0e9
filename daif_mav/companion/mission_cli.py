"""`daif-mav mission`: put a plan's mission and fence on an autopilot, or read what it has.

    daif-mav mission upload examples/mission.plan --connect udpin://0.0.0.0:14550
    daif-mav mission download --connect udpin://0.0.0.0:14550 --out onboard.plan

The MAVLink mission protocol with retries (daif_mav.link.mission). Exit status: 0 done; 1 the
autopilot did not answer or refused; 2 a usage error (a bad plan: one line naming the item).
"""

from __future__ import annotations

import asyncio
import json
import sys

from daif_mav.core.fence import Circle
from daif_mav.core.mission import fence_from_items, load_mission, MissionError, MissionItem
from daif_mav.errors import UsageError
from daif_mav.link import mavlink as mav, modes, open_endpoint
from daif_mav.link.mission import FENCE, MISSION, MissionClient, MissionTransferError, plan_items


async def _transfer(args) -> int:
    """The transfer; again from a fresh connection when the link drops under it (a booting SITL
    closes its TCP ports once), until --timeout."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + args.timeout
    while True:
        rc = await _session(args, deadline)
        if rc is not None:
            return rc
        if loop.time() > deadline:
            print(f"daif-mav mission: {getattr(args, 'last_error', None) or f'the link to {args.connect} kept dropping'}",
                  file=sys.stderr)
            return 1
        await asyncio.sleep(1.0)


async def _session(args, deadline: float) -> int | None:
    """One connection's transfer: its exit status, or None when the link dropped under it."""
    loop = asyncio.get_running_loop()
    while True:  # a TCP port that a booting SITL closes and reopens: connect again
        try:
            ep = await open_endpoint(args.connect, source_system=args.sysid,
                                     source_component=mav.MAV_COMP_ID_MISSIONPLANNER)
        except OSError:
            if loop.time() > deadline:
                raise
            await asyncio.sleep(1.0)
            continue
        try:
            hb = await ep.recv_match(lambda m: m.get_type() == "HEARTBEAT" and m.autopilot != mav.MAV_AUTOPILOT_INVALID
                                     and (args.target_sysid is None or m.get_srcSystem() == args.target_sysid),
                                     min(5.0, max(0.1, deadline - loop.time())))
            break
        except asyncio.TimeoutError:
            await ep.close()
            if loop.time() > deadline:
                print(f"daif-mav mission: no autopilot HEARTBEAT on {args.connect} within {args.timeout:g} s",
                      file=sys.stderr)
                return 1
    try:
        sysid = hb.msg.get_srcSystem()
        flavour = modes.flavour_of(hb.msg.autopilot) or "px4"
        client = MissionClient(ep.send, sysid, hb.msg.get_srcComponent(), timeout_s=lambda: args.request_timeout,
                               retries=args.retries)

        dropped = []

        async def pump():
            while True:
                rx = await ep.recv()
                if rx is None:  # the endpoint closed: the remote end dropped the link
                    dropped.append(True)
                    return
                client.feed(rx.msg)

        task = asyncio.create_task(pump())
        try:
            if args.action == "upload":
                home = args.mission.planned_home
                if flavour == "ardupilot" and home is None:  # item 0 is home: the one it has, if it says
                    ep.send(mav.MAVLink_command_long_message(sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                                             float(mav.MAVLINK_MSG_ID_HOME_POSITION), 0, 0, 0, 0, 0, 0))
                    try:
                        rx = await ep.recv_match(lambda m: m.get_type() == "HOME_POSITION", 3.0)
                        home = (rx.msg.latitude / 1e7, rx.msg.longitude / 1e7, rx.msg.altitude / 1000.0)
                    except asyncio.TimeoutError:
                        home = (0.0, 0.0, 0.0)  # ArduPilot keeps its own home whatever item 0 says
                items, fence = plan_items(args.mission, home, ardupilot=flavour == "ardupilot")
                await client.upload(items, MISSION)
                await client.upload(fence, FENCE)
                print(f"uploaded to system {sysid} ({flavour}): {len(items)} mission items, {len(fence)} fence items "
                      f"({client.counters['retries']} retries)")
            else:
                items = await client.download(MISSION)
                fence = await client.download(FENCE)
                if flavour == "ardupilot" and items:
                    items = items[1:]
                for it in items:
                    print(f"{it.seq:3d} cmd {it.command:5d} frame {it.frame:2d} {it.lat:.7f} {it.lon:.7f} {it.alt:g} "
                          f"params {', '.join(f'{p:g}' for p in it.params)}")
                print(f"system {sysid} ({flavour}): {len(items)} mission items, {len(fence)} fence items")
                if args.out:
                    _write_plan(args.out, items, fence)
        finally:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        return 0
    except MissionTransferError as exc:
        # a dropped link, or a refusal from an autopilot still booting (ArduPilot answers NO_SPACE
        # for its first seconds): again, until --timeout
        args.last_error = str(exc)
        if dropped or asyncio.get_running_loop().time() < deadline:
            return None
        print(f"daif-mav mission: {exc}", file=sys.stderr)
        return 1
    finally:
        await ep.close()


def _write_plan(path: str, items, fence) -> None:
    """A QGroundControl .plan of downloaded items (fence polygons and circles included)."""
    zones = fence_from_items([MissionItem(f.command, f.frame, f.params, f.lat, f.lon, f.alt, f"fence item {f.seq}")
                              for f in fence])
    doc = {"fileType": "Plan", "groundStation": "daif-mav", "version": 1,
           "mission": {"version": 2, "items": [
               {"type": "SimpleItem", "command": it.command, "frame": it.frame, "autoContinue": True,
                "doJumpId": k + 1, "params": [*it.params, it.lat, it.lon, it.alt]} for k, it in enumerate(items)]},
           "geoFence": {"version": 2,
                        "polygons": [{"inclusion": z.inclusion, "polygon": [list(v) for v in z.vertices], "version": 1}
                                     for z in zones if not isinstance(z, Circle)],
                        "circles": [{"inclusion": z.inclusion, "version": 1,
                                     "circle": {"center": list(z.center), "radius": z.radius_m}}
                                    for z in zones if isinstance(z, Circle)]},
           "rallyPoints": {"version": 2, "points": []}}
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=2)


def run(args) -> int:
    if args.action == "upload":
        if not args.plan:
            raise UsageError("upload needs a PLAN (.plan or .waypoints)")
        try:
            with open(args.plan) as fh:
                args.mission = load_mission(args.plan, fh.read())
        except OSError as exc:
            raise UsageError(f"{args.plan}: {exc.strerror}") from None
        except MissionError as exc:
            raise UsageError(str(exc)) from None
    return asyncio.run(_transfer(args))


def register(sub) -> None:
    p = sub.add_parser("mission", help="upload a QGC plan's mission and fence to an autopilot, or download them",
                       description=__doc__, formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("upload", "download"))
    p.add_argument("plan", nargs="?", help="upload: a QGroundControl .plan or QGC WPL 110 file")
    p.add_argument("--connect", default="udpin://0.0.0.0:14550", help="MAVLink connection (as the companion's)")
    p.add_argument("--target-sysid", type=int, default=None, help="autopilot system id (default: the first heard)")
    p.add_argument("--sysid", type=int, default=246, help="our system id (default 246)")
    p.add_argument("--timeout", type=float, default=30.0, help="wait this long for the autopilot, s")
    p.add_argument("--request-timeout", type=float, default=1.0, help="repeat a request after this long, s")
    p.add_argument("--retries", type=int, default=10, help="repeats per request before giving up")
    p.add_argument("--out", default=None, help="download: also write a .plan of what the autopilot has")
    p.set_defaults(func=run)
