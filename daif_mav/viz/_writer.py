"""The sink's writer process: reads pickled batches from the parent on stdin, sends them to
rerun, answers on stdout (JSON lines). Run by ``RerunSink``; not a user command.

Parent -> child: a config dict, then ``("steps", StepColumns)``, ``("events", t_s, texts,
levels)``, ``("path", points)``, ``("flush", n)``; end of input closes the recording and exits.
Child -> parent: ``{"ready": true, "url": ...}`` or ``{"fatal": ...}`` once, then
``{"flushed": n, "steps": rows, "events": rows, "errors": count, "last_error": ...}`` per flush.

It runs at a lower priority (nice 10) than the control process. Ctrl-C and SIGTERM are ignored here: the parent owns the lifetime, and a parent that dies in any
way closes the pipe, which flushes and closes the recording.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import signal
import sys


def main() -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with contextlib.suppress(OSError):  # on a busy machine, the control process comes first
        os.nice(10)
    answers = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything else printed goes to stderr, not into the protocol
    sys.stdout = sys.stderr
    source = sys.stdin.buffer

    def answer(**kw):
        answers.write(json.dumps(kw) + "\n")
        answers.flush()

    try:
        cfg = pickle.load(source)
    except (EOFError, OSError):  # the parent gave up before configuring us
        return 1
    try:
        from . import rerun_api as rx  # lazy: rerun-sdk takes seconds to load, in the writer process only
        from .blueprint import dashboard_blueprint, fleet_blueprint
        from .dashboard import Layout
        fleet = cfg.get("fleet")  # None: one vehicle; a list (maybe empty): a fleet's sysids
        layout = Layout(cfg["prefix"], cfg["frame"])
        bp = dashboard_blueprint(cfg["prefix"], cfg["frame"]) if fleet is None else fleet_blueprint(fleet)
        rec = rx.open_stream(cfg["app_id"], recording_id=cfg["recording_id"], rrd_path=cfg["rrd_path"],
                             spawn_port=cfg["spawn_port"], serve_grpc_port=cfg["grpc_port"], blueprint=bp,
                             serve_host=cfg["serve_host"])
        url, web = (rx.serve_web_viewer(cfg["web_port"], cfg["grpc_port"], cfg["serve_host"])
                    if cfg["grpc_port"] else (None, None))
        layouts = {None: layout}
        if fleet is None:
            layout.log_styles(rec)

        def layout_of(msg, n):  # a fleet vehicle's messages carry its prefix after n fields
            prefix = msg[n] if len(msg) > n else None
            if prefix not in layouts:
                layouts[prefix] = Layout(prefix, cfg["frame"])
                layouts[prefix].log_styles(rec, label=prefix.rsplit("/", 1)[-1])
            return layouts[prefix]
    except Exception as exc:
        answer(fatal=f"{type(exc).__name__}: {exc}")
        return 1
    answer(ready=True, url=url)
    counts = {"steps": 0, "events": 0, "errors": 0, "last_error": None}
    while True:
        try:
            msg = pickle.load(source)
        except (EOFError, OSError):
            break
        try:
            kind = msg[0]
            if kind == "steps":
                layout_of(msg, 2).write_steps(rec, msg[1])
                counts["steps"] += len(msg[1].t_s)
            elif kind == "events":
                layout_of(msg, 4).write_events(rec, msg[1], msg[2], msg[3])
                counts["events"] += len(msg[2])
            elif kind == "path":
                layout_of(msg, 2).log_target_path(rec, msg[1])
            elif kind == "home":
                layout_of(msg, 2).log_home(rec, msg[1])
            elif kind == "flush":
                rx.flush(rec)
                answer(flushed=msg[1], **counts)
        except Exception as exc:  # a bad batch must not end the recording
            counts["errors"] += 1
            counts["last_error"] = f"{type(exc).__name__}: {exc}"
            print(f"rerun sink writer: {counts['last_error']}", file=sys.stderr)
    rx.close(rec)
    if web is not None:  # a served web viewer stops with the recording
        web.terminate()
        web.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
