"""`daif-mav companion`: fly an autopilot over MAVLink with D-AIF (or a baseline).

Exit status: 0 flew to the end (--duration, Ctrl-C, SIGTERM); 1 the flight could not go on (no
autopilot, not ready in time, refused); 2 a usage error (a bad option or plan, a path starting
farther than --max-approach); 3 the operator took over (mode change,
disarm, landing): the companion stopped streaming and sent nothing more. With --fleet: 1 if any
vehicle's flight could not go on, else 3 if an operator took any over, else 0. With --serve a
takeover ends a segment, not the run: 0 once stopped (Ctrl-C, SIGTERM).
"""

from __future__ import annotations

import asyncio
import sys

from daif_mav.errors import CompanionError, UsageError

from .config import add_arguments, from_args
from .daemon import EXIT_TAKEOVER, Companion, fly
from .report import fleet_table, summary_table
from .workers import run_sharded


def make_sink(cfg, app_id: str = "daif-mav"):
    """The rerun dashboard sink for --rrd / --viewer (None when neither is asked for); with
    --fleet one recording, each vehicle under ``vehicles/<sysid>/``."""
    if not cfg.rrd and not cfg.viewer:
        return None
    from daif_mav.viz import RerunSink  # lazy: rerun-sdk takes seconds to load; only with --rrd / --viewer
    if cfg.fleet:
        from daif_mav.viz import FleetSink  # lazy: as RerunSink
        return FleetSink(app_id=app_id, rrd_path=cfg.rrd, viewer=cfg.viewer, serve_host=cfg.serve_host)
    return RerunSink(app_id=app_id, rrd_path=cfg.rrd, viewer=cfg.viewer, serve_host=cfg.serve_host)


def run(args) -> int:
    cfg = from_args(args)
    try:
        if cfg.workers > 1:
            doc = run_sharded(cfg)
            companion = None
        else:
            companion = Companion(cfg, sink=make_sink(cfg))
            doc = asyncio.run(fly(companion))
    except UsageError:
        raise
    except CompanionError as exc:
        print(f"daif-mav companion: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        raise UsageError(f"--connect {cfg.connect}: {exc.strerror or exc}") from None
    if companion is not None and companion.exit_reason:
        print(f"stopped: {companion.exit_reason}", file=sys.stderr)
    if not cfg.fleet:
        print(summary_table([doc]))
        return EXIT_TAKEOVER if doc["operator_takeover"] and not cfg.serve else 0
    print(fleet_table(doc))
    if doc["fleet"]["errors"]:
        return 1
    return EXIT_TAKEOVER if doc["fleet"]["takeovers"] else 0


def register(sub) -> None:
    p = sub.add_parser("companion", help="fly a PX4/ArduPilot autopilot over MAVLink with D-AIF",
                       description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)
