"""`daif-mav companion --fleet`: several autopilots behind one companion on loopback, in both
wirings (every vehicle on one companion port, as a router presents them; a port per vehicle),
fault isolation, the fleet file, the separation watch and the fleet's output."""

from __future__ import annotations

import asyncio
import io
import json
import math
import subprocess
import sys
import types

import numpy as np
import pytest

from daif_mav.companion import CompanionConfig, ConfigError, FleetSpec
from daif_mav.companion.fleet import (RELEASE_AFTER_S, SeparationWatch, close_pairs, fleet_document,
                                      fleet_status_line, home_from_global, ne_of, vehicle_documents)
from daif_mav.companion.vehicle import Vehicle
from daif_mav.core.geodesy import WGS84_A
from daif_mav.link import expand_connection
from daif_mav.sitl import fault_isolation, fleet_emulators, fly_emulated
from daif_mav.link import lockstep

pytestmark = pytest.mark.timeout(120)
BOUND_M = 0.35  # the single-vehicle bound (test_companion_sitl: velocity setpoints, 150 ms)


def _fly(n, wiring, duration_s=8.0, speedup=2.0, **cfg):
    cfg = CompanionConfig(fleet=True, arm=True, duration=duration_s, quiet=True, settle=3.0, **cfg).validate()
    return lockstep.run(asyncio.wait_for(fly_emulated(cfg, fleet_emulators(n, speedup), wiring), 90))


def test_streams_are_set_though_the_autopilots_stream_unasked():
    """PX4 streams position, ATTITUDE (100 Hz) and HEARTBEAT (1 Hz) before anyone asks, so a
    fleet companion often has a position before its sequence starts: it still sets the rates it
    flies on (HEARTBEAT at 10 Hz, ATTITUDE off), read back from each autopilot's stream table."""
    from daif_mav.companion.commands import FLEET_HEARTBEAT_HZ
    from daif_mav.link import mavlink as mav

    f = _fly(3, "shared", duration_s=2.0)
    for sysid, emu in f.emulators.items():
        streams = emu.aircraft[0].autopilot.streams
        assert streams[mav.MAVLINK_MSG_ID_HEARTBEAT][0] == pytest.approx(1.0 / FLEET_HEARTBEAT_HZ), sysid
        assert mav.MAVLINK_MSG_ID_ATTITUDE not in streams, sysid


@pytest.mark.parametrize("wiring,n", [("shared", 3), ("per-port", 2)])
def test_every_vehicle_flies_its_own_flight_and_gets_its_own_setpoints(wiring, n):
    f = _fly(n, wiring)
    doc = f.metrics
    assert [v["sysid"] for v in doc["vehicles"]] == list(range(1, n + 1))
    for v in doc["vehicles"]:
        emu = f.emulators[v["sysid"]].counters()
        assert v["error"] is None and v["operator_takeover"] is None, v
        assert v["duration_s"] == pytest.approx(8.0, abs=0.2), v
        assert v["rms_cross_track_m"] < BOUND_M, v
        assert v["setpoints_per_sample"] >= 0.99, v
        # each vehicle's setpoints reached that vehicle (its address), addressed to it
        assert emu["setpoints_received"] >= v["setpoints_sent"] * 0.95, (v, emu)
        assert emu.get("ignored.not_for_us", 0) == 0, emu
    fl = doc["fleet"]
    assert fl["vehicles"] == fl["tracked"] == n and fl["errors"] == fl["takeovers"] == 0
    assert fl["worst_loop_latency_ms_p99"] == max(v["loop_latency_ms_p99"] for v in doc["vehicles"])
    assert fl["setpoints_per_sample_min"] >= 0.99 and fl["cpu_us_per_vehicle_sample"] > 0
    pooled = np.sqrt(np.mean([v["rms_cross_track_m"] ** 2 for v in doc["vehicles"]]))
    assert fl["rms_cross_track_m"] == pytest.approx(pooled, rel=0.05)  # same sample counts, nearly
    assert len(f.companion.endpoints) == (1 if wiring == "shared" else n)


def test_fault_isolation_one_link_dark_one_reboot_one_takeover():
    """The smaller version of tools/bench_fleet.py --faults: 4 vehicles, faults on 1-3; the
    fourth flies on as in the clean run (its RMS within 25 % here: two short runs on a loaded
    CI machine; the tool measures the 10 % of the issue on 10 vehicles)."""
    r = lockstep.run(asyncio.wait_for(fault_isolation(4, duration_s=14.0, speedup=2.0), 110))
    assert set(r["injected"]) == {1, 2, 3}, r
    fv = r["faulted_vehicles"]
    assert fv[1]["operator_takeover"] is not None       # PX4's own failsafe after the outage
    assert fv[2]["operator_takeover"] is not None       # the new boot: HOLD, disarmed
    assert fv[3]["operator_takeover"]["reason"] == "mode changed to POSCTL", fv[3]
    assert r["rms_faulted_m"][4] < BOUND_M and abs(r["ratio"][4] - 1) <= 0.25, r


