"""The companion against REAL autopilots (issue 10): ArduCopter SITL and PX4 SITL (SIH), each
behind `daif-mav proxy` adding 150 ms each way, everything in a private network namespace.

Opt-in: the binaries are not part of the project. Set
    DAIF_ARDUCOPTER   an ArduCopter SITL binary (build/sitl/bin/arducopter); its defaults file is
                      found beside the build, or set DAIF_ARDUCOPTER_DEFAULTS
    DAIF_PX4          a PX4 px4_sitl_default build directory (bin/px4, etc/)
and run `python -m pytest -m real_sitl -n 2` (each flight has its own namespace, so they run side
by side). Each test runs `python -m daif_mav.real_sitl` (also what measured the figures in docs/measurements.md) and
reads its JSON: exit status, metrics, and every setpoint the companion's tlog recorded.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"
ENV = {"ardupilot": "DAIF_ARDUCOPTER", "px4": "DAIF_PX4"}

pytestmark = [pytest.mark.real_sitl, pytest.mark.timeout(420)]


def fly(autopilot: str, *args: str, tmp_path: Path) -> dict:
    var = ENV[autopilot]
    if not os.environ.get(var):
        pytest.skip(f"{var} is not set (path of a real {autopilot} SITL build)")
    if os.geteuid() != 0 and shutil.which("unshare") is None:
        pytest.skip("needs unshare for a private network namespace")
    proc = subprocess.run([sys.executable, "-m", "daif_mav.real_sitl", "--autopilot", autopilot, "--out", str(tmp_path), *args],
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    result["companion_log"] = (tmp_path / "companion.log").read_text(errors="replace")
    return result


def assert_bounded(r: dict, max_speed: float = 5.0, max_accel: float = 2.5) -> None:
    tl = r["tlog"]
    assert tl["setpoints"] > 100, tl
    assert tl["non_finite"] == 0 and tl["over_limit"] == 0, tl
    assert tl["max_speed_m_s"] <= max_speed + 1e-4 and tl["max_accel_m_s2"] <= max_accel + 1e-4, tl


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_cold_boot_to_tracking(autopilot, tmp_path):
    """Companion started 1.5 s after a cold-booted SITL: waits for the position estimate, arms,
    takes off, tracks for 20 s, exits 0."""
    r = fly(autopilot, "--duration", "20", tmp_path=tmp_path)
    m = r["metrics"]
    assert r["exit_status"] == 0, r["companion_log"][-2000:]
    assert r["companion_started_s"] <= 2.0
    assert m["duration_s"] == pytest.approx(20.0, abs=0.3) and m["operator_takeover"] is None, m
    assert m["delay_estimate_s"] > 0.3, m  # the 2 x 150 ms of the proxy are measured
    assert_bounded(r)
    # Bounds with margin over what README reports for these builds (see "Real autopilots")
    bound = {"ardupilot": (0.05, 0.1), "px4": (0.6, 0.6)}[autopilot]
    assert m["rms_cross_track_m"] < bound[0] and m["rms_along_track_m"] < bound[1], m


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_operator_takeover_stops_the_companion(autopilot, tmp_path):
    """The operator switches to RTL from a second MAVLink client mid-track: the companion's last
    setpoint leaves no later than the HEARTBEAT that shows it, nothing follows, exit status 3."""
    r = fly(autopilot, "--duration", "30", "--takeover-after", "6", tmp_path=tmp_path)
    m = r["metrics"]
    assert r["exit_status"] == 3, r["companion_log"][-2000:]
    assert m["operator_takeover"]["reason"] == "mode changed to RTL", m
    assert 5.0 < m["operator_takeover"]["flight_time_s"] < 8.0, m
    tl = r["tlog"]
    assert tl["sent_after_takeover"] == [], tl       # no setpoint, no mode or hold command
    assert r["stop_after_notice_s"] <= 0.0, r        # stopped on the HEARTBEAT that showed it
    assert r["stop_after_change_s"] < 0.15 + 0.1, r  # downlink + a telemetry period or two
    assert_bounded(r)


def test_ctrl_c_holds_and_exits_zero(tmp_path):
    r = fly("ardupilot", "--duration", "60", "--interrupt-after", "5", tmp_path=tmp_path)
    assert r["exit_status"] == 0
    assert r["metrics"] is not None and 4.0 < r["metrics"]["duration_s"] < 7.0, r["metrics"]
    assert "sent hold (LOITER): accepted" in r["companion_log"]
    assert_bounded(r)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_operator_flies_and_hands_over(autopilot, tmp_path):
    """Without --arm: the operator (a second client) arms (Copter: in GUIDED), waits 3 s on the
    ground, takes off (PX4: then OFFBOARD); the companion tracks only once airborne. On Copter it
    sends nothing before; PX4 needs its zero-velocity stream to accept OFFBOARD."""
    r = fly(autopilot, "--duration", "15", "--operator-flies", tmp_path=tmp_path)
    assert r["exit_status"] == 0, r["companion_log"][-2000:]
    op = r["operator"]
    assert op["takeoff"] == 0 and op["phase_on_ground"] == 0, op  # not tracking while on the ground
    assert op.get("guided", 0) == 0 and op.get("offboard", 0) == 0, op
    if autopilot == "ardupilot":
        assert r["tlog"]["first_setpoint_altitude_m"] > 0.5, r["tlog"]
    assert r["metrics"]["duration_s"] == pytest.approx(15.0, abs=0.3), r["metrics"]
    assert r["metrics"]["rms_cross_track_m"] < {"ardupilot": 0.05, "px4": 0.6}[autopilot], r["metrics"]
    assert_bounded(r)


@pytest.mark.parametrize("controller", ["daif", "daif+", "ppd", "smith", "pi", "aifc", "onboard"])
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_every_controller_stays_within_the_limits(autopilot, controller, tmp_path):
    r = fly(autopilot, "--duration", "15", "--controller", controller, tmp_path=tmp_path)
    assert r["exit_status"] == 0, r["companion_log"][-2000:]
    assert_bounded(r)


def test_identify_real_arducopter_live_and_from_its_own_log(tmp_path):
    """`daif-mav identify --arm` through the proxy's 150 ms each way: a <= 10 s excitation, the
    autopilot's own dead time (the link kept apart) and lag; the same from the companion's tlog
    and from ArduCopter's own .bin (GUIP against PSCN/PSCE). Measured (README): first order
    ~300 ms + ~420 ms, 63 % at ~0.72 s after arrival whichever model."""
    r = fly("ardupilot", "--identify", tmp_path=tmp_path)
    assert r["exit_status"] == 0, r["companion_log"][-2000:]
    ident = r["identify"]
    for source in ("live", "tlog", "autopilot_log"):
        doc = ident[source]
        assert doc and doc["ok"], (source, doc)
        fit = doc["profile"]["fit"]
        assert fit["span_s"] <= 10.5
        # the step's 63 % point after arrival: dead time + dominant time constant
        t63 = doc["profile"]["dead_time_s"] + doc["profile"]["lag_s"]
        assert 0.55 < t63 < 0.9, (source, doc["profile"])
    assert ident["autopilot_log"]["log"].lower().endswith(".bin")
    assert ident["live"]["profile"]["fit"]["link_one_way_s"] == pytest.approx(0.15, abs=0.03)
    # the link's 150 ms each way is not in the dead time: live and the autopilot's own log agree
    # (the profile's headline is the first-order fit: its dead time is the profile's)
    assert ident["live"]["profile"]["fit"]["model"] == ident["autopilot_log"]["profile"]["fit"]["model"] == "first-order"
    assert abs(ident["live"]["profile"]["dead_time_s"] - ident["autopilot_log"]["profile"]["dead_time_s"]) < 0.03


def _gust_figures(r: dict) -> dict:
    sys.path.insert(0, str(TOOLS))   # tools/gust_flights.py and its sibling gust_floor.py
    import gust_flights
    return gust_flights.figures(r, 0.15, gust=True)


def test_arducopter_reads_its_model_and_daif_plus_rejects_a_gust_no_worse_than_ppd(tmp_path):
    """Issue 20 on real ArduCopter: the companion reads the parameters of its autopilot model,
    and through a 6 m/s wind from the east for 5 s across the 45 deg line `daif+` (on that
    model) peaks no higher than `ppd`, with a calm flight before the gust (measured: 0.306 vs
    0.310 m, calm 0.0011 m; README "The autopilot in the model")."""
    peaks = {}
    for controller in ("daif+", "ppd"):
        r = fly("ardupilot", "--controller", controller, "--duration", "25", "--wind", "6,90,12,5",
                tmp_path=tmp_path / controller)
        assert r["exit_status"] == 0, r["companion_log"][-2000:]
        assert_bounded(r)
        fig = _gust_figures(r)
        peaks[controller] = fig["gust_peak_m"]
        if controller == "daif+":
            model = r["metrics"]["autopilot_model"]
            assert model["model"] == "autopilot" and model["missing"] == [], model
            assert model["parameters"]["PSC_JERK_XY"] > 0 and "autopilot model from its parameters" in r["companion_log"]
            assert fig["calm_rms_cross_m"] < 0.005, fig
    assert peaks["daif+"] <= peaks["ppd"] * 1.02, peaks


def test_arducopter_turbulence_is_flown_bounded(tmp_path):
    """SIM_WIND_TURB 2 on a 4 m/s mean wind: `daif+` on the autopilot model stays on the line
    (every setpoint bounded, RMS cross-track well under a metre)."""
    r = fly("ardupilot", "--controller", "daif+", "--duration", "30", "--wind", "4,90,0", "--turbulence", "2",
            tmp_path=tmp_path)
    assert r["exit_status"] == 0, r["companion_log"][-2000:]
    assert_bounded(r)
    assert r["metrics"]["rms_cross_track_m"] < 0.3, r["metrics"]
