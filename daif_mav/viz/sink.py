"""The live dashboard sink: the control loop enqueues, a worker thread talks to rerun.

``log_step``/``log_event``/``log_path`` only append to a deque (O(1), no rerun call, no lock on
the caller's side); a daemon worker wakes every ``batch_interval_s``, turns what has arrived
into columns and sends them (``send_columns``, one call per entity per batch). ``flush()``
waits until everything enqueued so far has been handed to rerun; ``close()`` flushes, then
closes the sinks (the .rrd gets its footer). ``close`` also runs at interpreter exit, so a
normal exit, Ctrl-C (KeyboardInterrupt) and a SIGTERM turned into SystemExit lose nothing.

Records are kept by reference until sent: do not mutate a record's arrays after logging it.
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import socket
import sys
import threading
import time
import uuid
from collections import deque

import numpy as np

from daif_mav.records import Event, StepRecord

from . import rerun_api as rx
from .blueprint import dashboard_blueprint
from .dashboard import Layout, StepColumns, records_to_columns

VIEWERS = (None, "spawn", "serve")
DEFAULT_SPAWN_PORT = 9876
DEFAULT_GRPC_PORT = 9877
DEFAULT_WEB_PORT = 9090


class _Flush:
    """A marker in the queue: set once everything before it has been sent."""

    def __init__(self):
        self.done = threading.Event()


class _Path:
    def __init__(self, points):
        self.points = np.array(points, dtype=float)


def free_port() -> int:
    """A TCP port free on localhost right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RerunSink:
    """Stream StepRecords and Events to rerun without slowing the caller.

    ``rrd_path``: save to this file; ``viewer``: None, ``"spawn"`` (native viewer, only where a
    display exists; otherwise says so and skips it) or ``"serve"`` (web viewer on localhost,
    its URL printed and kept in ``self.url``). All combine. ``prefix``: entity path prefix;
    ``frame``: "ned" (flights) or "xy" (planar runs). ``out``: where notices are printed.
    """

    def __init__(self, app_id: str = "daif-mav", rrd_path=None, viewer: str | None = None, *,
                 recording_id: str | None = None, prefix: str = "", frame: str = "ned",
                 web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT,
                 spawn_port: int = DEFAULT_SPAWN_PORT, batch_interval_s: float = 0.05,
                 blueprint=None, out=None):
        if viewer not in VIEWERS:
            raise ValueError(f"viewer must be 'spawn', 'serve' or None, got {viewer!r}")
        if not batch_interval_s > 0:
            raise ValueError(f"batch_interval_s must be > 0, got {batch_interval_s}")
        self.layout = Layout(prefix, frame)
        out = out or sys.stderr
        self.batch_interval_s = float(batch_interval_s)
        self.url: str | None = None
        self.viewer = viewer
        if viewer == "spawn" and not rx.display_available():
            print("rerun: no display (DISPLAY/WAYLAND_DISPLAY unset): not opening the native viewer; "
                  "use --viewer serve or --rrd", file=out)
            self.viewer = None
        bp = blueprint if blueprint is not None else dashboard_blueprint(prefix, frame)
        self._rec = rx.open_stream(
            app_id, recording_id=recording_id or str(uuid.uuid4()), rrd_path=rrd_path,
            spawn_port=spawn_port if self.viewer == "spawn" else None,
            serve_grpc_port=grpc_port if self.viewer == "serve" else None, blueprint=bp)
        if self.viewer == "serve":
            self.url = rx.serve_web_viewer(web_port, grpc_port)
            print(f"rerun web viewer: {self.url}", file=out, flush=True)
        self.layout.log_styles(self._rec)
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._closed = False
        self.steps_sent = 0
        self.events_sent = 0
        self.errors = 0
        self.last_error: BaseException | None = None
        self._worker = threading.Thread(target=self._run, name="rerun-sink", daemon=True)
        self._worker.start()
        atexit.register(self.close)

    @classmethod
    def from_args(cls, args, app_id: str = "daif-mav", **kw) -> "RerunSink | None":
        """A sink from ``add_viewer_args`` options, or None when neither --rrd nor --viewer."""
        if not args.rrd and not args.viewer:
            return None
        return cls(app_id, rrd_path=args.rrd, viewer=args.viewer, web_port=args.web_port,
                   grpc_port=args.grpc_port, **kw)

    # --- the caller's side: enqueue only ----------------------------------------------------
    def log_step(self, record: StepRecord) -> None:
        if not self._closed:
            self._queue.append(record)

    def log_event(self, event: Event) -> None:
        if not self._closed:
            self._queue.append(event)

    def log_columns(self, columns: StepColumns) -> None:
        """Many steps at once, as columns (replay, offline runs)."""
        if not self._closed:
            self._queue.append(columns)

    def log_path(self, points) -> None:
        """The target path (N >= 2 points of [n, e(, d)] or [x, y]), drawn on the map."""
        if not self._closed:
            self._queue.append(_Path(points))

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait (bounded) until everything logged so far is handed to rerun; True if it was."""
        if self._closed or not self._worker.is_alive():
            return False
        marker = _Flush()
        self._queue.append(marker)
        self._wake.set()
        return marker.done.wait(timeout_s)

    def close(self, timeout_s: float = 30.0) -> None:
        """Send everything, then close the sinks (idempotent). A served web viewer stops."""
        if self._closed:
            return
        self.flush(timeout_s)
        self._closed = True
        self._wake.set()
        self._worker.join(timeout_s)
        try:
            rx.close(self._rec)
        except Exception as exc:  # never let closing raise at exit
            self._error(exc)
        atexit.unregister(self.close)

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the worker -------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            self._wake.wait(self.batch_interval_s)
            self._wake.clear()
            self._drain()
            if self._closed:
                self._drain()
                return

    def _drain(self) -> None:
        steps, events, markers = [], [], []
        q = self._queue
        while q:
            item = q.popleft()
            if isinstance(item, StepRecord):
                steps.append(item)
            elif isinstance(item, Event):
                events.append(item)
            elif isinstance(item, StepColumns):
                self._send_batch(steps, events)  # keep order
                steps, events = [], []
                if self._send(lambda: self.layout.write_steps(self._rec, item)):
                    self.steps_sent += len(item.t_s)
            elif isinstance(item, _Path):
                self._send(lambda: self.layout.log_target_path(self._rec, item.points))
            elif isinstance(item, _Flush):
                markers.append(item)
                self._send_batch(steps, events)  # keep order around the marker
                steps, events = [], []
        self._send_batch(steps, events)
        if markers:
            self._send(lambda: rx.flush(self._rec))
            for m in markers:
                m.done.set()

    def _send_batch(self, steps, events) -> None:
        if steps:
            # one batch per setpoint kind (a batch normally has one)
            for kind in dict.fromkeys(r.setpoint_kind for r in steps):
                part = [r for r in steps if r.setpoint_kind == kind]
                if self._send(lambda: self.layout.write_steps(self._rec, records_to_columns(part))):
                    self.steps_sent += len(part)
        if events:
            if self._send(lambda: self.layout.write_events(
                    self._rec, [e.t_flight_s for e in events], [f"[{e.kind}] {e.text}" for e in events],
                    [e.level for e in events])):
                self.events_sent += len(events)

    def _send(self, fn) -> bool:
        try:
            fn()
            return True
        except Exception as exc:  # a logging failure must never stop the worker
            self._error(exc)
            return False

    def _error(self, exc: BaseException) -> None:
        self.errors += 1
        if self.last_error is None:
            print(f"rerun sink: {type(exc).__name__}: {exc}", file=sys.stderr)
        self.last_error = exc


def add_viewer_args(parser, rrd_help: str = "save the recording to this .rrd file") -> None:
    """--rrd, --viewer, --web-port, --grpc-port (what RerunSink.from_args reads)."""
    parser.add_argument("--rrd", default=None, metavar="FILE", help=rrd_help)
    parser.add_argument("--viewer", choices=["spawn", "serve"], default=None,
                        help="spawn: native rerun viewer (needs a display); serve: web viewer on "
                             "localhost, URL printed")
    parser.add_argument("--web-port", type=int, default=DEFAULT_WEB_PORT,
                        help="web viewer HTTP port for --viewer serve (default %(default)s)")
    parser.add_argument("--grpc-port", type=int, default=DEFAULT_GRPC_PORT,
                        help="gRPC data port for --viewer serve (default %(default)s)")


@contextlib.contextmanager
def sigterm_as_interrupt():
    """Within the block, SIGTERM raises KeyboardInterrupt (so ``finally`` blocks flush)."""
    def _term(*_):
        raise KeyboardInterrupt
    try:
        old = signal.signal(signal.SIGTERM, _term)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def wait_forever(what: str = "serving", out=None) -> None:
    """Block until Ctrl-C (or SIGTERM inside ``sigterm_as_interrupt``), keeping a viewer up."""
    print(f"{what}; Ctrl-C to stop", file=out or sys.stderr, flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