def test_connection_lists_and_port_ranges():
    assert expand_connection("udpin://0.0.0.0:14541-14543") == [
        "udpin://0.0.0.0:14541", "udpin://0.0.0.0:14542", "udpin://0.0.0.0:14543"]
    assert expand_connection("udpin://127.0.0.1:0 udpin://127.0.0.1:0") == ["udpin://127.0.0.1:0"] * 2
    assert expand_connection("/dev/ttyUSB0,57600") == ["/dev/ttyUSB0,57600"]
    with pytest.raises(ConfigError, match="--connect"):
        CompanionConfig(connect="udpin://0.0.0.0:14550-14540", fleet=True).validate()


def _spec(tmp_path, text, **cfg):
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    return FleetSpec.load(CompanionConfig(fleet=True, fleet_file=str(p), **cfg).validate())


def test_fleet_file_sets_options_per_vehicle_and_the_offset_rule(tmp_path):
    spec = _spec(tmp_path, """
[defaults]
altitude = 8
[vehicles.2]
path = "line:0,0,100,0"
speed = 2.0
controller = "pi"
offset = [0, 15]
home = [0, 40]
""", fleet_spacing=10.0)
    c1, c2, c3 = (spec.config_for(s) for s in (1, 2, 3))
    assert (c1.altitude, c2.altitude, c2.speed, c2.controller) == (8, 8, 2.0, "pi")
    assert c1.path_offset is None                                     # (1 - 1) x 10 m
    assert np.allclose(c2.make_path().points[0], [0, 15])             # its own offset
    p = spec.config_for(3).make_path().points
    base = CompanionConfig().make_path().points
    d = base[1] - base[0]
    right = np.array([-d[1], d[0]]) / np.hypot(*d)
    assert np.allclose(p - base, 20.0 * right)                        # (3 - 1) x 10 m to the right
    assert spec.homes_ne[2] == (0.0, 40.0)
    assert FleetSpec.load(CompanionConfig(fleet=True).validate()).config_for(7).path_offset is None


