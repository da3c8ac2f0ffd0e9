"""The live sink: every documented entity, row counts, the flight_time timeline, nothing lost on
close, rerun called only from the worker thread, no window without a display."""

import re
import socket
import sys
from pathlib import Path

import numpy as np
import pytest

from daif_mav.records import Event, StepRecord
from daif_mav.viz import RerunSink
from daif_mav.viz import rerun_api as rx
from daif_mav.viz.dashboard import Layout

ENTITIES_MD = Path(__file__).resolve().parents[2] / "daif_mav" / "viz" / "ENTITIES.md"


def full_record(i: int, dt_s: float = 0.01) -> StepRecord:
    t = i * dt_s
    s = np.array([t, 2 * t, -5.0, 1.0, 2.0, 0.0])
    return StepRecord(
        t_flight_s=t, controller="daif", measured=s - 0.01, target=s + 0.1, setpoint=np.array([1.0, 2.0, 0.1]),
        setpoint_kind="velocity", cross_track_m=0.1 * np.sin(t), along_track_m=-0.2,
        belief=s, predicted=s + 0.05, spe=0.01, free_energy=3.0, free_energy_state=1.0,
        free_energy_sensory=1.5, free_energy_control=0.5, delay_estimate_s=0.3, telemetry_age_s=0.15,
        loop_latency_ms=0.4, saturated=bool(i % 2), truth=s + 0.02, configured_delay_s=0.3)


def test_every_documented_entity_with_one_row_per_step(tmp_path):
    rrd = tmp_path / "flight.rrd"
    n = 250
    with RerunSink("test", rrd_path=rrd, recording_id="flight-1") as sink:
        sink.log_path([[0.0, 0.0], [10.0, 20.0]])
        for i in range(n):
            sink.log_step(full_record(i))
        sink.log_event(Event(0.5, "mode", "OFFBOARD"))
        sink.log_event(Event(1.0, "reject", "NaN telemetry", "WARN"))
    info = rx.read_rrd(rrd)
    assert info["recordings"] == [("test", "flight-1")]
    assert info["blueprints"] == 1
    ents = info["entities"]
    expected = Layout("", "ned").entity_paths()
    for path in expected:
        assert "/" + path in ents, path
    for path in expected:
        e = ents["/" + path]
        if path == "map/target_path":
            assert e["static"] >= 1 and e["rows"] == 0
        elif path == "events":
            assert e["rows"] == 2 and e["timelines"] == {rx.TIMELINE}
        else:
            assert e["rows"] == n, path
            assert e["timelines"] == {rx.TIMELINE}, path
    # values and times survive the trip: measured positions drawn north-up (east, -north)
    t, pts = rx.read_column(rrd, "map/measured", "Points2D:positions")
    np.testing.assert_allclose(t, np.arange(n) * 0.01, atol=1e-9)
    xy = np.array([p[0] for p in pts])
    np.testing.assert_allclose(xy[:, 0], 2 * np.arange(n) * 0.01 - 0.01, atol=1e-5)
    np.testing.assert_allclose(xy[:, 1], -(np.arange(n) * 0.01 - 0.01), atol=1e-5)
    t, sat = rx.read_column(rrd, "status/saturated", "Scalars:scalars")
    assert [v[0] for v in sat] == [float(i % 2) for i in range(n)]
    _, texts = rx.read_column(rrd, "events", "TextLog:text")
    assert texts == [["[mode] OFFBOARD"], ["[reject] NaN telemetry"]]


def test_missing_fields_are_skipped_not_faked(tmp_path):
    rrd = tmp_path / "pi.rrd"
    with RerunSink("test", rrd_path=rrd) as sink:
        for i in range(40):
            r = full_record(i)
            if i >= 10:  # a controller without belief; no ground truth
                r.belief = r.spe = r.free_energy = r.truth = None
            sink.log_step(r)
    ents = rx.read_rrd(rrd)["entities"]
    assert ents["/map/belief"]["rows"] == 10
    assert ents["/spe"]["rows"] == 10
    assert ents["/map/truth"]["rows"] == 10
    assert ents["/map/measured"]["rows"] == 40


