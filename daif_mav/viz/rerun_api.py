"""Every call into rerun-sdk lives here (written against rerun-sdk 0.41), so an upgrade touches
one file. The rest of ``daif_mav.viz`` speaks numpy arrays and plain strings.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import rerun_cli

RERUN_VERSION = rr.__version__
TIMELINE = "flight_time"          # a duration timeline, seconds


# --- recording streams and sinks -------------------------------------------------------------

def open_stream(app_id: str, recording_id: str | None = None, rrd_path=None,
                spawn_port: int | None = None, serve_grpc_port: int | None = None,
                blueprint=None, serve_host: str = "127.0.0.1"):
    """A recording stream writing to every sink asked for: an .rrd file, a spawned native viewer
    (gRPC on ``spawn_port``), a gRPC server on ``serve_host``:``serve_grpc_port`` for the web
    viewer. With no sink at all the data are kept in memory (and dropped on close)."""
    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    sinks = []
    if rrd_path is not None:
        sinks.append(rr.FileSink(str(rrd_path)))
    if spawn_port is not None:
        rr.spawn(port=spawn_port, connect=False, recording=rec)
        sinks.append(rr.GrpcSink(grpc_url(spawn_port)))
    if serve_grpc_port is not None:
        sinks.append(rr.GrpcServerSink(bind_ip=serve_host, port=serve_grpc_port))
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    else:
        rec.memory_recording()
    return rec


def grpc_url(port: int, host: str = "127.0.0.1") -> str:
    return f"rerun+http://{host}:{port}/proxy"


def _rerun_cli() -> list[str]:
    """The rerun CLI: its binary in the rerun_cli package, else ``python -m rerun``."""
    binary = Path(rerun_cli.__file__).parent / "rerun"
    return [str(binary)] if binary.is_file() else [sys.executable, "-m", "rerun"]


def _child_of_this_process() -> None:
    """In the child before exec: SIGTERM / SIGINT as by default (the writer ignores them, and
    ignored signals are inherited), and on Linux ended with its parent (never left serving)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


#: how long the rerun CLI may take to start hosting the web viewer (s)
WEB_VIEWER_START_S = 30.0


def serve_web_viewer(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> tuple[str, subprocess.Popen]:
    """Serve the web viewer on ``host``:``web_port``, connected to our gRPC server; returns its
    URL and the serving process (terminate it to stop serving).

    The rerun CLI serves it (``rerun --serve-web --bind``): the SDK's own ``serve_web_viewer``
    always listens on every interface. Raises RuntimeError if it does not start (a port in use)."""
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    connect = grpc_url(grpc_port, shown)
    proc = subprocess.Popen([*_rerun_cli(), "--serve-web", "--bind", host,
                             "--web-viewer-port", str(web_port), connect],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, RUST_LOG="info"), preexec_fn=_child_of_this_process)
    hosting = threading.Event()

    def read():  # until it says it hosts the viewer; then only drained
        for line in proc.stderr:
            if "Hosting a web-viewer" in line:
                hosting.set()

    threading.Thread(target=read, name="rerun-web-viewer", daemon=True).start()
    deadline = time.monotonic() + WEB_VIEWER_START_S
    while not hosting.wait(0.05):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise RuntimeError(f"the web viewer did not start on {host}:{web_port} (port in use?)")
    return f"http://{shown}:{web_port}/?url={connect}", proc


def flush(rec, timeout_s: float = 10.0) -> None:
    rec.flush(timeout_sec=timeout_s)


def close(rec) -> None:
    rec.flush(timeout_sec=10.0)
    rec.disconnect()


def set_recording_name(rec, name: str) -> None:
    rec.send_recording_name(name)


# --- data ------------------------------------------------------------------------------------

def _times(t_s):
    return [rr.TimeColumn(TIMELINE, duration=np.asarray(t_s, dtype=float))]


