"""Missions: geodesy (against pymap3d), QGC plans and WPL files (and their refusals), the mission
path, the fence geometry, the emulator's mission protocol over a lossy loopback link, and flights
of the sample plans on the emulator at 150 ms each way."""

import asyncio
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from daif_mav.core.fence import Circle, Fence, Polygon, stopping_point
from daif_mav.core.geodesy import geodetic_to_ned, ned_to_geodetic
from daif_mav.core.mission import MissionError, load_mission, mission_path, parse_plan, parse_wpl
from daif_mav.core.mission_progress import track_difference_m
from daif_mav.core.mission_paths import SmoothPath

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
HOME = (47.397742, 8.545594, 488.0)


def plan_text(items, fence=None):
    return json.dumps({"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
                       "mission": {"items": items, "hoverSpeed": 2, "version": 2},
                       "geoFence": fence or {"circles": [], "polygons": [], "version": 2},
                       "rallyPoints": {"points": [], "version": 2}})


def wp(lat, lon, alt=10.0, cmd=16, frame=3):
    return {"type": "SimpleItem", "command": cmd, "frame": frame, "autoContinue": True,
            "params": [0, 0, 0, None, lat, lon, alt]}


# -- geodesy ------------------------------------------------------------------------------------
def test_geodetic_to_ned_matches_pymap3d_and_inverts():
    rng = np.random.default_rng(5)
    for _ in range(200):
        lat0, lon0, alt0 = rng.uniform(-80, 80), rng.uniform(-180, 180), rng.uniform(-100, 3000)
        lat, lon = lat0 + rng.uniform(-0.05, 0.05), lon0 + rng.uniform(-0.05, 0.05)
        alt = alt0 + rng.uniform(-200, 500)
        ours = np.array(geodetic_to_ned(lat, lon, alt, lat0, lon0, alt0), dtype=float)
        ref = np.array(pymap3d.geodetic2ned(lat, lon, alt, lat0, lon0, alt0))
        assert np.max(np.abs(ours - ref)) < 1e-6
        back = ned_to_geodetic(*ours, lat0, lon0, alt0)
        assert abs(back[0] - lat) < 1e-10 and abs(back[1] - lon) < 1e-10 and abs(back[2] - alt) < 1e-5


# -- parsing ------------------------------------------------------------------------------------
def test_sample_plan_parses_to_local_waypoints_speeds_and_rtl():
    m = load_mission("mission.plan", (EXAMPLES / "mission.plan").read_text())
    loc = m.to_local(HOME)
    assert len(loc.waypoints) == 6 and loc.end_action == "rtl" and loc.takeoff_alt_m == 10.0
    np.testing.assert_allclose(loc.waypoints[0].ned, [10, 0, -10], atol=0.01)
    np.testing.assert_allclose(loc.waypoints[3].ned, [10, 30, -12], atol=0.01)
    assert [w.speed_mps for w in loc.waypoints] == [2, 2, 3, 3, 1.5, 1.5]  # two DO_CHANGE_SPEED
    assert loc.waypoints[4].hold_s == 2.0


def test_amsl_frame_and_wpl_file():
    la, lo, _ = ned_to_geodetic(20.0, -10.0, 0.0, *HOME)
    m = parse_plan(plan_text([wp(la, lo, 498.0, frame=0), wp(la, lo + 1e-4, 10.0)]), "p")
    loc = m.to_local(HOME)
    np.testing.assert_allclose(loc.waypoints[0].ned, [20, -10, -10], atol=1e-3)
    wpl = "QGC WPL 110\n" + "\n".join([
        f"0\t1\t0\t16\t0\t0\t0\t0\t{HOME[0]}\t{HOME[1]}\t{HOME[2]}\t1",
        f"1\t0\t3\t16\t0\t0\t0\t0\t{la:.8f}\t{lo:.8f}\t10\t1",
        f"2\t0\t3\t16\t0\t0\t0\t0\t{la:.8f}\t{lo + 1e-4:.8f}\t10\t1",
        "3\t0\t2\t21\t0\t0\t0\t0\t0\t0\t0\t1"])
    loc = parse_wpl(wpl, "w.waypoints").to_local(HOME)
    assert len(loc.waypoints) == 2 and loc.end_action == "land"