def test_close_right_after_a_burst_loses_nothing(tmp_path):
    rrd = tmp_path / "burst.rrd"
    sink = RerunSink("test", rrd_path=rrd, batch_interval_s=0.5)
    n = 3000
    for i in range(n):
        sink.log_step(full_record(i, 0.001))
    sink.close()
    sink.close()  # idempotent
    sink.log_step(full_record(n))  # after close: ignored, no error
    assert sink.steps_sent == n and sink.errors == 0
    assert rx.read_rrd(rrd)["entities"]["/errors/cross_track_m"]["rows"] == n


def test_no_rerun_call_in_the_callers_process(tmp_path, monkeypatch):
    """All rerun work happens in the writer process: with every rerun entry point of this
    process broken, the recording is still complete."""
    def boom(*a, **k):
        raise AssertionError("rerun called in the caller's process")
    for name in ("open_stream", "send_scalars", "send_points", "send_arrows", "send_text",
                 "log_line_strip", "style_series", "style_points", "flush", "close"):
        monkeypatch.setattr(rx, name, boom)
    monkeypatch.setattr(rx.rr.RecordingStream, "send_columns", boom)
    monkeypatch.setattr(rx.rr.RecordingStream, "log", boom)
    rrd = tmp_path / "t.rrd"
    sink = RerunSink("test", rrd_path=rrd, batch_interval_s=10.0)
    sink.log_path([[0, 0], [1, 1]])
    for i in range(20):
        sink.log_step(full_record(i))
    sink.log_event(Event(0.1, "arm", "armed"))
    assert sink.steps_sent == 0  # enqueued only: nothing sent yet (next batch in 10 s)
    assert sink.flush(10.0)
    assert sink.steps_sent == 20 and sink.events_sent == 1
    sink.close()
    monkeypatch.undo()
    ents = rx.read_rrd(rrd)["entities"]
    assert ents["/map/measured"]["rows"] == 20 and ents["/events"]["rows"] == 1


def test_log_calls_are_cheap_and_never_block(tmp_path):
    """Enqueueing is O(1) and does not wait for rerun, even while the writer is busy."""
    import time
    with RerunSink("test", rrd_path=tmp_path / "c.rrd") as sink:
        rec = full_record(1)
        costs = []
        for _ in range(5000):
            t0 = time.perf_counter()
            sink.log_step(rec)
            costs.append(time.perf_counter() - t0)
    assert np.percentile(costs, 99) < 100e-6  # measured ~2 us; 100 us is a loud margin
    assert sink.steps_sent == 5000


def test_spawn_without_display_says_so_and_opens_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    rrd = tmp_path / "s.rrd"
    with RerunSink("test", rrd_path=rrd, viewer="spawn") as sink:
        sink.log_step(full_record(0))
    assert sink.viewer is None and sink.config["spawn_port"] is None  # the writer is told no spawn
    assert "no display" in capsys.readouterr().err
    assert rx.read_rrd(rrd)["entities"]["/map/measured"]["rows"] == 1


def test_nowhere_to_record_says_so_and_does_nothing(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with RerunSink("test", viewer="spawn") as sink:
        sink.log_step(full_record(0))
        sink.log_event(Event(0.0, "info", "x"))
        assert not sink.flush(1.0)
    err = capsys.readouterr().err
    assert "no display" in err and "not recorded" in err
    assert not hasattr(sink, "_proc")


def test_writer_that_cannot_start_is_reported(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(RuntimeError, match="writer did not start"):
            RerunSink("test", viewer="serve", grpc_port=port, web_port=port)


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match="viewer"):
        RerunSink("test", viewer="window")
    with pytest.raises(ValueError, match="frame"):
        RerunSink("test", frame="enu")


def test_entities_md_documents_every_entity():
    text = ENTITIES_MD.read_text()
    documented = set(re.findall(r"`([a-z_]+(?:/[a-z_]+)*)`", text))
    for path in Layout("", "ned").entity_paths() + Layout("", "xy").entity_paths():
        assert path in documented, path
