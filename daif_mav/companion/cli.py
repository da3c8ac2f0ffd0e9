"""`daif-mav companion`: fly an autopilot over MAVLink with D-AIF (or a baseline).

Exit status: 0 flew to the end (--duration, Ctrl-C, SIGTERM); 1 the flight could not go on (no
autopilot, not ready in time, refused); 2 a usage error; 3 the operator took over (mode change,
disarm, landing): the companion stopped streaming and sent nothing more.
"""

from __future__ import annotations

import asyncio
import signal
import sys

from daif_mav.cli import UsageError

from .config import ConfigError, add_arguments, from_args
from .daemon import EXIT_TAKEOVER, Companion, CompanionError, summary_table


def make_sink(cfg, app_id: str = "daif-mav"):
    """The rerun dashboard sink for --rrd / --viewer (None when neither is asked for)."""
    if not cfg.rrd and not cfg.viewer:
        return None
    from daif_mav.viz import RerunSink
    return RerunSink(app_id=app_id, rrd_path=cfg.rrd, viewer=cfg.viewer)


async def fly(companion: Companion) -> dict:
    """Run a companion with Ctrl-C and SIGTERM turned into a clean stop (hold, flush, exit 0)."""
    loop = asyncio.get_running_loop()
    for sig, name in ((signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")):
        try:
            loop.add_signal_handler(sig, companion.stop, name)
        except (NotImplementedError, RuntimeError):
            pass
    return await companion.run()


def run(args) -> int:
    try:
        cfg = from_args(args)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    companion = Companion(cfg, sink=make_sink(cfg))
    try:
        doc = asyncio.run(fly(companion))
    except CompanionError as exc:
        print(f"daif-mav companion: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        raise UsageError(f"--connect {cfg.connect}: {exc.strerror or exc}") from None
    print(summary_table([doc]))
    if companion.exit_reason:
        print(f"stopped: {companion.exit_reason}", file=sys.stderr)
    return EXIT_TAKEOVER if doc["operator_takeover"] else 0


def register(sub) -> None:
    p = sub.add_parser("companion", help="fly a PX4/ArduPilot autopilot over MAVLink with D-AIF",
                       description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)
