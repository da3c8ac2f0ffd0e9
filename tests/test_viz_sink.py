"""The live sink: every documented entity, row counts, the flight_time timeline, nothing lost on
close, rerun called only from the worker thread, no window without a display."""

import re
import threading
from pathlib import Path

import numpy as np
import pytest

from daif_mav.records import Event, StepRecord
from daif_mav.viz import RerunSink
from daif_mav.viz import rerun_api as rx
from daif_mav.viz.dashboard import Layout

ENTITIES_MD = Path(__file__).resolve().parents[1] / "daif_mav" / "viz" / "ENTITIES.md"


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


def test_rerun_is_called_only_from_the_worker_thread(tmp_path, monkeypatch):
    callers = []
    for name in ("send_scalars", "send_points", "send_arrows", "send_text", "log_line_strip"):
        real = getattr(rx, name)

        def spy(*a, _real=real, **k):
            callers.append(threading.current_thread().name)
            return _real(*a, **k)
        monkeypatch.setattr(rx, name, spy)
    sink = RerunSink("test", rrd_path=tmp_path / "t.rrd", batch_interval_s=10.0)
    sink.log_path([[0, 0], [1, 1]])
    for i in range(20):
        sink.log_step(full_record(i))
    sink.log_event(Event(0.1, "arm", "armed"))
    assert callers == []  # enqueue only: nothing sent on the caller's thread
    assert sink.flush(10.0)
    sink.close()
    assert callers and set(callers) == {"rerun-sink"}


def test_spawn_without_display_says_so_and_opens_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rx.sys, "platform", "linux")

    def no_spawn(*a, **k):
        raise AssertionError("tried to spawn a viewer without a display")
    monkeypatch.setattr(rx.rr, "spawn", no_spawn)
    rrd = tmp_path / "s.rrd"
    with RerunSink("test", rrd_path=rrd, viewer="spawn") as sink:
        sink.log_step(full_record(0))
    assert sink.viewer is None
    assert "no display" in capsys.readouterr().err
    assert rx.read_rrd(rrd)["entities"]["/map/measured"]["rows"] == 1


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