@pytest.mark.parametrize("text, words", [
    ("{ not json", ["not JSON"]),
    (plan_text([wp(47.4, 8.5), {**wp(47.4, 8.51), "command": 9999}]), ["mission item 2", "unknown command id 9999"]),
    (plan_text([wp(47.4, 8.5), {"type": "ComplexItem", "complexItemType": "survey"}]), ["mission item 2", "survey"]),
    (plan_text([wp(47.4, 8.5), wp(None, None)]), ["mission item 2", "no coordinates"]),
    (plan_text([wp(47.4, 8.5), wp(47.4, 8.51, frame=10)]), ["mission item 2", "GLOBAL_TERRAIN_ALT"]),
    (plan_text([wp(47.4, 8.5), wp(47.4, 8.51)],
               {"polygons": [{"inclusion": True, "polygon": [[47.4, 8.5], [47.41, 8.5]]}], "circles": []}),
     ["fence polygon 1", "not a closed polygon"]),
])
def test_bad_plans_are_refused_by_name_with_exit_2(tmp_path, text, words):
    with pytest.raises(MissionError) as exc:
        load_mission("bad.plan", text)
    for w in words:
        assert w in str(exc.value)
    f = tmp_path / "bad.plan"
    f.write_text(text)
    r = subprocess.run([sys.executable, "-m", "daif_mav", "companion", "--path", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and all(w in lines[0] for w in words), r.stderr


# -- path and fence geometry ----------------------------------------------------------------------
def test_smooth_path_turns_within_half_the_acceptance_at_bounded_acceleration():
    pts = [[0, 0, -10], [20, 0, -10], [20, 20, -10], [0, 20, -12], [5, 5, -10]]
    p = SmoothPath(pts, [2, 3, 1.5, 2], 1.0, acceptance_m=[1, 1, 2, 1, 1])
    t = np.arange(0, p.duration_s, 0.005)
    S = p.state(t)
    speed = np.linalg.norm(S[:, 3:], axis=1)
    assert speed.max() <= 3.0 + 1e-9 and speed[0] == 0 and np.linalg.norm(p.state(p.duration_s)[3:]) == 0
    acc = np.linalg.norm(np.diff(S[:, 3:], axis=0) / 0.005, axis=1)
    assert acc.max() <= 1.0 + 1e-6
    for i, a in [(1, 1), (2, 2), (3, 1)]:
        d = np.linalg.norm(S[:, :3] - pts[i], axis=1).min()
        assert 0.4 * a <= d <= 0.5 * a + 1e-3  # cut inside, never past: within half the radius
    # legs at their speeds: the middle of leg 2 at 3 m/s
    k = np.argmin(np.abs(S[:, 0] - 20) + np.abs(S[:, 1] - 10))
    assert speed[k] == pytest.approx(3.0)
    assert p.cross_track([10, 0.3]) == pytest.approx(0.3) and p.cross_track([10, -0.3]) == pytest.approx(-0.3)


def test_fence_contains_allows_and_breach():
    f = Fence([Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], True), Circle((5, 5), 1.0, False)])
    assert f.contains((2, 2)) and not f.contains((5, 5.5)) and not f.contains((11, 5))
    assert f.allows((2, 2), (8, 2)) and not f.allows((2, 5), (8, 5)) and not f.allows((2, 2), (12, 2))
    assert f.breach_m((11, 5)) == pytest.approx(1.0) and f.breach_m((5, 5.5)) == pytest.approx(0.5)
    assert f.allows((10.2, 5), (9, 5))       # a slight breach: only the way back is allowed
    assert not f.allows((10.2, 5), (11, 5))
    np.testing.assert_allclose(stopping_point([0, 0, 0], [2, 0, 0], 0.25, 2.5), [0.8, 0, 0])


# -- the emulator's mission protocol -------------------------------------------------------------
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_upload_and_download_over_a_lossy_link(autopilot):
    from tests.emulator_fixture import running
    from daif_mav.link.linkmodel import LinkParams
    from daif_mav.link.mission import FENCE, MISSION, MissionClient, plan_items

    mission = load_mission("fenced.plan", (EXAMPLES / "fenced.plan").read_text())
    async with running(wait_heartbeat=True, autopilot=autopilot, speedup=4.0, seed=3,
                       link=LinkParams(latency_up_s=0.05, latency_down_s=0.05, loss_up=0.2, loss_down=0.2)
                       ) as (emu, cli):
        client = MissionClient(cli.send, 1, 1, timeout_s=lambda: 0.3, retries=40)

        async def pump():
            while True:
                client.feed((await cli.recv(5.0)).msg)

        task = asyncio.create_task(pump())
        try:
            items, fence = plan_items(mission, HOME, ardupilot=autopilot == "ardupilot")
            await asyncio.wait_for(client.upload(items, MISSION), 30)
            await asyncio.wait_for(client.upload(fence, FENCE), 30)
            got = await asyncio.wait_for(client.download(MISSION), 30)
            got_fence = await asyncio.wait_for(client.download(FENCE), 30)
        finally:
            task.cancel()
        assert client.counters["retries"] > 0  # the loss was there, and retried through
        assert [(g.command, round(g.lat, 7), round(g.lon, 7)) for g in got] == \
            [(i.command, round(i.lat, 7), round(i.lon, 7)) for i in items]
        assert [g.command for g in got_fence] == [f.command for f in fence] and len(fence) == 5
        if autopilot == "ardupilot":  # item 0 is home
            assert got[0].lat == pytest.approx(emu.config.home.lat_deg, abs=1e-7)


