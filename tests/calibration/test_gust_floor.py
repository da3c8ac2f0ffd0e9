"""tools/gust_floor.py --tlog: the gust floor through a jerk-limited setpoint shaper, read from a
flight's tlog (real MAVLink frames written with pymavlink), against its closed form."""

import importlib.util
import json
import math
import os

import pytest
from pymavlink.dialects.v20 import common as mavlink

from daif_mav.link.tlog import TlogWriter

_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(__file__))), "tools", "gust_floor.py")
_spec = importlib.util.spec_from_file_location("gust_floor", _PATH)
gust_floor = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(gust_floor)

DT, T_WIND, V_PUSH = 0.02, 5.005, 0.5


def write_flight(path, v_push=V_PUSH, t_wind=T_WIND, duration_s=10.0):
    """North at 1 m/s on setpoints that hold (vx 1); from ``t_wind`` the wind pushes west at
    ``v_push`` and nothing corrects it. 50 Hz samples stamped with vehicle time."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(path) as log:
        for i in range(int(duration_s / DT) + 1):
            t = i * DT
            east = -v_push * max(0.0, t - t_wind)
            ve = -v_push if t > t_wind else 0.0
            usec = 1_000_000_000 + int(t * 1e6)
            log.write(mav.local_position_ned_encode(int(round(t * 1000)), t, east, -5.0, 1.0, ve, 0.0).pack(mav), usec)
            log.write(mav.set_position_target_local_ned_encode(int(round(t * 1000)), 1, 1, 1, 0x0DC7,
                                                                0, 0, 0, 1.0, 0.0, 0.0, 0, 0, 0, 0, 0).pack(mav), usec + 1)


def closed_form(latency_s, jerk, v_push=V_PUSH):
    """max over t of v (t - t_w) - J (t - t_c)^3 / 6 on the tool's clock (0 = the last sample
    before the push is seen, 0.005 s before the push): at t_c + sqrt(2 v / J)."""
    lead = T_WIND - 5.0
    t_c = DT + 2 * latency_s          # the push is first seen one sample later, then a round trip
    s = math.sqrt(2 * v_push / jerk)
    return v_push * (t_c - lead) + (2.0 / 3.0) * v_push * s


@pytest.mark.parametrize("latency_s,jerk", [(0.15, 5.0), (0.1, 5.0), (0.15, 20.0)])
def test_floor_matches_its_closed_form(tmp_path, latency_s, jerk):
    path = tmp_path / "held.tlog"
    write_flight(path)
    held = gust_floor.held_response(str(path))
    assert held["seen_s"] == pytest.approx(DT, abs=1e-6)
    row = gust_floor.shaped_floor(held, latency_s, jerk)
    assert row["first_correction_s"] == pytest.approx(DT + 2 * latency_s, abs=1e-3)
    # the tool takes the max over the 50 Hz samples: within 1 mm of the continuous maximum
    assert row["floor_m"] == pytest.approx(closed_form(latency_s, jerk), abs=1e-3)
    assert row["held_peak_m"] == pytest.approx(V_PUSH * (10.0 - T_WIND), abs=1e-3)


def test_a_longer_link_or_a_softer_shaper_raises_the_floor(tmp_path):
    path = tmp_path / "held.tlog"
    write_flight(path)
    held = gust_floor.held_response(str(path))
    f = {(L, J): gust_floor.shaped_floor(held, L, J)["floor_m"] for L in (0.1, 0.2) for J in (2.0, 8.0)}
    assert f[(0.2, 2.0)] > f[(0.1, 2.0)] and f[(0.2, 8.0)] > f[(0.1, 8.0)]
    assert f[(0.1, 2.0)] > f[(0.1, 8.0)] and f[(0.2, 2.0)] > f[(0.2, 8.0)]


def test_cli_prints_json_and_refuses_a_flight_without_a_gust(tmp_path, capsys):
    path = tmp_path / "held.tlog"
    write_flight(path)
    assert gust_floor.main(["--tlog", str(path), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["floor_m"] == pytest.approx(closed_form(0.15, 5.0), abs=1e-3)
    calm = tmp_path / "calm.tlog"
    write_flight(calm, v_push=0.0)
    assert gust_floor.main(["--tlog", str(calm)]) == 2
    assert "no wind step found" in capsys.readouterr().err
    assert gust_floor.main(["--tlog", str(tmp_path / "missing.tlog")]) == 2
    assert "missing.tlog" in capsys.readouterr().err
    assert gust_floor.main(["--tlog", str(path), "--jerk", "0"]) == 2


@pytest.mark.parametrize("preset,each_way_s", [("racer", 0.5), ("arducopter", 0.1)])
def test_no_controller_flown_offline_beats_the_shaped_floor(preset, each_way_s):
    """The bound through the preset's shaper holds for every controller flown against it (the
    sweeps' 6 m/s side step): on the racer at 0.5 s it is within 10 % of `daif`'s peak, so a
    bound that is not one (the shaper's reach left out, or counted against the controller) fails."""
    from daif_mav.sim.closed_loop import airframe_scenario, simulate_batch
    from daif_mav.sim.sweep import WIND_CASES

    row = next(r for r in gust_floor.floors(6.0, [each_way_s]) if r["airframe"] == preset)
    assert row["shaped_floor_m"] >= row["floor_m"]
    for controller in ("ppd", "daif", "daif+"):
        m = simulate_batch([airframe_scenario(controller, preset, 2 * each_way_s, wind=WIND_CASES["step"],
                                              duration_s=18.0)])[0]
        assert m["disturbance_peak_m"] >= row["shaped_floor_m"], (controller, m["disturbance_peak_m"], row)
