"""tlog replay reproduces the track, setpoints, timing and events; its CLI errors are one-liners;
``--viewer serve`` answers HTTP on localhost and stops on SIGTERM."""

import math
import os
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from daif_mav.cli import main
from daif_mav.core import paper_line
from daif_mav.viz import rerun_api as rx
from daif_mav.viz.sink import free_port

T0_UNIX = 1.7e9
LATENCY_S = 0.15      # stamp of each telemetry record - its time_boot_ms
LOOP_S = 0.0004       # telemetry record -> setpoint record


def write_tlog(path, n=200, dt_s=0.02, jitter=None):
    """A companion-like tlog: LOCAL_POSITION_NED received, SET_POSITION_TARGET_LOCAL_NED (velocity)
    sent after each, a HEARTBEAT mode change to armed OFFBOARD and a STATUSTEXT at sample 50.
    Returns [(boot_s, state)] and the setpoint velocities."""
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    cc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    truth, sps = [], []
    with open(path, "wb") as f:
        def rec(unix_s, msg, mav):
            f.write(struct.pack(">Q", int(round(unix_s * 1e6))) + msg.pack(mav))
        rec(T0_UNIX, mavlink.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3), ap)
        for i in range(n):
            tb = 10.0 + i * dt_s
            st = [math.sin(tb), 0.5 * tb, -2.0, math.cos(tb), 0.5, 0.0]
            truth.append((tb, st))
            rx_s = T0_UNIX + tb + LATENCY_S + (jitter[i] if jitter is not None else 0.0)
            rec(rx_s, mavlink.MAVLink_local_position_ned_message(int(round(tb * 1000)), *st), ap)
            # another vehicle's telemetry must not enter the track
            rec(rx_s, mavlink.MAVLink_local_position_ned_message(int(round(tb * 1000)), 99, 99, 0, 0, 0, 0), other)
            v = [1.0, 0.5 + i * 1e-3, 0.0]
            sps.append(v)
            rec(rx_s + LOOP_S, mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, 0x0DC7, 0, 0, 0, *v, 0, 0, 0, 0, 0), cc)
            if i == 50:
                rec(rx_s + 0.001, mavlink.MAVLink_heartbeat_message(2, 12, 1 | 128, 6 << 16, 4, 3), ap)
                rec(rx_s + 0.002, mavlink.MAVLink_statustext_message(4, b"low battery"), ap)
    return truth, np.array(sps)


def test_replay_reproduces_the_track(tmp_path):
    tlog, rrd = tmp_path / "flight.tlog", tmp_path / "flight.rrd"
    truth, sps = write_tlog(tlog, jitter=np.r_[0.0, np.full(199, 0.01)])
    assert main(["replay", str(tlog), "--rrd", str(rrd), "--path", "paper"]) == 0
    info = rx.read_rrd(rrd)
    ents = info["entities"]
    assert info["blueprints"] == 1
    n = len(truth)
    for path in ("map/measured", "map/setpoint", "command/n", "command/e", "command/d",
                 "delay/telemetry_age_s", "timing/loop_latency_ms", "errors/cross_track_m"):
        assert ents["/" + path]["rows"] == n, path
        assert ents["/" + path]["timelines"] == {rx.TIMELINE}
    assert ents["/map/target_path"]["static"] >= 1
    # positions at their own sample times, north up: (east, -north)
    t, pts = rx.read_column(rrd, "map/measured", "Points2D:positions")
    np.testing.assert_allclose(t, [tb for tb, _ in truth], atol=1e-6)
    xy = np.array([p[0] for p in pts])
    st = np.array([s for _, s in truth])
    np.testing.assert_allclose(xy, np.column_stack((st[:, 1], -st[:, 0])), atol=1e-5)
    # setpoints: values per axis, on the autopilot clock (stamp - freshest offset)
    t_sp, ve = rx.read_column(rrd, "command/e", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in ve], sps[:, 1], atol=1e-6)
    expected_t = np.array([tb for tb, _ in truth]) + LOOP_S + np.r_[0.0, np.full(n - 1, 0.01)]
    np.testing.assert_allclose(t_sp, expected_t, atol=1e-5)
    _, lat = rx.read_column(rrd, "timing/loop_latency_ms", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in lat], LOOP_S * 1000, atol=2e-3)
    _, age = rx.read_column(rrd, "delay/telemetry_age_s", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in age], np.r_[0.0, np.full(n - 1, 0.01)], atol=2e-6)
    _, cross = rx.read_column(rrd, "errors/cross_track_m", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in cross], paper_line().cross_track(st[:, :2]), atol=1e-5)
    _, texts = rx.read_column(rrd, "events", "TextLog:text")
    flat = [x[0] for x in texts]
    assert "[arm] armed" in flat and "[info] autopilot: low battery" in flat
    assert any(x.startswith("[mode] mode ") for x in flat)
    _, levels = rx.read_column(rrd, "events", "TextLog:level")
    assert ["WARN"] in levels


def test_replay_default_output_and_usage_errors(tmp_path, capsys):
    tlog = tmp_path / "f.tlog"
    write_tlog(tlog, n=5)
    assert main(["replay", str(tlog)]) == 0
    assert rx.read_rrd(tmp_path / "f.rrd")["entities"]["/map/measured"]["rows"] == 5
    assert main(["replay", str(tmp_path / "missing.tlog")]) == 2
    assert "no such file" in capsys.readouterr().err
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert main(["replay", str(empty), "--rrd", str(tmp_path / "e.rrd")]) == 2
    assert "no LOCAL_POSITION_NED" in capsys.readouterr().err
    assert main(["replay", str(tlog), "--viewer", "serve", "--web-port", "0"]) == 2
    assert "--web-port" in capsys.readouterr().err
    assert main(["replay", str(tlog), "--path", str(tmp_path / "nope.txt")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--path" in err


def test_serve_answers_http_on_localhost_then_stops(tmp_path):
    tlog, rrd = tmp_path / "f.tlog", tmp_path / "f.rrd"
    write_tlog(tlog, n=20)
    web, grpc = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen([sys.executable, "-m", "daif_mav", "replay", str(tlog), "--viewer", "serve",
                             "--rrd", str(rrd), "--web-port", str(web), "--grpc-port", str(grpc)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True).start()
    try:
        url, serving, deadline = None, False, time.monotonic() + 30
        while not serving and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.5)
            except queue.Empty:
                assert proc.poll() is None, "replay exited before serving"
                continue
            if line.startswith("rerun web viewer: "):
                url = line.split(": ", 1)[1].strip()
            serving = "Ctrl-C to stop" in line  # replay written, now only serving
        assert url and url.startswith(f"http://127.0.0.1:{web}/")
        assert f"127.0.0.1:{grpc}" in url
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200
            assert "rerun" in resp.read().decode("utf-8", "replace").lower()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert rx.read_rrd(rrd)["entities"]["/map/measured"]["rows"] == 20
    with pytest.raises(OSError):  # stopped: nothing answers any more
        urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2)