def test_fleet_file_gives_a_vehicle_its_identified_profile(tmp_path):
    """``profile`` per vehicle: each aircraft flown with the model `daif-mav identify` wrote."""
    prof = tmp_path / "v2.toml"
    prof.write_text('setpoint = "velocity"\nautopilot = "px4"\ndead_time_s = 0.12\nlag_s = 0.55\n')
    spec = _spec(tmp_path, f"[vehicles.2]\nprofile = '{prof}'\n")
    assert spec.config_for(1).profile_values is None
    assert (spec.config_for(2).profile_values["dead_time_s"], spec.config_for(2).profile_values["lag_s"]) == (0.12, 0.55)
    with pytest.raises(ConfigError, match="vehicles.3.profile") as e:
        _spec(tmp_path, f"[vehicles.3]\nprofile = '{tmp_path / 'none.toml'}'\n").config_for(3)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("text,needle", [
    ("[vehicles.2]\naltitude = -5\n", "vehicles.2.altitude must be a number >= 0"),
    ("[vehicles.2]\nwingspan = 3\n", "unknown key vehicles.2.wingspan"),
    ("[vehicles.x]\naltitude = 5\n", "vehicles.x: a system id 1..255"),
    ("[defaults]\ncontroller = \"lqr\"\n", "defaults.controller must be one of"),
    ("[vehicles.3]\noffset = [1]\n", "vehicles.3.offset"),
    ("[fleet]\n", "unknown key 'fleet'"),
    ("[vehicles.2\n", "not valid TOML"),
])
def test_a_bad_fleet_file_is_one_line_naming_the_key(tmp_path, text, needle):
    with pytest.raises(ConfigError, match="--fleet-file") as e:
        _spec(tmp_path, text)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_a_bad_fleet_file_on_the_command_line(tmp_path):
    p = tmp_path / "fleet.toml"
    p.write_text("[vehicles.4]\nspeed = \"fast\"\n")
    r = subprocess.run([sys.executable, "-m", "daif_mav", "companion", "--fleet", "--fleet-file", str(p)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "vehicles.4.speed" in r.stderr, r.stderr


@pytest.mark.parametrize("argv,needle", [
    (["--target-sysid", "1,2"], "add --fleet"),
    (["--fleet", "--target-sysid", "1,x"], "--target-sysid"),
    (["--fleet", "--target-sysid", "3,3"], "--target-sysid"),
    (["--separation-hold", "--fleet"], "--min-separation"),
    (["--min-separation", "5"], "add --fleet"),
    (["--fleet", "--workers", "0"], "--workers"),
])
def test_fleet_options_are_checked(argv, needle):
    from daif_mav.companion.config import add_arguments, from_args
    import argparse
    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(ConfigError, match=needle):
        from_args(p.parse_args(argv))


def _fake(sysid, pos, phase="tracking", home=None):
    v = Vehicle(CompanionConfig(quiet=True).validate(), sysid, out=io.StringIO())
    v.phase, v.stop_point_ned, v.home_lat_lon = phase, np.array(pos, dtype=float), home
    return v


def test_separation_watch_common_frame_warns_and_holds_the_higher_id():
    said = []
    watch = SeparationWatch(5.0, True, lambda text, *a: said.append(text))
    # 2 and 3: 10 m apart locally, but 3's home is 8 m west of 2's: 2 m apart in the common frame
    h2 = (47.0, 8.0)
    h3 = (47.0, 8.0 - np.degrees(8.0 / (WGS84_A * np.cos(np.radians(47.0)))))
    vs = {1: _fake(1, [100, 100, -5]), 2: _fake(2, [0, 0, -5], home=h2), 3: _fake(3, [0, 10, -5], home=h3)}
    watch.check(vs, now_s=0.0)
    assert watch.active == {(2, 3)} and watch.warnings == 1
    assert [s for s, v in vs.items() if v.held] == [3]  # neither moves: the higher id holds
    assert "vehicles 2 and 3" in said[0] and "vehicle 3 holds" in said[0]
    assert watch.min_distance_m == pytest.approx(2.0, abs=0.01)
    vs[3].stop_point_ned = np.array([0.0, 30.0, -5.0])
    watch.check(vs, now_s=0.5)  # apart, but held until apart for RELEASE_AFTER_S
    assert not watch.active and vs[3].held and "apart again" in said[-1]
    watch.check(vs, now_s=0.5 + RELEASE_AFTER_S)
    assert not vs[3].held
    # the one closing on the other holds, whichever its id: here 2 flies east towards 3
    vs[3].stop_point_ned = np.array([0.0, 10.0, -5.0])
    vs[2].velocity_ned = np.array([0.0, 2.0, 0.0])
    watch.check(vs, now_s=10.0)
    assert [s for s, v in vs.items() if v.held] == [2] and "vehicle 2 holds" in said[-1], said[-1]
    vs[3].velocity_ned = np.array([0.0, -1.0, 0.0])  # both closing: both hold
    watch.check(vs, now_s=10.1)
    assert [s for s, v in vs.items() if v.held] == [2, 3]
    # the fleet file's home wins over the autopilot's
    vs[3].stop_point_ned = np.array([0.0, 30.0, -5.0])
    watch.check(vs, now_s=20.0)
    spec = types.SimpleNamespace(homes_ne={3: (0.0, -27.0)})  # 3 m east of 2
    watch.check(vs, spec, now_s=20.1)
    assert watch.active == {(2, 3)} and watch.warnings == 3


def _converging_flight(tmp_path, hold: bool):
    """Vehicles 1 and 2 (homes 10 m apart) told to fly the same line in the common frame (2's
    path moved 10 m west): the closest true distance between them over the flight, and the
    fleet document."""
    fleet_file = tmp_path / "fleet.toml"
    fleet_file.write_text("[vehicles.2]\noffset = [0, -10]\n")
    closest = [math.inf]

    async def watch(companion, emus):
        e1, e2 = emus[1], emus[2]
        while True:  # the truths, in the common frame (2's home is 10 m east of 1's)
            p1, p2 = e1.truth().position, e2.truth().position + np.array([0.0, 10.0, 0.0])
            if -p1[2] > 2.0 and -p2[2] > 2.0:
                closest[0] = min(closest[0], float(np.linalg.norm(p1[:2] - p2[:2])))
            await asyncio.sleep(0.01)  # a sampler of the truths (not a wait for an event)

    cfg = CompanionConfig(fleet=True, arm=True, duration=10.0, quiet=True, settle=0.0, fleet_file=str(fleet_file),
                          min_separation=3.0, separation_hold=hold).validate()
    f = lockstep.run(asyncio.wait_for(fly_emulated(cfg, fleet_emulators(2, 2.0), during=watch), 90))
    return closest[0], f.metrics


def test_separation_hold_flown_keeps_converging_vehicles_apart(tmp_path):
    """Flown, not only unit-tested: without the hold the two close to well under a metre (the
    watch only warns); with it, vehicle 2 holds whenever their predicted positions come within
    3 m, and the true distance never falls far below it."""
    free, doc_free = _converging_flight(tmp_path, hold=False)
    held, doc_held = _converging_flight(tmp_path, hold=True)
    assert doc_free["fleet"]["separation_warnings"] >= 1 and free < 1.0, (free, doc_free["fleet"])
    assert doc_held["fleet"]["separation_warnings"] >= 1, doc_held["fleet"]
    assert held > 2.0, (held, doc_held["fleet"])
    v1 = next(v for v in doc_held["vehicles"] if v["sysid"] == 1)
    assert v1["rms_cross_track_m"] < BOUND_M, v1  # the lower id flew on


def test_close_pairs_and_flat_earth():
    pts = np.array([[0, 0, 0], [3, 0, 0], [10, 0, 0], [10, 4, 0.0]])
    assert [(i, j) for i, j, _ in close_pairs(pts, 5.0)] == [(0, 1), (2, 3)]
    home = home_from_global(47.0001, 8.0002, (11.1, 15.2, -5.0))
    assert ne_of((47.0001, 8.0002), home) == pytest.approx((11.1, 15.2), abs=1e-3)


def test_fleet_status_line_fits_80_columns_and_document_shape():
    vs = {s: _fake(s, [0, 0, -5]) for s in range(1, 101)}
    for v in vs.values():
        v.metrics.cross.append(0.1234)
        v.metrics.received = 123456
        v.metrics.window_latency_max_ms = 123.4
    vs[7].supervisor.failsafe = True
    vs[9].phase = "done"
    line = fleet_status_line(vs)
    assert len(line) < 80 and "fleet 100:" in line and "1 fs" in line and "1 off" in line, line
    doc = fleet_document(vehicle_documents(vs), cpu_s=2.0, wall_s=10.0)
    json.dumps(doc)
    assert len(doc["vehicles"]) == 100 and doc["fleet"]["telemetry_received"] == 100 * 123456
    assert doc["fleet"]["rms_cross_track_m"] == pytest.approx(0.1234)


@pytest.mark.wallclock
def test_workers_shard_the_fleet_behind_one_port(tmp_path):
    from daif_mav.link import free_udp_port
    port = free_udp_port()
    emu = subprocess.Popen([sys.executable, "-m", "daif_mav", "sim", "--vehicles", "3", "--connect",
                            f"udpout:127.0.0.1:{port}", "--speedup", "2", "--latency", "0.05",
                            "--arm-delay", "1", "--quiet"])
    try:
        r = subprocess.run([sys.executable, "-m", "daif_mav", "companion", "--fleet", "--workers", "2",
                            "--connect", f"udpin://127.0.0.1:{port}", "--arm", "--duration", "6",
                            "--settle", "2", "--quiet", "--metrics", str(tmp_path / "m.json")],
                           capture_output=True, text=True, timeout=90)
    finally:
        emu.terminate()
        emu.wait(10)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((tmp_path / "m.json").read_text())
    assert [v["sysid"] for v in doc["vehicles"]] == [1, 2, 3]
    # processes on the wall clock (not lockstep): what is tested is the sharding, so the tracking
    # bound is generous (a host at load 8 stalled the shards 30-40 ms: 0.25-0.4 m at 2x)
    assert all(v["rms_cross_track_m"] < 3 * BOUND_M and v["setpoints_per_sample"] >= 0.99 for v in doc["vehicles"]), doc
    fl = doc["fleet"]
    assert fl["workers"] == 2 and fl["tracked"] == 3 and fl["link"]["forwarded"] > 1000, fl


def test_workers_refuse_what_needs_one_process():
    r = subprocess.run([sys.executable, "-m", "daif_mav", "companion", "--fleet", "--workers", "2",
                        "--rrd", "x.rrd"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--workers" in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_a_vehicle_class_flies_something_else():
    """Companion(vehicle_class=...): each vehicle built by it (identification flies an excitation)."""
    made = []

    class Marked(Vehicle):
        def make_flight(self, profile):
            made.append(self.target_sysid)
            return super().make_flight(profile)

    from daif_mav.companion import Companion
    cfg = CompanionConfig(fleet=True, arm=True, duration=3.0, quiet=True, settle=1.0).validate()

    def build(cfg, sink=None, truth=None, configured_delay_s=None):
        return Companion(cfg, sink=sink, truth=truth, configured_delay_s=configured_delay_s, vehicle_class=Marked)

    f = lockstep.run(asyncio.wait_for(fly_emulated(cfg, fleet_emulators(2, 2.0), companion_class=build), 60))
    assert sorted(made) == [1, 2] and all(isinstance(v, Marked) for v in f.companion.vehicles.values())
    assert f.metrics["fleet"]["tracked"] == 2
