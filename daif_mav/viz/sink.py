"""The live dashboard sink: the control loop enqueues, a writer process talks to rerun.

Threading model:

* caller (the control task): ``log_step``/``log_event``/``log_path`` append to a deque: O(1),
  ~2 us, no lock, no rerun call, never blocks;
* a daemon thread in the caller's process wakes every ``batch_interval_s``, turns what arrived
  into columns and pickles them down a pipe (its Python work is ~0.1 ms per batch, so it
  holds the GIL, which the control task needs, only briefly);
* a child process (``python -m daif_mav.viz._writer``, nice 10) does all rerun work:
  ``send_columns`` per entity per batch, the .rrd file, the gRPC/web viewer server. rerun's own
  Python layer costs ~0.2 ms per call, ~5 ms per batch; in a thread it would hold the GIL that
  long and delay control steps (measured: p99 x1.5-2 at 100 Hz with 50 ms batches).

The default batch of 0.5 s keeps the writer's CPU low and its wake-ups rare: with the
dashboard on, a 100 Hz companion's loop-latency p99 stayed within 20% of it off (measured
side by side with tools/bench_companion.py --viz: 0.73 vs 0.77 ms; with 0.2 s batches 0.95 vs
0.77 ms). The live viewer lags by about half a second.

``flush()`` waits until everything enqueued so far is in rerun; ``close()`` flushes, ends the
writer (the .rrd gets its footer, a served viewer stops) and also runs at interpreter exit; Ctrl-C
and SIGTERM reach only the caller (the writer ignores them) so the caller's ``close`` decides; if
the caller dies the closed pipe makes the writer flush and exit. Nothing enqueued is dropped.

Records are kept by reference until the thread converts them (within one batch interval): do not
mutate a record's arrays after logging it.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import json
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque

import numpy as np

from daif_mav.records import Event, StepRecord

from .dashboard import Layout, StepColumns, records_to_columns

VIEWERS = (None, "spawn", "serve")
DEFAULT_SPAWN_PORT = 9876
DEFAULT_GRPC_PORT = 9877
DEFAULT_WEB_PORT = 9090
#: a served viewer listens on this machine only unless told otherwise (--serve-host)
DEFAULT_SERVE_HOST = "127.0.0.1"
START_TIMEOUT_S = 60.0


class _Flush:
    """A marker in the queue: set once everything before it is in rerun."""

    def __init__(self, n: int):
        self.n = n
        self.done = threading.Event()


class _Path:
    def __init__(self, points):
        self.points = np.array(points, dtype=float)


class _Home:
    def __init__(self, north_east):
        self.north_east = (float(north_east[0]), float(north_east[1]))


def free_port() -> int:
    """A TCP port free on localhost right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def display_available() -> bool:
    """Whether a native viewer window can open here."""
    import os
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class RerunSink:
    """Stream StepRecords and Events to rerun without slowing the caller.

    ``rrd_path``: save to this file; ``viewer``: None, ``"spawn"`` (native viewer, only where a
    display exists; otherwise says so and skips it) or ``"serve"`` (web viewer on ``serve_host``
    (default 127.0.0.1: this machine only):``web_port``, data on ``grpc_port``; its URL printed
    and kept in ``self.url``). All combine.
    ``prefix``: entity path prefix; ``frame``: "ned" (flights) or "xy" (planar runs); ``out``:
    where notices go (default stderr). Raises RuntimeError if the writer cannot start (e.g. a
    port in use).
    """

    def __init__(self, app_id: str = "daif-mav", rrd_path=None, viewer: str | None = None, *,
                 recording_id: str | None = None, prefix: str = "", frame: str = "ned",
                 web_port: int = DEFAULT_WEB_PORT, grpc_port: int = DEFAULT_GRPC_PORT,
                 spawn_port: int = DEFAULT_SPAWN_PORT, batch_interval_s: float = 0.5, out=None,
                 serve_host: str = DEFAULT_SERVE_HOST):
        if viewer not in VIEWERS:
            raise ValueError(f"viewer must be 'spawn', 'serve' or None, got {viewer!r}")
        if not batch_interval_s > 0:
            raise ValueError(f"batch_interval_s must be > 0, got {batch_interval_s}")
        self.layout = Layout(prefix, frame)  # validates prefix/frame
        out = out or sys.stderr
        self.batch_interval_s = float(batch_interval_s)
        self.viewer = viewer
        if viewer == "spawn" and not display_available():
            print("rerun: no display (DISPLAY/WAYLAND_DISPLAY unset): not opening the native viewer; "
                  "use --viewer serve or --rrd", file=out)
            self.viewer = None
        self.config = {"app_id": app_id, "recording_id": recording_id or str(uuid.uuid4()),
                       "rrd_path": None if rrd_path is None else str(rrd_path),
                       "spawn_port": spawn_port if self.viewer == "spawn" else None,
                       "grpc_port": grpc_port if self.viewer == "serve" else None,
                       "web_port": web_port, "prefix": prefix, "frame": frame, "serve_host": serve_host}
        self.steps_sent = 0    # rows in rerun, as of the last flush
        self.events_sent = 0
        self.errors = 0
        self.last_error: str | None = None
        self._broken = False
        self._closed = True    # until started
        self.url: str | None = None
        if rrd_path is None and self.viewer is None:
            print("rerun: no .rrd and no viewer: the dashboard is not recorded", file=out)
            return  # every log_* call is then a no-op
        self._proc = subprocess.Popen([sys.executable, "-m", "daif_mav.viz._writer"],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._pipe = self._proc.stdin
        self._send(self.config)
        hello = self._read_answer(START_TIMEOUT_S)
        if not hello or not hello.get("ready"):
            self._proc.kill()
            self._proc.wait(5)
            why = hello.get("fatal") if hello else "no answer"
            raise RuntimeError(f"rerun sink: the writer did not start ({why})")
        self.url = hello.get("url")
        if self.url:
            print(f"rerun web viewer: {self.url}", file=out, flush=True)
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._closed = False
        self._markers: dict[int, _Flush] = {}
        self._ids = itertools.count(1)
        self._reader = threading.Thread(target=self._read_answers, name="rerun-sink-answers", daemon=True)
        self._reader.start()
        self._worker = threading.Thread(target=self._run, name="rerun-sink", daemon=True)
        self._worker.start()
        atexit.register(self.close)

    @classmethod
    def from_args(cls, args, app_id: str = "daif-mav", **kw) -> "RerunSink | None":
        """A sink from ``add_viewer_args`` options, or None when neither --rrd nor --viewer."""
        if not args.rrd and not args.viewer:
            return None
        return cls(app_id, rrd_path=args.rrd, viewer=args.viewer, web_port=args.web_port,
                   grpc_port=args.grpc_port, serve_host=args.serve_host, **kw)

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
        """Wait (bounded) until everything logged so far is in rerun; True if it is."""
        if self._closed or self._broken:
            return False
        marker = _Flush(next(self._ids))
        self._markers[marker.n] = marker
        self._queue.append(marker)
        self._wake.set()
        return marker.done.wait(timeout_s) and not self._broken

    def close(self, timeout_s: float = 30.0) -> None:
        """Send everything, then end the writer (idempotent). A served web viewer stops."""
        if self._closed:
            return
        self.flush(timeout_s)
        self._closed = True
        self._wake.set()
        self._worker.join(timeout_s)
        with contextlib.suppress(OSError):
            self._pipe.close()
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(5)
        self._reader.join(5)
        atexit.unregister(self.close)

    def __enter__(self) -> "RerunSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            self._wake.wait(self.batch_interval_s)
            self._wake.clear()
            self._drain()
            if self._closed:
                self._drain()
                return

    def _drain(self) -> None:
        groups: dict = {}  # prefix (None: the sink's own) -> (steps, events), in arrival order
        q = self._queue
        while q:
            item = q.popleft()
            prefix = None
            if type(item) is tuple:  # (prefix, item): one vehicle of a fleet (FleetSink)
                prefix, item = item
            if isinstance(item, StepRecord):
                groups.setdefault(prefix, ([], []))[0].append(item)
            elif isinstance(item, Event):
                groups.setdefault(prefix, ([], []))[1].append(item)
            else:  # keep the order around anything else
                for p, (steps, events) in groups.items():
                    self._send_batch(steps, events, p)
                groups = {}
                tag = () if prefix is None else (prefix,)
                if isinstance(item, StepColumns):
                    self._send(("steps", item, *tag))
                elif isinstance(item, _Path):
                    self._send(("path", item.points, *tag))
                elif isinstance(item, _Home):
                    self._send(("home", item.north_east, *tag))
                elif isinstance(item, _Flush):
                    self._send(("flush", item.n))
        for p, (steps, events) in groups.items():
            self._send_batch(steps, events, p)

    def _send_batch(self, steps, events, prefix: str | None = None) -> None:
        tag = () if prefix is None else (prefix,)
        if steps:
            for kind in dict.fromkeys(r.setpoint_kind for r in steps):  # normally one kind
                self._send(("steps", records_to_columns([r for r in steps if r.setpoint_kind == kind]), *tag))
        if events:
            self._send(("events", [e.t_flight_s for e in events], [f"[{e.kind}] {e.text}" for e in events],
                        [e.level for e in events], *tag))

    def _send(self, obj) -> None:
        if self._broken:
            return
        try:
            pickle.dump(obj, self._pipe, protocol=pickle.HIGHEST_PROTOCOL)
            self._pipe.flush()
        except (OSError, ValueError) as exc:  # the writer died: say so once, keep the caller going
            self._broken = True
            self._error(f"writer gone: {exc}")
            for m in self._markers.values():
                m.done.set()

    # --- answers from the writer ------------------------------------------------------------
    def _read_answer(self, timeout_s: float) -> dict | None:
        box: list = []
        t = threading.Thread(target=lambda: box.append(self._proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout_s)
        if not box or not box[0]:
            return None
        return json.loads(box[0])

    def _read_answers(self) -> None:
        for line in self._proc.stdout:
            msg = json.loads(line)
            if "flushed" in msg:
                self.steps_sent, self.events_sent = msg["steps"], msg["events"]
                if msg["errors"] > self.errors:
                    self.errors, self.last_error = msg["errors"], msg["last_error"]
                marker = self._markers.pop(msg["flushed"], None)
                if marker:
                    marker.done.set()
        if not self._closed:  # the writer ended by itself
            self._broken = True
            self._error(f"writer exited ({self._proc.poll()})")
            for m in self._markers.values():
                m.done.set()

    def _error(self, text: str) -> None:
        self.errors += 1
        if self.last_error is None:
            print(f"rerun sink: {text}", file=sys.stderr)
        self.last_error = text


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
    parser.add_argument("--serve-host", default=DEFAULT_SERVE_HOST, metavar="ADDRESS",
                        help="address --viewer serve listens on (default %(default)s: this machine only; "
                             "0.0.0.0: every interface, for another machine's browser)")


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


class FleetSink(RerunSink):
    """One recording for a fleet: vehicle ``s`` logs through ``vehicle(s)`` (the same calls as a
    RerunSink) under ``vehicles/<s>/``, one writer process for all. ``set_home`` places a
    vehicle's local frame on the fleet map (its home, north/east metres in the common frame).
    The blueprint opens on the fleet map (every vehicle's path, track and prediction) beside
    every vehicle's cross-track error, then one dashboard tab per vehicle of ``sysids`` (when
    known at the start)."""

    def __init__(self, app_id: str = "daif-mav", rrd_path=None, viewer: str | None = None, *,
                 sysids=None, **kw):
        self._sysids = sorted(sysids) if sysids else []
        super().__init__(app_id, rrd_path, viewer, **kw)

    def _send(self, obj) -> None:
        if isinstance(obj, dict):  # the config: the writer lays out a fleet
            obj = dict(obj, fleet=self._sysids)
        super()._send(obj)

    def vehicle(self, sysid: int) -> "VehicleSink":
        return VehicleSink(self, f"vehicles/{int(sysid)}")


class VehicleSink:
    """One vehicle's view of a :class:`FleetSink` (``close`` leaves the fleet's recording open)."""

    def __init__(self, fleet: FleetSink, prefix: str):
        self.fleet, self.prefix = fleet, prefix

    def _put(self, item) -> None:
        if not self.fleet._closed:
            self.fleet._queue.append((self.prefix, item))

    def log_step(self, record: StepRecord) -> None:
        self._put(record)

    def log_event(self, event: Event) -> None:
        self._put(event)

    def log_path(self, points) -> None:
        self._put(_Path(points))

    def set_home(self, north_east) -> None:
        self._put(_Home(north_east))

    def close(self) -> None:
        pass