def send_scalars(rec, path: str, t_s, values) -> None:
    rec.send_columns(path, indexes=_times(t_s),
                     columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


def send_points(rec, path: str, t_s, xy) -> None:
    """One 2-D point per time."""
    rec.send_columns(path, indexes=_times(t_s),
                     columns=rr.Points2D.columns(positions=np.asarray(xy, dtype=float)))


def send_arrows(rec, path: str, t_s, origins_xy, vectors_xy) -> None:
    """One 2-D arrow per time."""
    rec.send_columns(path, indexes=_times(t_s),
                     columns=rr.Arrows2D.columns(origins=np.asarray(origins_xy, dtype=float),
                                                 vectors=np.asarray(vectors_xy, dtype=float)))


def send_text(rec, path: str, t_s, texts, levels) -> None:
    rec.send_columns(path, indexes=_times(t_s),
                     columns=rr.TextLog.columns(text=list(texts), level=list(levels)))


def log_line_strip(rec, path: str, xy, color, width: float = 0.05) -> None:
    """A static polyline (metres)."""
    rec.log(path, rr.LineStrips2D([np.asarray(xy, dtype=float)], colors=[color], radii=[width / 2]),
            static=True)


def style_series(rec, path: str, name: str, color=None) -> None:
    rec.log(path, rr.SeriesLines(names=name, colors=None if color is None else [color]), static=True)


def style_points(rec, path: str, color, radius: float) -> None:
    rec.log(path, rr.Points2D.from_fields(colors=[color], radii=[radius]), static=True)


def style_arrows(rec, path: str, color, radius: float) -> None:
    rec.log(path, rr.Arrows2D.from_fields(colors=[color], radii=[radius]), static=True)


def log_translation(rec, path: str, xy) -> None:
    """A static 2-D translation of ``path`` and everything under it (display coordinates)."""
    rr.log(path, rr.Transform3D(translation=[float(xy[0]), float(xy[1]), 0.0]), static=True, recording=rec)


# --- blueprint -------------------------------------------------------------------------------

def map_view(name: str, contents: list[str], trail: bool):
    """A top-down 2-D view; ``trail`` shows every sample up to the time cursor, else only the
    latest one."""
    ranges = None
    if trail:
        ranges = [rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                       end=rrb.TimeRangeBoundary.cursor_relative())]
    return rrb.Spatial2DView(name=name, origin="/", contents=contents, time_ranges=ranges)


def series_view(name: str, contents: list[str]):
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents)


def text_view(name: str, contents: list[str]):
    return rrb.TextLogView(name=name, origin="/", contents=contents)


def vertical(*parts, shares=None, name=None):
    return rrb.Vertical(*parts, row_shares=shares, name=name)


def horizontal(*parts, shares=None, name=None):
    return rrb.Horizontal(*parts, column_shares=shares, name=name)


def tabs(*parts, name=None):
    return rrb.Tabs(*parts, name=name)


def blueprint(root):
    """The recording's layout; its time cursor follows the latest data (live: now; a recording
    opened afterwards: its end, the whole flight drawn)."""
    return rrb.Blueprint(root, rrb.TimePanel(play_state="following"), collapse_panels=False)


# --- reading back ----------------------------------------------------------------------------

def read_rrd(path) -> dict:
    """Summary of an .rrd: ``{"recordings": [(app_id, recording_id)], "blueprints": n,
    "entities": {path: {"rows": temporal rows, "static": static rows, "timelines": set}}}``
    for the first recording store."""
    reader = rr.chunk.RrdReader(str(path))
    recs = reader.recordings()
    entities: dict = defaultdict(lambda: {"rows": 0, "static": 0, "timelines": set()})
    for chunk in reader.stream().to_chunks():
        e = entities[str(chunk.entity_path)]
        names = set(chunk.timeline_names)
        if names:
            e["rows"] += chunk.num_rows
            e["timelines"] |= names
        else:
            e["static"] += chunk.num_rows
    return {"recordings": [(r.application_id, r.recording_id) for r in recs],
            "blueprints": len(reader.blueprints()), "entities": dict(entities)}


def read_column(path, entity: str, component: str) -> tuple[np.ndarray, list]:
    """(flight times s, values) of one component of one entity, in time order; ``component``
    is the rerun column name, e.g. ``"Points2D:positions"`` or ``"Scalars:scalars"``."""
    reader = rr.chunk.RrdReader(str(path))
    ts, vals = [], []
    want = entity if entity.startswith("/") else "/" + entity
    for chunk in reader.stream().to_chunks():
        if str(chunk.entity_path) != want or TIMELINE not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if component not in names:
            continue
        t = batch.column(names.index(TIMELINE)).cast("int64").to_numpy() / 1e9
        ts.extend(t.tolist())
        vals.extend(batch.column(names.index(component)).to_pylist())
    order = np.argsort(ts, kind="stable")
    return np.asarray(ts)[order], [vals[i] for i in order]