# -- flights (at 2x: a loaded host's stalls are simulated time) -----------------------------------
def fly(path, autopilot="px4", during=None, speedup=2.0, airframe=None, in_lockstep=False, **kw):
    from daif_mav.companion import CompanionConfig
    from daif_mav.link import lockstep
    from daif_mav.link.linkmodel import LinkParams
    from daif_mav.sim.emulator.emulator import EmulatorConfig
    from daif_mav.sitl import fly_sitl
    cfg = CompanionConfig(path=str(path), arm=True, duration=300, quiet=True, **kw).validate()
    truth = f"/tmp/daif-mission-truth-{id(cfg)}.csv"
    emu = EmulatorConfig(autopilot=autopilot, speedup=1.0 if in_lockstep else speedup, seed=1,
                         sensor_noise=(0.02, 0.02), arm_delay_s=1.0, airframe=airframe,
                         link=LinkParams(latency_up_s=0.15, latency_down_s=0.15), truth_path=truth,
                         truth_rate_hz=50)
    if in_lockstep:
        f = lockstep.run(fly_sitl(cfg, emu, during=during))
    else:
        f = asyncio.run(asyncio.wait_for(fly_sitl(cfg, emu, during=during), 240 / speedup))
    rows = list(csv.DictReader(open(truth)))
    Path(truth).unlink()
    track = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in rows])
    return f, track


def check_mission(doc):
    m = doc["mission"]
    assert m["complete"] and m["all_reached"], m["waypoints"]
    for w in m["waypoints"]:
        assert w["closest_m"] <= w["acceptance_m"] and w["corner_overshoot_m"] <= w["acceptance_m"]
    for leg in m["legs"]:
        assert leg["rms_cross_track_m"] <= 0.1, leg
    assert m["end_action"] == {"action": "rtl", "result": 0, "accepted": True}


@pytest.mark.timeout(600)  # two lockstep flights of a minute each: CPU time, slow on a busy host
def test_plan_and_autopilot_mission_fly_the_same_track():
    # on the preset fitted to real PX4 SIH (in lockstep): its velocity integral against SIH's drag
    # follows a speed change seconds late and after a corner still pushes along the old leg;
    # with the lag model and the target's velocity as the feed-forward the legs were 0.3-0.4 m
    # and the corners overshot by 0.8-1.0 m. The autopilot's model and its inverse along the path:
    from daif_mav.sim.emulator.autopilot import preload_mission
    plan = EXAMPLES / "mission.plan"
    f1, track1 = fly(plan, airframe="px4-sih", in_lockstep=True)
    check_mission(f1.metrics)
    assert f1.metrics["autopilot_model"]["model"] == "autopilot"
    assert max(w["corner_overshoot_m"] for w in f1.metrics["mission"]["waypoints"]) < 0.3
    assert f1.metrics["saturations"] == 0 and f1.metrics["setpoints_clamped"] == 0
    assert f1.metrics["approach"]["saturations"] == 0 and f1.emulator.autopilot.mode.name == "RTL"
    mission = load_mission(str(plan), plan.read_text())

    async def upload(companion, emu):  # as a GCS had uploaded it before the companion asks
        preload_mission(emu.autopilot, mission)

    f2, track2 = fly("autopilot", during=upload, airframe="px4-sih", in_lockstep=True)
    check_mission(f2.metrics)
    # the same track: each flight's offset from the planned path as a function of the distance
    # along it (the samples near the plan, between its ends), the second against the first
    planned = mission_path(mission.to_local(HOME), accel_m_s2=1.0)
    rms, covered = track_difference_m(planned, track1[::2], track2[::2])
    assert covered > 0.9 and rms < 0.05


@pytest.mark.timing  # flights: run on their own (README's test command), as the other timing checks
def test_fenced_plan_holds_at_the_boundaries_and_finishes_the_inside_legs():
    plan = EXAMPLES / "fenced.plan"
    f, track = fly(plan)
    fence = load_mission(str(plan), plan.read_text()).to_local(HOME).fence
    breach = max(fence.breach_m(p[:2]) for p in track)
    assert breach <= 0.5
    doc = f.metrics
    assert doc["fence"]["holds"] >= 2 and doc["fence"]["rejoins"] >= 2
    assert doc["approach"]["saturations"] == 0
    assert doc["mission"]["waypoints"][-1]["reached"]  # the last legs, inside, flown


@pytest.mark.timing  # flights: run on their own (README's test command), as the other timing checks
def test_far_start_is_refused_and_a_30m_start_is_approached(tmp_path):
    from daif_mav.errors import PathRefused
    for dist, ok in ((2000.0, False), (30.0, True)):
        pts = [ned_to_geodetic(dist, 0, 0, *HOME), ned_to_geodetic(dist + 10, 0, 0, *HOME)]
        f = tmp_path / f"start{dist:g}.plan"
        f.write_text(plan_text([wp(la, lo) for la, lo, _ in pts]))
        if not ok:
            with pytest.raises(PathRefused) as exc:
                fly(f)
            assert "2000 m" in str(exc.value) and "--max-approach 500 m" in str(exc.value)
            assert "\n" not in str(exc.value)
        else:
            fl, _ = fly(f, speedup=2.0)
            a = fl.metrics["approach"]
            assert a["distance_m"] == pytest.approx(30, abs=1.5) and a["saturations"] == 0
            assert fl.metrics["setpoints_clamped"] == 0 and fl.metrics["mission"]["all_reached"]
